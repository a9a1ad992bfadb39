//! remap's maps for one frame: every output pixel's undistorted viewing ray through a
//! plane's homography, into the texture's coordinates in OpenCV's fixed point ((x, y)
//! in 16-bit integers and the 5-bit fractions as an index into remap's interpolation
//! table, as `cv::convertMaps` makes them).
//!
//! This is most of the render's arithmetic (a division per pixel), so CPUs with AVX2
//! take eight pixels at a time. Both paths do the same IEEE single-precision operations
//! in the same order (nothing is fused), so their maps are the same bit for bit, and a
//! run renders the same frames on any x86-64 machine.

use nalgebra::Matrix3;
use opencv::core::{self, Mat};
use opencv::prelude::*;

use crate::error::{Error, Result};

/// Fills the maps inside `roi` from the rays (row-major, rows of `width`) through
/// homography `hm`; a ray that misses the plane gets (`outside`, `outside`).
pub fn fill_maps(rays: &[[f32; 2]], width: usize, roi: core::Rect, hm: &Matrix3<f64>, maps: &mut [Mat; 2], outside: i16) -> Result<()> {
    let cv = |e: opencv::Error| Error::Render(e.to_string());
    let h: [f32; 9] = std::array::from_fn(|i| hm[(i / 3, i % 3)] as f32);
    let [xy, frac] = maps;
    let xy = xy.data_typed_mut::<core::Vec2s>().map_err(cv)?;
    let frac = frac.data_typed_mut::<u16>().map_err(cv)?;
    let (x0, n) = (roi.x as usize, roi.width as usize);
    for row in roi.y as usize..(roi.y + roi.height) as usize {
        let span = row * width + x0..row * width + x0 + n;
        let (rays, xy, frac) = (&rays[span.clone()], &mut xy[span.clone()], &mut frac[span]);
        #[cfg(target_arch = "x86_64")]
        if std::is_x86_feature_detected!("avx2") {
            // SAFETY: the CPU has AVX2, checked just above.
            unsafe { avx2::fill_row(rays, &h, xy, frac, outside) };
            continue;
        }
        fill_row(rays, &h, xy, frac, outside);
    }
    Ok(())
}

/// A ray through homography `h`, in 1/32 texel, and whether it meets the plane in
/// front of the camera.
#[inline(always)]
fn project_ray(h: &[f32; 9], [x, y]: [f32; 2]) -> (f32, f32, bool) {
    let w = h[6] * x + h[7] * y + h[8];
    let inv = 32.0 / w.max(1e-9);
    (((h[0] * x + h[1] * y + h[2]) * inv).clamp(-1.0e6, 1.0e6), ((h[3] * x + h[4] * y + h[5]) * inv).clamp(-1.0e6, 1.0e6), w > 1e-9)
}

/// One pixel's map entries from its projection.
#[inline(always)]
fn fixed_point((u, v, ok): (f32, f32, bool), outside: i16) -> (core::Vec2s, u16) {
    if !ok {
        return (core::Vec2s::from([outside, outside]), 0);
    }
    let iu = floor_to_i32(u + 0.5);
    let iv = floor_to_i32(v + 0.5);
    let xy = core::Vec2s::from([(iu >> 5).clamp(-32768, 32767) as i16, (iv >> 5).clamp(-32768, 32767) as i16]);
    (xy, (((iv & 31) << 5) | (iu & 31)) as u16)
}

/// The portable path, a pixel at a time (and the AVX2 path's last few pixels).
fn fill_row(rays: &[[f32; 2]], h: &[f32; 9], xy: &mut [core::Vec2s], frac: &mut [u16], outside: i16) {
    for ((ray, xy), frac) in rays.iter().zip(xy).zip(frac) {
        (*xy, *frac) = fixed_point(project_ray(h, *ray), outside);
    }
}

/// floor() without libm: the baseline x86-64 target has no rounding instruction.
#[inline(always)]
fn floor_to_i32(x: f32) -> i32 {
    let t = x as i32;
    t - ((t as f32) > x) as i32
}

#[cfg(target_arch = "x86_64")]
mod avx2 {
    use std::arch::x86_64::*;

    use opencv::core;

    /// `super::fill_row`, eight pixels at a time, operation for operation.
    #[target_feature(enable = "avx2")]
    pub fn fill_row(rays: &[[f32; 2]], h: &[f32; 9], xy: &mut [core::Vec2s], frac: &mut [u16], outside: i16) {
        let n = rays.len().min(xy.len()).min(frac.len());
        let lanes = n / 8 * 8;
        let k = |i: usize| _mm256_set1_ps(h[i]);
        let (h0, h1, h2, h3, h4, h5, h6, h7, h8) = (k(0), k(1), k(2), k(3), k(4), k(5), k(6), k(7), k(8));
        let (tiny, scale, half) = (_mm256_set1_ps(1e-9), _mm256_set1_ps(32.0), _mm256_set1_ps(0.5));
        let (lo, hi) = (_mm256_set1_ps(-1.0e6), _mm256_set1_ps(1.0e6));
        let (i16_min, i16_max) = (_mm256_set1_epi32(-32768), _mm256_set1_epi32(32767));
        let (low5, low16) = (_mm256_set1_epi32(31), _mm256_set1_epi32(0xffff));
        let outside_pair = _mm256_set1_epi32(((outside as u16 as u32) | ((outside as u16 as u32) << 16)) as i32);
        let floor = |x: __m256| {
            let t = _mm256_cvttps_epi32(x);
            // t - (t > x): the comparison's mask is -1 where true.
            _mm256_add_epi32(t, _mm256_castps_si256(_mm256_cmp_ps::<_CMP_GT_OQ>(_mm256_cvtepi32_ps(t), x)))
        };
        let mut j = 0;
        while j < lanes {
            // x0 y0 .. x3 y3 | x4 y4 .. x7 y7, deinterleaved into pixel order.
            // SAFETY: j + 8 <= n, so the 16 floats of rays[j..j + 8] are in the slice.
            let (a, b) = unsafe {
                let p = rays.as_ptr().add(j) as *const f32;
                (_mm256_loadu_ps(p), _mm256_loadu_ps(p.add(8)))
            };
            let order = |v: __m256| _mm256_castpd_ps(_mm256_permute4x64_pd::<0b11_01_10_00>(_mm256_castps_pd(v)));
            let x = order(_mm256_shuffle_ps::<0b10_00_10_00>(a, b));
            let y = order(_mm256_shuffle_ps::<0b11_01_11_01>(a, b));
            let w = _mm256_add_ps(_mm256_add_ps(_mm256_mul_ps(h6, x), _mm256_mul_ps(h7, y)), h8);
            let inv = _mm256_div_ps(scale, _mm256_max_ps(w, tiny));
            let clamp = |v: __m256| _mm256_min_ps(_mm256_max_ps(v, lo), hi);
            let u = clamp(_mm256_mul_ps(_mm256_add_ps(_mm256_add_ps(_mm256_mul_ps(h0, x), _mm256_mul_ps(h1, y)), h2), inv));
            let v = clamp(_mm256_mul_ps(_mm256_add_ps(_mm256_add_ps(_mm256_mul_ps(h3, x), _mm256_mul_ps(h4, y)), h5), inv));
            let ok = _mm256_castps_si256(_mm256_cmp_ps::<_CMP_GT_OQ>(w, tiny));
            let (iu, iv) = (floor(_mm256_add_ps(u, half)), floor(_mm256_add_ps(v, half)));
            let sat = |i: __m256i| _mm256_min_epi32(_mm256_max_epi32(_mm256_srai_epi32::<5>(i), i16_min), i16_max);
            // (x, y) as two little-endian i16 in each 32-bit lane: a Vec2s.
            let pair = _mm256_or_si256(_mm256_and_si256(sat(iu), low16), _mm256_slli_epi32::<16>(sat(iv)));
            let pair = _mm256_blendv_epi8(outside_pair, pair, ok);
            // SAFETY: xy[j..j + 8] is 32 bytes inside the slice (j + 8 <= n).
            unsafe { _mm256_storeu_si256(xy.as_mut_ptr().add(j) as *mut __m256i, pair) };
            let f = _mm256_or_si256(_mm256_slli_epi32::<5>(_mm256_and_si256(iv, low5)), _mm256_and_si256(iu, low5));
            let f = _mm256_and_si256(f, ok);
            let packed = _mm_packus_epi32(_mm256_castsi256_si128(f), _mm256_extracti128_si256::<1>(f));
            // SAFETY: frac[j..j + 8] is 16 bytes inside the slice.
            unsafe { _mm_storeu_si128(frac.as_mut_ptr().add(j) as *mut __m128i, packed) };
            j += 8;
        }
        super::fill_row(&rays[lanes..n], h, &mut xy[lanes..n], &mut frac[lanes..n], outside);
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::{Isometry3, UnitQuaternion, Vector3};
    use vision_contract::camera::{CameraModel, Distortion, Mount};

    fn camera() -> CameraModel {
        CameraModel {
            name: "t".into(),
            width: 322,
            height: 240,
            fx: 300.0,
            fy: 300.0,
            cx: 160.5,
            cy: 119.5,
            distortion: Distortion { k1: -0.3, k2: 0.1, ..Default::default() },
            fps: 30.0,
            latency_s: 0.0,
            exposure_s: 0.0,
            mount: Mount::default(),
        }
    }

    fn rays(cam: &CameraModel) -> Vec<[f32; 2]> {
        (0..cam.height)
            .flat_map(|v| (0..cam.width).map(move |u| (u, v)))
            .map(|(u, v)| {
                let (x, y) = cam.undistort((u as f64 - cam.cx) / cam.fx, (v as f64 - cam.cy) / cam.fy);
                [x as f32, y as f32]
            })
            .collect()
    }

    #[test]
    fn the_maps_are_the_same_on_every_path_and_mark_the_rays_that_miss() {
        let cam = camera();
        let rays = rays(&cam);
        let (w, h) = (cam.width as usize, cam.height as usize);
        let outside = i16::MIN;
        // Level, tilted, and steeply tilted (the horizon in view), rolled and yawed.
        for (roll, pitch, height) in [(0.0, 0.0, 2.0), (0.1, -0.2, 1.0), (0.0, -1.3, 3.0), (0.4, 1.2, 0.6)] {
            let ned_from_camera = Isometry3::from_parts(Vector3::new(0.3, -0.2, -height).into(), UnitQuaternion::from_euler_angles(roll, pitch, 0.7) * cam.body_from_camera().rotation);
            let m = ned_from_camera.rotation.to_rotation_matrix().into_inner();
            let hm = Matrix3::new(0.0, 4000.0, 800.0, -4000.0, 0.0, 800.0, 0.0, 0.0, 1.0) * super::super::render::plane_homography(&ned_from_camera.translation.vector, &m, 0.0);
            let hf: [f32; 9] = std::array::from_fn(|i| hm[(i / 3, i % 3)] as f32);
            let (mut xy, mut frac) = (vec![core::Vec2s::from([7, 7]); w * h], vec![7u16; w * h]);
            let mut maps = [Mat::new_rows_cols_with_default(h as i32, w as i32, core::CV_16SC2, core::Scalar::all(0.0)).unwrap(), Mat::new_rows_cols_with_default(h as i32, w as i32, core::CV_16UC1, core::Scalar::all(0.0)).unwrap()];
            // An odd region: rows of a length that leaves a tail past the last eight.
            let roi = core::Rect::new(3, 5, w as i32 - 8, h as i32 - 9);
            fill_maps(&rays, w, roi, &hm, &mut maps, outside).unwrap();
            for row in roi.y as usize..(roi.y + roi.height) as usize {
                let span = row * w + roi.x as usize..row * w + (roi.x + roi.width) as usize;
                fill_row(&rays[span.clone()], &hf, &mut xy[span.clone()], &mut frac[span], outside);
            }
            let (got_xy, got_frac) = (maps[0].data_typed::<core::Vec2s>().unwrap(), maps[1].data_typed::<u16>().unwrap());
            let inside = |i: usize| (roi.x..roi.x + roi.width).contains(&((i % w) as i32)) && (roi.y..roi.y + roi.height).contains(&((i / w) as i32));
            for i in (0..w * h).filter(|&i| inside(i)) {
                assert!(got_xy[i] == xy[i] && got_frac[i] == frac[i], "pose {roll} {pitch} {height}, pixel {i}: {:?} {} against {:?} {}", got_xy[i], got_frac[i], xy[i], frac[i]);
            }
            assert_eq!(xy[0], core::Vec2s::from([7, 7]), "outside the region is left alone");
            let misses = (0..w * h).filter(|&i| inside(i) && xy[i] == core::Vec2s::from([outside, outside])).count();
            assert_eq!(pitch.abs() > 1.0, misses > 0, "pose {roll} {pitch}: {misses} rays miss the ground");
            // A ray that meets the plane lands where the homography says.
            let i = (roi.y as usize + 10) * w + roi.x as usize + 17;
            let (u, v, ok) = project_ray(&hf, rays[i]);
            if ok {
                let texel = (xy[i][0] as f32 + (frac[i] & 31) as f32 / 32.0, xy[i][1] as f32 + (frac[i] >> 5) as f32 / 32.0);
                assert!((texel.0 - u / 32.0).abs() <= 1.0 / 32.0 && (texel.1 - v / 32.0).abs() <= 1.0 / 32.0, "{texel:?} against {u} {v}");
            }
        }
    }
}

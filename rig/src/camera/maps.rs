//! Sampling a plane's texture through every output pixel's undistorted viewing ray: the
//! ray's homography gives its texture coordinate in OpenCV's fixed point (remap's maps:
//! (x, y) in 16-bit integers and the 5-bit fractions, as `cv::convertMaps` makes them),
//! then `sample` samples the texture there as remap does.
//!
//! This is most of the render's arithmetic (a division and two gathers per pixel), so
//! CPUs with AVX2 take eight pixels at a time and keep their map entries in registers,
//! straight from the projection into the sampling: the maps never go to memory. The
//! portable path makes a row's maps, then samples through them. Both do the same IEEE
//! single-precision operations in the same order (nothing is fused), so their map
//! entries are the same bit for bit, and a run renders the same frames on any x86-64
//! machine.

use nalgebra::Matrix3;
use opencv::core::Vec2s;

use super::sample::{sample_row, Border, Texture};

/// A ray that misses the plane: far outside any texture.
const OUTSIDE: i16 = i16::MIN;

/// Samples `texture` into `dst` (rows of `width` pixels, the texture's channels each)
/// at the pixels of `spans` (a row and its columns), through homography `hm` of the
/// rays (row-major, rows of `width`): the bytes `sample_row` gives through the rays'
/// maps.
pub fn sample_through_rays(rays: &[[f32; 2]], width: usize, spans: impl Iterator<Item = (usize, std::ops::Range<usize>)>, hm: &Matrix3<f64>, texture: &Texture, dst: &mut [u8], border: Border) {
    let h: [f32; 9] = std::array::from_fn(|i| hm[(i / 3, i % 3)] as f32);
    let ch = texture.channels;
    #[cfg(target_arch = "x86_64")]
    let avx2 = ch == 1 && texture.width >= 2 && texture.height >= 2 && std::is_x86_feature_detected!("avx2");
    for (row, columns) in spans {
        let span = row * width + columns.start..row * width + columns.end;
        let (rays, out) = (&rays[span.clone()], &mut dst[span.start * ch..span.end * ch]);
        #[cfg(target_arch = "x86_64")]
        if avx2 {
            // SAFETY: the CPU has AVX2, checked above.
            unsafe { avx2::sample_row_mono(texture, rays, &h, out, border) };
            continue;
        }
        sample_row_through_maps(texture, rays, &h, out, border);
    }
}

/// The portable path: the maps of up to 64 pixels at a time, then `sample_row`
/// through them.
fn sample_row_through_maps(texture: &Texture, rays: &[[f32; 2]], h: &[f32; 9], dst: &mut [u8], border: Border) {
    let (mut xy, mut frac) = ([Vec2s::default(); 64], [0u16; 64]);
    for (rays, out) in rays.chunks(64).zip(dst.chunks_mut(64 * texture.channels)) {
        let k = rays.len();
        fill_row(rays, h, &mut xy[..k], &mut frac[..k]);
        sample_row(texture, &xy[..k], &frac[..k], out, border);
    }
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
fn fixed_point((u, v, ok): (f32, f32, bool)) -> (Vec2s, u16) {
    if !ok {
        return (Vec2s::from([OUTSIDE, OUTSIDE]), 0);
    }
    let iu = floor_to_i32(u + 0.5);
    let iv = floor_to_i32(v + 0.5);
    let xy = Vec2s::from([(iu >> 5).clamp(-32768, 32767) as i16, (iv >> 5).clamp(-32768, 32767) as i16]);
    (xy, (((iv & 31) << 5) | (iu & 31)) as u16)
}

/// The maps of a row of rays, a pixel at a time.
fn fill_row(rays: &[[f32; 2]], h: &[f32; 9], xy: &mut [Vec2s], frac: &mut [u16]) {
    for ((ray, xy), frac) in rays.iter().zip(xy).zip(frac) {
        (*xy, *frac) = fixed_point(project_ray(h, *ray));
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

    use super::super::sample::avx2::Mono;
    use super::super::sample::{Border, Texture};

    /// `fill_row` eight pixels at a time, operation for operation, each eight sampled
    /// at once (`sample::avx2::Mono`); a group the sampling leaves to the portable path
    /// (Replicate, a pixel off the texture) and the last few pixels go by
    /// `sample_row_through_maps`.
    #[target_feature(enable = "avx2")]
    pub fn sample_row_mono(texture: &Texture, rays: &[[f32; 2]], h: &[f32; 9], dst: &mut [u8], border: Border) {
        let n = rays.len().min(dst.len());
        let kernel = Mono::new(texture);
        let k = |i: usize| _mm256_set1_ps(h[i]);
        let (h0, h1, h2, h3, h4, h5, h6, h7, h8) = (k(0), k(1), k(2), k(3), k(4), k(5), k(6), k(7), k(8));
        let (tiny, scale, half) = (_mm256_set1_ps(1e-9), _mm256_set1_ps(32.0), _mm256_set1_ps(0.5));
        let (lo, hi) = (_mm256_set1_ps(-1.0e6), _mm256_set1_ps(1.0e6));
        let (i16_min, i16_max) = (_mm256_set1_epi32(-32768), _mm256_set1_epi32(32767));
        let low5 = _mm256_set1_epi32(31);
        let outside = _mm256_set1_epi32(super::OUTSIDE as i32);
        let floor = |x: __m256| {
            let t = _mm256_cvttps_epi32(x);
            // t - (t > x): the comparison's mask is -1 where true.
            _mm256_add_epi32(t, _mm256_castps_si256(_mm256_cmp_ps::<_CMP_GT_OQ>(_mm256_cvtepi32_ps(t), x)))
        };
        if n < 8 {
            return super::sample_row_through_maps(texture, &rays[..n], h, &mut dst[..n], border);
        }
        // The last eight end at the row's end, overlapping the eight before: their
        // pixels get the same bytes again (Transparent blends with what the first
        // time wrote, which is the same).
        let mut next = 0;
        loop {
            let j = next.min(n - 8);
            next += 8;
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
            // The map entries as the i16 maps hold them, widened: (x, y) saturated, or
            // OUTSIDE for a ray that misses; the fractions 0 there.
            let sat = |i: __m256i| _mm256_min_epi32(_mm256_max_epi32(_mm256_srai_epi32::<5>(i), i16_min), i16_max);
            let (sx, sy) = (_mm256_blendv_epi8(outside, sat(iu), ok), _mm256_blendv_epi8(outside, sat(iv), ok));
            let (fx, fy) = (_mm256_and_si256(_mm256_and_si256(iu, low5), ok), _mm256_and_si256(_mm256_and_si256(iv, low5), ok));
            // SAFETY: dst[j..j + 8] is 8 bytes inside the slice.
            if !unsafe { kernel.sample8(sx, sy, fx, fy, dst.as_mut_ptr().add(j), border) } {
                super::sample_row_through_maps(texture, &rays[j..j + 8], h, &mut dst[j..j + 8], border);
            }
            if j + 8 == n {
                return;
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::{Isometry3, UnitQuaternion, Vector3};
    use opencv::core::{self, Mat, Scalar};
    use opencv::prelude::*;
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;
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

    /// Level, tilted, and steeply tilted (the horizon in view), rolled and yawed: the
    /// homography into a texture 4000 texels a metre about (800, 800).
    fn poses(cam: &CameraModel) -> Vec<((f64, f64, f64), Matrix3<f64>)> {
        [(0.0, 0.0, 2.0), (0.1, -0.2, 1.0), (0.0, -1.3, 3.0), (0.4, 1.2, 0.6), (0.05, 0.1, 0.3)]
            .into_iter()
            .map(|(roll, pitch, height)| {
                let ned_from_camera = Isometry3::from_parts(Vector3::new(0.3, -0.2, -height).into(), UnitQuaternion::from_euler_angles(roll, pitch, 0.7) * cam.body_from_camera().rotation);
                let m = ned_from_camera.rotation.to_rotation_matrix().into_inner();
                ((roll, pitch, height), Matrix3::new(0.0, 4000.0, 800.0, -4000.0, 0.0, 800.0, 0.0, 0.0, 1.0) * super::super::render::plane_homography(&ned_from_camera.translation.vector, &m, 0.0))
            })
            .collect()
    }

    #[test]
    fn the_maps_mark_the_rays_that_miss_and_land_where_the_homography_says() {
        let cam = camera();
        let rays = rays(&cam);
        let (w, h) = (cam.width as usize, cam.height as usize);
        for ((roll, pitch, height), hm) in poses(&cam) {
            let hf: [f32; 9] = std::array::from_fn(|i| hm[(i / 3, i % 3)] as f32);
            let (mut xy, mut frac) = (vec![Vec2s::from([7, 7]); w * h], vec![7u16; w * h]);
            fill_row(&rays, &hf, &mut xy, &mut frac);
            let misses = xy.iter().filter(|&&p| p == Vec2s::from([OUTSIDE, OUTSIDE])).count();
            assert_eq!(pitch.abs() > 1.0, misses > 0, "pose {roll} {pitch} {height}: {misses} rays miss the ground");
            // A ray that meets the plane lands where the homography says.
            for i in [10 * w + 17, 200 * w + 301, w * h / 2] {
                let (u, v, ok) = project_ray(&hf, rays[i]);
                if ok {
                    let texel = (xy[i][0] as f32 + (frac[i] & 31) as f32 / 32.0, xy[i][1] as f32 + (frac[i] >> 5) as f32 / 32.0);
                    assert!((texel.0 - u / 32.0).abs() <= 1.0 / 32.0 && (texel.1 - v / 32.0).abs() <= 1.0 / 32.0, "{texel:?} against {u} {v}");
                }
            }
        }
    }

    /// Sampling through the rays gives, on every path, the bytes of OpenCV's remap
    /// through the rays' maps: one and three channels, both borders, a texture the
    /// views see inside and one they mostly leave (the Replicate groups that go by the
    /// portable path), in a region whose rows leave a tail past the last eight.
    #[test]
    fn sampling_through_the_rays_is_remap_through_their_maps_on_every_path() {
        let cam = camera();
        let rays = rays(&cam);
        let (w, h) = (cam.width as usize, cam.height as usize);
        let roi = core::Rect::new(3, 5, w as i32 - 8, h as i32 - 9);
        let mut rng = ChaCha8Rng::seed_from_u64(31);
        for &(tw, th, ch) in &[(1601usize, 1500usize, 1usize), (900, 700, 1), (1601, 1500, 3)] {
            let texels: Vec<u8> = (0..tw * th * ch).map(|_| rng.random()).collect();
            let texture_mat = Mat::new_rows_cols_with_data(th as i32, (tw * ch) as i32, &texels).unwrap().reshape(ch as i32, th as i32).unwrap().try_clone().unwrap();
            let texture = Texture { data: &texels, width: tw, height: th, step: tw * ch, channels: ch };
            for ((roll, pitch, height), hm) in poses(&cam) {
                let hf: [f32; 9] = std::array::from_fn(|i| hm[(i / 3, i % 3)] as f32);
                let (mut xy, mut frac) = (vec![Vec2s::from([0, 0]); w * h], vec![0u16; w * h]);
                fill_row(&rays, &hf, &mut xy, &mut frac);
                let map_xy = Mat::new_rows_cols_with_data(h as i32, w as i32, &xy).unwrap().try_clone().unwrap();
                let map_frac = Mat::new_rows_cols_with_data(h as i32, w as i32, &frac).unwrap().try_clone().unwrap();
                for (border, cv_border) in [(Border::Replicate, core::BORDER_REPLICATE), (Border::Transparent, core::BORDER_TRANSPARENT)] {
                    let typ = core::CV_MAKETYPE(core::CV_8U, ch as i32);
                    let mut remapped = Mat::new_rows_cols_with_default(h as i32, w as i32, typ, Scalar::all(77.0)).unwrap();
                    opencv::imgproc::remap(&texture_mat, &mut remapped, &map_xy, &map_frac, opencv::imgproc::INTER_LINEAR, cv_border, Scalar::all(0.0)).unwrap();
                    // Outside the region, what was there.
                    let remapped = remapped.data_bytes().unwrap();
                    let inside = |i: usize| (roi.x..roi.x + roi.width).contains(&((i % w) as i32)) && (roi.y..roi.y + roi.height).contains(&((i / w) as i32));
                    let want: Vec<u8> = (0..w * h * ch).map(|b| if inside(b / ch) { remapped[b] } else { 77 }).collect();
                    let mut got = vec![77u8; w * h * ch];
                    let spans = (roi.y as usize..(roi.y + roi.height) as usize).map(|row| (row, roi.x as usize..(roi.x + roi.width) as usize));
                    sample_through_rays(&rays, w, spans, &hm, &texture, &mut got, border);
                    let mut portable = vec![77u8; w * h * ch];
                    for row in roi.y as usize..(roi.y + roi.height) as usize {
                        let span = row * w + roi.x as usize..row * w + (roi.x + roi.width) as usize;
                        sample_row_through_maps(&texture, &rays[span.clone()], &hf, &mut portable[span.start * ch..span.end * ch], border);
                    }
                    for (name, bytes) in [("fast", &got), ("portable", &portable)] {
                        if let Some(b) = (0..w * h * ch).find(|&b| bytes[b] != want[b]) {
                            panic!("{tw}x{th}x{ch} {border:?}, pose {roll} {pitch} {height}, {name} path: byte {b} is {} against remap's {} (map {:?} {})", bytes[b], want[b], xy[b / ch], frac[b / ch]);
                        }
                    }
                }
            }
        }
    }
}

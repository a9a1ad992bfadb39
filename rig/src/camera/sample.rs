//! Bilinear sampling of an 8-bit texture through remap's fixed-point maps (see `maps`),
//! giving the same bytes as OpenCV's `remap` with INTER_LINEAR, but without its general
//! path (a mask pass over every row, blocks of sixteen rows, a table load a pixel).
//!
//! OpenCV's bilinear weights for the fraction (fx, fy), in 1/32 texel, are
//! (32 - fx)(32 - fy), fx(32 - fy), (32 - fx)fy, fx fy, times 32 (scale 2^15); all are
//! exact integers, and the sum is rounded half up: (sum + 2^14) >> 15. Sampling in two
//! linear steps, a = v0 (32 - fx) + v1 fx, then a (32 - fy) + b fy = sum / 32, gives
//! the same integer, so the rounding becomes (r + 2^9) >> 10. A pixel whose 2x2
//! neighbourhood lies wholly inside the texture is sampled directly; the others clamp
//! (`Border::Replicate`) or keep what `dst` held (`Border::Transparent`), as OpenCV's
//! BORDER_REPLICATE and BORDER_TRANSPARENT do. Integer arithmetic only, so the AVX2
//! path gives the same bytes as the portable one.

use opencv::core::Vec2s;

/// What a pixel gets whose neighbourhood leaves the texture.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Border {
    /// The nearest texel on the edge.
    Replicate,
    /// Nothing: the destination keeps its value.
    Transparent,
}

/// A texture's bytes, row-major, `step` bytes a row, `channels` bytes a texel.
#[derive(Debug, Clone, Copy)]
pub struct Texture<'a> {
    pub data: &'a [u8],
    pub width: usize,
    pub height: usize,
    pub step: usize,
    pub channels: usize,
}

/// Samples one row: `xy[i]`, `frac[i]` give destination pixel i (`dst` holds
/// `xy.len() * channels` bytes).
pub fn sample_row(texture: &Texture, xy: &[Vec2s], frac: &[u16], dst: &mut [u8], border: Border) {
    assert!(texture.width >= 1 && texture.height >= 1 && texture.data.len() >= (texture.height - 1) * texture.step + texture.width * texture.channels);
    let n = xy.len().min(frac.len()).min(dst.len() / texture.channels);
    #[cfg(target_arch = "x86_64")]
    if texture.channels == 1 && texture.width >= 2 && texture.height >= 2 && std::is_x86_feature_detected!("avx2") {
        // SAFETY: the CPU has AVX2, checked just above.
        let done = unsafe { avx2::sample_row_mono(texture, &xy[..n], &frac[..n], &mut dst[..n], border) };
        sample_pixels(texture, &xy[done..n], &frac[done..n], &mut dst[done..n], border);
        return;
    }
    sample_pixels(texture, &xy[..n], &frac[..n], &mut dst[..n * texture.channels], border);
}

/// The portable path, a pixel at a time.
pub(super) fn sample_pixels(texture: &Texture, xy: &[Vec2s], frac: &[u16], dst: &mut [u8], border: Border) {
    let (w, h, step, ch) = (texture.width, texture.height, texture.step, texture.channels);
    let data = texture.data;
    for (i, (p, f)) in xy.iter().zip(frac).enumerate() {
        let (sx, sy) = (p[0] as i32, p[1] as i32);
        let (fx, fy) = ((*f & 31) as i32, ((*f >> 5) & 31) as i32);
        let out = &mut dst[i * ch..(i + 1) * ch];
        let inside = (sx as u32) < (w as u32).saturating_sub(1) && (sy as u32) < (h as u32).saturating_sub(1);
        let (x0, x1, y0, y1) = if inside {
            let (x, y) = (sx as usize, sy as usize);
            (x, x + 1, y, y + 1)
        } else if border == Border::Replicate {
            let clip = |v: i32, n: usize| v.clamp(0, n as i32 - 1) as usize;
            (clip(sx, w), clip(sx + 1, w), clip(sy, h), clip(sy + 1, h))
        } else {
            continue;
        };
        for (c, o) in out.iter_mut().enumerate() {
            let v = |x: usize, y: usize| data[y * step + x * ch + c] as i32;
            *o = bilinear(v(x0, y0), v(x1, y0), v(x0, y1), v(x1, y1), fx, fy);
        }
    }
}

/// The four texels (top left, top right, bottom left, bottom right) at fraction
/// (fx, fy) in 1/32: see the module's comment for why this is remap's rounding.
#[inline(always)]
fn bilinear(v0: i32, v1: i32, v2: i32, v3: i32, fx: i32, fy: i32) -> u8 {
    let top = v0 * 32 + (v1 - v0) * fx;
    let bottom = v2 * 32 + (v3 - v2) * fx;
    let r = top * 32 + (bottom - top) * fy;
    ((r + 512) >> 10).clamp(0, 255) as u8
}

/// Doubles an image's width and height (`channels` bytes a pixel, rows without
/// padding), as OpenCV's `resize` with INTER_LINEAR does, bit for bit. Output pixel 2i
/// sits at input i - 1/4 and 2i + 1 at i + 1/4, so in each direction it takes 3/4 of its
/// nearest input and 1/4 of the next nearest (clamped at the edges). OpenCV sums a row
/// exactly (H = 3 near + far, in its scale of 2^9), but its vertical pass keeps the
/// high halves of 16-bit products, which truncates each term: the output is
/// (floor(3 H_near / 4) + floor(H_far / 4) + 2) / 4, rounded down; this is what it
/// gives, checked against OpenCV 4.6 for widths 1 to 333, one and three channels.
/// `sums` is scratch space, kept by the caller so that a frame allocates nothing.
pub fn upsample_2x(src: &[u8], width: usize, height: usize, channels: usize, dst: &mut [u8], sums: &mut Vec<u16>) {
    #[cfg(target_arch = "x86_64")]
    if std::is_x86_feature_detected!("avx2") {
        // SAFETY: the CPU has AVX2, checked just above.
        unsafe { upsample_2x_avx2(src, width, height, channels, dst, sums) };
        return;
    }
    upsample_2x_rows(src, width, height, channels, dst, sums);
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
fn upsample_2x_avx2(src: &[u8], width: usize, height: usize, channels: usize, dst: &mut [u8], sums: &mut Vec<u16>) {
    upsample_2x_rows(src, width, height, channels, dst, sums)
}

#[inline(always)]
fn upsample_2x_rows(src: &[u8], width: usize, height: usize, channels: usize, dst: &mut [u8], sums: &mut Vec<u16>) {
    let (row, ch) = (width * channels, channels);
    let out_row = 2 * row;
    assert!(width >= 1 && height >= 1 && src.len() >= row * height && dst.len() >= 2 * out_row * height);
    // Each input row's horizontal sums, once: 3 nearest + next nearest, per output byte.
    sums.resize(out_row * height, 0);
    for (y, line) in sums.chunks_exact_mut(out_row).enumerate() {
        let input = &src[y * row..(y + 1) * row];
        if ch == 1 && width >= 3 {
            horizontal_sums_mono(input, line);
            continue;
        }
        let at = |i: usize, c: usize| input[i * ch + c] as u16;
        for i in 0..width {
            let (left, right) = (i.saturating_sub(1), (i + 1).min(width - 1));
            for c in 0..ch {
                let mid = 3 * at(i, c);
                line[2 * i * ch + c] = mid + at(left, c);
                line[(2 * i + 1) * ch + c] = mid + at(right, c);
            }
        }
    }
    vertical_pass(&sums[..], out_row, height, dst);
}

/// `upsample_2x`'s horizontal sums of one mono row (at least 3 pixels): the edges
/// clamp, the inside is the same sums without a branch, in pairs.
#[inline(always)]
fn horizontal_sums_mono(input: &[u8], line: &mut [u16]) {
    let w = input.len();
    line[0] = 4 * input[0] as u16;
    line[2 * w - 1] = 4 * input[w - 1] as u16;
    for (pair, inputs) in line[1..2 * w - 1].chunks_exact_mut(2).zip(input.windows(2)) {
        // Output 2i + 1 (3 in[i] + in[i + 1]) and 2i + 2 (3 in[i + 1] + in[i]).
        let (a, b) = (inputs[0] as u16, inputs[1] as u16);
        pair[0] = 3 * a + b;
        pair[1] = 3 * b + a;
    }
}

#[inline(always)]
fn vertical_pass(sums: &[u16], out_row: usize, height: usize, dst: &mut [u8]) {
    for out_y in 0..2 * height {
        let near = out_y / 2;
        let far = if out_y % 2 == 0 { near.saturating_sub(1) } else { (near + 1).min(height - 1) };
        let (near_sums, far_sums) = (&sums[near * out_row..(near + 1) * out_row], &sums[far * out_row..(far + 1) * out_row]);
        let out = &mut dst[out_y * out_row..(out_y + 1) * out_row];
        for ((o, n), f) in out.iter_mut().zip(near_sums).zip(far_sums) {
            *o = ((((3 * *n) >> 2) + (*f >> 2) + 2) >> 2) as u8;
        }
    }
}

#[cfg(target_arch = "x86_64")]
pub(super) mod avx2 {
    use std::arch::x86_64::*;

    use opencv::core::Vec2s;

    use super::{Border, Texture};

    /// Eight pixels at a time; with Replicate, a group with a pixel outside the texture
    /// goes by the portable path. Returns how many pixels it did.
    #[target_feature(enable = "avx2")]
    pub fn sample_row_mono(texture: &Texture, xy: &[Vec2s], frac: &[u16], dst: &mut [u8], border: Border) -> usize {
        let n = xy.len().min(frac.len()).min(dst.len());
        let lanes = n / 8 * 8;
        let kernel = Mono::new(texture);
        let low5 = _mm256_set1_epi32(31);
        let mut j = 0;
        while j < lanes {
            // SAFETY: j + 8 <= n: xy[j..j + 8] is 32 bytes and frac[j..j + 8] 16 bytes in their slices.
            let (pairs, f) = unsafe { (_mm256_loadu_si256(xy.as_ptr().add(j) as *const __m256i), _mm_loadu_si128(frac.as_ptr().add(j) as *const __m128i)) };
            let sx = _mm256_srai_epi32::<16>(_mm256_slli_epi32::<16>(pairs));
            let sy = _mm256_srai_epi32::<16>(pairs);
            let f = _mm256_cvtepu16_epi32(f);
            let (fx, fy) = (_mm256_and_si256(f, low5), _mm256_and_si256(_mm256_srli_epi32::<5>(f), low5));
            // SAFETY: dst[j..j + 8] is 8 bytes inside the slice.
            if !unsafe { kernel.sample8(sx, sy, fx, fy, dst.as_mut_ptr().add(j), border) } {
                super::sample_pixels(texture, &xy[j..j + 8], &frac[j..j + 8], &mut dst[j..j + 8], border);
            }
            j += 8;
        }
        lanes
    }

    /// A mono texture's bilinear sampling, eight pixels at a time.
    pub struct Mono<'a> {
        data: &'a [u8],
        w1: __m256i,
        h1: __m256i,
        step: __m256i,
    }

    impl<'a> Mono<'a> {
        /// A texture of at least 2 x 2 texels, one channel.
        #[target_feature(enable = "avx2")]
        pub fn new(texture: &Texture<'a>) -> Self {
            assert!(texture.channels == 1 && texture.width >= 2 && texture.height >= 2);
            // Texture sizes beyond i32 do not occur (textures are a few thousand texels a side).
            Self { data: texture.data, w1: _mm256_set1_epi32(texture.width as i32 - 1), h1: _mm256_set1_epi32(texture.height as i32 - 1), step: _mm256_set1_epi32(texture.step as i32) }
        }

        /// Samples eight pixels at texels (sx, sy) (i32 lanes) and fractions (fx, fy)
        /// (0..32) into `dst[..8]`, as `sample_pixels` does. Returns false, having
        /// written nothing, for a Replicate group with a pixel whose neighbourhood leaves
        /// the texture (the portable path does those).
        ///
        /// # Safety
        /// `dst` is valid for writing 8 bytes.
        #[target_feature(enable = "avx2")]
        #[inline]
        pub unsafe fn sample8(&self, sx: __m256i, sy: __m256i, fx: __m256i, fy: __m256i, dst: *mut u8, border: Border) -> bool {
            let minus_one = _mm256_set1_epi32(-1);
            let (byte, thirty_two, round) = (_mm256_set1_epi32(0xff), _mm256_set1_epi32(32), _mm256_set1_epi32(512));
            // 0 <= sx < width - 1 and 0 <= sy < height - 1, in every lane.
            let inside = _mm256_and_si256(
                _mm256_and_si256(_mm256_cmpgt_epi32(sx, minus_one), _mm256_cmpgt_epi32(self.w1, sx)),
                _mm256_and_si256(_mm256_cmpgt_epi32(sy, minus_one), _mm256_cmpgt_epi32(self.h1, sy)),
            );
            let all = _mm256_movemask_epi8(inside);
            if all == 0 && border == Border::Transparent {
                return true;
            }
            if all != -1 && border == Border::Replicate {
                return false;
            }
            // Lanes outside (Transparent only) read texel 0 and are not stored.
            let offset = _mm256_and_si256(_mm256_add_epi32(_mm256_mullo_epi32(sy, self.step), sx), inside);
            // Four bytes from the top-left texel (v0 v1 in the low half), and four ending
            // at the bottom-right one (v2 v3 in the high half): both reads stay inside
            // the texture, since the top row is never the last and the bottom pair starts
            // at least two bytes into its row.
            // SAFETY: for an inside pixel offset + 3 <= (height - 2) step + width + 1 and
            // offset + step - 2 >= 0, offset + step + 1 <= (height - 1) step + width - 1,
            // both within data (asserted by `sample_row` to hold (height - 1) step + width).
            let (top, bottom) = unsafe {
                let base = self.data.as_ptr() as *const i32;
                (_mm256_i32gather_epi32::<1>(base, offset), _mm256_i32gather_epi32::<1>(base, _mm256_add_epi32(offset, _mm256_sub_epi32(self.step, _mm256_set1_epi32(2)))))
            };
            let v0 = _mm256_and_si256(top, byte);
            let v1 = _mm256_and_si256(_mm256_srli_epi32::<8>(top), byte);
            let v2 = _mm256_and_si256(_mm256_srli_epi32::<16>(bottom), byte);
            let v3 = _mm256_srli_epi32::<24>(bottom);
            let lerp = |a: __m256i, b: __m256i, t: __m256i| _mm256_add_epi32(_mm256_mullo_epi32(a, thirty_two), _mm256_mullo_epi32(_mm256_sub_epi32(b, a), t));
            let r = lerp(lerp(v0, v1, fx), lerp(v2, v3, fx), fy);
            let out = _mm256_srai_epi32::<10>(_mm256_add_epi32(r, round));
            // Eight i32 in 0..=255 to eight bytes.
            let words = _mm_packus_epi32(_mm256_castsi256_si128(out), _mm256_extracti128_si256::<1>(out));
            let mut bytes = _mm_packus_epi16(words, words);
            // SAFETY (both): the caller's dst[..8].
            if all != -1 {
                // The lanes' masks (0 or -1) narrowed the same way, to keep what was there.
                let keep = _mm_packs_epi32(_mm256_castsi256_si128(inside), _mm256_extracti128_si256::<1>(inside));
                let keep = _mm_packs_epi16(keep, keep);
                let old = unsafe { _mm_loadl_epi64(dst as *const __m128i) };
                bytes = _mm_blendv_epi8(old, bytes, keep);
            }
            unsafe { _mm_storel_epi64(dst as *mut __m128i, bytes) };
            true
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use opencv::core::{self, Mat, Scalar};
    use opencv::prelude::*;
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    /// OpenCV's remap against ours, on a random texture and random maps whose points
    /// fall inside, on the edges and outside, for both borders and one and three
    /// channels; the destination starts non-zero so that Transparent shows.
    #[test]
    fn the_same_bytes_as_opencvs_remap() {
        let mut rng = ChaCha8Rng::seed_from_u64(15);
        for &(tw, th, ch) in &[(37usize, 23usize, 1usize), (64, 64, 1), (2, 2, 1), (19, 11, 3)] {
            let texels: Vec<u8> = (0..tw * th * ch).map(|_| rng.random()).collect();
            let texture = Mat::new_rows_cols_with_data(th as i32, (tw * ch) as i32, &texels).unwrap().reshape(ch as i32, th as i32).unwrap().try_clone().unwrap();
            let (w, h) = (203usize, 17usize);
            let xy: Vec<core::Vec2s> = (0..w * h)
                .map(|i| match i % 13 {
                    0 => core::Vec2s::from([i16::MIN, i16::MIN]),
                    1 => core::Vec2s::from([rng.random_range(-3..tw as i16 + 3), rng.random_range(-3..th as i16 + 3)]),
                    _ => core::Vec2s::from([rng.random_range(0..tw as i16 - 1).max(0), rng.random_range(0..th as i16 - 1).max(0)]),
                })
                .collect();
            let frac: Vec<u16> = (0..w * h).map(|i| if i % 17 == 0 { 0 } else { rng.random_range(0..1024) }).collect();
            let map_xy = Mat::new_rows_cols_with_data(h as i32, w as i32, &xy).unwrap().try_clone().unwrap();
            let map_frac = Mat::new_rows_cols_with_data(h as i32, w as i32, &frac).unwrap().try_clone().unwrap();
            for (border, cv_border) in [(Border::Replicate, core::BORDER_REPLICATE), (Border::Transparent, core::BORDER_TRANSPARENT)] {
                let typ = core::CV_MAKETYPE(core::CV_8U, ch as i32);
                let mut want = Mat::new_rows_cols_with_default(h as i32, w as i32, typ, Scalar::all(77.0)).unwrap();
                opencv::imgproc::remap(&texture, &mut want, &map_xy, &map_frac, opencv::imgproc::INTER_LINEAR, cv_border, Scalar::all(0.0)).unwrap();
                let mut got = vec![77u8; w * h * ch];
                let t = Texture { data: texture.data_bytes().unwrap(), width: tw, height: th, step: tw * ch, channels: ch };
                for row in 0..h {
                    sample_row(&t, &xy[row * w..(row + 1) * w], &frac[row * w..(row + 1) * w], &mut got[row * w * ch..(row + 1) * w * ch], border);
                }
                let want = want.data_bytes().unwrap();
                for i in 0..w * h * ch {
                    assert_eq!(got[i], want[i], "{tw}x{th}x{ch} {border:?}, byte {i}: map {:?} frac {}", xy[i / ch], frac[i / ch]);
                }
            }
        }
    }

    /// `upsample_2x` against OpenCV's `resize` (INTER_LINEAR, twice the size), one and
    /// three channels, odd sizes and the smallest.
    #[test]
    fn upsampling_gives_the_same_bytes_as_opencvs_resize() {
        let mut rng = ChaCha8Rng::seed_from_u64(17);
        for &(w, h, ch) in &[(320usize, 240usize, 1usize), (37, 5, 1), (1, 1, 1), (2, 3, 1), (21, 13, 3)] {
            let pixels: Vec<u8> = (0..w * h * ch).map(|i| if i % 7 == 0 { 255 } else { rng.random() }).collect();
            let src = Mat::new_rows_cols_with_data(h as i32, (w * ch) as i32, &pixels).unwrap().reshape(ch as i32, h as i32).unwrap().try_clone().unwrap();
            let mut want = Mat::default();
            opencv::imgproc::resize(&src, &mut want, core::Size::new(2 * w as i32, 2 * h as i32), 0.0, 0.0, opencv::imgproc::INTER_LINEAR).unwrap();
            let mut got = vec![0u8; 4 * w * h * ch];
            upsample_2x(&pixels, w, h, ch, &mut got, &mut Vec::new());
            let mut portable = vec![0u8; 4 * w * h * ch];
            upsample_2x_rows(&pixels, w, h, ch, &mut portable, &mut Vec::new());
            assert_eq!(got, portable, "{w}x{h}x{ch}: the paths differ");
            let want = want.data_bytes().unwrap();
            for i in 0..got.len() {
                assert_eq!(got[i], want[i], "{w}x{h}x{ch}, byte {i} (row {}, column {})", i / (2 * w * ch), i % (2 * w * ch) / ch);
            }
        }
    }

    /// The AVX2 path and the portable one agree where the AVX2 path runs.
    #[test]
    fn every_path_gives_the_same_bytes() {
        let mut rng = ChaCha8Rng::seed_from_u64(16);
        let (tw, th) = (300usize, 200usize);
        let texels: Vec<u8> = (0..tw * th).map(|_| rng.random()).collect();
        let t = Texture { data: &texels, width: tw, height: th, step: tw, channels: 1 };
        let n = 4099;
        // Mostly inside, the corners included (the reads nearest the ends of the data),
        // and groups of eight all outside and partly outside.
        let xy: Vec<core::Vec2s> = (0..n)
            .map(|i| match i % 97 {
                0 => core::Vec2s::from([tw as i16 - 2, th as i16 - 2]),
                1 => core::Vec2s::from([0, 0]),
                2 => core::Vec2s::from([tw as i16 - 1, 3]),
                3 => core::Vec2s::from([-1, 7]),
                40..=56 => core::Vec2s::from([i16::MIN, i16::MIN]),
                60..=70 if i % 3 == 0 => core::Vec2s::from([5, th as i16 + 4]),
                _ => core::Vec2s::from([rng.random_range(0..tw as i16 - 1), rng.random_range(0..th as i16 - 1)]),
            })
            .collect();
        let frac: Vec<u16> = (0..n).map(|_| rng.random_range(0..1024)).collect();
        for border in [Border::Transparent, Border::Replicate] {
            let mut fast = vec![5u8; n];
            let mut portable = vec![5u8; n];
            sample_row(&t, &xy, &frac, &mut fast, border);
            sample_pixels(&t, &xy, &frac, &mut portable, border);
            assert_eq!(fast, portable, "{border:?}");
        }
    }
}

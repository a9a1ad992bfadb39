//! The sensor's last stages over a sampled frame, a row at a time (so that a row's sums
//! stay in the cache): the motion blur, the lighting table, the noise.
//!
//! The blur is the average of the frame shifted to evenly spaced points along the image
//! motion (one per pixel of travel), as a moving camera integrates over its exposure;
//! each byte's sum is divided by the sample count with a fixed-point reciprocal,
//! ((sum + n / 2) * ceil(2^16 / n)) >> 16. The lighting is a table of grey levels, then
//! `noise[i]` is added to byte `i` (saturating). Integer arithmetic only, so the AVX2
//! path, the blur thirty-two bytes at a time with the sums in registers, gives the same
//! bytes as the portable one.

/// The most samples a blur takes: `render::MAX_BLUR_PX` (48) pixels of travel, one per
/// pixel and one more.
pub const MAX_SAMPLES: usize = 64;

/// Blurs, lights and adds noise to `data` (`size`: width, height, channels; rows
/// without padding) into `out`. `shifts` are the blur's sample offsets in pixels (at
/// most `MAX_SAMPLES`; None: no blur); `noise` holds at least a frame's bytes, or none.
/// `row` is scratch space for a blurred row, kept by the caller so that a frame
/// allocates nothing.
pub fn expose_frame(data: &[u8], out: &mut [u8], size: (usize, usize, usize), shifts: Option<&[(isize, isize)]>, lut: &[u8; 256], noise: &[i8], row: &mut Vec<u8>) {
    let (w, h, ch) = size;
    assert!(data.len() >= w * h * ch && out.len() >= w * h * ch);
    // One sample is the frame itself: ((sum + 0) * 2^16) >> 16 = sum.
    let blur = shifts.filter(|s| !(s.len() == 1 && s[0] == (0, 0))).map(|s| Blur::new(s, w, ch));
    row.resize(w * ch, 0);
    #[cfg(target_arch = "x86_64")]
    if std::is_x86_feature_detected!("avx2") {
        // SAFETY: the CPU has AVX2, checked just above.
        unsafe { avx2::expose_rows(data, out, size, blur.as_ref(), lut, noise, row) };
        return;
    }
    expose_rows(data, out, size, blur.as_ref(), lut, noise, row);
}

/// The portable path, a byte at a time.
fn expose_rows(data: &[u8], out: &mut [u8], size: (usize, usize, usize), blur: Option<&Blur>, lut: &[u8; 256], noise: &[i8], blurred: &mut [u8]) {
    let (w, h, ch) = size;
    for y in 0..h {
        let row = y * w * ch..(y + 1) * w * ch;
        let src = match blur {
            Some(blur) => {
                blur.edges(data, size, y, blurred);
                blur.interior(data, size, y, blurred);
                &blurred[..]
            }
            None => &data[row.clone()],
        };
        light_bytes(src, &mut out[row.clone()], lut, noise.get(row));
    }
}

/// A blur's samples: their shifts, the byte range of a row that every one of them reads
/// inside the row (the interior; outside it the columns clamp to the edges), and the
/// reciprocal of their count.
pub struct Blur<'a> {
    shifts: &'a [(isize, isize)],
    interior: std::ops::Range<usize>,
    reciprocal: u32,
}

impl<'a> Blur<'a> {
    fn new(shifts: &'a [(isize, isize)], w: usize, ch: usize) -> Self {
        assert!(!shifts.is_empty() && shifts.len() <= MAX_SAMPLES, "{} blur samples", shifts.len());
        let lo = shifts.iter().map(|&(ox, _)| (-ox).clamp(0, w as isize) as usize).max().unwrap_or(0);
        let hi = shifts.iter().map(|&(ox, _)| (w as isize - ox).clamp(0, w as isize) as usize).min().unwrap_or(w);
        let interior = if hi > lo { lo * ch..hi * ch } else { 0..0 };
        Self { shifts, interior, reciprocal: (1u32 << 16).div_ceil(shifts.len() as u32) }
    }

    #[inline(always)]
    fn average(&self, sum: u32) -> u8 {
        (((sum + self.shifts.len() as u32 / 2) * self.reciprocal) >> 16).min(255) as u8
    }

    /// Where row `y`'s samples start in `data`, into `starts[..n]` for `n` samples:
    /// byte `b` of the interior sums `data[start + b]` over the starts.
    #[inline(always)]
    fn starts(&self, (w, h, ch): (usize, usize, usize), y: usize, starts: &mut [usize; MAX_SAMPLES]) {
        for (start, &(ox, oy)) in starts.iter_mut().zip(self.shifts) {
            let sy = (y as isize + oy).clamp(0, h as isize - 1) as usize;
            // Inside the interior, column + ox is in the row, so the sum does not wrap
            // at any byte the interior reads.
            *start = (sy * w * ch).wrapping_add_signed(ox * ch as isize);
        }
    }

    /// The blurred bytes of row `y` outside the interior, a pixel at a time.
    fn edges(&self, data: &[u8], (w, h, ch): (usize, usize, usize), y: usize, out: &mut [u8]) {
        let row_len = w * ch;
        let (lo, hi) = (self.interior.start / ch, self.interior.end.max(self.interior.start) / ch);
        if lo == 0 && hi == w {
            return;
        }
        // Each sample's source row and column offset, once a row.
        let (mut rows, mut columns) = ([0usize; MAX_SAMPLES], [0isize; MAX_SAMPLES]);
        for ((row, column), &(ox, oy)) in rows.iter_mut().zip(columns.iter_mut()).zip(self.shifts) {
            *row = (y as isize + oy).clamp(0, h as isize - 1) as usize * row_len;
            *column = ox;
        }
        let n = self.shifts.len();
        let (rows, columns) = (&rows[..n], &columns[..n]);
        let last = w as isize - 1;
        for x in (0..lo).chain(hi..w) {
            for c in 0..ch {
                let mut sum = 0u32;
                for k in 0..n {
                    let sx = (x as isize + columns[k]).max(0).min(last) as usize;
                    sum += data[rows[k] + sx * ch + c] as u32;
                }
                out[x * ch + c] = self.average(sum);
            }
        }
    }

    /// The interior of row `y`, a byte at a time (the portable path).
    fn interior(&self, data: &[u8], size: (usize, usize, usize), y: usize, out: &mut [u8]) {
        let mut starts = [0usize; MAX_SAMPLES];
        self.starts(size, y, &mut starts);
        let starts = &starts[..self.shifts.len()];
        for b in self.interior.clone() {
            let sum: u32 = starts.iter().map(|&s| data[s.wrapping_add(b)] as u32).sum();
            out[b] = self.average(sum);
        }
    }
}

/// The lighting table, then the noise, from `src` into `dst`, a byte at a time.
#[inline(always)]
fn light_bytes(src: &[u8], dst: &mut [u8], lut: &[u8; 256], noise: Option<&[i8]>) {
    match noise {
        Some(noise) => {
            for ((d, s), n) in dst.iter_mut().zip(src).zip(noise) {
                *d = lut[*s as usize].saturating_add_signed(*n);
            }
        }
        None => {
            for (d, s) in dst.iter_mut().zip(src) {
                *d = lut[*s as usize];
            }
        }
    }
}

#[cfg(target_arch = "x86_64")]
mod avx2 {
    use std::arch::x86_64::*;

    use super::Blur;

    #[target_feature(enable = "avx2")]
    pub fn expose_rows(data: &[u8], out: &mut [u8], size: (usize, usize, usize), blur: Option<&Blur>, lut: &[u8; 256], noise: &[i8], blurred: &mut [u8]) {
        let (w, h, ch) = size;
        let row_len = w * ch;
        for y in 0..h {
            let row = y * row_len..(y + 1) * row_len;
            let src: &[u8] = match blur {
                Some(blur) => {
                    blur.edges(data, size, y, blurred);
                    blur_interior(blur, data, size, y, blurred);
                    blurred
                }
                None => &data[row.clone()],
            };
            // The table a byte at a time: AVX2 gathers of it took fewer instructions but
            // more CPU time on the AMD machine this was measured on (perf, cpu-clock).
            super::light_bytes(src, &mut out[row.clone()], lut, noise.get(row));
        }
    }

    /// `Blur::interior`, thirty-two bytes at a time: each sample's bytes widened to
    /// 16 bits and summed in registers (at most 64 x 255 fits), then divided by the
    /// high half of a 16-bit product, which is the portable path's u32 arithmetic:
    /// sum + n / 2 < 2^16 and the reciprocal, ceil(2^16 / n), is below 2^16 for n >= 2
    /// (one sample is the portable path's).
    #[target_feature(enable = "avx2")]
    fn blur_interior(blur: &Blur, data: &[u8], size: (usize, usize, usize), y: usize, out: &mut [u8]) {
        if blur.reciprocal > 0xffff {
            return blur.interior(data, size, y, out);
        }
        let mut starts = [0usize; super::MAX_SAMPLES];
        blur.starts(size, y, &mut starts);
        let starts = &starts[..blur.shifts.len()];
        let (half, reciprocal) = (_mm256_set1_epi16((starts.len() / 2) as i16), _mm256_set1_epi16(blur.reciprocal as u16 as i16));
        let (begin, end) = (blur.interior.start, blur.interior.end);
        let base = data.as_ptr();
        if end - begin < 32 {
            return blur.interior(data, size, y, out);
        }
        // Thirty-two bytes at a time, the last thirty-two ending at the interior's end
        // (overlapping the one before: the same bytes again).
        let mut b = begin;
        loop {
            let b0 = b.min(end - 32);
            let (mut low, mut high) = (_mm256_setzero_si256(), _mm256_setzero_si256());
            for &s in starts {
                // SAFETY: every byte of the interior, b0..b0 + 32 among them, is at
                // s + b for a start s inside `data` (Blur::starts).
                unsafe {
                    let p = base.add(s.wrapping_add(b0));
                    low = _mm256_add_epi16(low, _mm256_cvtepu8_epi16(_mm_loadu_si128(p as *const __m128i)));
                    high = _mm256_add_epi16(high, _mm256_cvtepu8_epi16(_mm_loadu_si128(p.add(16) as *const __m128i)));
                }
            }
            let average = |sum: __m256i| _mm256_mulhi_epu16(_mm256_add_epi16(sum, half), reciprocal);
            // packus works within 128-bit halves: the quadwords come out as bytes 0-7
            // 16-23 8-15 24-31, put back in order by the permute.
            let bytes = _mm256_permute4x64_epi64::<0b11_01_10_00>(_mm256_packus_epi16(average(low), average(high)));
            // SAFETY: b0 + 32 <= end <= out.len().
            unsafe { _mm256_storeu_si256(out.as_mut_ptr().add(b0) as *mut __m256i, bytes) };
            if b0 + 32 == end {
                return;
            }
            b += 32;
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    /// The blur, lighting and noise as first written (a row of 16-bit sums, shifted
    /// source rows added in runs, edges clamped, then the average, table and noise): the
    /// definition the paths are held to.
    fn expose_reference(data: &[u8], (w, h, ch): (usize, usize, usize), shifts: Option<&[(isize, isize)]>, lut: &[u8; 256], noise: &[i8]) -> Vec<u8> {
        let row_len = w * ch;
        let mut out = vec![0u8; w * h * ch];
        for y in 0..h {
            let blurred: Vec<u8> = match shifts {
                None => data[y * row_len..(y + 1) * row_len].to_vec(),
                Some(shifts) => {
                    let n = shifts.len() as u32;
                    let reciprocal = (1u32 << 16).div_ceil(n);
                    let mut acc = vec![0u32; row_len];
                    for &(ox, oy) in shifts {
                        let sy = (y as isize + oy).clamp(0, h as isize - 1) as usize;
                        for x in 0..w {
                            let sx = (x as isize + ox).clamp(0, w as isize - 1) as usize;
                            for c in 0..ch {
                                acc[x * ch + c] += data[sy * row_len + sx * ch + c] as u32;
                            }
                        }
                    }
                    acc.iter().map(|a| (((a + n / 2) * reciprocal) >> 16).min(255) as u8).collect()
                }
            };
            for (i, b) in blurred.iter().enumerate() {
                let lit = lut[*b as usize];
                let k = y * row_len + i;
                out[k] = if noise.is_empty() { lit } else { lit.saturating_add_signed(noise[k]) };
            }
        }
        out
    }

    fn shifts_along(dx: f64, dy: f64) -> Vec<(isize, isize)> {
        let samples = (dx * dx + dy * dy).sqrt().ceil() as i32 + 1;
        (0..samples)
            .map(|i| {
                let t = i as f64 / (samples - 1) as f64 - 0.5;
                ((dx * t).round() as isize, (dy * t).round() as isize)
            })
            .collect()
    }

    #[test]
    fn every_path_gives_the_reference_bytes() {
        let mut rng = ChaCha8Rng::seed_from_u64(21);
        let lut: [u8; 256] = std::array::from_fn(|i| ((i as f64 / 255.0).powf(1.3) * 230.0 + 10.0) as u8);
        // Sizes with interiors of a length that leaves a tail past the last sixteen and
        // thirty-two bytes, narrower than the blur, and three channels.
        for &(w, h, ch) in &[(97usize, 13usize, 1usize), (64, 9, 1), (5, 4, 1), (41, 7, 3), (1, 1, 1)] {
            let data: Vec<u8> = (0..w * h * ch).map(|i| if i % 11 == 0 { 255 } else { rng.random() }).collect();
            let noise: Vec<i8> = (0..w * h * ch + 3).map(|i| if i % 5 == 0 { rng.random_range(-128..=127) } else { rng.random_range(-6..=6) }).collect();
            let blurs: Vec<Option<Vec<(isize, isize)>>> = vec![None, Some(vec![(0, 0)]), Some(vec![(3, -1)]), Some(shifts_along(3.0, 1.5)), Some(shifts_along(-7.2, 0.0)), Some(shifts_along(0.3, -9.0)), Some(shifts_along(48.0, 0.0)), Some(shifts_along(-30.0, 38.0))];
            for shifts in &blurs {
                for noise in [&noise[..], &[][..]] {
                    let want = expose_reference(&data, (w, h, ch), shifts.as_deref(), &lut, noise);
                    let mut got = vec![7u8; w * h * ch];
                    expose_frame(&data, &mut got, (w, h, ch), shifts.as_deref(), &lut, noise, &mut Vec::new());
                    assert!(got == want, "{w}x{h}x{ch}, blur {shifts:?}, noise {}: the fast path differs", !noise.is_empty());
                    // The portable path, as a machine without AVX2 runs it.
                    let mut portable = vec![7u8; w * h * ch];
                    let blur = shifts.as_deref().filter(|s| !(s.len() == 1 && s[0] == (0, 0))).map(|s| Blur::new(s, w, ch));
                    expose_rows(&data, &mut portable, (w, h, ch), blur.as_ref(), &lut, noise, &mut vec![0u8; w * ch]);
                    assert!(portable == want, "{w}x{h}x{ch}, blur {shifts:?}, noise {}: the portable path differs", !noise.is_empty());
                }
            }
        }
    }
}

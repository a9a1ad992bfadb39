//! The downward camera's view: ground and pad textures mapped through the true camera
//! and platform poses with the camera's lens distortion, then motion blur, lighting and
//! sensor noise. The per-pixel sampling is OpenCV's remap, bit for bit, in `sample`.
//!
//! Both surfaces are planes, so each output pixel's texture coordinate is a homography
//! of its undistorted viewing ray. The rays are computed once per camera; a frame costs
//! two homography passes, two bilinear samplings and the effects.

use std::sync::{Arc, Mutex};

use nalgebra::{Isometry3, Matrix3, Vector2, Vector3};
use opencv::core::{self, Mat, Scalar, Size, CV_32F, CV_8U};
use opencv::prelude::*;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::StandardNormal;
use serde::{Deserialize, Serialize};
use vision_contract::camera::CameraModel;
use vision_contract::pad::PadLayout;
use vision_contract::stream::PixelFormat;

use super::expose::expose_frame;
use super::maps::sample_through_rays;
use super::sample::{upsample_2x, Border, Texture};
use super::tags;
use crate::error::{Error, Result};

/// Pad texture resolution at the finest level: 0.25 mm per texel.
const PAD_TEXELS_PER_M: f64 = 4000.0;
/// Ground texture: 2 cm per texel, tiling every 20.48 m.
const GROUND_TEXELS_PER_M: f64 = 50.0;
const GROUND_TEXELS: i32 = 1024;
/// Offsets into the precomputed noise pattern are drawn from this range.
const NOISE_SLACK: usize = 8192;

/// Scene lighting as the sensor sees it.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize, schemars::JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct Lighting {
    /// Multiplies the signal (exposure and sensor gain).
    #[schemars(range(min = 0, max = 10))]
    pub gain: f64,
    /// Scales contrast about mid-grey (1 = as printed; overcast skies flatten it).
    #[schemars(range(min = 0, max = 10))]
    pub contrast: f64,
    /// Applied after contrast (above 1 darkens the mid-tones).
    #[schemars(range(min = 0, max = 10))]
    pub gamma: f64,
}

/// Named lighting: the paper flew under constant overcast.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, schemars::JsonSchema, clap::ValueEnum)]
#[serde(rename_all = "lowercase")]
pub enum LightingPreset {
    Sunny,
    Overcast,
    Dusk,
}

impl LightingPreset {
    pub fn lighting(self) -> Lighting {
        match self {
            LightingPreset::Sunny => Lighting { gain: 1.0, contrast: 1.0, gamma: 1.0 },
            LightingPreset::Overcast => Lighting { gain: 0.8, contrast: 0.55, gamma: 1.15 },
            LightingPreset::Dusk => Lighting { gain: 0.4, contrast: 0.5, gamma: 1.4 },
        }
    }
}

#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RenderSettings {
    pub format: PixelFormat,
    pub lighting: Lighting,
    /// Standard deviation of the sensor's noise, in grey levels (0 = off).
    pub noise_sigma: f64,
    pub seed: u64,
}

impl Default for RenderSettings {
    fn default() -> Self {
        Self { format: PixelFormat::Mono8, lighting: LightingPreset::Sunny.lighting(), noise_sigma: 0.0, seed: 0 }
    }
}

/// Where the pad is: its centre on its surface in NED, and its heading.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PadPose {
    pub centre_in_ned: Vector3<f64>,
    pub heading: f64,
}

/// A tag's true corners in the image (OpenCV pixel convention).
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct TagInView {
    pub id: u32,
    pub bundle: String,
    pub corners: [[f64; 2]; 4],
    /// All four corners inside the image.
    pub in_view: bool,
}

/// The parts of a renderer that take nearly all of its building (about 0.25 s of CPU a
/// run: the rays through the lens, the pad's and the ground's pyramids, the noise
/// pattern), each depending only on what it is built from. A sweep builds a renderer
/// per run from one camera, one pad and a few seeds, so the parts are kept per process
/// (a few of each) and shared, read-only: a renderer made from them is the one built
/// afresh, byte for byte, and its random stream starts where a fresh one's does.
struct BuiltParts {
    rays: Built<CameraModel, (Arc<Vec<[f32; 2]>>, Arc<Vec<[f32; 2]>>)>,
    pad: Built<(PadLayout, i32), Arc<Vec<Mat>>>,
    ground: Built<(u64, i32), Arc<Vec<Mat>>>,
    /// By seed, sigma (its bits) and length: the pattern and the random stream after it.
    noise: Built<(u64, u64, usize), (Arc<Vec<i8>>, ChaCha8Rng)>,
}

impl BuiltParts {
    /// What this keeps at most, in mono8 at 640x480: two cameras' rays (3 MB each), two
    /// pads' pyramids (14 MB for a 0.8 m pad), eight seeds' grounds (6 MB) and noise
    /// (0.3 MB): about 80 MB. A sweep over more than eight seeds shares only the rays
    /// and the pad: its seeds come round in turn, each after its parts were dropped.
    const fn new() -> Self {
        Self { rays: Built::new(2), pad: Built::new(2), ground: Built::new(8), noise: Built::new(8) }
    }
}

static BUILT: BuiltParts = BuiltParts::new();

/// Up to `capacity` parts by the key they were built from, the least recently used
/// dropped first.
struct Built<K, V> {
    capacity: usize,
    entries: Mutex<Vec<(K, V)>>,
}

impl<K: PartialEq + Clone, V: Clone> Built<K, V> {
    const fn new(capacity: usize) -> Self {
        Self { capacity, entries: Mutex::new(Vec::new()) }
    }

    /// The part built from `key`, built now if it is not kept. It is built without the
    /// lock held: two camera threads building different parts do not wait for each
    /// other (two building the same one both build it, and one copy is kept).
    fn get_or_build(&self, key: &K, build: impl FnOnce() -> Result<V>) -> Result<V> {
        let lock = || self.entries.lock().unwrap_or_else(|poisoned| poisoned.into_inner());
        {
            let mut entries = lock();
            if let Some(i) = entries.iter().position(|(k, _)| k == key) {
                let entry = entries.remove(i);
                let value = entry.1.clone();
                entries.push(entry);
                return Ok(value);
            }
        }
        let value = build()?;
        let mut entries = lock();
        if !entries.iter().any(|(k, _)| k == key) {
            if entries.len() >= self.capacity {
                entries.remove(0);
            }
            entries.push((key.clone(), value.clone()));
        }
        Ok(value)
    }
}

/// Every output pixel's undistorted viewing ray, and those of the half-resolution grid
/// the ground is rendered on.
fn lens_rays(camera: &CameraModel) -> (Arc<Vec<[f32; 2]>>, Arc<Vec<[f32; 2]>>) {
    let (w, h) = (camera.width as i32, camera.height as i32);
    let ray = |u: f64, v: f64| {
        let (x, y) = camera.undistort((u - camera.cx) / camera.fx, (v - camera.cy) / camera.fy);
        [x as f32, y as f32]
    };
    let rays = (0..h).flat_map(|v| (0..w).map(move |u| (u, v))).map(|(u, v)| ray(u as f64, v as f64)).collect();
    // Half-resolution pixel i sits at full-resolution 2i + 0.5 (cv::resize's mapping).
    let half_rays = (0..h / 2)
        .flat_map(|v| (0..w / 2).map(move |u| (u, v)))
        .map(|(u, v)| ray(2.0 * u as f64 + 0.5, 2.0 * v as f64 + 0.5))
        .collect();
    (Arc::new(rays), Arc::new(half_rays))
}

/// The seeded ground's pyramid, each level with half a tile of wrapped border on every
/// side: a view never needs remap's slow BORDER_WRAP path.
fn padded_ground_levels(seed: u64, channels: i32) -> Result<Arc<Vec<Mat>>> {
    let levels = pyramid(ground_texture(seed, channels)?, 6)?
        .into_iter()
        .map(|level| {
            let b = level.cols() / 2;
            let mut padded = Mat::default();
            core::copy_make_border(&level, &mut padded, b, b, b, b, core::BORDER_WRAP, Scalar::all(0.0)).map(|_| padded)
        })
        .collect::<Result<Vec<_>, _>>()
        .map_err(cv)?;
    Ok(Arc::new(levels))
}

/// The sensor noise drawn once (grey levels, sigma `noise_sigma`; none at 0), and the
/// random stream after it, which picks each frame's offset into the pattern.
fn noise_pattern(seed: u64, noise_sigma: f64, len: usize) -> (Arc<Vec<i8>>, ChaCha8Rng) {
    let mut rng = ChaCha8Rng::seed_from_u64(seed ^ 0x6e6f_6973_65);
    let noise = if noise_sigma > 0.0 {
        (0..len)
            .map(|_| {
                let n: f64 = rng.sample(StandardNormal);
                (n * noise_sigma).round().clamp(-127.0, 127.0) as i8
            })
            .collect()
    } else {
        Vec::new()
    };
    (Arc::new(noise), rng)
}

fn cv(e: opencv::Error) -> Error {
    Error::Render(e.to_string())
}

pub struct Renderer {
    camera: CameraModel,
    /// Undistorted normalised coordinates of every output pixel, row-major.
    pub(super) rays: Arc<Vec<[f32; 2]>>,
    /// The same for the half-resolution grid the ground is rendered on.
    half_rays: Arc<Vec<[f32; 2]>>,
    pad_levels: Arc<Vec<Mat>>,
    pad_texels: i32,
    pad_size_m: f64,
    ground_levels: Arc<Vec<Mat>>,
    ground_half: Mat,
    /// Scratch for `upsample_2x` and for `expose`'s blurred rows.
    upsample_sums: Vec<u16>,
    blurred_row: Vec<u8>,
    /// Scratch for the columns of each row of the pad's region that can show it.
    pad_spans: Vec<std::ops::Range<usize>>,
    /// Every row of the pad's region whole, as the spans' test compares.
    #[cfg(test)]
    whole_pad_rows: bool,
    frame: Mat,
    scratch: Mat,
    /// The lighting as a table of grey levels.
    lut: [u8; 256],
    noise: Arc<Vec<i8>>,
    rng: ChaCha8Rng,
}

impl Renderer {
    pub fn new(camera: &CameraModel, layout: &PadLayout, settings: RenderSettings) -> Result<Self> {
        Self::from_parts(camera, layout, settings, &BUILT)
    }

    /// A renderer whose parts are taken from `parts`, or built there.
    fn from_parts(camera: &CameraModel, layout: &PadLayout, settings: RenderSettings, parts: &BuiltParts) -> Result<Self> {
        if settings.format == PixelFormat::None {
            return Err(Error::Render("a renderer needs a pixel format with pixels".into()));
        }
        let (w, h) = (camera.width as i32, camera.height as i32);
        if w % 2 != 0 || h % 2 != 0 {
            return Err(Error::Render(format!("{w}x{h}: the renderer needs an even width and height")));
        }
        let channels = settings.format.channels() as i32;
        let pad_texels = ((layout.size_m * PAD_TEXELS_PER_M).round() as i32).max(8);
        let (rays, half_rays) = parts.rays.get_or_build(camera, || Ok(lens_rays(camera)))?;
        let pad_levels = parts.pad.get_or_build(&(layout.clone(), channels), || Ok(Arc::new(pyramid(pad_texture(layout, pad_texels, channels)?, 8)?)))?;
        let ground_levels = parts.ground.get_or_build(&(settings.seed, channels), || padded_ground_levels(settings.seed, channels))?;
        let noise_len = (w * h * channels) as usize + NOISE_SLACK;
        let (noise, rng) = parts.noise.get_or_build(&(settings.seed, settings.noise_sigma.to_bits(), noise_len), || Ok(noise_pattern(settings.seed, settings.noise_sigma, noise_len)))?;
        Ok(Self {
            camera: camera.clone(),
            rays,
            half_rays,
            pad_levels,
            pad_texels,
            pad_size_m: layout.size_m,
            ground_levels,
            ground_half: Mat::default(),
            upsample_sums: Vec::new(),
            blurred_row: Vec::new(),
            pad_spans: Vec::new(),
            #[cfg(test)]
            whole_pad_rows: false,
            frame: Mat::default(),
            scratch: Mat::default(),
            lut: lighting_lut(&settings.lighting),
            noise,
            rng,
        })
    }

    pub fn camera(&self) -> &CameraModel {
        &self.camera
    }

    /// Renders the view from `ned_from_camera` (the pose in the middle of the exposure).
    /// `blur_px` is the image motion during the exposure (see `motion_blur_px`).
    pub fn render(&mut self, ned_from_camera: &Isometry3<f64>, pad: &PadPose, blur_px: Vector2<f64>) -> Result<&Mat> {
        let (w, h) = (self.camera.width as i32, self.camera.height as i32);
        let c = ned_from_camera.translation.vector;
        let m = ned_from_camera.rotation.to_rotation_matrix().into_inner();
        let focal = self.camera.fx.max(self.camera.fy);
        // Pad plane.
        let pad_depth = (pad.centre_in_ned.z - c.z).abs().max(1e-3);
        let pad_level = level_for(pad_depth / focal * PAD_TEXELS_PER_M, self.pad_levels.len());
        let scale = (1u32 << pad_level) as f64;
        let tc = (self.pad_texels - 1) as f64 / 2.0;
        let (s, co) = pad.heading.sin_cos();
        let o = pad.centre_in_ned;
        let k = PAD_TEXELS_PER_M;
        // texture (col, row) from world (x, y): q = R(-heading)(p - o); col = tc + k q_y;
        // row = tc - k q_x; then divided by the level's scale.
        let a_pad = Matrix3::new(
            -s * k, co * k, tc + k * (s * o.x - co * o.y),
            -co * k, -s * k, tc + k * (co * o.x + s * o.y),
            0.0, 0.0, scale,
        ) / scale;
        let h_pad = a_pad * plane_homography(&c, &m, pad.centre_in_ned.z);
        let pad_roi = self.pad_region(ned_from_camera, pad);

        // The ground, unless the pad fills the frame: half resolution is plenty for a
        // 2 cm texture seen from above, then scaled up.
        if !self.pad_covers_frame(&h_pad, pad_level) {
            let ground_depth = (0.0 - c.z).abs().max(1e-3);
            let ground_level = level_for(ground_depth / focal * GROUND_TEXELS_PER_M * 2.0, self.ground_levels.len());
            let gs = (1u32 << ground_level) as f64;
            let kg = GROUND_TEXELS_PER_M;
            let mut h_ground = Matrix3::new(0.0, kg / gs, 0.0, -kg / gs, 0.0, 0.0, 0.0, 0.0, 1.0) * plane_homography(&c, &m, 0.0);
            // The texture repeats: move the view's centre into the middle tile of the
            // padded texture, so its coordinates fit 16 bits and need no wrapping.
            let padded = self.ground_levels[ground_level].cols() as f64;
            let size = padded / 2.0;
            let centre = h_ground * Vector3::new(0.0, 0.0, 1.0);
            if centre.z.abs() > 1e-12 {
                let shift_u = (centre.x / centre.z / size).floor() * size - size / 2.0;
                let shift_v = (centre.y / centre.z / size).floor() * size - size / 2.0;
                let shift = Matrix3::new(1.0, 0.0, -shift_u, 0.0, 1.0, -shift_v, 0.0, 0.0, 1.0);
                h_ground = shift * h_ground;
            }
            let texture = &self.ground_levels[ground_level];
            if self.ground_half.rows() != h / 2 || self.ground_half.cols() != w / 2 || self.ground_half.typ() != texture.typ() {
                self.ground_half = Mat::new_rows_cols_with_default(h / 2, w / 2, texture.typ(), Scalar::all(0.0)).map_err(cv)?;
            }
            let whole = (0..(h / 2) as usize).map(|row| (row, 0..(w / 2) as usize));
            sample_through_rays(&self.half_rays, (w / 2) as usize, whole, &h_ground, &texture_of(texture)?, self.ground_half.data_bytes_mut().map_err(cv)?, Border::Replicate);
            if self.frame.rows() != h || self.frame.cols() != w || self.frame.typ() != texture.typ() {
                self.frame = Mat::new_rows_cols_with_default(h, w, texture.typ(), Scalar::all(0.0)).map_err(cv)?;
            }
            upsample_2x(self.ground_half.data_bytes().map_err(cv)?, (w / 2) as usize, (h / 2) as usize, texture.channels() as usize, self.frame.data_bytes_mut().map_err(cv)?, &mut self.upsample_sums);
        } else if self.frame.rows() != h || self.frame.cols() != w || self.frame.typ() != self.pad_levels[0].typ() {
            self.frame = Mat::new_rows_cols_with_default(h, w, self.pad_levels[0].typ(), Scalar::all(0.0)).map_err(cv)?;
        }
        if let Some(roi) = pad_roi {
            // Only the columns of each row that can show the pad: the rest of the
            // region's rectangle would be sampled only to be left as it was.
            self.pad_row_spans(ned_from_camera, pad, roi);
            let texture = texture_of(&self.pad_levels[pad_level])?;
            let spans = self.pad_spans.iter().enumerate().map(|(k, span)| (roi.y as usize + k, span.clone()));
            sample_through_rays(&self.rays, w as usize, spans, &h_pad, &texture, self.frame.data_bytes_mut().map_err(cv)?, Border::Transparent);
        }
        // Blur, lighting and noise in one pass over the frame.
        let offset = if self.noise.is_empty() { 0 } else { self.rng.random_range(0..NOISE_SLACK) };
        let noise = if self.noise.is_empty() { &[][..] } else { &self.noise[offset..] };
        let blur = (blur_px.norm() > 0.5).then_some(blur_px);
        expose(&self.frame, &mut self.scratch, blur, &self.lut, noise, &mut self.blurred_row)?;
        std::mem::swap(&mut self.frame, &mut self.scratch);
        Ok(&self.frame)
    }

    /// The image rectangle that can show the pad, from its outline projected through
    /// the lens (the edges sampled, since distortion bends them); None when it is out
    /// of view, the whole frame when part of it is behind the camera.
    fn pad_region(&self, ned_from_camera: &Isometry3<f64>, pad: &PadPose) -> Option<core::Rect> {
        let (w, h) = (self.camera.width as f64, self.camera.height as f64);
        let camera_from_ned = ned_from_camera.inverse();
        let ned_from_pad = Isometry3::new(pad.centre_in_ned, Vector3::z() * pad.heading);
        let half = self.pad_size_m / 2.0;
        let corners = [(-half, -half), (-half, half), (half, half), (half, -half)];
        let (mut lo, mut hi) = (Vector2::repeat(f64::MAX), Vector2::repeat(f64::MIN));
        for i in 0..4 {
            let (a, b) = (corners[i], corners[(i + 1) % 4]);
            for step in 0..=8 {
                let t = step as f64 / 8.0;
                let p_pad = nalgebra::Point3::new(a.0 + (b.0 - a.0) * t, a.1 + (b.1 - a.1) * t, 0.0);
                let p = camera_from_ned * (ned_from_pad * p_pad);
                if p.z <= 1e-3 {
                    return Some(core::Rect::new(0, 0, w as i32, h as i32));
                }
                let px = self.camera.project(&p.coords)?;
                lo = lo.inf(&px);
                hi = hi.sup(&px);
            }
        }
        let x0 = (lo.x - 2.0).floor().max(0.0);
        let y0 = (lo.y - 2.0).floor().max(0.0);
        let x1 = (hi.x + 3.0).ceil().min(w);
        let y1 = (hi.y + 3.0).ceil().min(h);
        (x1 > x0 && y1 > y0).then(|| core::Rect::new(x0 as i32, y0 as i32, (x1 - x0) as i32, (y1 - y0) as i32))
    }

    /// Into `pad_spans`, each row of `roi` narrowed to the columns that can show the
    /// pad: the pad's outline projected through the lens (16 points a side: the lens
    /// bends no edge by more than a fraction of a pixel between two), each edge swept over
    /// the rows it crosses and `SPAN_BAND_ROWS` on either side, widened by
    /// `SPAN_MARGIN_PX`. A pixel that sees the pad lies inside the outline (its ray is
    /// the pixel undistorted), so it is inside its row's span: the frame is the one the
    /// whole rectangle gives. Every row whole where the outline does not project.
    fn pad_row_spans(&mut self, ned_from_camera: &Isometry3<f64>, pad: &PadPose, roi: core::Rect) {
        const SIDE_POINTS: usize = 16;
        const SPAN_BAND_ROWS: f64 = 3.0;
        const SPAN_MARGIN_PX: f64 = 6.0;
        let (x0, x1) = (roi.x as usize, (roi.x + roi.width) as usize);
        let (y0, rows) = (roi.y as f64, roi.height as usize);
        self.pad_spans.clear();
        #[cfg(test)]
        if self.whole_pad_rows {
            return self.pad_spans.resize(rows, x0..x1);
        }
        let camera_from_ned = ned_from_camera.inverse();
        let ned_from_pad = Isometry3::new(pad.centre_in_ned, Vector3::z() * pad.heading);
        let half = self.pad_size_m / 2.0;
        let corners = [(-half, -half), (-half, half), (half, half), (half, -half)];
        let mut outline = [Vector2::zeros(); 4 * SIDE_POINTS + 1];
        let mut widest_r2 = 0.0f64;
        for (k, point) in outline.iter_mut().enumerate() {
            let (side, t) = ((k / SIDE_POINTS) % 4, (k % SIDE_POINTS) as f64 / SIDE_POINTS as f64);
            let (a, b) = (corners[side], corners[(side + 1) % 4]);
            let p = camera_from_ned * (ned_from_pad * nalgebra::Point3::new(a.0 + (b.0 - a.0) * t, a.1 + (b.1 - a.1) * t, 0.0));
            match (p.z > 1e-3).then(|| self.camera.project(&p.coords)).flatten() {
                Some(px) if px.iter().all(|v| v.is_finite()) => *point = px,
                _ => return self.pad_spans.resize(rows, x0..x1),
            }
            widest_r2 = widest_r2.max((p.x * p.x + p.y * p.y) / (p.z * p.z));
        }
        // The outline bounds what the pixels see only where the lens keeps the order of
        // radii (a barrel lens folds back far off axis: a pad just under the camera
        // reaches there): d(r (1 + k1 r^2 + k2 r^4 + k3 r^6)) / dr well above 0 out to
        // the widest point.
        let d = &self.camera.distortion;
        if !(0..=16).all(|i| {
            let r2 = widest_r2 * i as f64 / 16.0;
            1.0 + r2 * (3.0 * d.k1 + r2 * (5.0 * d.k2 + r2 * 7.0 * d.k3)) > 0.5
        }) {
            return self.pad_spans.resize(rows, x0..x1);
        }
        self.pad_spans.resize(rows, usize::MAX..0);
        // Rows and columns rounded outwards by truncation and one more (the baseline
        // x86-64 target's floor and ceil are library calls, hundreds of them a frame).
        let outwards = |v: f64, below: bool| if below { v as isize - 1 } else { v as isize + 1 };
        for edge in outline.windows(2) {
            let (a, b) = (edge[0], edge[1]);
            let (low, high) = (a.y.min(b.y), a.y.max(b.y));
            let first = outwards(low - SPAN_BAND_ROWS - y0, true).max(0);
            let last = outwards(high + SPAN_BAND_ROWS - y0, false).min(rows as isize - 1);
            for k in first..=last {
                // The edge's points within the band about row k.
                let row = y0 + k as f64;
                let (from, to) = ((row - SPAN_BAND_ROWS).max(low), (row + SPAN_BAND_ROWS).min(high));
                let (xa, xb) = if high - low < 1e-9 { (a.x, b.x) } else { (a.x + (b.x - a.x) * (from - a.y) / (b.y - a.y), a.x + (b.x - a.x) * (to - a.y) / (b.y - a.y)) };
                let lo = outwards(xa.min(xb) - SPAN_MARGIN_PX, true).clamp(x0 as isize, x1 as isize) as usize;
                let hi = outwards(xa.max(xb) + SPAN_MARGIN_PX, false).clamp(x0 as isize, x1 as isize) as usize;
                let span = &mut self.pad_spans[k as usize];
                *span = span.start.min(lo)..span.end.max(hi);
            }
        }
        for span in &mut self.pad_spans {
            if span.start >= span.end {
                *span = x0..x0;
            }
        }
    }

    /// Whether the four corners of the frame all see the pad.
    fn pad_covers_frame(&self, h_pad: &Matrix3<f64>, level: usize) -> bool {
        let n = self.pad_levels[level].cols() as f64;
        let (w, h) = (self.camera.width as usize, self.camera.height as usize);
        [0, w - 1, (h - 1) * w, h * w - 1].iter().all(|&i| {
            let [x, y] = self.rays[i];
            let p = h_pad * Vector3::new(x as f64, y as f64, 1.0);
            p.z > 1e-9 && (0.0..n - 1.0).contains(&(p.x / p.z)) && (0.0..n - 1.0).contains(&(p.y / p.z))
        })
    }

    /// Image motion during the exposure of a world point (e.g. the pad centre): where it
    /// is at the end minus where it was at the start.
    pub fn motion_blur_px(&self, start: &Isometry3<f64>, end: &Isometry3<f64>, point_at_start: &Vector3<f64>, point_at_end: &Vector3<f64>) -> Vector2<f64> {
        let a = self.camera.project(&(start.inverse() * nalgebra::Point3::from(*point_at_start)).coords);
        let b = self.camera.project(&(end.inverse() * nalgebra::Point3::from(*point_at_end)).coords);
        match (a, b) {
            (Some(a), Some(b)) => b - a,
            _ => Vector2::zeros(),
        }
    }

    /// Every tag's true corners in the image of a camera at `ned_from_camera`.
    pub fn tags_in_view(&self, layout: &PadLayout, ned_from_camera: &Isometry3<f64>, pad: &PadPose) -> Vec<TagInView> {
        let camera_from_ned = ned_from_camera.inverse();
        let ned_from_pad = Isometry3::new(pad.centre_in_ned, Vector3::z() * pad.heading);
        let mut out = Vec::new();
        for (bundle, tag) in layout.tags() {
            let mut corners = [[f64::NAN; 2]; 4];
            let mut in_view = true;
            for (k, c) in tag.corners_in_pad().iter().enumerate() {
                let p = camera_from_ned * (ned_from_pad * nalgebra::Point3::from(*c));
                match self.camera.project(&p.coords) {
                    Some(px) => {
                        in_view &= self.camera.in_image(&px);
                        corners[k] = [px.x, px.y];
                    }
                    None => in_view = false,
                }
            }
            out.push(TagInView { id: tag.id, bundle: bundle.name.clone(), corners, in_view });
        }
        out
    }
}

/// A texture's bytes for `sample` (rows without padding, as every texture here is made).
fn texture_of(texture: &Mat) -> Result<Texture<'_>> {
    let channels = texture.channels() as usize;
    Ok(Texture { data: texture.data_bytes().map_err(cv)?, width: texture.cols() as usize, height: texture.rows() as usize, step: texture.cols() as usize * channels, channels })
}

/// A frame as JPEG (quality 85), as the record keeps its images.
pub fn jpeg(frame: &Mat) -> Result<Vec<u8>> {
    let mut buf = core::Vector::<u8>::new();
    let params = core::Vector::<i32>::from_slice(&[opencv::imgcodecs::IMWRITE_JPEG_QUALITY, 85]);
    opencv::imgcodecs::imencode(".jpg", frame, &mut buf, &params).map_err(cv)?;
    use opencv::core::VectorToVec;
    Ok(buf.to_vec())
}

/// Longest smear rendered, pixels: beyond it a frame is only grey, and the cost grows
/// with the length (`expose::MAX_SAMPLES` holds its samples).
pub const MAX_BLUR_PX: f64 = 48.0;

/// The sensor's last stages, from the sampled scene `src` into `dst` (see `expose`):
/// the motion blur, when given, then the lighting table, then the noise (`noise[i]`
/// added to byte `i`; empty: none). `row` is scratch space for a blurred row.
fn expose(src: &Mat, dst: &mut Mat, blur: Option<Vector2<f64>>, lut: &[u8; 256], noise: &[i8], row: &mut Vec<u8>) -> Result<()> {
    let (w, h, ch) = (src.cols() as usize, src.rows() as usize, src.channels() as usize);
    if dst.rows() != src.rows() || dst.cols() != src.cols() || dst.typ() != src.typ() {
        *dst = Mat::new_rows_cols_with_default(src.rows(), src.cols(), src.typ(), Scalar::all(0.0)).map_err(cv)?;
    }
    let data = src.data_bytes().map_err(cv)?;
    let out = dst.data_bytes_mut().map_err(cv)?;
    let blur = blur.map(|d| if d.norm() > MAX_BLUR_PX { d * (MAX_BLUR_PX / d.norm()) } else { d });
    let blur = blur.map(|d| if d.iter().all(|v| v.is_finite()) { d } else { Vector2::zeros() });
    // The shifts of the blur's samples (one per pixel of travel), outside the pixel
    // loops so that their float arithmetic is the same on every path.
    let mut shifts = [(0isize, 0isize); super::expose::MAX_SAMPLES];
    let shifts = blur.map(|d| {
        let samples = d.norm().ceil() as i32 + 1;
        for (i, shift) in shifts.iter_mut().take(samples as usize).enumerate() {
            let t = i as f64 / (samples - 1) as f64 - 0.5;
            *shift = ((d.x * t).round() as isize, (d.y * t).round() as isize);
        }
        &shifts[..samples as usize]
    });
    expose_frame(data, out, (w, h, ch), shifts, lut, noise, row);
    Ok(())
}

/// Maps a viewing ray in the camera frame (x, y, 1) to homogeneous world (x, y) on the
/// plane z = `plane_z`, scaled so that the third component is positive exactly when
/// the ray meets the plane in front of the camera.
pub(super) fn plane_homography(c: &Vector3<f64>, m: &Matrix3<f64>, plane_z: f64) -> Matrix3<f64> {
    let delta = plane_z - c.z;
    let delta = if delta.abs() < 1e-6 { 1e-6_f64.copysign(delta) } else { delta };
    let mz = m.row(2) / delta;
    let gx = mz * c.x + m.row(0);
    let gy = mz * c.y + m.row(1);
    Matrix3::from_rows(&[gx, gy, mz])
}

/// The finest pyramid level whose texel is no smaller than a pixel's footprint.
fn level_for(texels_per_pixel: f64, levels: usize) -> usize {
    if texels_per_pixel <= 1.0 {
        0
    } else {
        (texels_per_pixel.log2().floor() as usize).min(levels - 1)
    }
}

fn pyramid(base: Mat, levels: usize) -> Result<Vec<Mat>> {
    let mut out = vec![base];
    while out.len() < levels {
        let last = out.last().expect("not empty");
        let (w, h) = (last.cols(), last.rows());
        if w < 16 || h < 16 || w % 2 != 0 || h % 2 != 0 {
            break;
        }
        let mut next = Mat::default();
        opencv::imgproc::pyr_down(last, &mut next, Size::new(w / 2, h / 2), core::BORDER_REFLECT_101).map_err(cv)?;
        out.push(next);
    }
    Ok(out)
}

/// The pad: white, with every tag's bitmap at its place (nearest cell per texel).
fn pad_texture(layout: &PadLayout, texels: i32, channels: i32) -> Result<Mat> {
    let mut grey = vec![235u8; (texels * texels) as usize];
    let k = texels as f64 / layout.size_m;
    let tc = (texels - 1) as f64 / 2.0;
    for (_, tag) in layout.tags() {
        let bitmap = tags::bitmap(layout.family, tag.id).ok_or_else(|| Error::Render(format!("no bitmap for tag {}", tag.id)))?;
        let (inner, outer) = layout.family.cells();
        let cell_m = tag.size_m / inner as f64;
        let half = tag.outer_half_m(layout.family);
        let (s, c) = tag.yaw_deg.to_radians().sin_cos();
        // Texel range covering the tag's outer square.
        let reach = half * std::f64::consts::SQRT_2;
        let col_range = ((tc + k * (tag.y_m - reach)).floor().max(0.0) as i32)..=((tc + k * (tag.y_m + reach)).ceil().min((texels - 1) as f64) as i32);
        let row_range = ((tc - k * (tag.x_m + reach)).floor().max(0.0) as i32)..=((tc - k * (tag.x_m - reach)).ceil().min((texels - 1) as f64) as i32);
        for row in row_range.clone() {
            for col in col_range.clone() {
                // Pad coordinates of the texel centre, then the tag's image axes.
                let x = (tc - row as f64) / k - tag.x_m;
                let y = (col as f64 - tc) / k - tag.y_m;
                // Inverse of TagPlacement::point_in_pad: (x, y) = R(yaw) (-v, u).
                let along = c * x + s * y; // = -v
                let across = -s * x + c * y; // = u
                let (u, v) = (across, -along);
                if u.abs() >= half || v.abs() >= half {
                    continue;
                }
                let cx = ((u + half) / cell_m).floor() as usize;
                let cy = ((v + half) / cell_m).floor() as usize;
                let (cx, cy) = (cx.min(outer as usize - 1), cy.min(outer as usize - 1));
                let white = bitmap.white[cy * bitmap.cells + cx];
                grey[(row * texels + col) as usize] = if white { 235 } else { 20 };
            }
        }
    }
    let mono = Mat::new_rows_cols_with_data(texels, texels, &grey).map_err(cv)?.try_clone().map_err(cv)?;
    to_channels(mono, channels, [1.0, 1.0, 1.0])
}

/// A seeded ground: grass-and-dirt-like grey at several scales.
fn ground_texture(seed: u64, channels: i32) -> Result<Mat> {
    let n = GROUND_TEXELS;
    let mut rng = ChaCha8Rng::seed_from_u64(seed ^ 0x6772_6f75_6e64);
    let mut sum = Mat::new_rows_cols_with_default(n, n, CV_32F, Scalar::all(0.0)).map_err(cv)?;
    for (sigma, weight) in [(24.0, 0.5), (6.0, 0.3), (1.5, 0.2)] {
        let noise: Vec<f32> = (0..n * n).map(|_| rng.sample::<f64, _>(StandardNormal) as f32).collect();
        let layer = Mat::new_rows_cols_with_data(n, n, &noise).map_err(cv)?.try_clone().map_err(cv)?;
        // Blur a wrapped copy and keep the middle, so the tile stays seamless.
        let margin = (3.0 * sigma) as i32 + 1;
        let mut wrapped = Mat::default();
        core::copy_make_border(&layer, &mut wrapped, margin, margin, margin, margin, core::BORDER_WRAP, Scalar::all(0.0)).map_err(cv)?;
        let mut wide = Mat::default();
        opencv::imgproc::gaussian_blur(&wrapped, &mut wide, Size::new(0, 0), sigma, sigma, core::BORDER_REFLECT_101).map_err(cv)?;
        let blurred = Mat::roi(&wide, core::Rect::new(margin, margin, n, n)).map_err(cv)?.try_clone().map_err(cv)?;
        let mut std = core::Scalar::default();
        let mut mean = core::Scalar::default();
        core::mean_std_dev(&blurred, &mut mean, &mut std, &core::no_array()).map_err(cv)?;
        let mut acc = Mat::default();
        core::add_weighted(&sum, 1.0, &blurred, weight / std[0].max(1e-9), 0.0, &mut acc, -1).map_err(cv)?;
        sum = acc;
    }
    let mut grey = Mat::default();
    // About mid-grey 110 with a spread of 35 levels: darker than the pad.
    sum.convert_to(&mut grey, CV_8U, 35.0, 110.0).map_err(cv)?;
    to_channels(grey, channels, [0.75, 1.0, 0.85])
}

fn to_channels(mono: Mat, channels: i32, bgr_tint: [f64; 3]) -> Result<Mat> {
    if channels == 1 {
        return Ok(mono);
    }
    let mut planes = core::Vector::<Mat>::new();
    for t in bgr_tint {
        let mut p = Mat::default();
        mono.convert_to(&mut p, CV_8U, t, 0.0).map_err(cv)?;
        planes.push(p);
    }
    let mut out = Mat::default();
    core::merge(&planes, &mut out).map_err(cv)?;
    Ok(out)
}

fn lighting_lut(l: &Lighting) -> [u8; 256] {
    std::array::from_fn(|v| {
        let x = v as f64 / 255.0;
        let y = ((x - 0.5) * l.contrast + 0.5).clamp(0.0, 1.0).powf(l.gamma) * l.gain;
        (y * 255.0).round().clamp(0.0, 255.0) as u8
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::UnitQuaternion;
    use vision_contract::camera::{Distortion, Mount};
    use vision_contract::pad::{Bundle, TagFamily, TagPlacement};

    fn camera() -> CameraModel {
        CameraModel {
            name: "t".into(),
            width: 320,
            height: 240,
            fx: 300.0,
            fy: 300.0,
            cx: 159.5,
            cy: 119.5,
            distortion: Distortion { k1: -0.05, ..Default::default() },
            fps: 30.0,
            latency_s: 0.0,
            exposure_s: 0.0,
            mount: Mount::default(),
        }
    }

    fn layout() -> PadLayout {
        PadLayout {
            name: "t".into(),
            family: TagFamily::Tag36h11,
            size_m: 0.8,
            bundles: vec![Bundle {
                name: "b".into(),
                visible_from_m: 3.0,
                visible_to_m: 0.5,
                tags: vec![TagPlacement { id: 0, size_m: 0.4, x_m: 0.0, y_m: 0.0, yaw_deg: 0.0 }],
            }],
        }
    }

    fn above(height: f64) -> Isometry3<f64> {
        // Level, heading north: the camera's base orientation in NED.
        let body = Isometry3::translation(0.0, 0.0, -height);
        body * camera().body_from_camera()
    }

    #[test]
    fn same_seed_same_pixels_and_noise_changes_them() {
        let pad = PadPose { centre_in_ned: Vector3::zeros(), heading: 0.0 };
        let settings = RenderSettings { noise_sigma: 3.0, seed: 5, ..Default::default() };
        let mut a = Renderer::new(&camera(), &layout(), settings).unwrap();
        let mut b = Renderer::new(&camera(), &layout(), settings).unwrap();
        let fa = a.render(&above(2.0), &pad, Vector2::zeros()).unwrap().data_bytes().unwrap().to_vec();
        let fb = b.render(&above(2.0), &pad, Vector2::zeros()).unwrap().data_bytes().unwrap().to_vec();
        assert_eq!(fa, fb);
        let mut c = Renderer::new(&camera(), &layout(), RenderSettings { seed: 6, ..settings }).unwrap();
        let fc = c.render(&above(2.0), &pad, Vector2::zeros()).unwrap().data_bytes().unwrap().to_vec();
        assert_ne!(fa, fc);
    }

    #[test]
    fn a_renderer_from_kept_parts_renders_what_one_built_afresh_does() {
        let pad = PadPose { centre_in_ned: Vector3::new(0.1, -0.05, 0.0), heading: 0.3 };
        let settings = RenderSettings { noise_sigma: 3.0, seed: 11, ..Default::default() };
        let kept = BuiltParts::new();
        // The first builds every part; another seed in between, then the first's again,
        // taken from what was kept.
        let first = Renderer::from_parts(&camera(), &layout(), settings, &kept).unwrap();
        let other = Renderer::from_parts(&camera(), &layout(), RenderSettings { seed: 12, ..settings }, &kept).unwrap();
        let from_kept = Renderer::from_parts(&camera(), &layout(), settings, &kept).unwrap();
        assert!(Arc::ptr_eq(&first.ground_levels, &from_kept.ground_levels) && Arc::ptr_eq(&first.noise, &from_kept.noise), "the seed's parts were built again");
        assert!(Arc::ptr_eq(&first.rays, &other.rays) && Arc::ptr_eq(&first.pad_levels, &other.pad_levels), "the camera's and the pad's parts were built again");
        assert!(!Arc::ptr_eq(&first.noise, &other.noise));
        drop((first, other));
        let mut afresh = Renderer::from_parts(&camera(), &layout(), settings, &BuiltParts::new()).unwrap();
        let mut from_kept = from_kept;
        // Several frames: each draws its noise offset from the renderer's random stream.
        for (k, height) in [2.0, 1.5, 3.0, 0.8].into_iter().enumerate() {
            let blur = Vector2::new(k as f64 * 1.5, 0.5);
            let a = afresh.render(&above(height), &pad, blur).unwrap().data_bytes().unwrap().to_vec();
            let b = from_kept.render(&above(height), &pad, blur).unwrap().data_bytes().unwrap().to_vec();
            assert!(a == b, "frame {k} differs");
        }
    }

    /// Frames with the pad's row spans are the frames the pad's whole region gives:
    /// level, tilted and yawed views, the pad at the frame's edges and close, through
    /// the test camera and a wide one with the fixture webcam's distortion.
    #[test]
    fn the_pads_row_spans_leave_every_frame_as_the_whole_region_gives_it() {
        let wide = CameraModel { fx: 160.0, fy: 160.0, distortion: Distortion { k1: -0.06, k2: 0.012, p1: 0.0005, p2: -0.0003, k3: 0.0 }, ..camera() };
        let settings = RenderSettings { noise_sigma: 2.0, seed: 3, ..Default::default() };
        let mut narrowed = 0;
        for cam in [camera(), wide] {
            for &(x, y, height, roll, pitch, yaw, heading) in &[
                (0.0, 0.0, 2.0, 0.0, 0.0, 0.0, 0.0),
                (0.1, -0.05, 1.6, 0.03, -0.05, 0.4, 0.2),
                (0.5, 0.3, 1.2, 0.2, -0.3, 1.1, 0.7),
                (-0.7, 0.9, 2.5, -0.25, 0.35, -2.0, 2.4),
                (0.05, 0.0, 0.45, 0.1, 0.1, 0.78, 0.0),
                (1.6, -1.2, 1.0, 0.0, 0.6, 0.3, -0.5),
            ] {
                let ned_from_camera = Isometry3::from_parts(Vector3::new(x, y, -height).into(), UnitQuaternion::from_euler_angles(roll, pitch, yaw) * cam.body_from_camera().rotation);
                let pad = PadPose { centre_in_ned: Vector3::new(0.0, 0.0, -0.3), heading };
                let mut spans = Renderer::new(&cam, &layout(), settings).unwrap();
                let mut whole = Renderer::new(&cam, &layout(), settings).unwrap();
                whole.whole_pad_rows = true;
                for blur in [Vector2::zeros(), Vector2::new(4.0, -2.0)] {
                    let a = spans.render(&ned_from_camera, &pad, blur).unwrap().data_bytes().unwrap().to_vec();
                    let b = whole.render(&ned_from_camera, &pad, blur).unwrap().data_bytes().unwrap().to_vec();
                    assert!(a == b, "{} at {x} {y} {height} {roll} {pitch} {yaw}, pad heading {heading}: the frames differ", cam.fx);
                }
                if let Some(roi) = spans.pad_region(&ned_from_camera, &pad) {
                    narrowed += (spans.pad_spans.iter().map(|s| s.len()).sum::<usize>() < (roi.width * roi.height) as usize) as usize;
                }
            }
        }
        assert!(narrowed >= 6, "the spans narrowed only {narrowed} regions");
    }

    #[test]
    fn the_tag_is_dark_where_its_border_projects() {
        let pad = PadPose { centre_in_ned: Vector3::zeros(), heading: 0.0 };
        let mut r = Renderer::new(&camera(), &layout(), RenderSettings::default()).unwrap();
        let tags = r.tags_in_view(&layout(), &above(2.0), &pad);
        assert!(tags[0].in_view);
        let frame = r.render(&above(2.0), &pad, Vector2::zeros()).unwrap().clone();
        // A point just inside the black border near corner 0, and one outside the quiet zone.
        let c0 = Vector2::from(tags[0].corners[0]);
        let c2 = Vector2::from(tags[0].corners[2]);
        let inside = c0 + (c2 - c0) * 0.03;
        let outside = c0 - (c2 - c0) * 0.3;
        let at = |p: Vector2<f64>| *frame.at_2d::<u8>(p.y.round() as i32, p.x.round() as i32).unwrap();
        assert!(at(inside) < 60, "border reads {}", at(inside));
        assert!(at(outside) > 80, "outside reads {}", at(outside));
    }

    #[test]
    fn bgr_frames_have_three_channels_and_blur_smears() {
        let pad = PadPose { centre_in_ned: Vector3::zeros(), heading: 0.0 };
        let mut r = Renderer::new(&camera(), &layout(), RenderSettings { format: PixelFormat::Bgr8, ..Default::default() }).unwrap();
        let sharp = r.render(&above(2.0), &pad, Vector2::zeros()).unwrap().clone();
        assert_eq!(sharp.channels(), 3);
        let blurred = r.render(&above(2.0), &pad, Vector2::new(12.0, 0.0)).unwrap().clone();
        let diff = |m: &Mat| {
            let b = m.data_bytes().unwrap();
            b.chunks(3).collect::<Vec<_>>().windows(2).map(|w| (w[0][1] as i64 - w[1][1] as i64).pow(2) as u64).sum::<u64>()
        };
        assert!(diff(&blurred) < diff(&sharp) / 3, "blur should soften edges: {} vs {}", diff(&blurred), diff(&sharp));
    }
}

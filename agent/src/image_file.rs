//! PNG files read as mono8, pixel for pixel as OpenCV 4.6's
//! `imread(path, IMREAD_GRAYSCALE)` reads them (`agent detect`, `agent bench`), through
//! the `png` crate: linking OpenCV's imgcodecs cost the agent's every start-up about
//! 90 ms of CPU (the README's "Performance").
//!
//! OpenCV hands a PNG to libpng with these transformations, reproduced here:
//! - 16-bit samples keep their high byte (`png_set_strip_16`);
//! - alpha is dropped, not composited (`png_set_strip_alpha`); a palette becomes RGB
//!   and grey of 1, 2 or 4 bits becomes 8 bits;
//! - colour becomes grey as `png_set_rgb_to_gray(1, 0.299, 0.587)` makes it: libpng's
//!   weights are 9797, 19234 and 3737 in 32768ths (0.299 and 0.587 truncated), and a
//!   pixel whose three samples are equal keeps its value. Without a gamma chunk (or with
//!   one of about 1.0) the weighted sum is truncated; with one (`gAMA`, or `sRGB`,
//!   which means 1/2.2) the samples are taken to linear light through libpng's 8-bit
//!   tables, weighed, rounded and brought back.
//!
//! 16-bit colour with a gamma chunk goes through libpng's 16-bit tables, which are not
//! reproduced: such a file is refused with the reason, as bad input.

use std::path::Path;

use crate::{Error, Result};

/// A mono8 image, rows without padding.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct MonoImage {
    pub pixels: Vec<u8>,
    pub width: usize,
    pub height: usize,
}

/// libpng's weights of red and green for (0.299, 0.587): `x * 32768 / 100000` of the
/// fixed-point values, truncated; blue takes the rest.
const RED_WEIGHT: u32 = 29_900 * 32_768 / 100_000;
const GREEN_WEIGHT: u32 = 58_700 * 32_768 / 100_000;
const BLUE_WEIGHT: u32 = 32_768 - RED_WEIGHT - GREEN_WEIGHT;
/// libpng's fixed-point 1.0 and the distance from it below which a gamma changes
/// nothing (`png_gamma_significant`).
const FIXED_ONE: u32 = 100_000;
const GAMMA_THRESHOLD: u32 = 5_000;
/// The gamma an `sRGB` chunk stands for (libpng's `PNG_GAMMA_sRGB_INVERSE`).
const SRGB_GAMMA: u32 = 45_455;

/// Reads a PNG file as mono8 (see the module's notes for colour).
pub fn read_png_mono8(path: &Path) -> Result<MonoImage> {
    let bad = |why: String| Error::ImageFile { path: path.to_path_buf(), why };
    let file = std::fs::File::open(path).map_err(|e| bad(e.to_string()))?;
    let mut decoder = png::Decoder::new(std::io::BufReader::new(file));
    decoder.set_transformations(png::Transformations::EXPAND);
    let mut reader = decoder.read_info().map_err(|e| bad(format!("not a PNG file the agent can read ({e}); the agent reads PNG images")))?;
    let gamma = file_gamma(reader.info());
    let mut buffer = vec![0u8; reader.output_buffer_size()];
    let frame = reader.next_frame(&mut buffer).map_err(|e| bad(format!("a damaged PNG file ({e})")))?;
    let (width, height) = (frame.width as usize, frame.height as usize);
    let (colour, depth) = reader.output_color_type();
    let channels = colour.samples();
    let bytes_per_sample = match depth {
        png::BitDepth::Eight => 1,
        png::BitDepth::Sixteen => 2,
        // EXPAND brings every depth below 8 to 8.
        other => return Err(bad(format!("{other:?}-bit samples after expansion: expected 8 or 16"))),
    };
    let stride = frame.line_size;
    // The high byte of a 16-bit sample (PNG stores them big-endian); an 8-bit one as is.
    let sample = |row: &[u8], i: usize| row[i * bytes_per_sample];
    let wide = |row: &[u8], i: usize| u16::from_be_bytes([row[2 * i], row[2 * i + 1]]);
    let mut pixels = Vec::with_capacity(width * height);
    match colour {
        png::ColorType::Grayscale | png::ColorType::GrayscaleAlpha => {
            for row in buffer.chunks(stride).take(height) {
                pixels.extend((0..width).map(|x| sample(row, x * channels)));
            }
        }
        png::ColorType::Rgb | png::ColorType::Rgba => {
            let tables = gamma.filter(|g| significant(*g)).map(GammaTables::new);
            if tables.is_some() && bytes_per_sample == 2 {
                return Err(bad("16-bit colour with a gamma chunk (gAMA or sRGB): OpenCV converts it through libpng's 16-bit gamma tables, which the agent does not reproduce; give the agent an 8-bit or grey PNG".into()));
            }
            for row in buffer.chunks(stride).take(height) {
                for x in 0..width {
                    let at = x * channels;
                    pixels.push(if bytes_per_sample == 2 {
                        grey_of_16(wide(row, at), wide(row, at + 1), wide(row, at + 2))
                    } else {
                        grey_of_8(row[at], row[at + 1], row[at + 2], tables.as_ref())
                    });
                }
            }
        }
        png::ColorType::Indexed => return Err(bad("a palette left unexpanded".into())),
    }
    Ok(MonoImage { pixels, width, height })
}

/// The file's gamma in libpng's fixed point, as libpng takes it: an `sRGB` chunk's, else
/// a `gAMA` chunk's.
fn file_gamma(info: &png::Info) -> Option<u32> {
    if info.srgb.is_some() {
        return Some(SRGB_GAMMA);
    }
    info.source_gamma.map(|g| g.into_scaled())
}

fn significant(gamma: u32) -> bool {
    gamma < FIXED_ONE - GAMMA_THRESHOLD || gamma > FIXED_ONE + GAMMA_THRESHOLD
}

/// libpng's 8-bit tables of a file gamma: to linear light and back.
struct GammaTables {
    to_linear: [u8; 256],
    from_linear: [u8; 256],
}

impl GammaTables {
    fn new(file_gamma: u32) -> Self {
        // libpng's `png_reciprocal`: 1e10 / x, rounded, in fixed point.
        let reciprocal = |x: u32| (1e10 / x as f64 + 0.5).floor() as u32;
        // The screen's gamma is taken as the file's reciprocal (OpenCV sets none).
        let screen_gamma = reciprocal(file_gamma);
        Self { to_linear: table(reciprocal(file_gamma)), from_linear: table(reciprocal(screen_gamma)) }
    }
}

/// `png_build_8bit_table` with `png_gamma_8bit_correct` (libpng built with floating
/// point, as Debian's is).
fn table(gamma: u32) -> [u8; 256] {
    let mut t = [0u8; 256];
    for (i, v) in t.iter_mut().enumerate() {
        *v = if significant(gamma) && i > 0 && i < 255 { (255.0 * (i as f64 / 255.0).powf(gamma as f64 * 1e-5) + 0.5).floor() as u8 } else { i as u8 };
    }
    t
}

fn grey_of_8(red: u8, green: u8, blue: u8, gamma: Option<&GammaTables>) -> u8 {
    if red == green && red == blue {
        return red;
    }
    match gamma {
        None => ((RED_WEIGHT * red as u32 + GREEN_WEIGHT * green as u32 + BLUE_WEIGHT * blue as u32) >> 15) as u8,
        Some(t) => {
            let [r, g, b] = [red, green, blue].map(|v| t.to_linear[v as usize] as u32);
            t.from_linear[((RED_WEIGHT * r + GREEN_WEIGHT * g + BLUE_WEIGHT * b + 16_384) >> 15) as usize]
        }
    }
}

/// libpng weighs 16-bit samples (rounded), then OpenCV keeps the high byte.
fn grey_of_16(red: u16, green: u16, blue: u16) -> u8 {
    let grey = if red == green && red == blue { red as u32 } else { (RED_WEIGHT * red as u32 + GREEN_WEIGHT * green as u32 + BLUE_WEIGHT * blue as u32 + 16_384) >> 15 };
    (grey >> 8) as u8
}


#[cfg(test)]
mod tests {
    use super::*;
    use opencv::prelude::*;
    use std::path::PathBuf;

    /// A PNG of `colour` at `depth` with reproducible pixels (and a palette of 256
    /// colours with a tRNS chunk for `Indexed`), and the chunks `extra` adds.
    fn write_png(path: &Path, colour: png::ColorType, depth: png::BitDepth, extra: impl FnOnce(&mut png::Encoder<'_, std::fs::File>)) {
        let (width, height) = (67u32, 41u32);
        let mut encoder = png::Encoder::new(std::fs::File::create(path).unwrap(), width, height);
        encoder.set_color(colour);
        encoder.set_depth(depth);
        if colour == png::ColorType::Indexed {
            let entries = 1u32 << (depth as u32);
            encoder.set_palette((0..entries).flat_map(|i| [(i * 7) as u8, (i * 13 + 5) as u8, (255 - i) as u8]).collect::<Vec<u8>>());
            encoder.set_trns((0..entries / 4).map(|i| (i * 4) as u8).collect::<Vec<u8>>());
        }
        extra(&mut encoder);
        let bits = depth as usize;
        let row_bytes = (width as usize * colour.samples() * bits).div_ceil(8);
        let mut state = 0x2545_f491_4f6c_dd1du64;
        let data: Vec<u8> = (0..row_bytes * height as usize)
            .map(|i| {
                state ^= state << 13;
                state ^= state >> 7;
                state ^= state << 17;
                // Every fifth byte a run of equal samples, so that grey pixels of a colour
                // file (kept as they are) come up too.
                if i % 5 == 0 { 0x80 } else { (state >> 32) as u8 }
            })
            .collect();
        let mut writer = encoder.write_header().unwrap();
        writer.write_image_data(&data).unwrap();
    }

    fn imread_grey(path: &Path) -> MonoImage {
        let m = opencv::imgcodecs::imread(path.to_str().unwrap(), opencv::imgcodecs::IMREAD_GRAYSCALE).unwrap();
        assert!(!m.empty(), "{}: OpenCV read nothing", path.display());
        MonoImage { pixels: m.data_bytes().unwrap().to_vec(), width: m.cols() as usize, height: m.rows() as usize }
    }

    fn differing(a: &MonoImage, b: &MonoImage) -> usize {
        a.pixels.iter().zip(&b.pixels).filter(|(x, y)| x != y).count()
    }

    #[test]
    fn pngs_read_as_opencv_reads_them_in_grey() {
        use png::{BitDepth::*, ColorType::*};
        let dir = tempfile::tempdir().unwrap();
        let gamma = |g: f32| move |e: &mut png::Encoder<'_, std::fs::File>| e.set_source_gamma(png::ScaledFloat::new(g));
        let srgb = |e: &mut png::Encoder<'_, std::fs::File>| e.set_source_srgb(png::SrgbRenderingIntent::Perceptual);
        let none = |_: &mut png::Encoder<'_, std::fs::File>| {};
        let mut cases: Vec<(&str, Box<dyn Fn(&Path)>)> = vec![
            ("grey8", Box::new(move |p| write_png(p, Grayscale, Eight, none))),
            ("grey16", Box::new(move |p| write_png(p, Grayscale, Sixteen, none))),
            ("grey4", Box::new(move |p| write_png(p, Grayscale, Four, none))),
            ("grey1", Box::new(move |p| write_png(p, Grayscale, One, none))),
            ("grey-alpha8", Box::new(move |p| write_png(p, GrayscaleAlpha, Eight, none))),
            ("grey8-gamma", Box::new(move |p| write_png(p, Grayscale, Eight, gamma(0.45455)))),
            ("rgb8", Box::new(move |p| write_png(p, Rgb, Eight, none))),
            ("rgba8", Box::new(move |p| write_png(p, Rgba, Eight, none))),
            ("rgb16", Box::new(move |p| write_png(p, Rgb, Sixteen, none))),
            ("rgba16", Box::new(move |p| write_png(p, Rgba, Sixteen, none))),
            ("palette8", Box::new(move |p| write_png(p, Indexed, Eight, none))),
            ("palette4", Box::new(move |p| write_png(p, Indexed, Four, none))),
            ("rgb8-gamma-1.0", Box::new(move |p| write_png(p, Rgb, Eight, gamma(1.0)))),
            ("rgb8-gamma-2.2", Box::new(move |p| write_png(p, Rgb, Eight, gamma(0.45455)))),
            ("rgb8-gamma-0.7", Box::new(move |p| write_png(p, Rgb, Eight, gamma(0.7)))),
            ("rgb8-srgb", Box::new(move |p| write_png(p, Rgb, Eight, srgb))),
            ("palette8-gamma", Box::new(move |p| write_png(p, Indexed, Eight, gamma(0.45455)))),
        ];
        let fixtures = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../fixtures/frames");
        let mut paths: Vec<(String, PathBuf)> = ["0.5m", "1m", "2m", "4m"].iter().map(|h| (format!("fixture {h}"), fixtures.join(format!("paper-pad-{h}.png")))).collect();
        for (name, write) in cases.drain(..) {
            let path = dir.path().join(format!("{name}.png"));
            write(&path);
            paths.push((name.to_string(), path));
        }
        for (name, path) in &paths {
            let ours = read_png_mono8(path).unwrap_or_else(|e| panic!("{name}: {e}"));
            let opencv = imread_grey(path);
            assert_eq!((ours.width, ours.height), (opencv.width, opencv.height), "{name}");
            assert_eq!(differing(&ours, &opencv), 0, "{name}: pixels differ from imread's");
        }
    }

    #[test]
    fn colour_is_weighed_as_libpng_weighs_it_for_opencv() {
        // 0.299 and 0.587 in 32768ths, truncated, and the rest for blue.
        assert_eq!((RED_WEIGHT, GREEN_WEIGHT, BLUE_WEIGHT), (9797, 19234, 3737));
        assert_eq!(grey_of_8(255, 0, 0, None), 76);
        assert_eq!(grey_of_8(7, 7, 7, None), 7);
        assert_eq!(grey_of_16(0xffff, 0xffff, 0xfffe), 0xff);
    }

    #[test]
    fn what_is_not_a_readable_png_is_refused_naming_the_file() {
        let dir = tempfile::tempdir().unwrap();
        let junk = dir.path().join("junk.png");
        std::fs::write(&junk, b"not a png").unwrap();
        let e = read_png_mono8(&junk).unwrap_err().to_string();
        assert!(e.contains("junk.png") && e.contains("PNG"), "{e}");
        let missing = dir.path().join("missing.png");
        let e = read_png_mono8(&missing).unwrap_err().to_string();
        assert!(e.contains("missing.png") && e.contains("No such file"), "{e}");
        let wide = dir.path().join("rgb16-gamma.png");
        write_png(&wide, png::ColorType::Rgb, png::BitDepth::Sixteen, |e| e.set_source_gamma(png::ScaledFloat::new(0.45455)));
        let e = read_png_mono8(&wide).unwrap_err().to_string();
        assert!(e.contains("rgb16-gamma.png") && e.contains("16-bit colour with a gamma chunk"), "{e}");
        // A PNG cut short.
        let whole = dir.path().join("whole.png");
        write_png(&whole, png::ColorType::Rgb, png::BitDepth::Eight, |_| {});
        let bytes = std::fs::read(&whole).unwrap();
        let cut = dir.path().join("cut.png");
        std::fs::write(&cut, &bytes[..bytes.len() / 2]).unwrap();
        let e = read_png_mono8(&cut).unwrap_err().to_string();
        assert!(e.contains("cut.png"), "{e}");
    }
}

//! AprilTag detection with the AprilTag library's own detector, and the paper's
//! outlier rules (hamming distance, decision margin).

use apriltag::{DetectorBuilder, Family, Image};
use serde::Serialize;

use crate::error::{Error, Result};

use crate::config::DetectorConfig;

/// One detected tag. Corners in OpenCV's pixel convention (centres at integers), in
/// AprilTag's order (see `vision_contract::pad::TagPlacement::corners_in_pad`).
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct TagDetection {
    pub id: u32,
    pub hamming: usize,
    pub decision_margin: f32,
    pub corners: [[f64; 2]; 4],
    pub centre: [f64; 2],
}

/// A rectangle of an image, in pixels: columns `x0..x1`, rows `y0..y1` (ends excluded).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
pub struct Window {
    pub x0: usize,
    pub y0: usize,
    pub x1: usize,
    pub y1: usize,
}

impl Window {
    pub fn whole(width: usize, height: usize) -> Self {
        Self { x0: 0, y0: 0, x1: width, y1: height }
    }

    pub fn width(&self) -> usize {
        self.x1 - self.x0
    }

    pub fn height(&self) -> usize {
        self.y1 - self.y0
    }

    pub fn is_whole(&self, width: usize, height: usize) -> bool {
        *self == Self::whole(width, height)
    }
}

pub struct TagDetector {
    detector: apriltag::Detector,
    settings: DetectorConfig,
}

impl TagDetector {
    pub fn new(settings: DetectorConfig) -> Result<Self> {
        let family: Family = "tag36h11".parse().map_err(|e| Error::Detector(format!("{e:?}")))?;
        let mut detector = DetectorBuilder::new()
            .add_family_bits(family, settings.max_hamming.min(2))
            .build()
            .map_err(|e| Error::Detector(e.to_string()))?;
        detector.set_decimation(settings.decimation);
        detector.set_thread_number(settings.threads.max(1));
        detector.set_refine_edges(true);
        let raw = detector.into_raw();
        // SAFETY: the pointer came from `into_raw` just now and goes back to a Detector
        // that owns it; only a plain field of the C struct is written.
        let detector = unsafe {
            (*raw.as_ptr()).qtp.min_white_black_diff = settings.min_white_black_diff as i32;
            apriltag::Detector::from_raw(raw.as_ptr())
        };
        Ok(Self { detector, settings })
    }

    /// Detects tags in a mono8 image.
    pub fn detect(&mut self, pixels: &[u8], width: usize, height: usize, stride: usize) -> Result<Vec<TagDetection>> {
        self.detect_window(pixels, width, height, stride, Window::whole(width, height))
    }

    /// Detects tags in a window of a mono8 image; corners and centres come back in the
    /// whole image's pixels. The window is searched at the detector's decimation: see
    /// `grid_px` for why its corner should sit on the decimation's tile grid.
    pub fn detect_window(&mut self, pixels: &[u8], width: usize, height: usize, stride: usize, window: Window) -> Result<Vec<TagDetection>> {
        if stride < width || pixels.len() < stride * height || width == 0 || height == 0 {
            return Err(Error::BadImage { width, height, stride, len: pixels.len() });
        }
        if window.x0 >= window.x1 || window.y0 >= window.y1 || window.x1 > width || window.y1 > height {
            return Err(Error::BadWindow { window, width, height });
        }
        // AprilTag reads the window where it is in the frame, through an image that
        // borrows the frame's rows (no copy): its `image_u8_t` is a size, a stride and a
        // pointer, and the detector only reads it (it would blur it in place only with a
        // `quad_sigma` at decimation 1, which is never set here).
        let mut view = apriltag_sys::image_u8_t {
            width: window.width() as i32,
            height: window.height() as i32,
            stride: stride as i32,
            buf: pixels[window.y0 * stride + window.x0..].as_ptr().cast_mut(),
        };
        // SAFETY: the view covers rows y0..y1 and columns x0..x1 of `pixels`, which the
        // checks above keep inside it, and lives until `detect` returns; ManuallyDrop
        // keeps `Image`'s drop from freeing the frame's memory as its own.
        let image = std::mem::ManuallyDrop::new(unsafe { Image::from_raw(&mut view) });
        let found = self.detector.detect(&image);
        // AprilTag puts pixel centres at +0.5; OpenCV, and everything here, at 0. The
        // window's corner moves its pixels back to the whole image's.
        let (dx, dy) = (window.x0 as f64 - 0.5, window.y0 as f64 - 0.5);
        Ok(found
            .into_iter()
            .filter(|d| d.hamming() <= self.settings.max_hamming && d.decision_margin() >= self.settings.min_decision_margin)
            .map(|d| {
                let corners = d.corners().map(|[x, y]| [x + dx, y + dy]);
                let [cx, cy] = d.center();
                TagDetection { id: d.id() as u32, hamming: d.hamming(), decision_margin: d.decision_margin(), corners, centre: [cx + dx, cy + dy] }
            })
            .collect())
    }
}

/// The period, in whole-image pixels, of the grid AprilTag's quad search works on at
/// this decimation: it keeps every `decimation`-th pixel (1.5 maps 3x3 blocks to 2x2)
/// and sets its threshold per tile of 4x4 decimated pixels. A window whose corner is on
/// this grid gives the quad search the very pixels and tiles the whole frame gives it,
/// so a tag inside the window is found with the same corners as in the whole frame.
pub fn grid_px(decimation: f32) -> usize {
    if decimation == 1.5 {
        6
    } else {
        4 * (decimation as usize).max(1)
    }
}

/// How a frame was searched (`RoiDetector::detect`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
pub enum Search {
    /// The whole frame only: the region of interest is off, the last frame showed no
    /// tag, or the predicted window was the whole frame anyway.
    Frame,
    /// The predicted window was enough (`window_missed` says when it is not).
    Window(Window),
    /// The predicted window missed; then the whole frame.
    WindowThenFrame(Window),
}

/// Frames searched each way so far.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize)]
pub struct SearchCounts {
    pub frame: u64,
    pub window: u64,
    pub window_then_frame: u64,
}

/// Where the next frame is searched first, and the tags it was predicted from.
#[derive(Debug, Clone)]
struct Prediction {
    window: Window,
    last: Vec<TagDetection>,
}

/// The region-of-interest detector: it searches a frame first in a window around the
/// last frame's tags (`predict_window`), and the whole frame when nothing was seen last
/// or when the window misses (`window_missed`). A miss costs one window and one whole
/// frame. The choice depends only on the frames before, never on time, so the same
/// frames give the same detections.
///
/// The window is searched at the detector's decimation, not at 1: with its corner on
/// the decimation's grid the quad search sees the whole frame's pixels, so the window
/// finds what the whole frame finds (the same tags, the same corners) and a miss can be
/// told from a tag the whole frame would not show either. At decimation 1 a window
/// costs 2.5 to 3.4 times as much per pixel, finds another set of tags than the whole
/// frame (from 4 m the fixture frame's medium tag 12 is found at 2 and not at 1), and
/// gains little: AprilTag refines corners on the full-resolution image at any
/// decimation, and on the fixture frames the corners of the tags both find are 0.086-
/// 0.188 px RMS from the rendered truth at 1 against 0.090-0.198 px at 2.
pub struct RoiDetector {
    detector: TagDetector,
    settings: DetectorConfig,
    prediction: Option<Prediction>,
    last_search: Search,
    counts: SearchCounts,
}

impl RoiDetector {
    pub fn new(settings: DetectorConfig) -> Result<Self> {
        Ok(Self { detector: TagDetector::new(settings)?, settings, prediction: None, last_search: Search::Frame, counts: SearchCounts::default() })
    }

    /// Detects tags in a mono8 frame; corners in the whole frame's pixels.
    pub fn detect(&mut self, pixels: &[u8], width: usize, height: usize, stride: usize) -> Result<Vec<TagDetection>> {
        let prediction = self.prediction.take().filter(|p| !p.window.is_whole(width, height) && p.window.x1 <= width && p.window.y1 <= height);
        let (found, search) = match prediction {
            Some(p) => {
                let found = self.detector.detect_window(pixels, width, height, stride, p.window)?;
                if window_missed(&p.last, &found, p.window, width, height, grid_px(self.settings.decimation)) {
                    (self.detector.detect(pixels, width, height, stride)?, Search::WindowThenFrame(p.window))
                } else {
                    (found, Search::Window(p.window))
                }
            }
            None => (self.detector.detect(pixels, width, height, stride)?, Search::Frame),
        };
        match search {
            Search::Frame => self.counts.frame += 1,
            Search::Window(_) => self.counts.window += 1,
            Search::WindowThenFrame(_) => self.counts.window_then_frame += 1,
        }
        self.last_search = search;
        if self.settings.roi {
            self.prediction = predict_window(&found, width, height, &self.settings).map(|window| Prediction { window, last: found.clone() });
        }
        Ok(found)
    }

    /// How the last frame was searched.
    pub fn last_search(&self) -> Search {
        self.last_search
    }

    pub fn counts(&self) -> SearchCounts {
        self.counts
    }
}

/// Whether a window searched for the tags `last` showed must be followed by the whole
/// frame: it found none of them, or it lost one that may have moved out of it. A lost
/// tag may have moved out when its last corners, moved by as much as the found tags'
/// corners moved and by two of the decimation's tiles (`grid_px`: how far the window's
/// edge changes what the quad search sees), reach past the window's edge; an edge on
/// the image's own edge does not count, the whole frame ends there too. A tag lost deep
/// inside the window is lost in the whole frame too (the window gives the quad search
/// the same pixels): small tags near the decimation's limit come and go with the
/// pixel grid, and searching the whole frame for them would find nothing more.
pub fn window_missed(last: &[TagDetection], found: &[TagDetection], window: Window, width: usize, height: usize, grid: usize) -> bool {
    let mut moved_px: f64 = 0.0;
    let mut matched = false;
    for d in found {
        if let Some(before) = last.iter().find(|l| l.id == d.id) {
            matched = true;
            for (a, b) in d.corners.iter().zip(&before.corners) {
                moved_px = moved_px.max((a[0] - b[0]).abs()).max((a[1] - b[1]).abs());
            }
        }
    }
    if !matched {
        return true;
    }
    let reach = moved_px + 2.0 * grid as f64;
    last.iter().filter(|l| !found.iter().any(|d| d.id == l.id)).any(|lost| {
        lost.corners.iter().any(|c| {
            (window.x0 > 0 && c[0] - reach < window.x0 as f64)
                || (window.y0 > 0 && c[1] - reach < window.y0 as f64)
                || (window.x1 < width && c[0] + reach > window.x1 as f64 - 1.0)
                || (window.y1 < height && c[1] + reach > window.y1 as f64 - 1.0)
        })
    })
}

/// The window the next frame is searched in first: the box around every corner of
/// `detections`, grown on each side by the motion a frame may bring (`roi_margin` times
/// the box's longer side, plus `roi_margin_px`), its corner put on the decimation's grid
/// (`grid_px`), clipped to the image. None without a detection.
pub fn predict_window(detections: &[TagDetection], width: usize, height: usize, settings: &DetectorConfig) -> Option<Window> {
    let corners = || detections.iter().flat_map(|d| d.corners.iter());
    let min_x = corners().map(|c| c[0]).fold(f64::INFINITY, f64::min);
    let max_x = corners().map(|c| c[0]).fold(f64::NEG_INFINITY, f64::max);
    let min_y = corners().map(|c| c[1]).fold(f64::INFINITY, f64::min);
    let max_y = corners().map(|c| c[1]).fold(f64::NEG_INFINITY, f64::max);
    if !(min_x.is_finite() && max_x.is_finite() && min_y.is_finite() && max_y.is_finite()) {
        return None;
    }
    let grow = settings.roi_margin * (max_x - min_x).max(max_y - min_y) + settings.roi_margin_px;
    let grid = grid_px(settings.decimation);
    // Down to the grid at the start; the end up to it (a window size that changes less
    // often lets the detector keep its image), both clipped to the image.
    let start = |v: f64| ((v - grow).floor().max(0.0) as usize) / grid * grid;
    let end = |v: f64, limit: usize| (((v + grow).ceil() + 1.0).max(0.0) as usize).div_ceil(grid).saturating_mul(grid).min(limit);
    let window = Window { x0: start(min_x).min(width.saturating_sub(1)), y0: start(min_y).min(height.saturating_sub(1)), x1: end(max_x, width), y1: end(max_y, height) };
    (window.x0 < window.x1 && window.y0 < window.y1).then_some(window)
}

#[cfg(test)]
mod tests {
    use std::path::PathBuf;

    use super::*;
    use crate::bench::{drifting_sequence, load_frames, shifted};

    /// The fixture camera's frames (fixtures/frames/README.md).
    const WIDTH: usize = 640;
    const HEIGHT: usize = 480;
    /// How far a tag's corner found in a window may lie from the same corner found in the
    /// whole frame, pixels. The window's corner is on the quad search's grid, so the
    /// search sees the same pixels; only its edges see less of the image around them.
    const SAME_CORNER_PX: f64 = 0.05;
    /// The same for a tag at the very edge of a window, which AprilTag refines on less of
    /// the image around it.
    const EDGE_CORNER_PX: f64 = 0.25;

    fn frame(height: &str) -> Vec<u8> {
        let path = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join(format!("../fixtures/frames/paper-pad-{height}.png"));
        let frame = load_frames(&[path.as_path()]).unwrap().remove(0);
        assert_eq!(frame.len(), WIDTH * HEIGHT, "{}", path.display());
        frame
    }

    fn settings(roi: bool) -> DetectorConfig {
        DetectorConfig { roi, ..DetectorConfig::default() }
    }

    fn whole_frame(pixels: &[u8]) -> Vec<TagDetection> {
        TagDetector::new(settings(false)).unwrap().detect(pixels, WIDTH, HEIGHT, WIDTH).unwrap()
    }

    fn ids(detections: &[TagDetection]) -> Vec<u32> {
        let mut ids: Vec<u32> = detections.iter().map(|d| d.id).collect();
        ids.sort_unstable();
        ids
    }

    /// The largest distance between a tag's corners in `found` and the same tag's in
    /// `reference`; every tag of `found` must be in `reference`.
    fn corner_gap_px(found: &[TagDetection], reference: &[TagDetection]) -> f64 {
        let mut gap: f64 = 0.0;
        for d in found {
            let r = reference.iter().find(|r| r.id == d.id).unwrap_or_else(|| panic!("tag {} is not in the whole frame's {:?}", d.id, ids(reference)));
            for (a, b) in d.corners.iter().zip(&r.corners) {
                gap = gap.max((a[0] - b[0]).hypot(a[1] - b[1]));
            }
        }
        gap
    }

    fn assert_same(found: &[TagDetection], reference: &[TagDetection], what: &str) {
        assert_eq!(ids(found), ids(reference), "{what}: tag ids");
        let gap = corner_gap_px(found, reference);
        assert!(gap <= SAME_CORNER_PX, "{what}: corners {gap:.4} px from the whole frame's");
    }

    #[test]
    fn no_previous_detection_searches_the_whole_frame() {
        let still = frame("4m");
        let mut roi = RoiDetector::new(settings(true)).unwrap();
        let found = roi.detect(&still, WIDTH, HEIGHT, WIDTH).unwrap();
        assert_eq!(roi.last_search(), Search::Frame);
        assert_same(&found, &whole_frame(&still), "first frame");
        assert!(found.len() >= 5, "the fixture's 4 m frame shows the large bundle: {:?}", ids(&found));

        // A frame without a tag leaves nothing to predict from: the next is searched whole.
        let blank = vec![128u8; WIDTH * HEIGHT];
        assert!(roi.detect(&blank, WIDTH, HEIGHT, WIDTH).unwrap().is_empty());
        assert!(matches!(roi.last_search(), Search::WindowThenFrame(_)), "the blank frame missed the window: {:?}", roi.last_search());
        roi.detect(&still, WIDTH, HEIGHT, WIDTH).unwrap();
        assert_eq!(roi.last_search(), Search::Frame);
    }

    #[test]
    fn a_right_prediction_finds_the_whole_frames_tags_in_the_window() {
        let mut windows = 0;
        for height in ["4m", "2m", "1m", "0.5m"] {
            let still = frame(height);
            let reference = whole_frame(&still);
            let mut roi = RoiDetector::new(settings(true)).unwrap();
            roi.detect(&still, WIDTH, HEIGHT, WIDTH).unwrap();
            let found = roi.detect(&still, WIDTH, HEIGHT, WIDTH).unwrap();
            match roi.last_search() {
                Search::Window(w) => {
                    windows += 1;
                    assert!(w.width() * w.height() < WIDTH * HEIGHT, "{height}: {w:?}");
                }
                // Close to the pad the window grows to the whole frame: one search, no miss.
                Search::Frame => assert!(predict_window(&reference, WIDTH, HEIGHT, &settings(true)).is_some_and(|w| w.is_whole(WIDTH, HEIGHT)), "{height}"),
                other => panic!("{height}: the same frame again missed its window: {other:?}"),
            }
            assert_same(&found, &reference, height);
        }
        assert!(windows >= 2, "the 4 m and 2 m frames are searched in a window");
    }

    #[test]
    fn a_drifting_pad_stays_in_the_window() {
        let sequence = drifting_sequence(&[frame("4m"), frame("2m")], WIDTH, HEIGHT);
        let mut roi = RoiDetector::new(settings(true)).unwrap();
        for (k, pixels) in sequence.iter().enumerate() {
            let found = roi.detect(pixels, WIDTH, HEIGHT, WIDTH).unwrap();
            assert_same(&found, &whole_frame(pixels), &format!("frame {k}"));
        }
        // Misses only where the 4 m frames give way to the 2 m ones: the medium bundle's
        // tag 12, at the limit of decimation 2 from 4 m, comes and goes as the pad moves
        // by whole pixels, in the whole frame as in the window.
        let counts = roi.counts();
        assert_eq!(counts.frame, 1, "{counts:?}");
        assert!(counts.window_then_frame <= 1, "{counts:?}");
        assert_eq!(counts.window + counts.window_then_frame + counts.frame, sequence.len() as u64);
    }

    #[test]
    fn a_wrong_prediction_falls_back_to_the_whole_frame() {
        let still = frame("4m");
        let mut roi = RoiDetector::new(settings(true)).unwrap();
        // The pad seen far up and to the left: the window the next frame gets is there.
        let elsewhere = shifted(&still, WIDTH, HEIGHT, -200, -150);
        assert!(!roi.detect(&elsewhere, WIDTH, HEIGHT, WIDTH).unwrap().is_empty());
        let found = roi.detect(&still, WIDTH, HEIGHT, WIDTH).unwrap();
        assert!(matches!(roi.last_search(), Search::WindowThenFrame(_)), "{:?}", roi.last_search());
        assert_same(&found, &whole_frame(&still), "after the fall-back");
        // And the frame after is back in a window around the pad where it is now.
        roi.detect(&still, WIDTH, HEIGHT, WIDTH).unwrap();
        assert!(matches!(roi.last_search(), Search::Window(_)), "{:?}", roi.last_search());
    }

    #[test]
    fn a_tag_cut_by_the_window_is_found_in_the_whole_frame() {
        let still = frame("4m");
        let reference = whole_frame(&still);
        // No margin: the window is the tags' own box; the pad then moves 40 px left, so
        // the window cuts off the tags on the left.
        let tight = DetectorConfig { roi_margin: 0.0, roi_margin_px: 0.0, ..settings(true) };
        let before = shifted(&still, WIDTH, HEIGHT, 40, 0);
        let window = predict_window(&whole_frame(&before), WIDTH, HEIGHT, &tight).unwrap();
        let cut: Vec<u32> = reference.iter().filter(|d| d.corners.iter().any(|c| c[0] < window.x0 as f64)).map(|d| d.id).collect();
        assert!(!cut.is_empty(), "some tag reaches out of {window:?}");

        // The window alone loses a cut tag, and never reports one with wrong corners
        // (a tag at its very edge is refined on less of the image around it).
        let in_window = TagDetector::new(tight).unwrap().detect_window(&still, WIDTH, HEIGHT, WIDTH, window).unwrap();
        assert!(cut.iter().any(|id| !in_window.iter().any(|d| d.id == *id)), "cut {cut:?}, found {:?}", ids(&in_window));
        let gap = corner_gap_px(&in_window, &reference);
        assert!(gap <= EDGE_CORNER_PX, "corners {gap:.4} px from the whole frame's");

        // The detector sees the loss as a miss and searches the whole frame.
        let mut roi = RoiDetector::new(tight).unwrap();
        roi.detect(&before, WIDTH, HEIGHT, WIDTH).unwrap();
        let found = roi.detect(&still, WIDTH, HEIGHT, WIDTH).unwrap();
        assert_eq!(roi.last_search(), Search::WindowThenFrame(window));
        assert_same(&found, &reference, "after the fall-back");
    }

    #[test]
    fn roi_off_searches_every_frame_whole() {
        let still = frame("2m");
        let mut detector = RoiDetector::new(settings(false)).unwrap();
        for _ in 0..3 {
            detector.detect(&still, WIDTH, HEIGHT, WIDTH).unwrap();
            assert_eq!(detector.last_search(), Search::Frame);
        }
    }

    #[test]
    fn the_same_frames_give_the_same_detections() {
        let sequence = drifting_sequence(&[frame("2m"), frame("1m")], WIDTH, HEIGHT);
        let run = || {
            let mut roi = RoiDetector::new(settings(true)).unwrap();
            sequence.iter().map(|f| (roi.detect(f, WIDTH, HEIGHT, WIDTH).unwrap(), roi.last_search())).collect::<Vec<_>>()
        };
        assert!(run() == run());
    }

    #[test]
    fn predicted_windows_sit_on_the_grid_inside_the_image() {
        for decimation in [1.0, 1.5, 2.0, 3.0] {
            let config = DetectorConfig { decimation, ..settings(true) };
            let grid = grid_px(decimation);
            let reference = whole_frame(&frame("4m"));
            let w = predict_window(&reference, WIDTH, HEIGHT, &config).unwrap();
            assert!(w.x0 % grid == 0 && w.y0 % grid == 0, "{decimation}: {w:?} on a grid of {grid}");
            assert!(w.x1 <= WIDTH && w.y1 <= HEIGHT && w.x0 < w.x1 && w.y0 < w.y1, "{w:?}");
            for d in &reference {
                for c in &d.corners {
                    assert!(c[0] >= w.x0 as f64 && c[0] < w.x1 as f64 && c[1] >= w.y0 as f64 && c[1] < w.y1 as f64, "{c:?} outside {w:?}");
                }
            }
        }
        assert_eq!(predict_window(&[], WIDTH, HEIGHT, &settings(true)), None);
    }

    #[test]
    fn a_window_outside_the_image_is_refused() {
        let still = frame("4m");
        let mut detector = TagDetector::new(settings(true)).unwrap();
        for window in [Window { x0: 600, y0: 0, x1: 700, y1: 100 }, Window { x0: 10, y0: 10, x1: 10, y1: 20 }] {
            assert!(matches!(detector.detect_window(&still, WIDTH, HEIGHT, WIDTH, window), Err(Error::BadWindow { .. })), "{window:?}");
        }
    }
}

//! Camera faults, applied to a rendered frame at its delivery (after the renderer,
//! which they never touch): drops (an image-less tick goes instead, so the agent's
//! clock keeps going), freezes (the same image again with fresh timestamps),
//! blackouts, glare, an occluding patch, extra latency in simulated time, and the
//! camera's death (the frame stream closes). No I/O.

use rand::Rng;
use rand_chacha::ChaCha8Rng;

use super::{rng_for, FaultKind, FaultSpec};

/// Grey level of an occluding patch (dirt on the lens: dark, not black).
const PATCH_GREY: u8 = 12;

struct CameraFault {
    index: usize,
    spec: FaultSpec,
    rng: ChaCha8Rng,
    active: bool,
}

/// What the faults did to one frame.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct FrameFate {
    /// Dropped: an image-less tick goes instead.
    pub dropped: bool,
    /// The image is the one held since the freeze began.
    pub frozen: bool,
    /// The camera died: the stream closes now.
    pub died: bool,
    /// The faults (scenario indexes) that acted on it.
    pub faults: Vec<usize>,
}

/// The camera's faults.
#[derive(Default)]
pub struct CameraFaults {
    faults: Vec<CameraFault>,
    /// The image a freeze holds.
    held: Option<Vec<u8>>,
    /// Frames still to drop in the current burst, and the fault that started it.
    burst: Option<(usize, u32)>,
}

impl CameraFaults {
    pub fn new<'a>(seed: u64, specs: impl IntoIterator<Item = (usize, &'a FaultSpec)>) -> Self {
        let faults = specs.into_iter().filter(|(_, s)| s.kind.is_camera()).map(|(index, spec)| CameraFault { index, spec: spec.clone(), rng: rng_for(seed, index), active: false }).collect();
        Self { faults, ..Default::default() }
    }

    pub fn is_empty(&self) -> bool {
        self.faults.is_empty()
    }

    pub fn set_active(&mut self, index: usize, active: bool) -> bool {
        let mut found = false;
        for f in self.faults.iter_mut().filter(|f| f.index == index) {
            f.active = active;
            found = true;
            if !active && f.spec.kind == FaultKind::CameraFreeze {
                self.held = None;
            }
        }
        found
    }

    /// Extra delivery latency of a frame exposed now, µs of simulated time.
    pub fn extra_latency_us(&self) -> (u64, Vec<usize>) {
        let mut total = 0;
        let mut by = Vec::new();
        for f in self.faults.iter().filter(|f| f.active && f.spec.kind == FaultKind::CameraLatency) {
            total += (f.spec.params.latency_ms.unwrap_or(0.0) * 1e3).round() as u64;
            by.push(f.index);
        }
        (total, by)
    }

    /// Applies the active faults to a frame's `pixels` (`width` x `height`, `channels`
    /// bytes a pixel, rows `stride` bytes apart), in place. Each active drop fault
    /// draws once a frame, whatever else happens, so its draws never shift.
    pub fn apply(&mut self, pixels: &mut [u8], width: u32, height: u32, stride: u32, channels: u32) -> FrameFate {
        let mut fate = FrameFate::default();
        if !self.faults.iter().any(|f| f.active) {
            return fate;
        }
        for f in self.faults.iter_mut().filter(|f| f.active) {
            match f.spec.kind {
                FaultKind::CameraDeath => {
                    fate.died = true;
                    fate.faults.push(f.index);
                }
                FaultKind::CameraDrop => {
                    let starts = f.rng.random::<f64>() < f.spec.params.probability.unwrap_or(0.0);
                    if self.burst.is_none() && starts {
                        self.burst = Some((f.index, f.spec.params.burst_frames.unwrap_or(1)));
                    }
                }
                _ => {}
            }
        }
        if fate.died {
            return fate;
        }
        if let Some((index, left)) = self.burst.take() {
            fate.dropped = true;
            fate.faults.push(index);
            if left > 1 {
                self.burst = Some((index, left - 1));
            }
            return fate;
        }
        for f in self.faults.iter().filter(|f| f.active) {
            let p = &f.spec.params;
            match f.spec.kind {
                FaultKind::CameraFreeze => {
                    match &self.held {
                        Some(held) if held.len() == pixels.len() => pixels.copy_from_slice(held),
                        _ => self.held = Some(pixels.to_vec()),
                    }
                    fate.frozen = true;
                }
                FaultKind::CameraBlackout => pixels.fill(0),
                FaultKind::CameraGlare => {
                    let gain = p.gain.unwrap_or(1.0);
                    for v in pixels.iter_mut() {
                        *v = (f64::from(*v) * gain).min(255.0) as u8;
                    }
                }
                FaultKind::CameraOcclusion => {
                    let side = (p.size.unwrap_or(0.0) * f64::from(width)).round() as i64;
                    let cx = (p.x.unwrap_or(0.5) * f64::from(width)).round() as i64;
                    let cy = (p.y.unwrap_or(0.5) * f64::from(height)).round() as i64;
                    let (x0, x1) = ((cx - side / 2).max(0), (cx - side / 2 + side).min(i64::from(width)));
                    let (y0, y1) = ((cy - side / 2).max(0), (cy - side / 2 + side).min(i64::from(height)));
                    for y in y0..y1 {
                        let row = y as usize * stride as usize;
                        pixels[row + x0 as usize * channels as usize..row + x1 as usize * channels as usize].fill(PATCH_GREY);
                    }
                }
                _ => continue,
            }
            fate.faults.push(f.index);
        }
        fate
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::run::faults::FaultParams;

    fn faults(specs: &[(FaultKind, FaultParams)]) -> CameraFaults {
        let specs: Vec<FaultSpec> = specs.iter().map(|(kind, params)| FaultSpec { kind: *kind, target: "camera".into(), at_s: None, duration_s: None, trigger: None, params: params.clone() }).collect();
        let mut c = CameraFaults::new(2, specs.iter().enumerate());
        for i in 0..specs.len() {
            c.set_active(i, true);
        }
        c
    }

    fn image(level: u8) -> Vec<u8> {
        (0..16 * 8).map(|i| level.wrapping_add(i as u8)).collect()
    }

    #[test]
    fn a_frozen_frame_repeats_until_the_freeze_ends() {
        let mut c = faults(&[(FaultKind::CameraFreeze, FaultParams::default())]);
        let first = image(10);
        let mut a = first.clone();
        assert!(c.apply(&mut a, 16, 8, 16, 1).frozen);
        assert_eq!(a, first, "the first frame of a freeze is itself");
        let mut b = image(50);
        assert!(c.apply(&mut b, 16, 8, 16, 1).frozen);
        assert_eq!(b, first, "the next repeats it");
        c.set_active(0, false);
        let mut d = image(90);
        assert_eq!(c.apply(&mut d, 16, 8, 16, 1), FrameFate::default());
        assert_eq!(d, image(90));
    }

    #[test]
    fn blackout_glare_and_a_patch_change_the_pixels() {
        let mut px = image(100);
        faults(&[(FaultKind::CameraBlackout, FaultParams::default())]).apply(&mut px, 16, 8, 16, 1);
        assert!(px.iter().all(|v| *v == 0));
        let mut px = vec![100u8; 16 * 8];
        faults(&[(FaultKind::CameraGlare, FaultParams { gain: Some(3.0), ..Default::default() })]).apply(&mut px, 16, 8, 16, 1);
        assert!(px.iter().all(|v| *v == 255), "saturated");
        let mut px = vec![200u8; 16 * 8];
        let fate = faults(&[(FaultKind::CameraOcclusion, FaultParams { size: Some(0.25), x: Some(0.5), y: Some(0.5), ..Default::default() })]).apply(&mut px, 16, 8, 16, 1);
        assert_eq!(fate.faults, vec![0]);
        let dark: Vec<(usize, usize)> = (0..8).flat_map(|y| (0..16).map(move |x| (x, y))).filter(|(x, y)| px[y * 16 + x] == PATCH_GREY).collect();
        assert_eq!(dark.len(), 16, "a 4 x 4 patch");
        assert!(dark.iter().all(|(x, y)| (6..10).contains(x) && (2..6).contains(y)), "{dark:?}");
    }

    #[test]
    fn drops_come_in_bursts_from_the_seed() {
        let run = || -> Vec<bool> {
            let mut c = faults(&[(FaultKind::CameraDrop, FaultParams { probability: Some(0.1), burst_frames: Some(3), ..Default::default() })]);
            (0..300).map(|_| c.apply(&mut image(1), 16, 8, 16, 1).dropped).collect()
        };
        let a = run();
        assert_eq!(a, run(), "same seed, same drops");
        let dropped = a.iter().filter(|d| **d).count();
        assert!(dropped > 30 && dropped < 150, "{dropped}");
        // Every run of drops is a whole number of bursts (3, or more back to back).
        let mut runs = Vec::new();
        let mut n = 0;
        for d in a.iter().chain([&false]) {
            if *d {
                n += 1;
            } else if n > 0 {
                runs.push(n);
                n = 0;
            }
        }
        assert!(runs.iter().all(|r| *r >= 3), "{runs:?}");
    }

    #[test]
    fn death_closes_and_latency_adds_up() {
        let mut c = faults(&[(FaultKind::CameraDeath, FaultParams::default()), (FaultKind::CameraLatency, FaultParams { latency_ms: Some(120.0), ..Default::default() })]);
        assert!(c.apply(&mut image(0), 16, 8, 16, 1).died);
        assert_eq!(c.extra_latency_us(), (120_000, vec![1]));
    }
}

//! Frames out: the camera's exposures handed to its thread, what it rendered taken at
//! each frame's delivery time, the camera faults applied, the frame offered to the
//! agent on the frame stream (its image and its `/camera/frames` record as the agent
//! got it), and its answer awaited, now or, pipelined, with the next frame.

use std::collections::VecDeque;
use std::ops::ControlFlow;

use base64::Engine as _;
use nalgebra::Isometry3;
use vision_contract::stream::{FrameHeader, PixelFormat};
use vision_contract::stream_io::Offer;

use super::super::backend::VehicleSide;
use super::super::faults::camera::{CameraFaults, FrameFate};
use super::super::log::Log;
use super::super::setup::FlightSetup;
use super::agent::Agent;
use super::answers::await_answer;
use super::{timed, Flight, Next};
use crate::camera::capture::CameraTimeline;
use crate::camera::render::PadPose;
use crate::camera::worker::{CameraWorker, FrameJob, RenderedFrame};
use crate::error::{Error, Result};
use crate::record::topics::{CameraFrame, CameraFrameFault, CompressedImage, Time};
use crate::record::Topic;

/// What the flight's frames came to, for its report.
#[derive(Default)]
pub(super) struct FrameCounts {
    pub(super) sent: u64,
    pub(super) dropped: u64,
    pub(super) detected: u64,
    pub(super) timeouts: u64,
}

/// The camera's side of an agent's flight.
pub(super) struct FramesOut {
    camera: CameraWorker,
    timeline: CameraTimeline,
    /// The camera faults; the fault schedule turns them on and off.
    pub(super) faults: CameraFaults,
    latency_us: u64,
    /// When each exposure handed to the camera thread is delivered.
    deliveries: VecDeque<(u64, Vec<usize>)>,
    sequence: u64,
    camera_drops: u32,
    /// A camera fault killed the stream: the world flies on without frames.
    pub(super) dead: bool,
    /// The frame sent whose answer lands with the next one (`pipelined`).
    pub(super) pending: Option<(FrameHeader, CameraFrame)>,
    pub(super) counts: FrameCounts,
    /// The agent had closed its side when a frame was offered to it.
    pub(super) gone_at_end: bool,
}

impl FramesOut {
    /// The renderer is built on its thread from here (`ready` waits for it).
    pub(super) fn start(setup: &FlightSetup) -> Result<Self> {
        Ok(FramesOut {
            camera: CameraWorker::start(&setup.camera, &setup.layout, setup.render)?,
            timeline: CameraTimeline::new(&setup.camera),
            faults: CameraFaults::new(setup.seed, setup.faults.iter().enumerate()),
            latency_us: (setup.camera.latency_s * 1e6).round() as u64,
            deliveries: VecDeque::new(),
            sequence: 0,
            camera_drops: 0,
            dead: false,
            pending: None,
            counts: FrameCounts::default(),
            gone_at_end: false,
        })
    }

    pub(super) async fn ready(&mut self) -> Result<()> {
        self.camera.ready().await
    }

    /// The stopped agent's frames: the one on its way to it, and the ones being
    /// rendered, are never delivered: recorded as unanswered, the camera's queue
    /// emptied.
    pub(super) async fn abandon(&mut self, log: &mut Log<'_>, t_ns: u64) -> Result<()> {
        if let Some((_, record)) = self.pending.take() {
            log.rec.write(Topic::CameraFrames, t_ns, &record)?;
        }
        for _ in self.deliveries.drain(..) {
            self.camera.take().await?;
        }
        Ok(())
    }

    /// The camera follows the world; the exposure due now goes to the camera thread,
    /// and every frame whose delivery time has come goes to the agent flying (if one
    /// does).
    pub(super) async fn send_due<V: VehicleSide>(&mut self, flight: &mut Flight<'_, V>, flying: &mut Option<Agent>, now_us: u64) -> Result<Next> {
        let setup = flight.setup;
        let s = &flight.side.world().vehicle.state;
        let p = &flight.side.world().platform.state;
        self.timeline.record(now_us, &Isometry3::from_parts(s.pos_in_ned.into(), s.ned_from_body), PadPose { centre_in_ned: p.pad_centre_in_ned, heading: p.heading });
        // Frames go out only while an agent flies.
        if let (Some(exposure), false) = (self.timeline.due(now_us), self.dead || flying.is_none()) {
            // Rendered on the camera thread while the vehicle steps on to its delivery.
            let (extra_us, late_by) = self.faults.extra_latency_us();
            let at = exposure.mid_us + self.latency_us + extra_us;
            let with_jpeg = setup.image_every > 0 && exposure.index % setup.image_every as u64 == 0;
            self.camera.submit(FrameJob { exposure, with_jpeg })?;
            self.deliveries.push_back((at, late_by));
        }
        let t_ns = now_us * 1000;
        while self.deliveries.front().is_some_and(|(at, _)| *at <= now_us) {
            let Some(agent) = flying.as_mut() else { break };
            let late_by = self.deliveries.pop_front().map(|(_, by)| by).unwrap_or_default();
            let mut rendered = timed(&mut flight.profile.camera_wait_s, self.camera.take()).await?;
            let fate = (!self.faults.is_empty()).then(|| {
                let channels = setup.render.format.channels();
                let mut fate = self.faults.apply(&mut rendered.pixels, setup.camera.width, setup.camera.height, setup.camera.width * channels, channels);
                fate.faults.extend(late_by);
                fate
            });
            if fate.as_ref().is_some_and(|f| f.died) {
                if let ControlFlow::Break(end) = self.close_dead_stream(flight, agent, t_ns).await? {
                    return Ok(ControlFlow::Break(end));
                }
                break;
            }
            let (header, pixels, record) = self.frame_for_agent(flight, rendered, fate, t_ns)?;
            if let ControlFlow::Break(end) = self.offer(flight, agent, header, &pixels, record, t_ns).await? {
                return Ok(ControlFlow::Break(end));
            }
        }
        Ok(ControlFlow::Continue(()))
    }

    /// A camera fault killed the camera: the previous frame's reaction first, then the
    /// stream stops and the world flies on without frames.
    async fn close_dead_stream<V: VehicleSide>(&mut self, flight: &mut Flight<'_, V>, agent: &mut Agent, t_ns: u64) -> Result<Next> {
        if let ControlFlow::Break(end) = self.answer_pending(flight, agent, t_ns).await? {
            return Ok(ControlFlow::Break(end));
        }
        agent.frames.close().await;
        self.dead = true;
        self.deliveries.clear();
        flight.log.event(t_ns, 3, "camera fault: the camera died; the frame stream is closed")?;
        Ok(ControlFlow::Continue(()))
    }

    /// The rendered frame as the agent gets it (`fate`: what the camera faults did to
    /// it): its header, its pixels and its `/camera/frames` record; its image, when it
    /// has one, on `/camera/image`.
    fn frame_for_agent<V: VehicleSide>(&mut self, flight: &mut Flight<'_, V>, rendered: RenderedFrame, fate: Option<FrameFate>, t_ns: u64) -> Result<(FrameHeader, Vec<u8>, CameraFrame)> {
        let setup = flight.setup;
        let RenderedFrame { exposure, mut pixels, tags_in_view: in_view, blur_px: blur, jpeg } = rendered;
        let channels = setup.render.format.channels();
        let stride = setup.camera.width * channels;
        let dropped_by_fault = fate.as_ref().is_some_and(|f| f.dropped);
        self.camera_drops += u32::from(dropped_by_fault);
        let header = FrameHeader {
            sequence: self.sequence,
            capture_time_us: flight.side.capture_time_us(exposure.mid_us),
            mavlink_barrier: flight.router.frame_barrier(),
            pixel_format: if dropped_by_fault { PixelFormat::None } else { setup.render.format },
            width: if dropped_by_fault { 0 } else { setup.camera.width },
            height: if dropped_by_fault { 0 } else { setup.camera.height },
            stride: if dropped_by_fault { 0 } else { stride },
            dropped_frames: self.camera_drops,
        };
        if dropped_by_fault {
            pixels.clear();
        }
        // A frame a fault changed is recorded as the agent got it.
        let jpeg = match (&fate, jpeg) {
            (Some(f), Some(_)) if !f.faults.is_empty() => if f.dropped { None } else { Some(jpeg_of(&pixels, setup.camera.height, channels)?) },
            (_, jpeg) => jpeg,
        };
        if let Some(jpeg) = jpeg {
            let data = base64::engine::general_purpose::STANDARD.encode(jpeg);
            flight.log.rec.write(Topic::CameraImage, t_ns, &CompressedImage { timestamp: Time::from_ns(exposure.mid_us * 1000), frame_id: "camera".into(), data, format: "jpeg".into() })?;
        }
        self.sequence += 1;
        let record = CameraFrame {
            sequence: header.sequence,
            capture_time_s: exposure.mid_us as f64 * 1e-6,
            delivered_time_s: t_ns as f64 * 1e-9,
            tags_in_view: in_view,
            answered: false,
            detected: false,
            dropped: false,
            blur_px: [blur.x, blur.y],
            fault: fate.map(|f| CameraFrameFault { faults: f.faults, dropped: f.dropped, frozen: f.frozen, image_crc32: (!f.dropped).then(|| crc32fast::hash(&pixels)) }),
        };
        Ok((header, pixels, record))
    }

    /// The answer to the frame sent before, when one is outstanding (`pipelined`).
    async fn answer_pending<V: VehicleSide>(&mut self, flight: &mut Flight<'_, V>, agent: &mut Agent, t_ns: u64) -> Result<Next> {
        match self.pending.take() {
            Some((previous, record)) => await_answer(flight, agent, &mut self.counts, &previous, record, t_ns).await,
            None => Ok(ControlFlow::Continue(())),
        }
    }

    /// Offers the frame to the agent and, unless pipelined, waits for its answer.
    async fn offer<V: VehicleSide>(&mut self, flight: &mut Flight<'_, V>, agent: &mut Agent, header: FrameHeader, pixels: &[u8], mut record: CameraFrame, t_ns: u64) -> Result<Next> {
        // Pipelined: the previous frame's reaction lands now, before this frame goes.
        if let ControlFlow::Break(end) = self.answer_pending(flight, agent, t_ns).await? {
            return Ok(ControlFlow::Break(end));
        }
        let offered = agent.frames.offer(&header, pixels)?;
        if offered != Offer::Queued {
            if agent.frames.is_gone() {
                // The agent has closed its side: this frame never existed for it.
                self.gone_at_end = true;
                return Ok(ControlFlow::Break(None));
            }
            record.dropped = true;
            flight.log.rec.write(Topic::CameraFrames, t_ns, &record)?;
            return Ok(ControlFlow::Continue(()));
        }
        self.counts.sent += 1;
        if flight.setup.pipelined {
            self.pending = Some((header, record));
            return Ok(ControlFlow::Continue(()));
        }
        await_answer(flight, agent, &mut self.counts, &header, record, t_ns).await
    }
}

/// The image of a frame a camera fault changed, as JPEG (the record's images show
/// what the agent got).
fn jpeg_of(pixels: &[u8], height: u32, channels: u32) -> Result<Vec<u8>> {
    use opencv::core::{Mat, MatTraitConst};
    let cv = |e: opencv::Error| Error::Render(e.to_string());
    let flat = Mat::from_slice(pixels).map_err(cv)?;
    let image = flat.reshape(channels as i32, height as i32).map_err(cv)?.try_clone().map_err(cv)?;
    crate::camera::render::jpeg(&image)
}

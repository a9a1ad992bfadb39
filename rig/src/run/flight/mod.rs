//! The flight loop: one flight of the agent process against a vehicle side (a
//! `backend::VehicleSide`), in lockstep. It only sequences the parts: the backend
//! steps the world, the router carries MAVLink, the camera renders and the frame
//! stream delivers, the barrier says when the world may step on (the agent has
//! answered the current frame and the MAVLink messages its answer names have arrived),
//! so a flight against the built-in vehicle is deterministic for a seed and as fast
//! as the machine allows (or paced by the wall clock with `realtime`). Everything
//! that crosses a wire, the true state and the agent's output go to the recorder.

mod agent;
mod answers;
mod fault_changes;
mod frames;
mod records;

use std::collections::VecDeque;
use std::time::{Duration, Instant};

use base64::Engine as _;
use nalgebra::Isometry3;
use tokio::sync::mpsc;
use tokio_util::sync::CancellationToken;
use vision_contract::stream::{End, EndReason, FrameHeader, PixelFormat};
use vision_contract::stream_io::{FrameServer, Offer};

use super::backend::VehicleSide;
use super::end::{agent_exit, record_run_end, EndCause, FlightReport};
use super::faults::camera::CameraFaults;
use super::faults::{Change, Schedule};
use super::log::Log;
use super::router::Router;
use super::setup::FlightSetup;
use super::steps::drive::StepDriver;
use super::steps::Action as StepAction;
use crate::camera::capture::CameraTimeline;
use crate::camera::render::PadPose;
use crate::camera::worker::{CameraWorker, FrameJob, RenderedFrame};
use crate::error::{Error, Result};
use crate::landing::LandingSample;
use crate::record::topics::{CameraFrame, CameraFrameFault, CompressedImage, FlightProfile, Time, Wind};
use crate::record::{Recorder, Topic};
use agent::{record_lines, start_agent, Agent, AGENT_STOP_GRACE, CONSOLE_DRAIN_TIMEOUT};
use answers::Waiter;
use fault_changes::{apply_vehicle_fault, conditions, record_fault};
use frames::jpeg_of;
use records::{record_calibration, record_contacts, record_truth, CALIBRATION_EVERY_US, TRUTH_EVERY_US, WIND_EVERY_US};

/// How long the world waits for an answer, or for the messages it names, before the
/// agent counts as hung.
pub const ANSWER_TIMEOUT: Duration = Duration::from_secs(5);

/// Flies the agent until it exits, hangs, the duration is over or `cancel` fires,
/// recording everything, the run's end last; the MCAP is finished by the caller.
pub(crate) async fn fly(setup: &FlightSetup, side: &mut impl VehicleSide, rec: &mut Recorder, cancel: CancellationToken) -> Result<FlightReport> {
    let mut report = if setup.with_agent { fly_recorded(setup, side, rec, cancel).await? } else { fly_steps(setup, side, rec, cancel).await? };
    let t_ns = report.end_time_ns;
    let mut log = Log { rec };
    let summary = side.finish(t_ns, &mut log).await?;
    if let Some(note) = summary.note {
        report.detail = format!("{} ({note})", report.detail);
    }
    report.link = summary.link;
    report.profile.vehicle_cpu_s = summary.vehicle_cpu_s;
    record_run_end(log.rec, &report)?;
    Ok(report)
}

/// The flight's router, for the side's vehicle and the scenario's link faults; with
/// `steps`, the steps speak on the GCS link.
async fn bind_router(setup: &FlightSetup, side: &impl VehicleSide, steps: bool) -> Result<Router> {
    let mut router = Router::bind(setup.gcs, side.vehicle_system(), side.speaker(), &setup.faults, setup.seed, steps).await?;
    if !side.takes_named_values() {
        router.hold_named_values();
    }
    Ok(router)
}

async fn fly_recorded(setup: &FlightSetup, side: &mut impl VehicleSide, rec: &mut Recorder, cancel: CancellationToken) -> Result<FlightReport> {
    let mut log = Log { rec };
    let mut router = bind_router(setup, side, !setup.steps.is_empty()).await?;
    let mut steps = (!setup.steps.is_empty()).then(|| StepDriver::new(&setup.steps, &setup.step_faults));
    let mut schedule = Schedule::with_step_faults(&setup.faults, &setup.step_faults.iter().flatten().copied().collect::<Vec<_>>());
    let mut camera_faults = CameraFaults::new(setup.seed, setup.faults.iter().enumerate());
    let mavlink_port = router.agent_port()?;
    let server = FrameServer::bind(&"tcp://127.0.0.1:0".parse().map_err(Error::Render)?).await?;
    // The renderer is built on its thread while the agent starts.
    let mut camera = CameraWorker::start(&setup.camera, &setup.layout, setup.render)?;

    let (lines_tx, mut lines) = mpsc::unbounded_channel::<String>();
    // The agent starts with the run, unless a step starts it (`start_agent`).
    let started_by_step = setup.steps.iter().any(|s| s.action == StepAction::StartAgent);
    let mut agent: Option<Agent> = None;
    if !started_by_step {
        match start_agent(setup, &server, mavlink_port, &lines_tx, &mut lines, &mut log, 0).await? {
            Ok(a) => agent = Some(a),
            Err((cause, detail, code)) => return Ok(report(side, &[], cause, detail, code, 0, 0, 0, 0)),
        }
    }
    camera.ready().await?;
    let mut timeline = CameraTimeline::new(&setup.camera);
    // Frames the stopped agents' links dropped, and the exit status of the last agent a
    // step stopped.
    let (mut dropped_before, mut stopped_exit) = (0u64, None::<Option<i32>>);
    let latency_us = (setup.camera.latency_s * 1e6).round() as u64;
    // When each exposure handed to the camera thread is delivered.
    let mut deliveries: VecDeque<(u64, Vec<usize>)> = VecDeque::new();
    let (mut sent, mut detected_count, mut timeouts) = (0u64, 0u64, 0u64);
    let mut sequence = 0u64;
    let end_us = (setup.duration_s * 1e6) as u64;
    let mut ended: Option<(EndCause, String, Option<i32>)> = None;
    let mut armed_ever = false;
    let mut touchdowns_logged = 0;
    let mut crash_logged = false;
    let started = Instant::now();
    let rig_cpu_at_start = crate::process_group::own_cpu_s();
    let mut profile = FlightProfile::default();
    let mut gone_at_end = false;
    let mut pending: Option<(FrameHeader, CameraFrame)> = None;
    // What the landing rule reads of every truth sample recorded (eval reads the same).
    let mut landing_samples: Vec<LandingSample> = Vec::new();

    let mut platform_stopped = false;
    // A camera fault killed the stream: the world flies on without frames.
    let mut camera_dead = false;
    let mut camera_drops = 0u32;
    'flight: while side.time_us() < end_us {
        if setup.stop_with_platform && side.world().platform.arrived() {
            platform_stopped = true;
            break;
        }
        if cancel.is_cancelled() {
            ended = Some((EndCause::Interrupted, "interrupted (Ctrl-C or SIGTERM)".into(), None));
            break;
        }
        let before_us = side.time_us();
        // Faults start and end before the step, so that one due now acts on what the
        // step sends.
        for change in schedule.update(before_us, &conditions(side, &router)) {
            let (index, active) = match change {
                Change::Started(i) => (i, true),
                Change::Ended(i) => (i, false),
            };
            router.set_fault_active(index, active);
            camera_faults.set_active(index, active);
            record_fault(&mut log, before_us * 1000, &schedule, index, active)?;
            apply_vehicle_fault(side, &schedule, index, active, before_us * 1000, &mut log)?;
        }
        router.poll_gcs(before_us * 1000, &mut log, &mut |from, bytes| side.receive(from, bytes))?;
        let stepped = timed(&mut profile.vehicle_s, side.step(&mut router, &mut log, &cancel)).await?;
        if let Some((cause, detail)) = stepped {
            log.event(side.time_us() * 1000, 4, &detail)?;
            ended = Some((cause, detail, None));
            break;
        }
        let now_us = side.time_us();
        let t_ns = now_us * 1000;
        router.release(now_us, &mut |from, bytes| side.receive(from, bytes));
        if let Some(driver) = steps.as_mut() {
            driver.drive(&mut router, &mut log, now_us, &mut |from, bytes| side.receive(from, bytes))?;
            for (fault, step) in driver.take_fault_starts() {
                schedule.start_by_step(fault, now_us, step + 1);
            }
            for (step, start) in driver.take_agent_actions() {
                if start && agent.is_none() {
                    log.event(t_ns, 2, &format!("step {} starts the agent", step + 1))?;
                    match start_agent(setup, &server, mavlink_port, &lines_tx, &mut lines, &mut log, t_ns).await? {
                        Ok(a) => agent = Some(a),
                        Err(ending) => {
                            ended = Some(ending);
                            break 'flight;
                        }
                    }
                } else if let (false, Some(Agent { mut child, group, console, frames })) = (start, agent.take()) {
                    // The frame on its way to it, and the ones being rendered, are
                    // never delivered: recorded as unanswered, the camera's queue
                    // emptied.
                    if let Some((_, record)) = pending.take() {
                        log.rec.write(Topic::CameraFrames, t_ns, &record)?;
                    }
                    for _ in deliveries.drain(..) {
                        camera.take().await?;
                    }
                    dropped_before += frames.dropped();
                    profile.agent_cpu_s = group.leader_cpu_s().or(profile.agent_cpu_s);
                    // Signalled, not told the run is over: it is stopped as a crash
                    // or a kill would stop it, mid-flight.
                    group.stop(&mut child, AGENT_STOP_GRACE).await;
                    console.drained(CONSOLE_DRAIN_TIMEOUT).await;
                    record_lines(&mut log, &mut lines, t_ns)?;
                    drop(frames);
                    let code = child.try_wait().ok().flatten().and_then(|s| s.code());
                    let how = code.map_or_else(|| "killed by a signal".to_string(), |c| format!("exit status {c}"));
                    log.event(t_ns, 3, &format!("step {} stopped the agent ({how}); the run goes on with the steps", step + 1))?;
                    stopped_exit = Some(code);
                }
            }
            // No agent flies now (not started yet, or stopped): the steps end the run.
            if agent.is_none() && driver.is_done() {
                let detail = if driver.failed() { "the steps are over: one failed, the rest were skipped" } else { "the steps are over: every one passed" };
                ended = Some((EndCause::StepsDone, detail.into(), stopped_exit.flatten()));
                break;
            }
        }
        router.flush();
        if camera_dead {
            // Nothing waits on frames now: what the agent sends is taken as it comes,
            // and its exit ends the flight.
            router.poll_agent(t_ns, &mut log, &mut |from, bytes| side.receive(from, bytes))?;
            if agent.as_mut().is_some_and(|a| a.child.try_wait().ok().flatten().is_some()) {
                break 'flight;
            }
        }
        let crossed = |every_us: u64| now_us / every_us != before_us / every_us;
        armed_ever |= side.armed();
        start_platform_on_event(setup, side, &router, &mut log, t_ns)?;
        if crossed(TRUTH_EVERY_US) {
            landing_samples.push(LandingSample::from(&record_truth(&mut log, t_ns, side, &setup.camera)?));
            record_lines(&mut log, &mut lines, t_ns)?;
        }
        if crossed(WIND_EVERY_US) {
            let w = side.world().air_vel_in_ned;
            log.rec.write(Topic::Wind, t_ns, &Wind { time_s: t_ns as f64 * 1e-9, air_vel_ned: w.into() })?;
        }
        if crossed(CALIBRATION_EVERY_US) {
            record_calibration(&mut log, t_ns, &setup.camera)?;
            // Read while it runs: an agent that exits by itself takes its figure along.
            profile.agent_cpu_s = agent.as_ref().and_then(|a| a.group.leader_cpu_s()).or(profile.agent_cpu_s);
        }
        record_contacts(&mut log, t_ns, &side.world().contact, &mut touchdowns_logged, &mut crash_logged)?;

        let s = &side.world().vehicle.state;
        let p = &side.world().platform.state;
        timeline.record(now_us, &Isometry3::from_parts(s.pos_in_ned.into(), s.ned_from_body), PadPose { centre_in_ned: p.pad_centre_in_ned, heading: p.heading });
        // Frames go out only while an agent flies.
        if let (Some(exposure), false) = (timeline.due(now_us), camera_dead || agent.is_none()) {
            // Rendered on the camera thread while the vehicle steps on to its delivery.
            let (extra_us, late_by) = camera_faults.extra_latency_us();
            let at = exposure.mid_us + latency_us + extra_us;
            let with_jpeg = setup.image_every > 0 && exposure.index % setup.image_every as u64 == 0;
            camera.submit(FrameJob { exposure, with_jpeg })?;
            deliveries.push_back((at, late_by));
        }
        while deliveries.front().is_some_and(|(at, _)| *at <= now_us) {
            let Some(a) = agent.as_mut() else { break };
            let late_by = deliveries.pop_front().map(|(_, by)| by).unwrap_or_default();
            let RenderedFrame { exposure, mut pixels, tags_in_view: in_view, blur_px: blur, jpeg } = timed(&mut profile.camera_wait_s, camera.take()).await?;
            let channels = setup.render.format.channels();
            let stride = setup.camera.width * channels;
            let fault = (!camera_faults.is_empty()).then(|| {
                let mut fate = camera_faults.apply(&mut pixels, setup.camera.width, setup.camera.height, stride, channels);
                fate.faults.extend(late_by);
                fate
            });
            if fault.as_ref().is_some_and(|f| f.died) {
                // The previous frame's reaction first, then the stream stops.
                if let Some((previous, previous_record)) = pending.take() {
                    let mut waiter = Waiter { frames: &mut a.frames, router: &mut router, side: &mut *side, log: &mut log, child: &mut a.child, group: a.group, cancel: &cancel };
                    if let Some(end) = timed(&mut profile.agent_wait_s, waiter.answer(&previous, previous_record, t_ns, &mut detected_count)).await? {
                        if end.0 == EndCause::AgentHung {
                            timeouts += 1;
                        }
                        ended = end.1;
                        break 'flight;
                    }
                }
                a.frames.close().await;
                camera_dead = true;
                deliveries.clear();
                log.event(t_ns, 3, "camera fault: the camera died; the frame stream is closed")?;
                break;
            }
            let dropped_by_fault = fault.as_ref().is_some_and(|f| f.dropped);
            camera_drops += u32::from(dropped_by_fault);
            let header = FrameHeader {
                sequence,
                capture_time_us: side.capture_time_us(exposure.mid_us),
                mavlink_barrier: router.frame_barrier(),
                pixel_format: if dropped_by_fault { PixelFormat::None } else { setup.render.format },
                width: if dropped_by_fault { 0 } else { setup.camera.width },
                height: if dropped_by_fault { 0 } else { setup.camera.height },
                stride: if dropped_by_fault { 0 } else { stride },
                dropped_frames: camera_drops,
            };
            if dropped_by_fault {
                pixels.clear();
            }
            // A frame a fault changed is recorded as the agent got it.
            let jpeg = match (&fault, jpeg) {
                (Some(f), Some(_)) if !f.faults.is_empty() => if f.dropped { None } else { Some(jpeg_of(&pixels, setup.camera.height, channels)?) },
                (_, jpeg) => jpeg,
            };
            if let Some(jpeg) = jpeg {
                let data = base64::engine::general_purpose::STANDARD.encode(jpeg);
                log.rec.write(Topic::CameraImage, t_ns, &CompressedImage { timestamp: Time::from_ns(exposure.mid_us * 1000), frame_id: "camera".into(), data, format: "jpeg".into() })?;
            }
            sequence += 1;
            let mut record = CameraFrame {
                sequence: header.sequence,
                capture_time_s: exposure.mid_us as f64 * 1e-6,
                delivered_time_s: t_ns as f64 * 1e-9,
                tags_in_view: in_view,
                answered: false,
                detected: false,
                dropped: false,
                blur_px: [blur.x, blur.y],
                fault: fault.map(|f| CameraFrameFault { faults: f.faults, dropped: f.dropped, frozen: f.frozen, image_crc32: (!f.dropped).then(|| crc32fast::hash(&pixels)) }),
            };
            // Pipelined: the previous frame's reaction lands now, before this frame goes.
            if let Some((previous, previous_record)) = pending.take() {
                let mut waiter = Waiter { frames: &mut a.frames, router: &mut router, side: &mut *side, log: &mut log, child: &mut a.child, group: a.group, cancel: &cancel };
                let outcome = timed(&mut profile.agent_wait_s, waiter.answer(&previous, previous_record, t_ns, &mut detected_count)).await?;
                if let Some(end) = outcome {
                    if end.0 == EndCause::AgentHung {
                        timeouts += 1;
                    }
                    ended = end.1;
                    break 'flight;
                }
            }
            let offered = a.frames.offer(&header, &pixels)?;
            if offered != Offer::Queued {
                if a.frames.is_gone() {
                    // The agent has closed its side: this frame never existed for it.
                    gone_at_end = true;
                    break 'flight;
                }
                record.dropped = true;
                log.rec.write(Topic::CameraFrames, t_ns, &record)?;
                continue;
            }
            sent += 1;
            if setup.pipelined {
                pending = Some((header, record));
                continue;
            }
            let mut waiter = Waiter { frames: &mut a.frames, router: &mut router, side: &mut *side, log: &mut log, child: &mut a.child, group: a.group, cancel: &cancel };
            let outcome = timed(&mut profile.agent_wait_s, waiter.answer(&header, record, t_ns, &mut detected_count)).await?;
            if let Some(end) = outcome {
                if end.0 == EndCause::AgentHung {
                    timeouts += 1;
                }
                ended = end.1;
                break 'flight;
            }
        }
        if setup.realtime {
            let ahead = Duration::from_micros(side.time_us()).saturating_sub(started.elapsed());
            if ahead > Duration::from_millis(2) {
                tokio::time::sleep(ahead).await;
                profile.paced_s += ahead.as_secs_f64();
            }
        }
    }
    // The last frame's answer, when the flight ended with one outstanding.
    if let (Some((previous, record)), None, Some(a)) = (pending.take(), &ended, agent.as_mut()) {
        let t_ns = side.time_us() * 1000;
        if !a.frames.is_gone() {
            let mut waiter = Waiter { frames: &mut a.frames, router: &mut router, side: &mut *side, log: &mut log, child: &mut a.child, group: a.group, cancel: &cancel };
            if let Some(end) = waiter.answer(&previous, record, t_ns, &mut detected_count).await? {
                if end.0 == EndCause::AgentHung {
                    timeouts += 1;
                }
                ended = end.1;
            }
        }
    }
    router.drain(side.time_us() * 1000, &mut log, &mut |from, bytes| side.receive(from, bytes))?;
    if let Some(driver) = steps.as_mut() {
        driver.finish(&mut log, side.time_us())?;
    }
    let t_ns = side.time_us() * 1000;
    let mut dropped = dropped_before;
    // The agent flying at the end hears that the run is over.
    let mut last = None;
    if let Some(Agent { child, group, console, frames }) = agent.take() {
        dropped += frames.dropped() - gone_at_end as u64;
        frames.end(&End { reason: EndReason::Finished, message: "the run is over".into() }).await;
        last = Some((child, group, console));
    }
    let (cause, detail, code) = match (ended, last.as_mut()) {
        (Some(e), _) => e,
        // No agent at the end (a step stopped it, or never started it): the duration.
        (None, None) => (EndCause::DurationReached, format!("the duration of {} s was reached", setup.duration_s), stopped_exit.flatten()),
        (None, Some((child, group, _))) => {
            let group = *group;
            // The duration is over (or the agent closed its stream): let it exit.
            match tokio::time::timeout(Duration::from_secs(5), child.wait()).await {
                Ok(Ok(status)) if platform_stopped => (EndCause::PlatformStopped, "the platform drove its whole path".into(), status.code()),
                Ok(Ok(status)) if side.time_us() < end_us => agent_exit(status.code()),
                Ok(Ok(status)) => (EndCause::DurationReached, format!("the duration of {} s was reached", setup.duration_s), status.code()),
                _ if platform_stopped => {
                    group.stop(child, AGENT_STOP_GRACE).await;
                    (EndCause::PlatformStopped, "the platform drove its whole path; the agent was stopped".into(), None)
                }
                _ => {
                    group.stop(child, AGENT_STOP_GRACE).await;
                    (EndCause::DurationReached, format!("the duration of {} s was reached; the agent was stopped", setup.duration_s), None)
                }
            }
        }
    };
    // A flight that ended by itself without ever arming says so; one cut short by the
    // agent, the vehicle side or a signal keeps its own cause.
    let ended_by_itself = matches!(cause, EndCause::DurationReached | EndCause::PlatformStopped | EndCause::AgentFinished | EndCause::AgentFailed);
    let (cause, detail) = if !armed_ever && ended_by_itself {
        (EndCause::NeverArmed, format!("the vehicle never armed ({detail})"))
    } else {
        (cause, detail)
    };
    let flight_wall_s = started.elapsed().as_secs_f64();
    profile.loop_s = (flight_wall_s - profile.vehicle_s - profile.agent_wait_s - profile.camera_wait_s - profile.paced_s).max(0.0);
    profile.rig_cpu_s = crate::process_group::own_cpu_s().zip(rig_cpu_at_start).map(|(end, start)| end - start);
    // The agent's whole group is ended (a hung or crashed agent's helpers too, and an
    // agent still running after the run's own end), and its console read to the end.
    if let Some((mut child, group, console)) = last {
        profile.agent_cpu_s = group.leader_cpu_s().or(profile.agent_cpu_s);
        group.stop(&mut child, AGENT_STOP_GRACE).await;
        console.drained(CONSOLE_DRAIN_TIMEOUT).await;
    }
    record_lines(&mut log, &mut lines, t_ns)?;
    let mut report = report(side, &landing_samples, cause, detail, code, sent, dropped, detected_count, timeouts);
    report.links = router.counts();
    report.flight_wall_s = flight_wall_s;
    report.profile = profile;
    Ok(report)
}

/// A flight of the scenario's steps alone, without an agent (a bench test): the world
/// steps, the steps act and check as a ground station on the vehicle's GCS link, until
/// every step has ended or the duration is over. Recorded as an agent's flight is,
/// without the camera.
async fn fly_steps(setup: &FlightSetup, side: &mut impl VehicleSide, rec: &mut Recorder, cancel: CancellationToken) -> Result<FlightReport> {
    let mut log = Log { rec };
    let mut router = bind_router(setup, side, true).await?;
    let mut driver = StepDriver::new(&setup.steps, &setup.step_faults);
    let mut schedule = Schedule::with_step_faults(&setup.faults, &setup.step_faults.iter().flatten().copied().collect::<Vec<_>>());
    log.event(0, 2, &format!("{} steps, no agent", setup.steps.len()))?;
    let end_us = (setup.duration_s * 1e6) as u64;
    let started = Instant::now();
    let rig_cpu_at_start = crate::process_group::own_cpu_s();
    let mut profile = FlightProfile::default();
    let mut landing_samples: Vec<LandingSample> = Vec::new();
    let (mut touchdowns_logged, mut crash_logged) = (0, false);
    let mut ended: Option<(EndCause, String)> = None;
    while side.time_us() < end_us {
        if cancel.is_cancelled() {
            ended = Some((EndCause::Interrupted, "interrupted (Ctrl-C or SIGTERM)".into()));
            break;
        }
        let before_us = side.time_us();
        for change in schedule.update(before_us, &conditions(side, &router)) {
            let (index, active) = match change {
                Change::Started(i) => (i, true),
                Change::Ended(i) => (i, false),
            };
            router.set_fault_active(index, active);
            record_fault(&mut log, before_us * 1000, &schedule, index, active)?;
            // A bench test's sensor and vehicle faults act as an agent's flight's do.
            apply_vehicle_fault(side, &schedule, index, active, before_us * 1000, &mut log)?;
        }
        router.poll_gcs(before_us * 1000, &mut log, &mut |from, bytes| side.receive(from, bytes))?;
        if let Some((cause, detail)) = timed(&mut profile.vehicle_s, side.step(&mut router, &mut log, &cancel)).await? {
            log.event(side.time_us() * 1000, 4, &detail)?;
            ended = Some((cause, detail));
            break;
        }
        let now_us = side.time_us();
        let t_ns = now_us * 1000;
        router.release(now_us, &mut |from, bytes| side.receive(from, bytes));
        driver.drive(&mut router, &mut log, now_us, &mut |from, bytes| side.receive(from, bytes))?;
        for (fault, step) in driver.take_fault_starts() {
            schedule.start_by_step(fault, now_us, step + 1);
        }
        router.flush();
        let crossed = |every_us: u64| now_us / every_us != before_us / every_us;
        if crossed(TRUTH_EVERY_US) {
            landing_samples.push(LandingSample::from(&record_truth(&mut log, t_ns, side, &setup.camera)?));
        }
        if crossed(WIND_EVERY_US) {
            let w = side.world().air_vel_in_ned;
            log.rec.write(Topic::Wind, t_ns, &Wind { time_s: t_ns as f64 * 1e-9, air_vel_ned: w.into() })?;
        }
        record_contacts(&mut log, t_ns, &side.world().contact, &mut touchdowns_logged, &mut crash_logged)?;
        if driver.is_done() {
            let detail = if driver.failed() { "the steps are over: one failed, the rest were skipped" } else { "the steps are over: every one passed" };
            ended = Some((EndCause::StepsDone, detail.into()));
            break;
        }
        if setup.realtime {
            let ahead = Duration::from_micros(side.time_us()).saturating_sub(started.elapsed());
            if ahead > Duration::from_millis(2) {
                tokio::time::sleep(ahead).await;
                profile.paced_s += ahead.as_secs_f64();
            }
        }
    }
    router.drain(side.time_us() * 1000, &mut log, &mut |from, bytes| side.receive(from, bytes))?;
    driver.finish(&mut log, side.time_us())?;
    let (cause, detail) = ended.unwrap_or_else(|| (EndCause::DurationReached, format!("the duration of {} s was reached before the steps were over", setup.duration_s)));
    let flight_wall_s = started.elapsed().as_secs_f64();
    profile.loop_s = (flight_wall_s - profile.vehicle_s - profile.paced_s).max(0.0);
    profile.rig_cpu_s = crate::process_group::own_cpu_s().zip(rig_cpu_at_start).map(|(end, start)| end - start);
    let mut report = report(side, &landing_samples, cause, detail, None, 0, 0, 0, 0);
    report.links = router.counts();
    report.flight_wall_s = flight_wall_s;
    report.profile = profile;
    Ok(report)
}

/// Awaits `work`, adding the wall-clock seconds it took to `total` (the flight's profile).
async fn timed<T>(total: &mut f64, work: impl std::future::Future<Output = T>) -> T {
    let started = Instant::now();
    let out = work.await;
    *total += started.elapsed().as_secs_f64();
    out
}

/// Starts the platform when the scenario's start event has come (`platform.start`),
/// and says when in the record.
fn start_platform_on_event(setup: &FlightSetup, side: &mut impl VehicleSide, router: &Router, log: &mut Log, t_ns: u64) -> Result<()> {
    use crate::world::platform::StartEvent;
    let Some(start) = &setup.sim.platform.start else { return Ok(()) };
    if side.world().platform.departs_at_s().is_some() {
        return Ok(());
    }
    let (came, what) = match start.on {
        StartEvent::Armed => (side.armed(), "the vehicle armed".to_string()),
        StartEvent::Airborne => (side.world().last_contact.feet_in_contact == 0, "the vehicle left the ground".to_string()),
        StartEvent::AgentStage => {
            let stage = start.stage.as_deref().unwrap_or("");
            (router.agent_stage().is_some_and(|code| vision_contract::telemetry::stage_name(code) == stage), format!("the agent reached {stage}"))
        }
    };
    if let (true, Some(at)) = (came, came.then(|| side.world_mut().platform.start_event()).flatten()) {
        log.event(t_ns, 2, &format!("platform start: {what} at {:.3} s; the rover drives off at {at:.3} s", t_ns as f64 * 1e-9))?;
    }
    Ok(())
}

#[allow(clippy::too_many_arguments)]
fn report(side: &impl VehicleSide, samples: &[LandingSample], cause: EndCause, detail: String, agent_exit_code: Option<i32>, sent: u64, dropped: u64, detected: u64, timeouts: u64) -> FlightReport {
    let world = side.world();
    let mut report = FlightReport::from_world(world, samples, side.time_us(), cause, detail, side.name());
    report.agent_exit_code = agent_exit_code;
    report.frames_sent = sent;
    report.frames_dropped = dropped;
    report.frames_detected = detected;
    report.lockstep_timeouts = timeouts;
    report.final_armed = side.armed();
    report
}

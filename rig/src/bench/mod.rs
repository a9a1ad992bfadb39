//! The rig's own performance figures (`rig bench`): each a line `name: value unit`.

use std::time::Instant;

pub mod suite;

use crate::config::SimConfig;
use crate::link::codec::Encoder;
use crate::vehicle::telemetry::LinkProfile;
use crate::vehicle::BuiltinVehicle;
use crate::{Error, Result};
use crate::camera::render::{LightingPreset, PadPose, RenderSettings, Renderer};
use nalgebra::{Isometry3, UnitQuaternion, Vector2, Vector3};
use vision_contract::camera::CameraModel;
use vision_contract::pad::PadLayout;
use vision_contract::stream::{Answer, FrameHeader, Message, PixelFormat};
use vision_contract::stream_io::{FrameClient, FrameServer, Offer};

/// One measured figure.
#[derive(Debug, Clone, serde::Serialize)]
pub struct Figure {
    pub name: &'static str,
    pub value: f64,
    pub unit: &'static str,
}

impl std::fmt::Display for Figure {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        // Three decimals for small figures (seconds), one for the rest.
        let decimals = if self.value.abs() < 10.0 { 3 } else { 1 };
        write!(f, "{}: {:.*} {}", self.name, decimals, self.value, self.unit)
    }
}

/// Flies the built-in vehicle for `sim_seconds` (hovering after a scripted take-off),
/// with 1 kHz physics and every telemetry message of two links encoded, and reports
/// how many times faster than real time it ran on this thread.
pub fn builtin_vehicle_speed(sim_seconds: f64) -> Result<Figure> {
    let mut vehicle = BuiltinVehicle::new(&SimConfig::default(), &[LinkProfile::Onboard, LinkProfile::Normal])?;
    let mut encoders = [Encoder::new(1, 1), Encoder::new(1, 1)];
    let mut buf = Vec::with_capacity(1 << 16);
    let steps = (sim_seconds * 1000.0) as u64;
    let started = Instant::now();
    for i in 0..steps {
        if i == 2500 {
            crate::vehicle::script::arm_and_take_off(&mut vehicle.autopilot, 5.0);
        }
        vehicle.step();
        buf.clear();
        for out in vehicle.drain_outbox() {
            match out.link {
                Some(l) => {
                    encoders[l].encode(&out, &mut buf);
                }
                None => {
                    for e in &mut encoders {
                        e.encode(&out, &mut buf);
                    }
                }
            }
        }
        std::hint::black_box(&buf);
    }
    let wall = started.elapsed().as_secs_f64();
    Ok(Figure { name: "builtin_vehicle_realtime_factor", value: sim_seconds / wall, unit: "x" })
}

/// Renders `frames` 640x480 mono8 frames (overcast, noise, blur, the fixture camera's
/// distortion) on one OpenCV thread; reports milliseconds per frame.
pub fn render_time(camera: &CameraModel, layout: &PadLayout, frames: u32) -> Result<Figure> {
    let _ = opencv::core::set_num_threads(1);
    let settings = RenderSettings { format: PixelFormat::Mono8, lighting: LightingPreset::Overcast.lighting(), noise_sigma: 2.0, seed: 1 };
    let mut renderer = Renderer::new(camera, layout, settings)?;
    let pad = PadPose { centre_in_ned: Vector3::new(0.0, 0.0, -0.3), heading: 0.2 };
    let mut pose = Isometry3::from_parts(
        Vector3::new(0.1, -0.05, -2.3).into(),
        UnitQuaternion::from_euler_angles(0.03, -0.05, 0.4) * camera.body_from_camera().rotation,
    );
    for _ in 0..20 {
        renderer.render(&pose, &pad, Vector2::new(3.0, 1.5))?;
    }
    let started = Instant::now();
    for i in 0..frames {
        pose.translation.vector.z = -2.3 + 0.001 * i as f64;
        renderer.render(&pose, &pad, Vector2::new(3.0, 1.5))?;
    }
    let ms = started.elapsed().as_secs_f64() * 1e3 / frames as f64;
    Ok(Figure { name: "render_640x480_mono8_ms", value: ms, unit: "ms" })
}

/// Sends `frames` 640x480 mono8 frames through the frame stream over loopback TCP, the
/// client answering each; waits for every answer. Returns the frames per second.
pub async fn stream_frames(frames: u64) -> Result<f64> {
    let server = FrameServer::bind(&"tcp://127.0.0.1:0".parse().map_err(|e: String| crate::Error::Render(e))?).await?;
    let endpoint = server.endpoint.clone();
    let client = tokio::spawn(async move {
        let mut c = FrameClient::connect(&endpoint).await?;
        loop {
            match c.next().await? {
                Message::Frame(f) => {
                    c.answer(&Answer { sequence: f.header.sequence, last_mavlink_sequence: None, detected: false, last: false, processing_us: 0 }).await?;
                }
                _ => return Ok::<(), vision_contract::Error>(()),
            }
        }
    });
    let mut link = server.accept().await?;
    let pixels = vec![128u8; 640 * 480];
    let started = Instant::now();
    let mut sent = 0u64;
    let mut answered = 0u64;
    while answered < frames {
        // Keep the queue full without dropping: offer again when it is.
        while sent < frames && sent < answered + vision_contract::stream_io::QUEUE_FRAMES as u64 {
            let header = FrameHeader {
                sequence: sent,
                capture_time_us: sent * 33_333,
                mavlink_barrier: None,
                pixel_format: PixelFormat::Mono8,
                width: 640,
                height: 480,
                stride: 640,
                dropped_frames: 0,
            };
            if link.offer(&header, &pixels)? == Offer::Queued {
                sent += 1;
            } else {
                break;
            }
        }
        match link.next_answer().await {
            Some(Ok(_)) => answered += 1,
            Some(Err(e)) => return Err(e.into()),
            None => break,
        }
    }
    let fps = answered as f64 / started.elapsed().as_secs_f64();
    link.end(&vision_contract::stream::End { reason: vision_contract::stream::EndReason::Finished, message: String::new() }).await;
    let _ = client.await;
    Ok(fps)
}

/// Flies a scenario in lockstep with the agent process, recording on or off; returns
/// simulated seconds per wall-clock second of the flight and of the whole run
/// (the agent's start-up and the evaluation included).
pub async fn scenario_speed(scenario: &std::path::Path, agent: &std::path::Path, logs: &std::path::Path, record: bool) -> Result<(f64, f64)> {
    let file = crate::run::PreparedRun::load(scenario)?;
    let options = crate::run::RunOptions { logs_dir: logs.to_path_buf(), realtime: false, gcs: None, default_agent: agent.to_path_buf(), tap: None };
    let started = Instant::now();
    let (sim, flight_wall) = crate::run::flight_speed(&file, &options, record).await?;
    Ok((sim / flight_wall, sim / started.elapsed().as_secs_f64()))
}

/// Reviews a run's record (`rig review`) `times` times; the median seconds.
pub fn review_time(mcap: &std::path::Path, out: &std::path::Path, times: usize) -> Result<f64> {
    let mut seconds = Vec::new();
    for _ in 0..times.max(1) {
        let started = Instant::now();
        crate::review::review(mcap, Some(out), None)?;
        seconds.push(started.elapsed().as_secs_f64());
    }
    seconds.sort_by(f64::total_cmp);
    Ok(seconds[seconds.len() / 2])
}

/// The dashboard's list of `n` runs over real HTTP, the index up to date: `n` hard
/// links of one record in folders of 100 (same size and time, so the index holds each
/// from one evaluation), then the median of 10 `GET /api/runs`, in milliseconds; and
/// the seconds one record's evaluation costs when the index first meets it.
pub async fn dashboard_list(mcap: &std::path::Path, dir: &std::path::Path, n: usize) -> Result<(f64, f64)> {
    use crate::serve::index::{entry_of, Entry, INDEX_FILE};
    use tokio::io::{AsyncReadExt, AsyncWriteExt};
    let logs = dir.join("logs");
    let _ = std::fs::remove_dir_all(&logs);
    let mut paths = Vec::new();
    for i in 0..n {
        let folder = logs.join(format!("night-{:02}", i / 100));
        std::fs::create_dir_all(&folder).map_err(|e| crate::Error::io(&folder, e))?;
        let link = folder.join(format!("run-{i:04}.mcap"));
        std::fs::hard_link(mcap, &link).or_else(|_| std::fs::copy(mcap, &link).map(|_| ())).map_err(|e| crate::Error::io(&link, e))?;
        paths.push(format!("night-{:02}/run-{i:04}.mcap", i / 100));
    }
    let meta = std::fs::metadata(logs.join(&paths[0])).map_err(|e| crate::Error::io(&logs, e))?;
    let modified = meta.modified().ok().and_then(|m| m.duration_since(std::time::UNIX_EPOCH).ok()).map_or(0, |d| d.as_nanos() as u64);
    let started = Instant::now();
    let one = entry_of(&logs, &paths[0], meta.len(), modified);
    let evaluation_s = started.elapsed().as_secs_f64();
    let entries: Vec<Entry> = paths.iter().map(|p| Entry { path: p.clone(), ..one.clone() }).collect();
    let index = logs.join(INDEX_FILE);
    std::fs::write(&index, serde_json::to_vec(&entries).unwrap_or_default()).map_err(|e| crate::Error::io(&index, e))?;
    let listener = tokio::net::TcpListener::bind("127.0.0.1:0").await.map_err(|e| crate::Error::io(&logs, e))?;
    let addr = listener.local_addr().map_err(|e| crate::Error::io(&logs, e))?;
    let config = crate::serve::ServeConfig { logs: logs.clone(), addr, token: "bench-token".into(), scenarios: logs.clone(), agent: "agent".into() };
    let cancel = tokio_util::sync::CancellationToken::new();
    let server = tokio::spawn(crate::serve::serve_on(listener, config, cancel.clone()));
    let mut times = Vec::new();
    for _ in 0..11 {
        let started = Instant::now();
        let mut stream = tokio::net::TcpStream::connect(addr).await.map_err(|e| crate::Error::io(&logs, e))?;
        stream.write_all(b"GET /api/runs HTTP/1.1\r\nHost: bench\r\nConnection: close\r\n\r\n").await.map_err(|e| crate::Error::io(&logs, e))?;
        let mut body = Vec::new();
        stream.read_to_end(&mut body).await.map_err(|e| crate::Error::io(&logs, e))?;
        let listed = body.windows(9).filter(|w| w == b"\"verdict\"").count();
        if listed != n {
            return Err(crate::Error::Render(format!("the dashboard listed {listed} runs of {n}")));
        }
        times.push(started.elapsed().as_secs_f64() * 1e3);
    }
    cancel.cancel();
    let _ = server.await;
    let _ = std::fs::remove_dir_all(&logs);
    times.remove(0);
    times.sort_by(f64::total_cmp);
    Ok((times[times.len() / 2], evaluation_s))
}

/// The simulator API's loop against a stand-in that answers every HIL_SENSOR at once
/// over loopback TCP (250 Hz sensors, lockstep, recording on): simulated seconds per
/// wall-clock second.
pub async fn hil_loop_speed(sim_seconds: f64, dir: &std::path::Path) -> Result<f64> {
    use tokio::io::{AsyncReadExt, AsyncWriteExt};
    let listener = tokio::net::TcpListener::bind("127.0.0.1:0").await.map_err(|e| crate::Error::io(dir, e))?;
    let addr = listener.local_addr().map_err(|e| crate::Error::io(dir, e))?;
    // The stand-in: hello, then one HIL_ACTUATOR_CONTROLS per HIL_SENSOR, stamped with it.
    let standin = tokio::spawn(async move {
        let Ok(mut s) = tokio::net::TcpStream::connect(addr).await else { return };
        let _ = s.set_nodelay(true);
        let mut enc = crate::link::codec::Encoder::new(1, 1);
        let mut out = Vec::new();
        let hello = crate::vehicle::autopilot::Outgoing { link: None, message: mavlink::dialects::common::MavMessage::HEARTBEAT(Default::default()), command_id_override: None };
        enc.encode(&hello, &mut out);
        if s.write_all(&out).await.is_err() {
            return;
        }
        let (mut frames, mut chunk) = (crate::link::codec::StreamDecoder::default(), vec![0u8; 8192]);
        loop {
            let Ok(n) = s.read(&mut chunk).await else { return };
            if n == 0 {
                return;
            }
            out.clear();
            for (d, _) in frames.push(&chunk[..n]) {
                if let crate::link::codec::Decoded::Message(_, mavlink::dialects::common::MavMessage::HIL_SENSOR(h)) = d {
                    let reply = crate::vehicle::autopilot::Outgoing { link: None, message: crate::hil::actuator_controls(h.time_usec, [0.5; 4], true), command_id_override: None };
                    enc.encode(&reply, &mut out);
                }
            }
            if !out.is_empty() && s.write_all(&out).await.is_err() {
                return;
            }
        }
    });
    let (stream, _) = listener.accept().await.map_err(|e| crate::Error::io(dir, e))?;
    let _ = stream.set_nodelay(true);
    let mut sim = crate::hil::HilSimulator::new(&SimConfig::default(), &crate::sensors::SensorConfig::default())?;
    let path = dir.join("hil-bench.mcap");
    let mut rec = crate::record::Recorder::create(&path, Default::default())?;
    let options = crate::hil::stream::HilOptions { duration_s: sim_seconds, paced: false, reply_timeout: std::time::Duration::from_secs(5), link_bits_per_s: 0, require_hitl: false };
    let report = crate::hil::stream::run(&mut sim, stream, &options, &mut rec, tokio_util::sync::CancellationToken::new()).await?;
    rec.finish()?;
    standin.abort();
    let _ = std::fs::remove_file(&path);
    if report.end != crate::hil::stream::HilEnd::DurationReached {
        return Err(crate::Error::Render(format!("the HIL loop ended early: {}", report.detail)));
    }
    // Includes the free run before the first reply (one sensor period in real time).
    Ok(report.sim_time_s / report.wall_s)
}

/// The real-PX4 fixture's flight on the PX4 SITL that PX4_SITL_BIN names (recording
/// on): its speed, and per simulated second where the wall time went and the CPU of
/// the rig, the agent and PX4. None when PX4_SITL_BIN is not set.
pub async fn px4_sitl_real_figures(scenario: &std::path::Path, agent: &std::path::Path, logs: &std::path::Path) -> Result<Option<Vec<Figure>>> {
    if std::env::var_os("PX4_SITL_BIN").is_none() {
        return Ok(None);
    }
    std::fs::create_dir_all(logs).map_err(|e| Error::io(logs, e))?;
    let file = crate::run::PreparedRun::prepare(crate::run::ScenarioFile::load(scenario)?)?;
    let options = crate::run::RunOptions { logs_dir: logs.to_path_buf(), realtime: false, gcs: None, default_agent: agent.to_path_buf(), tap: None };
    let (sim_s, end) = crate::run::flight_end(&file, &options, true).await?;
    let flight_wall_s = end.flight_wall_s.unwrap_or(f64::NAN);
    let profile = end.flight_profile.unwrap_or_default();
    let per_sim_s = |seconds: f64| seconds * 1000.0 / sim_s;
    let mut figures = vec![
        Figure { name: "px4_sitl_real_flight_realtime_factor", value: sim_s / flight_wall_s, unit: "x" },
        Figure { name: "px4_sitl_real_vehicle_steps_ms_per_sim_s", value: per_sim_s(profile.vehicle_s), unit: "ms" },
        Figure { name: "px4_sitl_real_agent_wait_ms_per_sim_s", value: per_sim_s(profile.agent_wait_s), unit: "ms" },
        Figure { name: "px4_sitl_real_camera_wait_ms_per_sim_s", value: per_sim_s(profile.camera_wait_s), unit: "ms" },
        Figure { name: "px4_sitl_real_loop_ms_per_sim_s", value: per_sim_s(profile.loop_s), unit: "ms" },
    ];
    for (name, cpu) in [("px4_sitl_real_rig_cpu_ms_per_sim_s", profile.rig_cpu_s), ("px4_sitl_real_agent_cpu_ms_per_sim_s", profile.agent_cpu_s), ("px4_sitl_real_px4_cpu_ms_per_sim_s", profile.vehicle_cpu_s)] {
        if let Some(cpu) = cpu {
            figures.push(Figure { name, value: per_sim_s(cpu), unit: "ms" });
        }
    }
    Ok(Some(figures))
}

/// The px4-sitl backend's whole flight (the real-PX4 fixture: moving pad, wind) with
/// `rig hil-client` in PX4's place, started by a script with PX4's command line;
/// simulated seconds per wall-clock second of the flight.
pub async fn px4_sitl_standin_speed(scenario: &std::path::Path, rig: &std::path::Path, agent: &std::path::Path, logs: &std::path::Path) -> Result<f64> {
    std::fs::create_dir_all(logs).map_err(|e| Error::io(logs, e))?;
    let script = logs.join("px4");
    let text = format!("#!/bin/sh\ni=0\nwhile [ $# -gt 0 ]; do case \"$1\" in -i) i=\"$2\"; shift 2;; *) shift;; esac; done\nexec '{}' hil-client --instance \"$i\"\n", rig.display());
    std::fs::write(&script, text).map_err(|e| Error::io(&script, e))?;
    use std::os::unix::fs::PermissionsExt;
    std::fs::set_permissions(&script, std::fs::Permissions::from_mode(0o755)).map_err(|e| Error::io(&script, e))?;
    let source = std::fs::read_to_string(scenario).map_err(|e| Error::io(scenario, e))?;
    let text = source.replacen("kind = \"px4-sitl\"", &format!("kind = \"px4-sitl\"\npx4 = \"{}\"", script.display()), 1);
    let file = crate::run::PreparedRun::prepare(crate::run::ScenarioFile { path: scenario.to_path_buf(), scenario: crate::scenario::Scenario::parse(&text, scenario)?, text })?;
    let options = crate::run::RunOptions { logs_dir: logs.to_path_buf(), realtime: false, gcs: None, default_agent: agent.to_path_buf(), tap: None };
    let (sim, flight_wall) = crate::run::flight_speed(&file, &options, true).await?;
    Ok(sim / flight_wall)
}

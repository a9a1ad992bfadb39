//! The rig's own performance figures (`rig bench`): each a line `name: value unit`.

use std::time::Instant;

use crate::config::SimConfig;
use crate::link::codec::Encoder;
use crate::vehicle::telemetry::LinkProfile;
use crate::vehicle::BuiltinVehicle;
use crate::Result;
use crate::camera::render::{LightingPreset, PadPose, RenderSettings, Renderer};
use nalgebra::{Isometry3, UnitQuaternion, Vector2, Vector3};
use vision_contract::camera::CameraModel;
use vision_contract::pad::PadLayout;
use vision_contract::stream::{Answer, FrameHeader, Message, PixelFormat};
use vision_contract::stream_io::{FrameClient, FrameServer, Offer};

/// One measured figure.
#[derive(Debug, Clone)]
pub struct Figure {
    pub name: &'static str,
    pub value: f64,
    pub unit: &'static str,
}

impl std::fmt::Display for Figure {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "{}: {:.1} {}", self.name, self.value, self.unit)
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
    let file = crate::run::ScenarioFile::load(scenario)?;
    let options = crate::run::RunOptions { logs_dir: logs.to_path_buf(), realtime: false, gcs: None, default_agent: agent.to_path_buf(), tap: None };
    let started = Instant::now();
    let (sim, flight_wall) = crate::run::flight_speed(&file, &options, record).await?;
    Ok((sim / flight_wall, sim / started.elapsed().as_secs_f64()))
}

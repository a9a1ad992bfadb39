//! The camera's speed: one 640x480 mono8 frame with distortion, noise and blur, and the
//! frame stream carrying such frames over loopback TCP.

use std::path::Path;
use std::time::Duration;

use criterion::{criterion_group, criterion_main, Criterion, Throughput};
use nalgebra::{Isometry3, UnitQuaternion, Vector2, Vector3};
use rig::camera::render::{LightingPreset, PadPose, RenderSettings, Renderer};
use vision_contract::camera::CameraModel;
use vision_contract::pad::PadLayout;
use vision_contract::stream::PixelFormat;

fn fixtures() -> (CameraModel, PadLayout) {
    let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("../fixtures");
    (
        CameraModel::load(&root.join("cameras/logitech-640x480.toml")).unwrap(),
        PadLayout::load(&root.join("pads/paper-pad.toml")).unwrap(),
    )
}

fn render(c: &mut Criterion) {
    let _ = opencv::core::set_num_threads(1);
    let (camera, layout) = fixtures();
    let settings = RenderSettings { format: PixelFormat::Mono8, lighting: LightingPreset::Overcast.lighting(), noise_sigma: 2.0, seed: 1 };
    let mut renderer = Renderer::new(&camera, &layout, settings).unwrap();
    let pad = PadPose { centre_in_ned: Vector3::new(0.0, 0.0, -0.3), heading: 0.2 };
    let pose = Isometry3::from_parts(
        Vector3::new(0.1, -0.05, -2.3).into(),
        UnitQuaternion::from_euler_angles(0.03, -0.05, 0.4) * camera.body_from_camera().rotation,
    );
    c.bench_function("render_640x480_mono8_distortion_noise_blur", |b| {
        b.iter(|| {
            renderer.render(&pose, &pad, Vector2::new(3.0, 1.5)).unwrap();
        })
    });
}

fn stream(c: &mut Criterion) {
    let runtime = tokio::runtime::Builder::new_multi_thread().worker_threads(2).enable_all().build().unwrap();
    let mut group = c.benchmark_group("frame_stream");
    group.throughput(Throughput::Elements(200));
    group.measurement_time(Duration::from_secs(5));
    group.bench_function("200_frames_640x480_mono8_tcp_loopback_with_answers", |b| {
        b.iter(|| runtime.block_on(rig::bench::stream_frames(200)).unwrap())
    });
    group.finish();
}

criterion_group!(benches, render, stream);
criterion_main!(benches);

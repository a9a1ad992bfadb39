//! The world with the built-in vehicle: 1 kHz physics, the flight stack and every
//! telemetry message of two links encoded. One iteration is one simulated second.

use criterion::{criterion_group, criterion_main, Criterion};
use rig::config::SimConfig;
use rig::link::codec::Encoder;
use rig::vehicle::telemetry::LinkProfile;
use rig::vehicle::{script, BuiltinVehicle};

fn hovering_vehicle() -> BuiltinVehicle {
    let mut v = BuiltinVehicle::new(&SimConfig::default(), &[LinkProfile::Onboard, LinkProfile::Normal]).unwrap();
    for i in 0..12_000 {
        if i == 2500 {
            script::arm_and_take_off(&mut v.autopilot, 5.0);
        }
        v.step();
        v.drain_outbox().for_each(drop);
    }
    v
}

fn one_simulated_second(c: &mut Criterion) {
    let mut v = hovering_vehicle();
    let mut encoders = [Encoder::new(1, 1), Encoder::new(1, 1)];
    let mut buf = Vec::with_capacity(1 << 16);
    c.bench_function("builtin_vehicle_1s_sim_1khz_with_telemetry", |b| {
        b.iter(|| {
            for _ in 0..1000 {
                v.step();
                buf.clear();
                for out in v.drain_outbox() {
                    match out.link {
                        Some(l) => {
                            encoders[l].encode(&out, &mut buf);
                        }
                        None => encoders.iter_mut().for_each(|e| {
                            e.encode(&out, &mut buf);
                        }),
                    }
                }
            }
            std::hint::black_box(&buf);
        })
    });
}

criterion_group!(benches, one_simulated_second);
criterion_main!(benches);

//! The built-in vehicle flown in simulated time through its MAVLink command interface
//! (no sockets): take-off, offboard, hold, land, failsafe, and the physics checks.

#![allow(deprecated)]

use mavlink::dialects::common::*;
use nalgebra::Vector3;
use rig::config::SimConfig;
use rig::vehicle::autopilot::LandedState;
use rig::vehicle::modes::FlightMode;
use rig::vehicle::script;
use rig::vehicle::telemetry::LinkProfile;
use rig::vehicle::BuiltinVehicle;

fn vehicle(config: &SimConfig) -> BuiltinVehicle {
    BuiltinVehicle::new(config, &[LinkProfile::Onboard]).unwrap()
}

/// Runs `seconds` of simulated time, calling `each_step` before every physics step, and
/// keeps the last COMMAND_ACKs and STATUSTEXTs.
fn run(v: &mut BuiltinVehicle, seconds: f64, log: &mut Vec<MavMessage>, mut each_step: impl FnMut(&mut BuiltinVehicle)) {
    let steps = (seconds * 1000.0).round() as u64;
    for _ in 0..steps {
        each_step(v);
        v.step();
        for out in v.drain_outbox() {
            if matches!(out.message, MavMessage::COMMAND_ACK(_) | MavMessage::STATUSTEXT(_)) {
                log.push(out.message);
            }
        }
    }
}

fn last_ack(log: &[MavMessage], command: MavCmd) -> Option<MavResult> {
    log.iter().rev().find_map(|m| match m {
        MavMessage::COMMAND_ACK(a) if a.command == command => Some(a.result),
        _ => None,
    })
}

fn altitude(v: &BuiltinVehicle) -> f64 {
    -v.world.vehicle.state.pos_in_ned.z
}

#[test]
fn take_off_fly_offboard_hold_land_and_disarm() {
    let mut v = vehicle(&SimConfig::default());
    let mut log = Vec::new();
    run(&mut v, 2.5, &mut log, |_| {});
    script::arm_and_take_off(&mut v.autopilot, 5.0);
    run(&mut v, 12.0, &mut log, |_| {});
    assert_eq!(last_ack(&log, MavCmd::MAV_CMD_COMPONENT_ARM_DISARM), Some(MavResult::MAV_RESULT_ACCEPTED));
    assert_eq!(last_ack(&log, MavCmd::MAV_CMD_NAV_TAKEOFF), Some(MavResult::MAV_RESULT_ACCEPTED));
    let alt = altitude(&v);
    assert!((alt - 5.1).abs() < 0.4, "altitude after take-off {alt}");
    assert_eq!(v.autopilot.mode, FlightMode::Hold);
    assert_eq!(v.autopilot.landed, LandedState::InAir);

    // Offboard: stream first, then switch; 2 m/s forward for 4 s.
    run(&mut v, 1.0, &mut log, |v| {
        if v.time_us() % 50_000 == 0 {
            script::velocity_body(&mut v.autopilot, 0.0, 0.0, 0.0, 0.0);
        }
    });
    script::set_mode(&mut v.autopilot, FlightMode::Offboard);
    assert_eq!(v.autopilot.mode, FlightMode::Offboard);
    let start = v.world.vehicle.state.pos_in_ned;
    run(&mut v, 4.0, &mut log, |v| {
        if v.time_us() % 50_000 == 0 {
            script::velocity_body(&mut v.autopilot, 2.0, 0.0, 0.0, 0.0);
        }
    });
    let moved = v.world.vehicle.state.pos_in_ned - start;
    assert!(moved.x > 4.0 && moved.y.abs() < 0.5, "moved {moved:?} (heading north)");
    assert!((altitude(&v) - 5.1).abs() < 0.5);

    script::set_mode(&mut v.autopilot, FlightMode::Hold);
    run(&mut v, 5.0, &mut log, |_| {});
    let speed = v.world.vehicle.state.vel_in_ned.norm();
    assert!(speed < 0.3, "still moving at {speed} m/s in Hold");

    script::command(&mut v.autopilot, 0, MavCmd::MAV_CMD_NAV_LAND, [0.0; 7]);
    run(&mut v, 20.0, &mut log, |_| {});
    assert!(!v.autopilot.armed, "did not disarm after landing: {log:?}");
    assert_eq!(v.autopilot.landed, LandedState::OnGround);
    assert!(altitude(&v) < 0.2);
    let texts: Vec<String> = log
        .iter()
        .filter_map(|m| match m {
            MavMessage::STATUSTEXT(t) => Some(t.text.to_str().unwrap_or("").trim_end_matches('\0').to_string()),
            _ => None,
        })
        .collect();
    assert!(texts.iter().any(|t| t == "Landing detected"), "{texts:?}");
    assert!(texts.iter().any(|t| t == "Disarmed by landing"), "{texts:?}");
    let touchdown = v.world.contact.touchdowns.last().expect("a touchdown");
    assert!(touchdown.impact_speed_mps < 1.0, "{touchdown:?}");
    assert!(v.world.contact.crash.is_none());
}

#[test]
fn offboard_needs_a_stream_and_its_loss_triggers_the_failsafe() {
    let mut v = vehicle(&SimConfig::default());
    let mut log = Vec::new();
    run(&mut v, 2.5, &mut log, |_| {});
    script::arm_and_take_off(&mut v.autopilot, 4.0);
    run(&mut v, 10.0, &mut log, |_| {});
    script::set_mode(&mut v.autopilot, FlightMode::Offboard);
    assert_eq!(last_ack(&log_after(&mut v, &mut log), MavCmd::MAV_CMD_DO_SET_MODE), Some(MavResult::MAV_RESULT_TEMPORARILY_REJECTED));
    assert_eq!(v.autopilot.mode, FlightMode::Hold);

    // With a stream it switches; when the stream stops, COM_OF_LOSS_T (1 s) later the
    // failsafe puts it in position hold.
    run(&mut v, 1.0, &mut log, |v| {
        if v.time_us() % 50_000 == 0 {
            script::velocity_body(&mut v.autopilot, 0.0, 0.0, 0.0, 0.0);
        }
    });
    script::set_mode(&mut v.autopilot, FlightMode::Offboard);
    assert_eq!(v.autopilot.mode, FlightMode::Offboard);
    run(&mut v, 0.9, &mut log, |_| {});
    assert_eq!(v.autopilot.mode, FlightMode::Offboard);
    run(&mut v, 0.3, &mut log, |_| {});
    assert_eq!(v.autopilot.mode, FlightMode::Posctl);
    assert!(v.autopilot.armed);
    run(&mut v, 3.0, &mut log, |_| {});
    assert!(v.world.vehicle.state.vel_in_ned.norm() < 0.3);
}

fn log_after(v: &mut BuiltinVehicle, log: &mut Vec<MavMessage>) -> Vec<MavMessage> {
    run(v, 0.01, log, |_| {});
    log.clone()
}

#[test]
fn hover_thrust_equals_weight() {
    let mut v = vehicle(&SimConfig::default());
    let mut log = Vec::new();
    run(&mut v, 2.5, &mut log, |_| {});
    script::arm_and_take_off(&mut v.autopilot, 5.0);
    run(&mut v, 15.0, &mut log, |_| {});
    let thrust: f64 = v.world.vehicle.rotor_thrust_n.iter().sum();
    let weight = v.world.vehicle.airframe.weight_n();
    assert!((thrust - weight).abs() / weight < 0.02, "thrust {thrust} N vs weight {weight} N");
}

fn windy(speed: f64) -> SimConfig {
    let mut c = SimConfig::default();
    c.wind.steady = Some(rig::world::wind::SteadyWind { speed_mps: speed, from_deg: 270.0 });
    c
}

#[test]
fn steady_wind_drifts_an_uncontrolled_vehicle_and_a_holding_one_recovers() {
    // Uncontrolled: dropped from 50 m with motors off, it drifts east (wind from west).
    let mut c = windy(8.0);
    c.seed = 3;
    let mut v = vehicle(&c);
    v.world.vehicle.state.pos_in_ned = Vector3::new(0.0, 0.0, -50.0);
    for _ in 0..3000 {
        v.world.step(&[0.0; 4]);
    }
    let east = v.world.vehicle.state.pos_in_ned.y;
    assert!(east > 2.0, "drifted only {east} m downwind");

    // Holding: an 8 m/s wind sets in within half a second (a CSV time series); the
    // vehicle is pushed off its point and comes back.
    let dir = tempfile::tempdir().unwrap();
    let csv = dir.path().join("step.csv");
    std::fs::write(&csv, "t,north,east,down\n0,0,0,0\n16,0,0,0\n16.5,0,8,0\n").unwrap();
    let mut c = SimConfig::default();
    c.wind.csv = Some(csv);
    let mut v = vehicle(&c);
    let mut log = Vec::new();
    run(&mut v, 2.5, &mut log, |_| {});
    script::arm_and_take_off(&mut v.autopilot, 5.0);
    run(&mut v, 13.0, &mut log, |_| {});
    let hold_east = v.world.vehicle.state.pos_in_ned.y;
    let mut max_offset: f64 = 0.0;
    // PX4's velocity integrator (MPC_XY_VEL_I_ACC 0.4) takes its time to wind up.
    run(&mut v, 40.0, &mut log, |v| {
        max_offset = max_offset.max(v.world.vehicle.state.pos_in_ned.y - hold_east);
    });
    assert!((v.world.air_vel_in_ned.y - 8.0).abs() < 1e-9);
    let offset = v.world.vehicle.state.pos_in_ned.y - hold_east;
    assert!(max_offset > 0.3, "the wind did not push it: {max_offset} m");
    assert!(offset.abs() < 0.3, "holding {offset} m off its point (pushed {max_offset} m at most)");
    let tilt = rig::world::frames::tilt_of(&v.world.vehicle.state.ned_from_body).to_degrees();
    assert!(tilt > 5.0, "leans {tilt} degrees into the wind");
}

#[test]
fn same_seed_same_trajectory_bit_for_bit() {
    let trajectory = |seed: u64| {
        let mut c = windy(5.0);
        c.wind.turbulence = Some(rig::world::wind::Turbulence { intensity_mps: 1.5 });
        c.seed = seed;
        let mut v = vehicle(&c);
        let mut log = Vec::new();
        let mut samples = Vec::new();
        run(&mut v, 2.5, &mut log, |_| {});
        script::arm_and_take_off(&mut v.autopilot, 5.0);
        run(&mut v, 10.0, &mut log, |v| {
            if v.time_us() % 100_000 == 0 {
                let p = v.world.vehicle.state.pos_in_ned;
                samples.push([p.x.to_bits(), p.y.to_bits(), p.z.to_bits()]);
            }
        });
        samples
    };
    let a = trajectory(11);
    assert_eq!(a, trajectory(11));
    assert_ne!(a, trajectory(12));
}

#[test]
fn a_vehicle_with_its_own_system_id_answers_only_to_it() {
    // PX4 SITL instance 2 is system 3 (MAV_SYS_ID = instance + 1).
    let mut config = SimConfig::default();
    config.vehicle.params.insert("MAV_SYS_ID".into(), 3.0);
    let mut v = vehicle(&config);
    assert_eq!(v.autopilot.system_id(), 3);
    let mut log = Vec::new();
    run(&mut v, 2.5, &mut log, |_| {});
    let arm_system = |target_system: u8| {
        MavMessage::COMMAND_LONG(COMMAND_LONG_DATA { command: MavCmd::MAV_CMD_COMPONENT_ARM_DISARM, param1: 1.0, target_system, target_component: 1, ..Default::default() })
    };
    v.autopilot.handle_message(0, &script::GCS_HEADER, &arm_system(1));
    run(&mut v, 0.1, &mut log, |_| {});
    assert_eq!(last_ack(&log, MavCmd::MAV_CMD_COMPONENT_ARM_DISARM), None, "a command for system 1 is not for system 3");
    assert!(!v.autopilot.armed);
    v.autopilot.handle_message(0, &script::GCS_HEADER, &arm_system(3));
    run(&mut v, 0.1, &mut log, |_| {});
    assert_eq!(last_ack(&log, MavCmd::MAV_CMD_COMPONENT_ARM_DISARM), Some(MavResult::MAV_RESULT_ACCEPTED));
    assert!(v.autopilot.armed);
}

/// The GPS fix goes in offboard flight: the telemetry says so at once; after
/// EKF2_NOAID_TOUT (5 s) the failsafe descends level and the wind carries the vehicle
/// off; with the fix back it returns to offboard.
#[test]
fn a_lost_gps_fix_descends_after_the_no_aid_timeout_and_the_wind_carries_it() {
    let mut v = vehicle(&windy(3.0));
    let mut log = Vec::new();
    let stream = |v: &mut BuiltinVehicle| {
        if v.time_us() % 50_000 == 0 {
            script::velocity_body(&mut v.autopilot, 0.0, 0.0, 0.0, 0.0);
        }
    };
    run(&mut v, 2.5, &mut log, |_| {});
    script::arm_and_take_off(&mut v.autopilot, 8.0);
    run(&mut v, 12.0, &mut log, stream);
    script::set_mode(&mut v.autopilot, FlightMode::Offboard);
    run(&mut v, 3.0, &mut log, stream);
    assert_eq!(v.autopilot.mode, FlightMode::Offboard);
    let gps_fix = |v: &BuiltinVehicle| match v.autopilot.build_message(rig::vehicle::telemetry::GPS_RAW_INT) {
        Some(MavMessage::GPS_RAW_INT(g)) => (g.fix_type, g.satellites_visible),
        other => panic!("{other:?}"),
    };
    assert_eq!(gps_fix(&v), (GpsFixType::GPS_FIX_TYPE_3D_FIX, 12));

    v.autopilot.set_gps_lost(true);
    let (alt_at_loss, east_at_loss) = (altitude(&v), v.world.vehicle.state.pos_in_ned.y);
    assert_eq!(gps_fix(&v), (GpsFixType::GPS_FIX_TYPE_NO_FIX, 0));
    let health = match v.autopilot.build_message(rig::vehicle::telemetry::SYS_STATUS) {
        Some(MavMessage::SYS_STATUS(s)) => s.onboard_control_sensors_health,
        other => panic!("{other:?}"),
    };
    assert!(!health.contains(MavSysStatusSensor::MAV_SYS_STATUS_SENSOR_GPS));
    run(&mut v, 4.9, &mut log, stream);
    assert_eq!(v.autopilot.mode, FlightMode::Offboard, "dead-reckoning for EKF2_NOAID_TOUT");
    run(&mut v, 0.2, &mut log, stream);
    assert_eq!(v.autopilot.mode, FlightMode::Descend);
    // Long texts come in 50-byte chunks: joined, as a ground station shows them.
    let said = |log: &[MavMessage], text: &str| {
        let all: String = log.iter().filter_map(|m| if let MavMessage::STATUSTEXT(s) = m { Some(String::from_utf8_lossy(&s.text[..]).trim_end_matches('\0').to_string()) } else { None }).collect();
        all.contains(text)
    };
    assert!(said(&log, "GNSS data fusion stopped") && said(&log, "switching to Descend"));
    script::set_mode(&mut v.autopilot, FlightMode::Offboard);
    assert_eq!(last_ack(&log_after(&mut v, &mut log), MavCmd::MAV_CMD_DO_SET_MODE), Some(MavResult::MAV_RESULT_TEMPORARILY_REJECTED));
    run(&mut v, 4.0, &mut log, stream);
    assert!(altitude(&v) < alt_at_loss - 1.5, "descends: {} m from {alt_at_loss} m", altitude(&v));
    let drift = v.world.vehicle.state.pos_in_ned.y - east_at_loss;
    assert!(drift > 1.0, "the wind from the west carried it only {drift} m east");

    v.autopilot.set_gps_lost(false);
    run(&mut v, 0.1, &mut log, stream);
    assert_eq!(v.autopilot.mode, FlightMode::Offboard, "back to the mode the failsafe took over from");
    assert!(said(&log, "Failsafe cleared"));
}

/// A motor that loses its thrust: at half thrust the vehicle still holds its height,
/// with the others working harder; dead, it falls.
#[test]
fn a_motor_losing_thrust_is_flown_around_until_it_dies() {
    let mut v = vehicle(&SimConfig::default());
    let mut log = Vec::new();
    run(&mut v, 2.5, &mut log, |_| {});
    script::arm_and_take_off(&mut v.autopilot, 10.0);
    run(&mut v, 15.0, &mut log, |_| {});
    v.world.vehicle.rotor_health[0] = 0.7;
    run(&mut v, 5.0, &mut log, |_| {});
    assert!((altitude(&v) - 10.0).abs() < 1.0, "holds at 70%: {} m", altitude(&v));
    // The same thrust from each (the torques balance), so motor 1 is driven harder.
    let commands = v.autopilot.motors();
    assert!(commands[0] > commands[2] * 1.2, "motor 1 is not driven harder than its neighbour: {commands:?}");
    v.world.vehicle.rotor_health[0] = 0.0;
    run(&mut v, 3.0, &mut log, |_| {});
    assert!(altitude(&v) < 5.0 || v.world.contact.crash.is_some(), "a quad with a dead motor falls: {} m", altitude(&v));
}

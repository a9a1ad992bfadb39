//! Commands a ground station would send, fed straight to the flight stack (no sockets):
//! for the bench and for tests that drive the vehicle in simulated time.

#![allow(deprecated)] // MAV_FRAME_BODY_NED is what PX4 and the paper use.

use mavlink::dialects::common::*;
use mavlink::MavHeader;

use super::autopilot::{Autopilot, LinkId};
use super::modes::FlightMode;

/// The header of a ground station (sysid 255, compid 190, as QGroundControl).
pub const GCS_HEADER: MavHeader = MavHeader { system_id: 255, component_id: 190, sequence: 0 };

pub fn command(autopilot: &mut Autopilot, link: LinkId, command: MavCmd, params: [f32; 7]) {
    let data = COMMAND_LONG_DATA {
        param1: params[0],
        param2: params[1],
        param3: params[2],
        param4: params[3],
        param5: params[4],
        param6: params[5],
        param7: params[6],
        command,
        target_system: autopilot.system_id(),
        target_component: 1,
        confirmation: 0,
    };
    autopilot.handle_message(link, &GCS_HEADER, &MavMessage::COMMAND_LONG(data));
}

pub fn arm(autopilot: &mut Autopilot) {
    command(autopilot, 0, MavCmd::MAV_CMD_COMPONENT_ARM_DISARM, [1.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0]);
}

pub fn set_mode(autopilot: &mut Autopilot, mode: FlightMode) {
    let (main, sub) = mode.main_sub();
    command(autopilot, 0, MavCmd::MAV_CMD_DO_SET_MODE, [1.0, main as f32, sub as f32, 0.0, 0.0, 0.0, 0.0]);
}

/// Arms and commands a take-off to `altitude_m` above home.
pub fn arm_and_take_off(autopilot: &mut Autopilot, altitude_m: f32) {
    arm(autopilot);
    let amsl = autopilot.geo_origin.alt_amsl_m as f32 + altitude_m;
    command(autopilot, 0, MavCmd::MAV_CMD_NAV_TAKEOFF, [0.0, 0.0, 0.0, f32::NAN, f32::NAN, f32::NAN, amsl]);
}

/// A velocity setpoint in MAV_FRAME_BODY_NED (forward, right, down) with a yaw rate.
pub fn velocity_body(autopilot: &mut Autopilot, forward: f32, right: f32, down: f32, yaw_rate: f32) {
    let mut data = SET_POSITION_TARGET_LOCAL_NED_DATA::DEFAULT;
    data.coordinate_frame = MavFrame::MAV_FRAME_BODY_NED;
    // Velocity and yaw rate used; position, acceleration and yaw ignored.
    data.type_mask = PositionTargetTypemask::from_bits_truncate(0b0000_0101_1100_0111);
    data.vx = forward;
    data.vy = right;
    data.vz = down;
    data.yaw_rate = yaw_rate;
    data.target_system = autopilot.system_id();
    data.target_component = 1;
    autopilot.handle_message(0, &GCS_HEADER, &MavMessage::SET_POSITION_TARGET_LOCAL_NED(data));
}

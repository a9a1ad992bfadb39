//! MAVLink frames for fuzzing: mostly whole frames with their CRC right (so decoding
//! succeeds and the flight stack or the simulator sees the message), carrying typed
//! messages with hostile field values or random payloads; some damaged ones.
// Old commands and messages are still sent by old ground stations.
#![allow(deprecated)]

use mavlink::dialects::common::*;
use mavlink::{MavlinkVersion, Message};
use rand::Rng;
use rand_chacha::ChaCha8Rng;

use super::{interesting_f32, interesting_u64};

/// A MAVLink 2 frame around `payload`, CRC computed; `signed` adds a (random)
/// signature block.
pub fn frame_v2(rng: &mut ChaCha8Rng, system_id: u8, component_id: u8, message_id: u32, payload: &[u8], signed: bool) -> Vec<u8> {
    let payload = &payload[..payload.len().min(255)];
    let mut f = vec![mavlink::MAV_STX_V2, payload.len() as u8, u8::from(signed), 0, rng.random(), system_id, component_id];
    f.extend_from_slice(&message_id.to_le_bytes()[..3]);
    f.extend_from_slice(payload);
    let crc = mavlink::calculate_crc(&f[1..], MavMessage::extra_crc(message_id));
    f.extend_from_slice(&crc.to_le_bytes());
    if signed {
        f.extend((0..13).map(|_| rng.random::<u8>()));
    }
    f
}

/// A MAVLink 1 frame (message ids up to 255 only).
pub fn frame_v1(rng: &mut ChaCha8Rng, system_id: u8, component_id: u8, message_id: u8, payload: &[u8]) -> Vec<u8> {
    let payload = &payload[..payload.len().min(255)];
    let mut f = vec![mavlink::MAV_STX, payload.len() as u8, rng.random(), system_id, component_id, message_id];
    f.extend_from_slice(payload);
    let crc = mavlink::calculate_crc(&f[1..], MavMessage::extra_crc(message_id as u32));
    f.extend_from_slice(&crc.to_le_bytes());
    f
}

fn payload_of(message: &MavMessage) -> Vec<u8> {
    let mut buf = [0u8; 280];
    let n = message.ser(MavlinkVersion::V2, &mut buf);
    buf[..n].to_vec()
}

/// Commands the flight stack and the simulator act on, and their neighbours.
const COMMANDS: &[MavCmd] = &[
    MavCmd::MAV_CMD_COMPONENT_ARM_DISARM,
    MavCmd::MAV_CMD_NAV_TAKEOFF,
    MavCmd::MAV_CMD_NAV_LAND,
    MavCmd::MAV_CMD_NAV_RETURN_TO_LAUNCH,
    MavCmd::MAV_CMD_DO_SET_MODE,
    MavCmd::MAV_CMD_SET_MESSAGE_INTERVAL,
    MavCmd::MAV_CMD_GET_MESSAGE_INTERVAL,
    MavCmd::MAV_CMD_REQUEST_MESSAGE,
    MavCmd::MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES,
    MavCmd::MAV_CMD_NAV_LOITER_UNLIM,
    MavCmd::MAV_CMD_DO_REPOSITION,
    MavCmd::MAV_CMD_DO_CHANGE_SPEED,
    MavCmd::MAV_CMD_PREFLIGHT_CALIBRATION,
];

/// Message ids the project's code looks at (from vehicle::telemetry's streamable set
/// and the simulator API), for requests and intervals.
const MESSAGE_IDS: &[u32] = &[0, 1, 2, 24, 30, 31, 32, 33, 74, 105, 115, 141, 147, 148, 242, 245, 331, 107, 113, 93, 999_999];

fn target_ids(rng: &mut ChaCha8Rng) -> (u8, u8) {
    match rng.random_range(0..6) {
        0 => (rng.random(), rng.random()),
        1 => (0, 0),
        2 => (1, 0),
        _ => (1, 1),
    }
}

fn param(rng: &mut ChaCha8Rng) -> f32 {
    match rng.random_range(0..6) {
        0 => MESSAGE_IDS[rng.random_range(0..MESSAGE_IDS.len())] as f32,
        // PX4 custom modes: main mode in byte 2, sub mode in byte 3.
        1 => rng.random_range(0..16) as f32,
        2 => ((rng.random_range(0..12u32) << 16) | (rng.random_range(0..12u32) << 24)) as f32,
        3 => 21196.0,
        _ => interesting_f32(rng),
    }
}

fn command(rng: &mut ChaCha8Rng) -> MavCmd {
    COMMANDS[rng.random_range(0..COMMANDS.len())]
}

fn param_id(rng: &mut ChaCha8Rng, names: &[String]) -> [u8; 16] {
    let mut id = [0u8; 16];
    match rng.random_range(0..4) {
        0 => id.iter_mut().for_each(|b| *b = rng.random()),
        1 => {}
        _ if !names.is_empty() => {
            let name = names[rng.random_range(0..names.len())].as_bytes();
            let n = name.len().min(16);
            id[..n].copy_from_slice(&name[..n]);
        }
        _ => {}
    }
    id
}

/// A typed message the project's code handles, with hostile fields.
pub fn typed_message(rng: &mut ChaCha8Rng, param_names: &[String]) -> MavMessage {
    let (target_system, target_component) = target_ids(rng);
    match rng.random_range(0..16) {
        0..=3 => MavMessage::COMMAND_LONG(COMMAND_LONG_DATA {
            param1: param(rng),
            param2: param(rng),
            param3: param(rng),
            param4: param(rng),
            param5: param(rng),
            param6: param(rng),
            param7: param(rng),
            command: command(rng),
            target_system,
            target_component,
            confirmation: rng.random(),
        }),
        4 => MavMessage::COMMAND_INT(COMMAND_INT_DATA {
            param1: param(rng),
            param2: param(rng),
            param3: param(rng),
            param4: param(rng),
            x: rng.random(),
            y: rng.random(),
            z: param(rng),
            command: command(rng),
            target_system,
            target_component,
            ..Default::default()
        }),
        5..=8 => {
            let mut sp = SET_POSITION_TARGET_LOCAL_NED_DATA {
                time_boot_ms: rng.random(),
                x: interesting_f32(rng),
                y: interesting_f32(rng),
                z: interesting_f32(rng),
                vx: interesting_f32(rng),
                vy: interesting_f32(rng),
                vz: interesting_f32(rng),
                afx: interesting_f32(rng),
                afy: interesting_f32(rng),
                afz: interesting_f32(rng),
                yaw: interesting_f32(rng),
                yaw_rate: interesting_f32(rng),
                type_mask: PositionTargetTypemask::from_bits_truncate(rng.random()),
                target_system,
                target_component,
                coordinate_frame: [MavFrame::MAV_FRAME_LOCAL_NED, MavFrame::MAV_FRAME_LOCAL_OFFSET_NED, MavFrame::MAV_FRAME_BODY_NED, MavFrame::MAV_FRAME_BODY_OFFSET_NED, MavFrame::MAV_FRAME_GLOBAL, MavFrame::MAV_FRAME_LOCAL_FRD][rng.random_range(0..6)],
            };
            if rng.random_bool(0.5) {
                // Mostly sane values, so the offboard rules run.
                (sp.x, sp.y, sp.z) = (rng.random_range(-20.0..20.0), rng.random_range(-20.0..20.0), rng.random_range(-10.0..0.5));
                (sp.vx, sp.vy, sp.vz) = (rng.random_range(-5.0..5.0), rng.random_range(-5.0..5.0), rng.random_range(-2.0..2.0));
            }
            MavMessage::SET_POSITION_TARGET_LOCAL_NED(sp)
        }
        9 => MavMessage::PARAM_SET(PARAM_SET_DATA {
            param_value: interesting_f32(rng),
            target_system,
            target_component,
            param_id: param_id(rng, param_names).into(),
            param_type: [MavParamType::MAV_PARAM_TYPE_INT32, MavParamType::MAV_PARAM_TYPE_REAL32, MavParamType::MAV_PARAM_TYPE_UINT8, MavParamType::MAV_PARAM_TYPE_INT8, MavParamType::MAV_PARAM_TYPE_REAL64][rng.random_range(0..5)],
        }),
        10 => MavMessage::PARAM_REQUEST_READ(PARAM_REQUEST_READ_DATA {
            param_index: [-1, 0, 1, i16::MAX, i16::MIN, rng.random()][rng.random_range(0..6)],
            target_system,
            target_component,
            param_id: param_id(rng, param_names).into(),
        }),
        11 => MavMessage::PARAM_REQUEST_LIST(PARAM_REQUEST_LIST_DATA { target_system, target_component }),
        12 => MavMessage::TIMESYNC(TIMESYNC_DATA { tc1: [0, 1, -1, i64::MAX, i64::MIN][rng.random_range(0..5)], ts1: rng.random(), ..Default::default() }),
        13 => MavMessage::LANDING_TARGET(LANDING_TARGET_DATA {
            time_usec: interesting_u64(rng),
            x: interesting_f32(rng),
            y: interesting_f32(rng),
            frame: if rng.random_bool(0.8) { MavFrame::MAV_FRAME_LOCAL_NED } else { MavFrame::MAV_FRAME_BODY_FRD },
            ..Default::default()
        }),
        14 => MavMessage::HEARTBEAT(HEARTBEAT_DATA { custom_mode: rng.random(), mavtype: MavType::MAV_TYPE_GCS, autopilot: MavAutopilot::MAV_AUTOPILOT_INVALID, base_mode: MavModeFlag::from_bits_truncate(rng.random()), system_status: MavState::MAV_STATE_ACTIVE, mavlink_version: 3 }),
        _ => MavMessage::SET_MODE(SET_MODE_DATA { custom_mode: rng.random(), target_system, base_mode: MavModeFlag::from_bits_truncate(rng.random()) }),
    }
}

/// One frame, from well-formed to damaged.
pub fn frame(rng: &mut ChaCha8Rng, message: &MavMessage) -> Vec<u8> {
    let (system_id, component_id) = if rng.random_bool(0.8) { (255, 190) } else { (rng.random(), rng.random()) };
    let id = message.message_id();
    let mut payload = payload_of(message);
    match rng.random_range(0..20) {
        // Random payload bytes under a valid CRC (the dialect may refuse an enum value).
        0..=2 => {
            let rounds = rng.random_range(1..6);
            super::mutate_bytes(rng, &mut payload, rounds);
            frame_v2(rng, system_id, component_id, id, &payload, false)
        }
        // A command number the dialect does not know.
        3 if matches!(message, MavMessage::COMMAND_LONG(_)) => {
            payload.resize(payload.len().max(30), 0);
            payload[28..30].copy_from_slice(&rng.random::<u16>().to_le_bytes());
            frame_v2(rng, system_id, component_id, id, &payload, false)
        }
        4 => frame_v2(rng, system_id, component_id, id, &payload, true),
        5 if id <= 255 => frame_v1(rng, system_id, component_id, id as u8, &payload),
        // Any message of the dialect, its payload random.
        6 => {
            let ids = MavMessage::all_ids();
            let id = ids[rng.random_range(0..ids.len())];
            let len = rng.random_range(0..=255);
            let payload: Vec<u8> = (0..len).map(|_| rng.random()).collect();
            frame_v2(rng, system_id, component_id, id, &payload, false)
        }
        // Damaged: CRC wrong, cut short, or a length that lies.
        7 => {
            let mut f = frame_v2(rng, system_id, component_id, id, &payload, false);
            let rounds = rng.random_range(1..4);
            super::mutate_bytes(rng, &mut f, rounds);
            f
        }
        _ => frame_v2(rng, system_id, component_id, id, &payload, false),
    }
}

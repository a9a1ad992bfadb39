//! Faults as data: a scenario's `[[faults]]` entries (what, where, when), checked
//! before anything runs, scheduled on simulated time or by a trigger, and applied at
//! one place each: link faults in the router (`link`), camera faults at the frame's
//! delivery (`camera`), sensor and vehicle faults in the backend (`vehicle`: the rig's
//! sensor models, the built-in's GPS, the world's motors, PX4's own injection). Every fault draws from its own random stream, derived from
//! the run's seed and the fault's index, so that adding a fault never shifts the
//! draws of another and the same seed gives the same faults. Nothing here does I/O.

pub mod camera;
pub mod link;
pub mod vehicle;

use std::path::Path;

use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use crate::error::{Error, Result};
use crate::record::topics::Party;

/// One `[[faults]]` entry of a scenario.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, schemars::JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct FaultSpec {
    pub kind: FaultKind,
    /// What it acts on: a MAVLink leg's direction (`agent->vehicle`, `vehicle->agent`,
    /// `vehicle->gcs`, `gcs->vehicle`, `agent->gcs`, `gcs->agent`, or both directions
    /// as `agent<->vehicle`...; `vehicle` is PX4 on the px4-sitl and pixhawk
    /// backends), `camera`, or for sensor and vehicle faults the part: `gps`, `mag`,
    /// `baro`, `imu`, `motor`, `px4` (PX4's own failure injection).
    pub target: String,
    /// Simulated seconds from the start (with a trigger: from the trigger) at which
    /// the fault starts; default 0.
    #[serde(default)]
    #[schemars(range(min = 0, max = 3600))]
    pub at_s: Option<f64>,
    /// How long it lasts; default: to the end of the run.
    #[serde(default)]
    #[schemars(range(min = 0, max = 3600))]
    pub duration_s: Option<f64>,
    /// Start on an event of the flight instead of at a time.
    #[serde(default)]
    pub trigger: Option<Trigger>,
    #[serde(default)]
    pub params: FaultParams,
}

/// The kinds of fault.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, schemars::JsonSchema)]
#[serde(rename_all = "snake_case")]
pub enum FaultKind {
    /// Each message lost with `probability`.
    Loss,
    /// Nothing gets through while it lasts.
    Outage,
    /// Each message delivered `latency_ms` later, plus up to `jitter_ms` (in order).
    Latency,
    /// Each message, with `probability`, held back `delay_ms` so that later ones
    /// overtake it.
    Reorder,
    /// Each message, with `probability`, delivered twice.
    Duplicate,
    /// Each message, with `probability`, gets one bit of its payload or checksum
    /// flipped: the receiver's MAVLink CRC refuses it (counted as dropped).
    Corrupt,
    /// At most `bytes_per_s` through a queue of `queue_bytes` (a telemetry radio:
    /// 57600 baud is 5760 bytes/s); a message that does not fit is dropped.
    Bandwidth,
    /// Each frame, with `probability`, dropped (an image-less tick goes instead),
    /// `burst_frames` in a row.
    CameraDrop,
    /// The same image again, with fresh timestamps.
    CameraFreeze,
    /// Black frames.
    CameraBlackout,
    /// An exposure spike: every pixel times `gain`.
    CameraGlare,
    /// A dark patch on the lens: a square of `size` (share of the image's width)
    /// centred at (`x`, `y`) (shares of width and height).
    CameraOcclusion,
    /// Frames delivered `latency_ms` later in simulated time.
    CameraLatency,
    /// The camera dies: the frame stream closes (for good).
    CameraDeath,
    /// The GPS has no fix (GPS_FIX_TYPE_NO_FIX, no satellites). On the built-in vehicle its
    /// flight stack reacts as PX4's failsafe does; on px4-sitl and pixhawk the rig's
    /// GPS model sends it to PX4.
    GpsLoss,
    /// The fix jumps by `north_m`, `east_m`, `down_m` (and back at the end).
    GpsGlitch,
    /// A poor fix: `eph_m` of scatter (and reported), `satellites` (default 5).
    GpsDegraded,
    /// `gauss` added to the magnetometer, along the body's `bearing_deg` (0 forward,
    /// 90 right; default 90).
    MagInterference,
    /// The barometer's height drifts at `rate_mps`.
    BaroDrift,
    /// The barometer repeats its last reading.
    BaroFreeze,
    /// A step in the IMU's bias: `accel_x_mps2`... and `gyro_x_rads`... (body FRD).
    ImuBias,
    /// Motor `motor` (PX4's numbering, 1 to 4) gives only `thrust` (a share, 0: dead)
    /// of its thrust.
    MotorFailure,
    /// PX4's own MAV_CMD_INJECT_FAILURE (px4-sitl; PX4's SYS_FAILURE_EN is set for
    /// the run): `unit` (FAILURE_UNIT without its prefix, e.g. SENSOR_GPS), `failure`
    /// (FAILURE_TYPE, e.g. OFF), `instance` (0: all). At its end, FAILURE_TYPE_OK.
    Px4Failure,
}

/// What a fault that is not a link's acts on.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Part {
    Camera,
    Gps,
    Mag,
    Baro,
    Imu,
    Motor,
    Px4,
}

impl Part {
    pub const ALL: [Part; 7] = [Part::Camera, Part::Gps, Part::Mag, Part::Baro, Part::Imu, Part::Motor, Part::Px4];

    pub fn name(self) -> &'static str {
        match self {
            Part::Camera => "camera",
            Part::Gps => "gps",
            Part::Mag => "mag",
            Part::Baro => "baro",
            Part::Imu => "imu",
            Part::Motor => "motor",
            Part::Px4 => "px4",
        }
    }

    /// The backends on which a fault of `kind` on this part can be injected, and how
    /// to say why not.
    fn backends(self, kind: FaultKind) -> (&'static [&'static str], &'static str) {
        match (self, kind) {
            (Part::Camera, _) => (&["builtin", "px4-sitl", "pixhawk", "attach"], ""),
            (Part::Gps, FaultKind::GpsLoss) => (&["builtin", "px4-sitl", "pixhawk"], "the built-in flight stack's GPS or the rig's GPS model (an attached vehicle's sensors are its own)"),
            (Part::Motor, _) => (&["builtin", "px4-sitl", "pixhawk"], "the rig's physics (an attached vehicle flies in its own)"),
            (Part::Px4, _) => (&["px4-sitl"], "PX4 SITL started by the rig, which sets SYS_FAILURE_EN"),
            _ => (&["px4-sitl", "pixhawk"], "the rig's sensor models, which only PX4 flies on (the built-in flight stack flies on the truth)"),
        }
    }
}

impl FaultKind {
    pub fn name(self) -> String {
        serde_json::to_value(self).ok().and_then(|v| v.as_str().map(str::to_string)).unwrap_or_default()
    }

    pub fn is_camera(self) -> bool {
        self.part() == Some(Part::Camera)
    }

    /// What it acts on, unless it acts on a MAVLink leg.
    pub fn part(self) -> Option<Part> {
        use FaultKind as K;
        Some(match self {
            K::Loss | K::Outage | K::Latency | K::Reorder | K::Duplicate | K::Corrupt | K::Bandwidth => return None,
            K::CameraDrop | K::CameraFreeze | K::CameraBlackout | K::CameraGlare | K::CameraOcclusion | K::CameraLatency | K::CameraDeath => Part::Camera,
            K::GpsLoss | K::GpsGlitch | K::GpsDegraded => Part::Gps,
            K::MagInterference => Part::Mag,
            K::BaroDrift | K::BaroFreeze => Part::Baro,
            K::ImuBias => Part::Imu,
            K::MotorFailure => Part::Motor,
            K::Px4Failure => Part::Px4,
        })
    }

    /// Parameters of which at least one must be given.
    fn one_of(self) -> &'static [&'static str] {
        match self {
            FaultKind::GpsGlitch => &["north_m", "east_m", "down_m"],
            FaultKind::ImuBias => &["accel_x_mps2", "accel_y_mps2", "accel_z_mps2", "gyro_x_rads", "gyro_y_rads", "gyro_z_rads"],
            _ => &[],
        }
    }

    /// The parameters this kind takes: (name, required).
    fn params(self) -> &'static [(&'static str, bool)] {
        match self {
            FaultKind::Loss | FaultKind::Duplicate | FaultKind::Corrupt => &[("probability", true)],
            FaultKind::Outage | FaultKind::CameraFreeze | FaultKind::CameraBlackout | FaultKind::CameraDeath | FaultKind::GpsLoss | FaultKind::BaroFreeze => &[],
            FaultKind::Latency => &[("latency_ms", true), ("jitter_ms", false)],
            FaultKind::Reorder => &[("probability", true), ("delay_ms", true)],
            FaultKind::Bandwidth => &[("bytes_per_s", true), ("queue_bytes", true)],
            FaultKind::CameraDrop => &[("probability", true), ("burst_frames", false)],
            FaultKind::CameraGlare => &[("gain", true)],
            FaultKind::CameraOcclusion => &[("size", true), ("x", false), ("y", false)],
            FaultKind::CameraLatency => &[("latency_ms", true)],
            FaultKind::GpsGlitch => &[("north_m", false), ("east_m", false), ("down_m", false)],
            FaultKind::GpsDegraded => &[("eph_m", true), ("satellites", false)],
            FaultKind::MagInterference => &[("gauss", true), ("bearing_deg", false)],
            FaultKind::BaroDrift => &[("rate_mps", true)],
            FaultKind::ImuBias => &[("accel_x_mps2", false), ("accel_y_mps2", false), ("accel_z_mps2", false), ("gyro_x_rads", false), ("gyro_y_rads", false), ("gyro_z_rads", false)],
            FaultKind::MotorFailure => &[("motor", true), ("thrust", false)],
            FaultKind::Px4Failure => &[("unit", true), ("failure", true), ("instance", false)],
        }
    }
}

/// A fault's parameters; which ones a kind takes is checked when the scenario is read.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize, schemars::JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct FaultParams {
    /// 0 to 1.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    #[schemars(range(min = 0, max = 1))]
    pub probability: Option<f64>,
    /// Milliseconds of simulated time.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    #[schemars(range(min = 0, max = 60000))]
    pub latency_ms: Option<f64>,
    /// Up to this many milliseconds more, drawn for each message.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    #[schemars(range(min = 0, max = 60000))]
    pub jitter_ms: Option<f64>,
    /// How long a reordered message is held back, milliseconds.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    #[schemars(range(min = 0, max = 60000))]
    pub delay_ms: Option<f64>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub bytes_per_s: Option<f64>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub queue_bytes: Option<u64>,
    /// Frames dropped in a row once a drop starts (default 1).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub burst_frames: Option<u32>,
    /// Brightness factor of a glare.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub gain: Option<f64>,
    /// Side of an occluding patch, a share of the image's width.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub size: Option<f64>,
    /// Centre of an occluding patch, shares of the width and height (default 0.5).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub x: Option<f64>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub y: Option<f64>,
    /// A GPS glitch's jump, metres.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub north_m: Option<f64>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub east_m: Option<f64>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub down_m: Option<f64>,
    /// A degraded fix's horizontal error, metres (1 sigma).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub eph_m: Option<f64>,
    /// A degraded fix's satellites (default 5).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub satellites: Option<u8>,
    /// Magnetic interference's strength, gauss (the Earth's field is about 0.5).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub gauss: Option<f64>,
    /// Its direction in the body, degrees from forward towards the right (default 90).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub bearing_deg: Option<f64>,
    /// A barometer's drift, metres of height per second.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub rate_mps: Option<f64>,
    /// An IMU bias step, per body axis.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub accel_x_mps2: Option<f64>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub accel_y_mps2: Option<f64>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub accel_z_mps2: Option<f64>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub gyro_x_rads: Option<f64>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub gyro_y_rads: Option<f64>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub gyro_z_rads: Option<f64>,
    /// The motor that fails, PX4's numbering 1 to 4 (quad X: front right, rear left,
    /// front left, rear right).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub motor: Option<u8>,
    /// The share of its thrust a failing motor still gives (default 0: dead).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub thrust: Option<f64>,
    /// PX4's failure injection: the unit (FAILURE_UNIT_ without the prefix).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub unit: Option<String>,
    /// The failure (FAILURE_TYPE_ without the prefix).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub failure: Option<String>,
    /// The unit's instance (default 0: all).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub instance: Option<u8>,
}

impl FaultParams {
    fn get(&self, name: &str) -> Option<f64> {
        match name {
            "probability" => self.probability,
            "latency_ms" => self.latency_ms,
            "jitter_ms" => self.jitter_ms,
            "delay_ms" => self.delay_ms,
            "bytes_per_s" => self.bytes_per_s,
            "queue_bytes" => self.queue_bytes.map(|b| b as f64),
            "burst_frames" => self.burst_frames.map(f64::from),
            "gain" => self.gain,
            "size" => self.size,
            "x" => self.x,
            "y" => self.y,
            "north_m" => self.north_m,
            "east_m" => self.east_m,
            "down_m" => self.down_m,
            "eph_m" => self.eph_m,
            "satellites" => self.satellites.map(f64::from),
            "gauss" => self.gauss,
            "bearing_deg" => self.bearing_deg,
            "rate_mps" => self.rate_mps,
            "accel_x_mps2" => self.accel_x_mps2,
            "accel_y_mps2" => self.accel_y_mps2,
            "accel_z_mps2" => self.accel_z_mps2,
            "gyro_x_rads" => self.gyro_x_rads,
            "gyro_y_rads" => self.gyro_y_rads,
            "gyro_z_rads" => self.gyro_z_rads,
            "motor" => self.motor.map(f64::from),
            "thrust" => self.thrust,
            "instance" => self.instance.map(f64::from),
            // Names are checked by `check_name`; a number stands for "given".
            "unit" => self.unit.as_ref().map(|_| 0.0),
            "failure" => self.failure.as_ref().map(|_| 0.0),
            _ => None,
        }
    }

    const NAMES: [&'static str; 30] = [
        "probability", "latency_ms", "jitter_ms", "delay_ms", "bytes_per_s", "queue_bytes", "burst_frames", "gain", "size", "x", "y", "north_m", "east_m", "down_m", "eph_m", "satellites", "gauss", "bearing_deg", "rate_mps", "accel_x_mps2", "accel_y_mps2", "accel_z_mps2", "gyro_x_rads", "gyro_y_rads", "gyro_z_rads", "motor", "thrust", "instance", "unit", "failure",
    ];

    /// What a value of `name` must be, and whether `v` is one.
    fn check(name: &str, v: f64) -> std::result::Result<(), &'static str> {
        let ok = match name {
            "probability" | "x" | "y" => (0.0..=1.0).contains(&v),
            "latency_ms" | "jitter_ms" | "delay_ms" => (0.0..=60_000.0).contains(&v),
            "bytes_per_s" => v > 0.0 && v <= 1e9,
            "queue_bytes" => (280.0..=1e9).contains(&v),
            "burst_frames" => (1.0..=100_000.0).contains(&v),
            "gain" => v > 0.0 && v <= 100.0,
            "size" => v > 0.0 && v <= 1.0,
            "north_m" | "east_m" | "down_m" => v.abs() <= 10_000.0,
            "eph_m" => (0.5..=1000.0).contains(&v),
            "satellites" => (0.0..=40.0).contains(&v),
            "gauss" => v > 0.0 && v <= 10.0,
            "bearing_deg" => (-360.0..=360.0).contains(&v),
            "rate_mps" => v != 0.0 && v.abs() <= 100.0,
            "accel_x_mps2" | "accel_y_mps2" | "accel_z_mps2" => v.abs() <= 50.0,
            "gyro_x_rads" | "gyro_y_rads" | "gyro_z_rads" => v.abs() <= 10.0,
            "motor" => (1.0..=4.0).contains(&v),
            "thrust" => (0.0..1.0).contains(&v),
            "instance" => (0.0..=8.0).contains(&v),
            "unit" | "failure" => true,
            _ => false,
        };
        if ok {
            return Ok(());
        }
        Err(match name {
            "probability" => "a probability from 0 to 1",
            "x" | "y" => "a share of the image from 0 to 1",
            "latency_ms" | "jitter_ms" | "delay_ms" => "milliseconds from 0 to 60000",
            "bytes_per_s" => "bytes per second above 0 (57600 baud is 5760)",
            "queue_bytes" => "bytes from 280 (one MAVLink 2 frame) up",
            "burst_frames" => "frames, 1 or more",
            "gain" => "a brightness factor above 0, at most 100",
            "size" => "a share of the image's width above 0, at most 1",
            "north_m" | "east_m" | "down_m" => "metres, at most 10000 either way",
            "eph_m" => "metres from 0.5 to 1000",
            "satellites" => "satellites, 0 to 40",
            "gauss" => "gauss above 0, at most 10 (the Earth's field is about 0.5)",
            "bearing_deg" => "degrees from -360 to 360",
            "rate_mps" => "metres per second, not 0, at most 100 either way",
            "accel_x_mps2" | "accel_y_mps2" | "accel_z_mps2" => "m/s^2, at most 50 either way",
            "gyro_x_rads" | "gyro_y_rads" | "gyro_z_rads" => "rad/s, at most 10 either way",
            "motor" => "a motor, 1 to 4 (PX4's numbering)",
            "thrust" => "the share of its thrust the motor still gives, from 0 (dead) to below 1",
            "instance" => "an instance, 0 (all) to 8",
            _ => "nothing",
        })
    }
}

/// A flight event that starts a fault (exactly one of these).
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize, schemars::JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct Trigger {
    /// The agent comes to this stage (vision_contract's telemetry names, e.g.
    /// `DESCEND`). Every trigger fires when its condition comes to hold, having not.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub agent_stage: Option<String>,
    /// The drone comes below this true height above the take-off ground, metres
    /// (from above: not while it waits on the ground).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub altitude_below_m: Option<f64>,
    /// The vehicle is armed (true) or disarmed (false).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub armed: Option<bool>,
    /// The pad's centre within this horizontal distance of the drone, metres.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub platform_within_m: Option<f64>,
}

impl Trigger {
    /// The trigger in words, for the record.
    pub fn describe(&self) -> String {
        if let Some(s) = &self.agent_stage {
            format!("the agent reached {s}")
        } else if let Some(h) = self.altitude_below_m {
            format!("the drone came below {h} m")
        } else if let Some(a) = self.armed {
            if a { "the vehicle armed".into() } else { "the vehicle disarmed".into() }
        } else if let Some(d) = self.platform_within_m {
            format!("the platform came within {d} m")
        } else {
            "never".into()
        }
    }

    fn holds(&self, c: &Conditions) -> bool {
        if let Some(s) = &self.agent_stage {
            c.agent_stage == Some(s.as_str())
        } else if let Some(h) = self.altitude_below_m {
            c.altitude_m < h
        } else if let Some(a) = self.armed {
            c.armed == a
        } else if let Some(d) = self.platform_within_m {
            c.platform_distance_m <= d
        } else {
            false
        }
    }
}

/// A direction of a MAVLink leg, by its two ends as the router names them.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum End {
    Agent,
    Vehicle,
    Gcs,
}

impl End {
    fn parse(text: &str) -> Option<Self> {
        match text.trim() {
            "agent" => Some(End::Agent),
            "vehicle" => Some(End::Vehicle),
            "gcs" => Some(End::Gcs),
            _ => None,
        }
    }

    /// The end as the record names it, the vehicle side speaking as `vehicle_party`.
    pub fn party(self, vehicle_party: Party) -> Party {
        match self {
            End::Agent => Party::Agent,
            End::Vehicle => vehicle_party,
            End::Gcs => Party::Gcs,
        }
    }
}

/// What a fault acts on.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Target {
    /// One or both directions of a leg: (from, to), and whether the way back too.
    Link { from: End, to: End, both: bool },
    /// The camera, a sensor, a motor or PX4.
    Part(Part),
}

impl Target {
    pub fn parse(text: &str) -> Option<Self> {
        if let Some(part) = Part::ALL.into_iter().find(|p| p.name() == text.trim()) {
            return Some(Target::Part(part));
        }
        let (from, to, both) = if let Some((a, b)) = text.split_once("<->") {
            (a, b, true)
        } else {
            let (a, b) = text.split_once("->")?;
            (a, b, false)
        };
        let (from, to) = (End::parse(from)?, End::parse(to)?);
        (from != to).then_some(Target::Link { from, to, both })
    }

    /// Whether the fault acts on messages from `from` to `to`.
    pub fn covers(self, from: End, to: End) -> bool {
        match self {
            Target::Link { from: f, to: t, both } => (f == from && t == to) || (both && f == to && t == from),
            Target::Part(_) => false,
        }
    }
}

/// The lines of entry `index` of `[[faults]]` (its sub-tables included), numbered
/// from 1.
fn entry_lines(text: &str, index: usize) -> impl Iterator<Item = (usize, &str)> {
    let mut entry: Option<usize> = None;
    let mut inside = false;
    text.lines().enumerate().filter_map(move |(i, line)| {
        let l = line.trim();
        if l.starts_with('[') {
            let name = l.trim_matches(|c| c == '[' || c == ']').trim();
            if l.starts_with("[[") && name == "faults" {
                entry = Some(entry.map_or(0, |e| e + 1));
                inside = entry == Some(index);
            } else if !name.starts_with("faults.") {
                inside = false;
            }
        }
        inside.then_some((i + 1, l))
    })
}

/// The line of entry `index` itself.
fn entry_line(text: &str, index: usize) -> Option<usize> {
    entry_lines(text, index).next().map(|(n, _)| n)
}

/// The line of `key` inside entry `index`.
fn key_line(text: &str, index: usize, key: &str) -> Option<usize> {
    entry_lines(text, index).find(|(_, l)| l.starts_with(&format!("{key} ")) || l.starts_with(&format!("{key}="))).map(|(n, _)| n)
}

/// PX4's FAILURE_UNIT and FAILURE_TYPE names (MAVLink's common dialect, without the
/// prefixes) and their values.
pub const PX4_FAILURE_UNITS: [(&str, u32); 15] = [
    ("SENSOR_GYRO", 0), ("SENSOR_ACCEL", 1), ("SENSOR_MAG", 2), ("SENSOR_BARO", 3), ("SENSOR_GPS", 4), ("SENSOR_OPTICAL_FLOW", 5), ("SENSOR_VIO", 6), ("SENSOR_DISTANCE_SENSOR", 7), ("SENSOR_AIRSPEED", 8),
    ("SYSTEM_BATTERY", 100), ("SYSTEM_MOTOR", 101), ("SYSTEM_SERVO", 102), ("SYSTEM_AVOIDANCE", 103), ("SYSTEM_RC_SIGNAL", 104), ("SYSTEM_MAVLINK_SIGNAL", 105),
];
pub const PX4_FAILURE_TYPES: [(&str, u32); 8] = [("OK", 0), ("OFF", 1), ("STUCK", 2), ("GARBAGE", 3), ("WRONG", 4), ("SLOW", 5), ("DELAYED", 6), ("INTERMITTENT", 7)];

/// Checks a scenario's faults against the backend that will fly them (its name, as
/// `Backend::name`): every field named by file, line and entry.
pub fn validate(faults: &[FaultSpec], duration_s: f64, backend: &str, text: &str, file: &Path) -> Result<()> {
    for (i, f) in faults.iter().enumerate() {
        let at = |key: &str, field: &str| {
            let name = format!("faults[{i}].{field}");
            // A field in a sub-table (`[faults.params]`) by its own name, else the
            // line of the key that holds it (`params = { ... }`).
            let last = field.rsplit('.').next().unwrap_or(field);
            let line = if last != key { key_line(text, i, last) } else { None };
            match line.or_else(|| key_line(text, i, key)).or_else(|| entry_line(text, i)) {
                Some(line) => format!("{name} (line {line})"),
                None => name,
            }
        };
        let bad = |key: &str, field: &str, expected: String| Err(Error::invalid(file, at(key, field), expected));
        check_entry(f, duration_s, backend, &bad)?;
    }
    Ok(())
}

/// Checks one fault entry (a `[[faults]]` entry, or a step's `fault`) against the
/// backend; `bad(key, field, expected)` says where, as its caller names the entry.
pub(crate) fn check_entry(f: &FaultSpec, duration_s: f64, backend: &str, bad: &dyn Fn(&str, &str, String) -> Result<()>) -> Result<()> {
    let target = Target::parse(&f.target);
    match (target, f.kind.part()) {
        (Some(Target::Link { .. }), None) => {}
        (Some(Target::Part(given)), Some(part)) if given == part => {}
        (_, Some(part)) => return bad("target", "target", format!("{} (a {} fault acts on the {})", part.name(), f.kind.name(), part.name())),
        (_, None) => return bad("target", "target", "a MAVLink leg's direction: agent->vehicle, vehicle->agent, agent<->vehicle, and the same with gcs".into()),
    }
    if let Some(part) = f.kind.part() {
        let (backends, through) = part.backends(f.kind);
        if !backends.contains(&backend) {
            return bad("kind", "kind", format!("a fault the {backend} backend can inject: a {} fault acts through {through}, so only on {}", f.kind.name(), backends.join(", ")));
        }
    }
    let time_ok = |v: f64| v.is_finite() && (0.0..=3600.0).contains(&v);
    if let Some(at_s) = f.at_s {
        if !time_ok(at_s) || (f.trigger.is_none() && at_s >= duration_s) {
            return bad("at_s", "at_s", format!("seconds from 0 to below the scenario's duration_s ({duration_s})"));
        }
    }
    if let Some(d) = f.duration_s {
        if !(time_ok(d) && d > 0.0) {
            return bad("duration_s", "duration_s", "seconds above 0, at most 3600 (or absent: to the end of the run)".into());
        }
        if f.kind == FaultKind::CameraDeath {
            return bad("duration_s", "duration_s", "nothing: a camera that died stays dead (leave duration_s out)".into());
        }
    }
    if let Some(t) = &f.trigger {
        let given = [t.agent_stage.is_some(), t.altitude_below_m.is_some(), t.armed.is_some(), t.platform_within_m.is_some()].iter().filter(|g| **g).count();
        if given != 1 {
            return bad("trigger", "trigger", "exactly one of agent_stage, altitude_below_m, armed, platform_within_m".into());
        }
        if let Some(s) = &t.agent_stage {
            if !vision_contract::telemetry::STAGES.contains(&s.as_str()) {
                return bad("trigger", "trigger.agent_stage", format!("one of the agent's stages {}", vision_contract::telemetry::STAGES.join(", ")));
            }
        }
        for (name, v) in [("altitude_below_m", t.altitude_below_m), ("platform_within_m", t.platform_within_m)] {
            if v.is_some_and(|v| !(v.is_finite() && v > 0.0 && v < 10_000.0)) {
                return bad("trigger", &format!("trigger.{name}"), "metres above 0".into());
            }
        }
    }
    let takes = f.kind.params();
    let one_of = f.kind.one_of();
    if !one_of.is_empty() && one_of.iter().all(|n| f.params.get(n).is_none()) {
        return bad("params", &format!("params.{}", one_of[0]), format!("at least one of {} for a {} fault", one_of.join(", "), f.kind.name()));
    }
    for (name, value, known) in [("unit", &f.params.unit, &PX4_FAILURE_UNITS[..]), ("failure", &f.params.failure, &PX4_FAILURE_TYPES[..])] {
        if let Some(v) = value.as_deref().filter(|v| !known.iter().any(|(n, _)| n == v)) {
            let names: Vec<&str> = known.iter().map(|(n, _)| *n).collect();
            return bad("params", &format!("params.{name}"), format!("one of {} (MAVLink's FAILURE_{}_ names without the prefix), not {v:?}", names.join(", "), if name == "unit" { "UNIT" } else { "TYPE" }));
        }
    }
    for name in FaultParams::NAMES {
        let value = f.params.get(name);
        let field = format!("params.{name}");
        match (takes.iter().find(|(n, _)| *n == name), value) {
            (None, Some(_)) => {
                let known: Vec<&str> = takes.iter().map(|(n, _)| *n).collect();
                let expected = if known.is_empty() { format!("no parameter (a {} fault takes none)", f.kind.name()) } else { format!("only {} for a {} fault", known.join(", "), f.kind.name()) };
                return bad("params", &field, expected);
            }
            (Some((_, true)), None) => return bad("params", &field, format!("{name}: a {} fault needs it", f.kind.name())),
            (Some(_), Some(v)) => {
                if let Err(expected) = FaultParams::check(name, v) {
                    return bad("params", &field, expected.into());
                }
            }
            _ => {}
        }
    }
    Ok(())
}

/// The random stream of fault `index` of a run seeded `seed`: the run's seed with a
/// stream of the fault's own (the world draws from stream 0).
pub fn rng_for(seed: u64, index: usize) -> ChaCha8Rng {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    rng.set_stream(FAULT_STREAMS + index as u64);
    rng
}

/// A fault as the place that applies it holds it: its scenario index, its entry, its
/// own random stream, and whether the schedule has it on now.
#[derive(Debug, Clone)]
pub struct Armed {
    pub index: usize,
    pub spec: FaultSpec,
    pub rng: ChaCha8Rng,
    pub active: bool,
}

impl Armed {
    /// The faults `specs` (index, entry) of a run seeded `seed`, all off.
    pub fn all<'a>(seed: u64, specs: impl IntoIterator<Item = (usize, &'a FaultSpec)>) -> Vec<Self> {
        specs.into_iter().map(|(index, spec)| Armed { index, spec: spec.clone(), rng: rng_for(seed, index), active: false }).collect()
    }
}

/// Turns fault `index` among `faults` on or off (the schedule's say); false when it is
/// not among them.
pub fn set_active(faults: &mut [Armed], index: usize, active: bool) -> bool {
    let mut found = false;
    for f in faults.iter_mut().filter(|f| f.index == index) {
        f.active = active;
        found = true;
    }
    found
}

/// Where the faults' streams start (far from any other user of the seed).
const FAULT_STREAMS: u64 = 1 << 32;

/// What the triggers look at, each step.
#[derive(Debug, Clone, Copy, Default)]
pub struct Conditions<'a> {
    pub armed: bool,
    /// The drone's true height above the take-off ground.
    pub altitude_m: f64,
    pub agent_stage: Option<&'a str>,
    /// Horizontal distance from the drone to the pad's centre.
    pub platform_distance_m: f64,
}

/// A fault starting or ending.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Change {
    Started(usize),
    Ended(usize),
}

#[derive(Debug, Clone)]
struct Window {
    /// When it starts (known at once for a time, once the trigger fired otherwise).
    start_us: Option<u64>,
    duration_us: Option<u64>,
    /// Since when it is active.
    active: bool,
    over: bool,
    /// A trigger's condition has been seen not to hold: it fires when it comes to
    /// hold (an event, not a state: a drone still on the ground is not "coming below
    /// 2 m").
    armed: bool,
}

/// When each fault is on: by its time, or from its trigger on. Fed the simulated time
/// and the flight's conditions each step.
#[derive(Debug, Clone)]
pub struct Schedule {
    specs: Vec<FaultSpec>,
    windows: Vec<Window>,
    /// Why each started (for the record).
    reasons: Vec<String>,
}

impl Schedule {
    pub fn new(specs: &[FaultSpec]) -> Self {
        Self::with_step_faults(specs, &[])
    }

    /// The faults `specs`, of which those in `by_steps` have no time of their own: a
    /// step's `fault` action starts each (`start_by_step`).
    pub fn with_step_faults(specs: &[FaultSpec], by_steps: &[usize]) -> Self {
        let windows = specs
            .iter()
            .enumerate()
            .map(|(i, f)| Window {
                start_us: (f.trigger.is_none() && !by_steps.contains(&i)).then(|| secs_us(f.at_s.unwrap_or(0.0))),
                duration_us: f.duration_s.map(secs_us),
                active: false,
                over: false,
                armed: false,
            })
            .collect();
        Self { specs: specs.to_vec(), windows, reasons: vec![String::new(); specs.len()] }
    }

    pub fn specs(&self) -> &[FaultSpec] {
        &self.specs
    }

    pub fn is_active(&self, index: usize) -> bool {
        self.windows.get(index).is_some_and(|w| w.active)
    }

    /// Why fault `index` started.
    pub fn reason(&self, index: usize) -> &str {
        &self.reasons[index]
    }

    /// Step number `step` (from 1, as the summary and JUnit count them) starts fault
    /// `index` at `now_us` (its `duration_s` ends it); the next
    /// `update` reports it started. A fault that started once does not start again.
    pub fn start_by_step(&mut self, index: usize, now_us: u64, step: usize) {
        let Some(w) = self.windows.get_mut(index) else { return };
        if w.start_us.is_none() && !w.over {
            w.start_us = Some(now_us);
            self.reasons[index] = format!("by step {step} at {:.3} s", now_us as f64 * 1e-6);
        }
    }

    /// The faults that start or end at `now_us`.
    pub fn update(&mut self, now_us: u64, conditions: &Conditions) -> Vec<Change> {
        let mut changes = Vec::new();
        for (i, (w, f)) in self.windows.iter_mut().zip(&self.specs).enumerate() {
            if w.over {
                continue;
            }
            if w.start_us.is_none() {
                let holds = f.trigger.as_ref().is_some_and(|t| t.holds(conditions));
                if !holds {
                    w.armed = true;
                }
                if let Some(t) = f.trigger.as_ref().filter(|_| holds && w.armed) {
                    let delay = f.at_s.unwrap_or(0.0);
                    w.start_us = Some(now_us + secs_us(delay));
                    self.reasons[i] = if delay > 0.0 { format!("{} s after {} at {:.3} s", delay, t.describe(), now_us as f64 * 1e-6) } else { format!("{} at {:.3} s", t.describe(), now_us as f64 * 1e-6) };
                }
            } else if f.trigger.is_none() && self.reasons[i].is_empty() {
                self.reasons[i] = format!("at {} s", f.at_s.unwrap_or(0.0));
            }
            let Some(start) = w.start_us else { continue };
            if !w.active && now_us >= start {
                w.active = true;
                changes.push(Change::Started(i));
            }
            if w.active && w.duration_us.is_some_and(|d| now_us >= start + d) {
                w.active = false;
                w.over = true;
                changes.push(Change::Ended(i));
            }
        }
        changes
    }
}

fn secs_us(s: f64) -> u64 {
    (s * 1e6).round().max(0.0) as u64
}

#[cfg(test)]
mod tests {
    use super::*;

    fn spec(text: &str) -> std::result::Result<Vec<FaultSpec>, String> {
        #[derive(Deserialize)]
        struct Doc {
            faults: Vec<FaultSpec>,
        }
        let doc: Doc = toml::from_str(text).map_err(|e| e.to_string())?;
        validate(&doc.faults, 60.0, "px4-sitl", text, Path::new("s.toml")).map_err(|e| e.to_string())?;
        Ok(doc.faults)
    }

    #[test]
    fn targets_name_a_direction_or_both() {
        assert_eq!(Target::parse("agent->vehicle"), Some(Target::Link { from: End::Agent, to: End::Vehicle, both: false }));
        let both = Target::parse("vehicle<->gcs").unwrap();
        assert!(both.covers(End::Vehicle, End::Gcs) && both.covers(End::Gcs, End::Vehicle) && !both.covers(End::Agent, End::Gcs));
        assert!(!Target::parse("agent->vehicle").unwrap().covers(End::Vehicle, End::Agent));
        assert_eq!(Target::parse("camera"), Some(Target::Part(Part::Camera)));
        assert_eq!(Target::parse("gps"), Some(Target::Part(Part::Gps)));
        assert_eq!(Target::parse("agent->agent"), None);
        assert_eq!(Target::parse("agent->px4"), None);
    }

    #[test]
    fn bad_entries_name_the_entry_the_field_and_the_line() {
        let ok = "[[faults]]\nkind = \"loss\"\ntarget = \"agent->vehicle\"\nparams = { probability = 0.3 }\n";
        assert_eq!(spec(ok).unwrap()[0].params.probability, Some(0.3));
        let two = format!("{ok}\n[[faults]]\nkind = \"latency\"\ntarget = \"vehicle->agent\"\nparams = {{ latency_ms = 200, probability = 0.5 }}\n");
        let e = spec(&two).unwrap_err();
        assert!(e.contains("s.toml") && e.contains("faults[1].params.probability (line 9)") && e.contains("only latency_ms, jitter_ms"), "{e}");
        let e = spec("[[faults]]\nkind = \"loss\"\ntarget = \"agent->vehicle\"\nparams = { probability = 1.5 }\n").unwrap_err();
        assert!(e.contains("faults[0].params.probability (line 4)") && e.contains("0 to 1"), "{e}");
        let e = spec("[[faults]]\nkind = \"loss\"\ntarget = \"agent->vehicle\"\n").unwrap_err();
        assert!(e.contains("faults[0].params.probability") && e.contains("needs it"), "{e}");
        let e = spec("[[faults]]\nkind = \"camera_freeze\"\ntarget = \"agent->vehicle\"\n").unwrap_err();
        assert!(e.contains("faults[0].target (line 3)") && e.contains("camera"), "{e}");
        let e = spec("[[faults]]\nkind = \"outage\"\ntarget = \"agent->px4\"\n").unwrap_err();
        assert!(e.contains("faults[0].target (line 3)"), "{e}");
        let e = spec("[[faults]]\nkind = \"outage\"\ntarget = \"agent->vehicle\"\nat_s = 61\n").unwrap_err();
        assert!(e.contains("faults[0].at_s (line 4)") && e.contains("duration_s (60)"), "{e}");
        let e = spec("[[faults]]\nkind = \"outage\"\ntarget = \"agent->vehicle\"\ntrigger = { agent_stage = \"NAP\" }\n").unwrap_err();
        assert!(e.contains("faults[0].trigger.agent_stage (line 4)") && e.contains("DESCEND"), "{e}");
        let e = spec("[[faults]]\nkind = \"outage\"\ntarget = \"agent->vehicle\"\ntrigger = { armed = true, altitude_below_m = 2 }\n").unwrap_err();
        assert!(e.contains("exactly one"), "{e}");
        let e = spec("[[faults]]\nkind = \"camera_death\"\ntarget = \"camera\"\nduration_s = 2\n").unwrap_err();
        assert!(e.contains("faults[0].duration_s (line 4)"), "{e}");
        let e = spec("[[faults]]\nkind = \"bandwidth\"\ntarget = \"vehicle->gcs\"\n[faults.params]\nbytes_per_s = 5760\nqueue_bytes = 10\n").unwrap_err();
        assert!(e.contains("faults[0].params.queue_bytes (line 6)"), "{e}");
        // Unknown kinds and fields are refused by the parser, which names the line.
        let e = spec("[[faults]]\nkind = \"gremlins\"\ntarget = \"camera\"\n").unwrap_err();
        assert!(e.contains("line 2") && e.contains("gremlins"), "{e}");
    }

    #[test]
    fn sensor_and_vehicle_faults_name_their_part_and_the_backends_that_inject_them() {
        let on = |backend: &str, text: &str| -> std::result::Result<(), String> {
            let doc: std::collections::BTreeMap<String, Vec<FaultSpec>> = toml::from_str(text).map_err(|e| e.to_string())?;
            validate(&doc["faults"], 60.0, backend, text, Path::new("s.toml")).map_err(|e| e.to_string())
        };
        let glitch = "[[faults]]\nkind = \"gps_glitch\"\ntarget = \"gps\"\nparams = { north_m = 20 }\n";
        assert!(on("px4-sitl", glitch).is_ok() && on("pixhawk", glitch).is_ok());
        let e = on("builtin", glitch).unwrap_err();
        assert!(e.contains("faults[0].kind (line 2)") && e.contains("only on px4-sitl, pixhawk") && e.contains("flies on the truth"), "{e}");
        let loss = "[[faults]]\nkind = \"gps_loss\"\ntarget = \"gps\"\n";
        assert!(on("builtin", loss).is_ok() && on("attach", loss).is_err());
        let e = on("px4-sitl", "[[faults]]\nkind = \"gps_loss\"\ntarget = \"baro\"\n").unwrap_err();
        assert!(e.contains("faults[0].target (line 3)") && e.contains("gps (a gps_loss fault acts on the gps)"), "{e}");
        let e = on("px4-sitl", "[[faults]]\nkind = \"imu_bias\"\ntarget = \"imu\"\n").unwrap_err();
        assert!(e.contains("faults[0].params.accel_x_mps2") && e.contains("at least one of accel_x_mps2"), "{e}");
        let e = on("builtin", "[[faults]]\nkind = \"motor_failure\"\ntarget = \"motor\"\nparams = { motor = 5 }\n").unwrap_err();
        assert!(e.contains("faults[0].params.motor (line 4)") && e.contains("1 to 4"), "{e}");
        let e = on("builtin", "[[faults]]\nkind = \"motor_failure\"\ntarget = \"motor\"\nparams = { motor = 2, thrust = 1.0 }\n").unwrap_err();
        assert!(e.contains("faults[0].params.thrust") && e.contains("below 1"), "{e}");
        let inject = "[[faults]]\nkind = \"px4_failure\"\ntarget = \"px4\"\nparams = { unit = \"SENSOR_GPS\", failure = \"OFF\" }\n";
        assert!(on("px4-sitl", inject).is_ok());
        assert!(on("pixhawk", inject).unwrap_err().contains("SYS_FAILURE_EN"));
        let e = on("px4-sitl", &inject.replace("SENSOR_GPS", "SENSOR_WARP")).unwrap_err();
        assert!(e.contains("faults[0].params.unit (line 4)") && e.contains("SENSOR_GYRO") && e.contains("\"SENSOR_WARP\""), "{e}");
        let e = on("px4-sitl", &inject.replace("\"OFF\"", "\"MELTED\"")).unwrap_err();
        assert!(e.contains("faults[0].params.failure") && e.contains("INTERMITTENT"), "{e}");
        let e = on("px4-sitl", "[[faults]]\nkind = \"baro_drift\"\ntarget = \"baro\"\nparams = { rate_mps = 0.5, gauss = 1 }\n").unwrap_err();
        assert!(e.contains("faults[0].params.gauss") && e.contains("only rate_mps"), "{e}");
    }

    #[test]
    fn timed_faults_start_and_end_on_simulated_time() {
        let f = spec("[[faults]]\nkind = \"outage\"\ntarget = \"agent->vehicle\"\nat_s = 1.0\nduration_s = 0.5\n").unwrap();
        let mut s = Schedule::new(&f);
        let c = Conditions::default();
        assert!(s.update(999_999, &c).is_empty());
        assert_eq!(s.update(1_000_000, &c), vec![Change::Started(0)]);
        assert!(s.is_active(0) && s.update(1_400_000, &c).is_empty());
        assert_eq!(s.update(1_500_000, &c), vec![Change::Ended(0)]);
        assert!(!s.is_active(0) && s.update(9_000_000, &c).is_empty(), "over for good");
        assert_eq!(s.reason(0), "at 1 s");
    }

    #[test]
    fn triggers_start_a_fault_when_their_event_comes() {
        let f = spec("[[faults]]\nkind = \"camera_freeze\"\ntarget = \"camera\"\nduration_s = 2\ntrigger = { agent_stage = \"DESCEND\" }\n\n[[faults]]\nkind = \"outage\"\ntarget = \"agent->vehicle\"\nat_s = 0.5\ntrigger = { altitude_below_m = 1.0 }\n").unwrap();
        let mut s = Schedule::new(&f);
        let on_the_ground = Conditions { altitude_m: 0.0, agent_stage: Some("ARMING"), ..Default::default() };
        assert!(s.update(0, &on_the_ground).is_empty(), "below 1 m, but not coming below it");
        let high = Conditions { altitude_m: 4.0, agent_stage: Some("FOLLOW"), ..Default::default() };
        assert!(s.update(3_000_000, &high).is_empty());
        let descending = Conditions { altitude_m: 3.0, agent_stage: Some("DESCEND"), ..Default::default() };
        assert_eq!(s.update(4_000_000, &descending), vec![Change::Started(0)]);
        assert_eq!(s.reason(0), "the agent reached DESCEND at 4.000 s");
        let low = Conditions { altitude_m: 0.9, ..descending };
        assert!(s.update(5_000_000, &low).is_empty(), "0.5 s after the trigger");
        assert_eq!(s.update(5_500_000, &low), vec![Change::Started(1)]);
        assert_eq!(s.update(6_000_000, &low), vec![Change::Ended(0)]);
        assert!(s.is_active(1), "no duration: to the end");
    }

    #[test]
    fn a_fault_a_step_starts_waits_for_the_step_then_keeps_its_duration() {
        let f = spec("[[faults]]\nkind = \"outage\"\ntarget = \"agent->vehicle\"\nduration_s = 2\n\n[[faults]]\nkind = \"outage\"\ntarget = \"vehicle->agent\"\n").unwrap();
        let mut s = Schedule::with_step_faults(&f, &[0]);
        let c = Conditions::default();
        assert_eq!(s.update(0, &c), vec![Change::Started(1)], "the other one starts at 0 as before");
        assert!(s.update(5_000_000, &c).is_empty(), "no time of its own: only a step starts it");
        s.start_by_step(0, 6_000_000, 3);
        assert_eq!(s.update(6_000_000, &c), vec![Change::Started(0)]);
        assert_eq!(s.reason(0), "by step 3 at 6.000 s");
        assert!(s.update(7_999_999, &c).is_empty());
        assert_eq!(s.update(8_000_000, &c), vec![Change::Ended(0)]);
        s.start_by_step(0, 9_000_000, 4);
        assert!(s.update(9_000_000, &c).is_empty(), "over for good");
    }

    #[test]
    fn each_fault_draws_from_its_own_stream() {
        use rand::Rng;
        let draws = |seed, index| -> Vec<u32> { let mut r = rng_for(seed, index); (0..4).map(|_| r.random()).collect() };
        assert_eq!(draws(7, 0), draws(7, 0), "same seed, same draws");
        assert_ne!(draws(7, 0), draws(7, 1));
        assert_ne!(draws(7, 0), draws(8, 0));
    }
}

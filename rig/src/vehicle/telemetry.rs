//! Telemetry streams per link: PX4's default rates for its onboard (API) and normal
//! (GCS) links, changed by MAV_CMD_SET_MESSAGE_INTERVAL, scheduled in simulated time.

/// The kind of MAVLink link, as PX4's `mavlink start -m` modes.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum LinkProfile {
    /// PX4's "onboard" mode on the offboard API port (14540).
    Onboard,
    /// PX4's "normal" mode on the GCS port (14550).
    Normal,
}

pub const HEARTBEAT: u32 = 0;
pub const SYS_STATUS: u32 = 1;
pub const SYSTEM_TIME: u32 = 2;
pub const GPS_RAW_INT: u32 = 24;
pub const ATTITUDE: u32 = 30;
pub const ATTITUDE_QUATERNION: u32 = 31;
pub const LOCAL_POSITION_NED: u32 = 32;
pub const GLOBAL_POSITION_INT: u32 = 33;
pub const VFR_HUD: u32 = 74;
pub const HIGHRES_IMU: u32 = 105;
pub const ALTITUDE: u32 = 141;
pub const BATTERY_STATUS: u32 = 147;
pub const HOME_POSITION: u32 = 242;
pub const EXTENDED_SYS_STATE: u32 = 245;
pub const ODOMETRY: u32 = 331;

/// Every message the built-in vehicle can stream.
pub const STREAMABLE: &[u32] = &[
    HEARTBEAT,
    SYS_STATUS,
    SYSTEM_TIME,
    GPS_RAW_INT,
    ATTITUDE,
    ATTITUDE_QUATERNION,
    LOCAL_POSITION_NED,
    GLOBAL_POSITION_INT,
    VFR_HUD,
    HIGHRES_IMU,
    ALTITUDE,
    BATTERY_STATUS,
    HOME_POSITION,
    EXTENDED_SYS_STATE,
    ODOMETRY,
];

/// Default rate in Hz of a message on a link of this profile; 0 means not streamed.
pub fn default_rate_hz(profile: LinkProfile, message_id: u32) -> f64 {
    match profile {
        LinkProfile::Onboard => match message_id {
            HEARTBEAT => 1.0,
            SYS_STATUS | EXTENDED_SYS_STATE => 5.0,
            SYSTEM_TIME => 1.0,
            GPS_RAW_INT => 5.0,
            ATTITUDE => 100.0,
            ATTITUDE_QUATERNION => 50.0,
            LOCAL_POSITION_NED => 30.0,
            GLOBAL_POSITION_INT => 50.0,
            HIGHRES_IMU => 50.0,
            ALTITUDE => 10.0,
            BATTERY_STATUS => 0.5,
            HOME_POSITION => 0.5,
            ODOMETRY => 30.0,
            _ => 0.0,
        },
        LinkProfile::Normal => match message_id {
            HEARTBEAT => 1.0,
            SYS_STATUS => 1.0,
            EXTENDED_SYS_STATE => 1.0,
            SYSTEM_TIME => 1.0,
            GPS_RAW_INT => 1.0,
            ATTITUDE => 15.0,
            ATTITUDE_QUATERNION => 10.0,
            LOCAL_POSITION_NED => 1.0,
            GLOBAL_POSITION_INT => 5.0,
            VFR_HUD => 4.0,
            ALTITUDE => 1.0,
            BATTERY_STATUS => 0.5,
            HOME_POSITION => 0.5,
            _ => 0.0,
        },
    }
}

#[derive(Debug, Clone, Copy)]
struct Stream {
    message_id: u32,
    /// 0 = off.
    interval_us: u64,
    next_due_us: u64,
}

/// The schedule of one link.
#[derive(Debug, Clone)]
pub struct StreamSchedule {
    profile: LinkProfile,
    streams: Vec<Stream>,
}

/// What SET_MESSAGE_INTERVAL was asked.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum IntervalRequest {
    Default,
    Disable,
    Every(u64),
}

impl StreamSchedule {
    pub fn new(profile: LinkProfile) -> Self {
        let streams = STREAMABLE
            .iter()
            .map(|&message_id| Stream { message_id, interval_us: rate_to_interval(default_rate_hz(profile, message_id)), next_due_us: 0 })
            .collect();
        Self { profile, streams }
    }

    /// Changes a stream's interval; false when the message cannot be streamed.
    pub fn set_interval(&mut self, message_id: u32, request: IntervalRequest, now_us: u64) -> bool {
        let profile = self.profile;
        let Some(stream) = self.streams.iter_mut().find(|s| s.message_id == message_id) else {
            return false;
        };
        stream.interval_us = match request {
            IntervalRequest::Default => rate_to_interval(default_rate_hz(profile, message_id)),
            IntervalRequest::Disable => 0,
            IntervalRequest::Every(us) => us.max(1000),
        };
        stream.next_due_us = now_us;
        true
    }

    pub fn interval_us(&self, message_id: u32) -> Option<u64> {
        self.streams.iter().find(|s| s.message_id == message_id).map(|s| s.interval_us)
    }

    /// Pushes every message due at `now_us` into `due`, and schedules its next time.
    pub fn due(&mut self, now_us: u64, due: &mut Vec<u32>) {
        for s in &mut self.streams {
            if s.interval_us == 0 || now_us < s.next_due_us {
                continue;
            }
            due.push(s.message_id);
            // Keep the phase; after a long pause, do not burst.
            s.next_due_us = (s.next_due_us + s.interval_us).max(now_us + 1);
            if s.next_due_us <= now_us {
                s.next_due_us = now_us + s.interval_us;
            }
        }
    }
}

fn rate_to_interval(rate_hz: f64) -> u64 {
    if rate_hz <= 0.0 { 0 } else { (1e6 / rate_hz).round() as u64 }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn onboard_rates_over_one_second() {
        let mut schedule = StreamSchedule::new(LinkProfile::Onboard);
        let mut due = Vec::new();
        for t in (0..1_000_000).step_by(1000) {
            schedule.due(t, &mut due);
        }
        let count = |id| due.iter().filter(|&&m| m == id).count();
        assert_eq!(count(ATTITUDE), 100);
        assert_eq!(count(GLOBAL_POSITION_INT), 50);
        assert_eq!(count(HEARTBEAT), 1);
        assert_eq!(count(VFR_HUD), 0);
        assert!(schedule.set_interval(ATTITUDE, IntervalRequest::Every(100_000), 1_000_000));
        due.clear();
        for t in (1_000_000..2_000_000).step_by(1000) {
            schedule.due(t, &mut due);
        }
        assert_eq!(due.iter().filter(|&&m| m == ATTITUDE).count(), 10);
        assert!(!schedule.set_interval(9999, IntervalRequest::Default, 0));
    }
}

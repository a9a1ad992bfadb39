//! Which vehicle a MAVLink peer flies, the rule the rig and the agent share: the
//! autopilot whose HEARTBEAT comes first (autopilot not MAV_AUTOPILOT_INVALID, as
//! MAVSDK picks one), or the first autopilot of a system given beforehand (PX4 SITL
//! instance N is system N + 1). Until then no message counts as the vehicle's. No I/O:
//! callers pass what a HEARTBEAT's header and `autopilot` field say.

/// PX4's magic number in MAV_CMD_COMPONENT_ARM_DISARM's param2 that forces arming or
/// disarming past its checks (the agent's forced disarm on a fast deck, the steps'
/// `force = true`, and the built-in vehicle that honours both).
pub const PX4_FORCE_MAGIC: f32 = 21196.0;

/// MAV_AUTOPILOT_INVALID: a HEARTBEAT from something that is not a flight controller
/// (a ground station, a companion computer, a camera).
pub const MAV_AUTOPILOT_INVALID: u8 = 8;

/// The vehicle's MAVLink identity, once known.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct VehiclePick {
    /// Only this system's autopilot counts (None: the first autopilot heard).
    wanted_system: Option<u8>,
    picked: Option<(u8, u8)>,
}

impl VehiclePick {
    /// The first autopilot of `wanted_system`, or of any system with None.
    pub fn new(wanted_system: Option<u8>) -> Self {
        Self { wanted_system, picked: None }
    }

    /// A HEARTBEAT from (`system`, `component`) whose `autopilot` field says what it
    /// is; true when this one picks the vehicle.
    pub fn heartbeat(&mut self, system: u8, component: u8, autopilot: u8) -> bool {
        if self.picked.is_some() || autopilot == MAV_AUTOPILOT_INVALID || self.wanted_system.is_some_and(|s| s != system) {
            return false;
        }
        self.picked = Some((system, component));
        true
    }

    /// Whether a message from (`system`, `component`) is the vehicle's.
    pub fn is_vehicle(&self, system: u32, component: u8) -> bool {
        self.picked.is_some_and(|(s, c)| u32::from(s) == system && c == component)
    }

    /// (system, component) of the vehicle, once picked.
    pub fn picked(&self) -> Option<(u8, u8)> {
        self.picked
    }

    /// The system to address commands to: the picked one, else the one wanted, else 1
    /// (PX4's default; a command before any heartbeat is a guess either way).
    pub fn target_system(&self) -> u8 {
        self.picked.map_or(self.wanted_system.unwrap_or(1), |(s, _)| s)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const PX4: u8 = 12;

    #[test]
    fn the_first_autopilot_heartbeat_picks_the_vehicle() {
        let mut pick = VehiclePick::new(None);
        assert_eq!(pick.picked(), None);
        assert!(!pick.is_vehicle(1, 1), "nothing counts before a heartbeat");
        // A ground station and a camera say they are no autopilot.
        assert!(!pick.heartbeat(255, 190, MAV_AUTOPILOT_INVALID));
        assert!(!pick.heartbeat(2, 100, MAV_AUTOPILOT_INVALID));
        assert!(pick.heartbeat(2, 1, PX4));
        assert_eq!(pick.picked(), Some((2, 1)));
        assert!(pick.is_vehicle(2, 1));
        assert!(!pick.is_vehicle(1, 1) && !pick.is_vehicle(2, 100));
        // A second autopilot later changes nothing.
        assert!(!pick.heartbeat(1, 1, PX4));
        assert_eq!(pick.target_system(), 2);
    }

    #[test]
    fn a_given_system_waits_for_its_own_autopilot() {
        let mut pick = VehiclePick::new(Some(3));
        assert_eq!(pick.target_system(), 3);
        assert!(!pick.heartbeat(1, 1, PX4), "another system's autopilot");
        assert!(!pick.heartbeat(3, 191, MAV_AUTOPILOT_INVALID), "its companion computer");
        assert!(pick.heartbeat(3, 1, PX4));
        assert!(pick.is_vehicle(3, 1));
    }

    #[test]
    fn without_a_heartbeat_commands_go_to_system_1() {
        assert_eq!(VehiclePick::new(None).target_system(), 1);
    }
}

//! PX4's flight modes as the heartbeat reports them: `custom_mode = main << 16 | sub << 24`.

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum FlightMode {
    Manual,
    Altctl,
    Posctl,
    Offboard,
    Stabilized,
    Takeoff,
    Hold,
    Rtl,
    Land,
    Precland,
    /// PX4's Descend: level, down at the landing speed, no position held (the failsafe
    /// without a position estimate). PX4 reports it as AUTO.LAND.
    Descend,
}

impl FlightMode {
    pub fn main_sub(self) -> (u8, u8) {
        match self {
            FlightMode::Manual => (1, 0),
            FlightMode::Altctl => (2, 0),
            FlightMode::Posctl => (3, 0),
            FlightMode::Offboard => (6, 0),
            FlightMode::Stabilized => (7, 0),
            FlightMode::Takeoff => (4, 2),
            FlightMode::Hold => (4, 3),
            FlightMode::Rtl => (4, 5),
            FlightMode::Land | FlightMode::Descend => (4, 6),
            FlightMode::Precland => (4, 9),
        }
    }

    pub fn custom_mode(self) -> u32 {
        let (main, sub) = self.main_sub();
        (main as u32) << 16 | (sub as u32) << 24
    }

    pub fn from_main_sub(main: u8, sub: u8) -> Option<Self> {
        Some(match (main, sub) {
            (1, _) => FlightMode::Manual,
            (2, _) => FlightMode::Altctl,
            (3, _) => FlightMode::Posctl,
            (6, _) => FlightMode::Offboard,
            (7, _) => FlightMode::Stabilized,
            (4, 2) => FlightMode::Takeoff,
            (4, 3) => FlightMode::Hold,
            (4, 5) => FlightMode::Rtl,
            (4, 6) => FlightMode::Land,
            (4, 9) => FlightMode::Precland,
            _ => return None,
        })
    }

    pub fn from_custom_mode(custom_mode: u32) -> Option<Self> {
        Self::from_main_sub((custom_mode >> 16) as u8, (custom_mode >> 24) as u8)
    }

    /// Modes that need a stick stream, which the built-in vehicle never has: like PX4
    /// without MANUAL_CONTROL, it accepts the command and stays where it is.
    pub fn needs_manual_control(self) -> bool {
        matches!(self, FlightMode::Manual | FlightMode::Altctl | FlightMode::Stabilized)
    }

    /// Modes that need a position estimate (all but Descend and the stick modes).
    pub fn needs_position(self) -> bool {
        !matches!(self, FlightMode::Descend | FlightMode::Manual | FlightMode::Altctl | FlightMode::Stabilized)
    }

    pub fn is_auto(self) -> bool {
        matches!(self, FlightMode::Takeoff | FlightMode::Hold | FlightMode::Rtl | FlightMode::Land | FlightMode::Precland | FlightMode::Descend)
    }

    pub fn name(self) -> &'static str {
        match self {
            FlightMode::Manual => "MANUAL",
            FlightMode::Altctl => "ALTCTL",
            FlightMode::Posctl => "POSCTL",
            FlightMode::Offboard => "OFFBOARD",
            FlightMode::Stabilized => "STABILIZED",
            FlightMode::Takeoff => "AUTO.TAKEOFF",
            FlightMode::Hold => "AUTO.LOITER",
            FlightMode::Rtl => "AUTO.RTL",
            FlightMode::Land | FlightMode::Descend => "AUTO.LAND",
            FlightMode::Precland => "AUTO.PRECLAND",
        }
    }
}

/// A HEARTBEAT's `custom_mode` by PX4's name for it: every mode PX4 reports (its
/// `px4_custom_mode.h`), the ones the built-in vehicle does not fly included, so a
/// record of a real PX4 names its mission or acro flight too; `custom N` otherwise.
pub fn px4_mode_name(custom_mode: u32) -> String {
    let (main, sub) = ((custom_mode >> 16) as u8, (custom_mode >> 24) as u8);
    let name = match (main, sub) {
        (1, _) => "MANUAL",
        (2, _) => "ALTCTL",
        (3, 1) => "POSCTL.ORBIT",
        (3, 2) => "POSCTL.SLOW",
        (3, _) => "POSCTL",
        (4, 1) => "AUTO.READY",
        (4, 2) => "AUTO.TAKEOFF",
        (4, 3) => "AUTO.LOITER",
        (4, 4) => "AUTO.MISSION",
        (4, 5) => "AUTO.RTL",
        (4, 6) => "AUTO.LAND",
        (4, 8) => "AUTO.FOLLOW_TARGET",
        (4, 9) => "AUTO.PRECLAND",
        (4, 10) => "AUTO.VTOL_TAKEOFF",
        (4, n @ 11..=18) => return format!("AUTO.EXTERNAL{}", n - 10),
        (5, _) => "ACRO",
        (6, _) => "OFFBOARD",
        (7, _) => "STABILIZED",
        (8, _) => "RATTITUDE",
        (10, _) => "TERMINATION",
        _ => return format!("custom {custom_mode}"),
    };
    name.to_string()
}

/// The main and sub mode (for MAV_CMD_DO_SET_MODE) of the mode PX4 calls `name`, as
/// `px4_mode_name` names them: the sub mode is 0 where the main mode has none.
pub fn px4_main_sub_of(name: &str) -> Option<(u8, u8)> {
    px4_modes().find(|(_, _, n)| n == name).map(|(main, sub, _)| (main, sub))
}

/// Every mode's name `px4_mode_name` can give, in PX4's order.
pub fn px4_mode_names() -> Vec<String> {
    px4_modes().map(|(_, _, n)| n).collect()
}

/// Every (main, sub) PX4 defines, once per name: the first sub mode that gives a name.
fn px4_modes() -> impl Iterator<Item = (u8, u8, String)> {
    let mut seen = std::collections::HashSet::new();
    (1..=10u8)
        .flat_map(|main| (0..=18u8).map(move |sub| (main, sub)))
        .map(|(main, sub)| (main, sub, px4_mode_name((main as u32) << 16 | (sub as u32) << 24)))
        .filter(move |(_, _, name)| !name.starts_with("custom ") && seen.insert(name.clone()))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_flown_mode_has_the_name_px4_gives_it_and_the_others_too() {
        for m in [FlightMode::Manual, FlightMode::Altctl, FlightMode::Posctl, FlightMode::Offboard, FlightMode::Stabilized, FlightMode::Takeoff, FlightMode::Hold, FlightMode::Rtl, FlightMode::Land, FlightMode::Precland, FlightMode::Descend] {
            assert_eq!(px4_mode_name(m.custom_mode()), m.name());
        }
        assert_eq!(px4_mode_name(4 << 16 | 4 << 24), "AUTO.MISSION");
        assert_eq!(px4_mode_name(4 << 16 | 12 << 24), "AUTO.EXTERNAL2");
        assert_eq!(px4_mode_name(5 << 16), "ACRO");
        assert_eq!(px4_mode_name(0), "custom 0");
        assert_eq!(px4_mode_name(4 << 16 | 7 << 24), format!("custom {}", 4 << 16 | 7 << 24));
        // And back: every name to the main and sub mode that gives it.
        for name in px4_mode_names() {
            let (main, sub) = px4_main_sub_of(&name).unwrap();
            assert_eq!(px4_mode_name((main as u32) << 16 | (sub as u32) << 24), name);
        }
        assert_eq!(px4_main_sub_of("OFFBOARD"), Some((6, 0)));
        assert_eq!(px4_main_sub_of("AUTO.MISSION"), Some((4, 4)));
        assert_eq!(px4_main_sub_of("AUTO.EXTERNAL8"), Some((4, 18)));
        assert_eq!(px4_main_sub_of("custom 0"), None);
        assert_eq!(px4_mode_names().len(), 27);
    }

    #[test]
    fn custom_modes_match_px4() {
        assert_eq!(FlightMode::Offboard.custom_mode(), 393216);
        assert_eq!(FlightMode::Hold.custom_mode(), 50593792);
        assert_eq!(FlightMode::Land.custom_mode(), 100925440);
        assert_eq!(FlightMode::Takeoff.custom_mode(), 33816576);
        assert_eq!(FlightMode::Precland.custom_mode(), 151257088);
        for m in [FlightMode::Posctl, FlightMode::Rtl, FlightMode::Stabilized] {
            assert_eq!(FlightMode::from_custom_mode(m.custom_mode()), Some(m));
        }
    }
}

//! The built-in vehicle's parameters: PX4's names, types and defaults (v1.16), read and
//! set through the MAVLink parameter protocol.

/// A parameter value as PX4 stores it.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum ParamValue {
    Real(f32),
    Int(i32),
}

impl ParamValue {
    pub fn as_f64(self) -> f64 {
        match self {
            ParamValue::Real(v) => v as f64,
            ParamValue::Int(v) => v as f64,
        }
    }

    /// The value as it travels in PARAM_VALUE.param_value: PX4 encodes integers
    /// byte-wise (MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE).
    pub fn to_wire(self) -> f32 {
        match self {
            ParamValue::Real(v) => v,
            ParamValue::Int(v) => f32::from_bits(v as u32),
        }
    }
}

#[derive(Debug, Clone)]
pub struct ParamEntry {
    pub name: &'static str,
    pub value: ParamValue,
}

/// Defaults of the parameters the built-in flight stack uses.
const DEFAULTS: &[(&str, ParamValue)] = {
    use ParamValue::{Int, Real};
    &[
        ("COM_DISARM_LAND", Real(2.0)),
        ("COM_DISARM_PRFLT", Real(10.0)),
        ("COM_OBL_RC_ACT", Int(0)),
        ("COM_OF_LOSS_T", Real(1.0)),
        ("EKF2_NOAID_TOUT", Int(5_000_000)),
        ("LNDMC_TRIG_TIME", Real(1.0)),
        ("LNDMC_XY_VEL_MAX", Real(1.5)),
        ("LNDMC_Z_VEL_MAX", Real(0.5)),
        ("MAV_SYS_ID", Int(1)),
        ("MC_PITCHRATE_D", Real(0.003)),
        ("MC_PITCHRATE_I", Real(0.2)),
        ("MC_PITCHRATE_K", Real(1.0)),
        ("MC_PITCHRATE_MAX", Real(220.0)),
        ("MC_PITCHRATE_P", Real(0.15)),
        ("MC_PITCH_P", Real(6.5)),
        ("MC_PR_INT_LIM", Real(0.3)),
        ("MC_ROLLRATE_D", Real(0.003)),
        ("MC_ROLLRATE_I", Real(0.2)),
        ("MC_ROLLRATE_K", Real(1.0)),
        ("MC_ROLLRATE_MAX", Real(220.0)),
        ("MC_ROLLRATE_P", Real(0.15)),
        ("MC_ROLL_P", Real(6.5)),
        ("MC_RR_INT_LIM", Real(0.3)),
        ("MC_YAWRATE_D", Real(0.0)),
        ("MC_YAWRATE_I", Real(0.1)),
        ("MC_YAWRATE_K", Real(1.0)),
        ("MC_YAWRATE_MAX", Real(200.0)),
        ("MC_YAWRATE_P", Real(0.2)),
        ("MC_YAW_P", Real(2.8)),
        ("MC_YR_INT_LIM", Real(0.3)),
        ("MIS_TAKEOFF_ALT", Real(2.5)),
        ("MPC_ACC_HOR", Real(3.0)),
        ("MPC_LAND_SPEED", Real(0.7)),
        ("MPC_THR_HOVER", Real(0.5)),
        ("MPC_THR_MAX", Real(1.0)),
        ("MPC_THR_MIN", Real(0.12)),
        ("MPC_TILTMAX_AIR", Real(45.0)),
        ("MPC_TKO_SPEED", Real(1.5)),
        ("MPC_XY_CRUISE", Real(5.0)),
        ("MPC_XY_P", Real(0.95)),
        ("MPC_XY_VEL_D_ACC", Real(0.2)),
        ("MPC_XY_VEL_I_ACC", Real(0.4)),
        ("MPC_XY_VEL_MAX", Real(12.0)),
        ("MPC_XY_VEL_P_ACC", Real(1.8)),
        ("MPC_YAWRAUTO_MAX", Real(45.0)),
        ("MPC_Z_P", Real(1.0)),
        ("MPC_Z_VEL_D_ACC", Real(0.0)),
        ("MPC_Z_VEL_I_ACC", Real(2.0)),
        ("MPC_Z_VEL_MAX_DN", Real(1.5)),
        ("MPC_Z_VEL_MAX_UP", Real(3.0)),
        ("MPC_Z_VEL_P_ACC", Real(4.0)),
        ("NAV_MC_ALT_RAD", Real(0.8)),
        ("RTL_RETURN_ALT", Real(30.0)),
        ("SYS_AUTOSTART", Int(10016)),
    ]
};

/// Why a parameter write was refused.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum ParamSetError {
    Unknown,
    NotFinite,
}

/// All parameters, in PX4's order (sorted by name), addressable by name or index.
#[derive(Debug, Clone)]
pub struct ParamStore {
    entries: Vec<ParamEntry>,
}

impl Default for ParamStore {
    fn default() -> Self {
        Self { entries: DEFAULTS.iter().map(|&(name, value)| ParamEntry { name, value }).collect() }
    }
}

impl ParamStore {
    pub fn len(&self) -> usize {
        self.entries.len()
    }

    pub fn is_empty(&self) -> bool {
        self.entries.is_empty()
    }

    pub fn entries(&self) -> &[ParamEntry] {
        &self.entries
    }

    pub fn index_of(&self, name: &str) -> Option<usize> {
        self.entries.binary_search_by(|e| e.name.cmp(name)).ok()
    }

    pub fn get(&self, name: &str) -> Option<ParamValue> {
        self.index_of(name).map(|i| self.entries[i].value)
    }

    pub fn real(&self, name: &str) -> f64 {
        self.get(name).map(ParamValue::as_f64).unwrap_or_else(|| panic!("parameter {name} is not in the table"))
    }

    /// Sets a parameter from its wire form; the type is the parameter's own.
    pub fn set_from_wire(&mut self, name: &str, wire: f32) -> Result<usize, ParamSetError> {
        let index = self.index_of(name).ok_or(ParamSetError::Unknown)?;
        let entry = &mut self.entries[index];
        entry.value = match entry.value {
            ParamValue::Real(_) if !wire.is_finite() => return Err(ParamSetError::NotFinite),
            ParamValue::Real(_) => ParamValue::Real(wire),
            ParamValue::Int(_) => ParamValue::Int(wire.to_bits() as i32),
        };
        Ok(index)
    }

    /// Sets a parameter by value (scenario files and the command line).
    pub fn set(&mut self, name: &str, value: f64) -> Result<(), ParamSetError> {
        let index = self.index_of(name).ok_or(ParamSetError::Unknown)?;
        if !value.is_finite() {
            return Err(ParamSetError::NotFinite);
        }
        let entry = &mut self.entries[index];
        entry.value = match entry.value {
            ParamValue::Real(_) => ParamValue::Real(value as f32),
            ParamValue::Int(_) => ParamValue::Int(value.round() as i32),
        };
        Ok(())
    }
}

/// The parameters in the form the controllers use, rebuilt whenever one changes.
#[derive(Debug, Clone, PartialEq)]
pub struct FlightParams {
    pub pos_p_xy: f64,
    pub pos_p_z: f64,
    pub vel_p_xy: f64,
    pub vel_i_xy: f64,
    pub vel_d_xy: f64,
    pub vel_p_z: f64,
    pub vel_i_z: f64,
    pub vel_d_z: f64,
    pub vel_max_xy: f64,
    pub vel_cruise_xy: f64,
    pub vel_max_up: f64,
    pub vel_max_down: f64,
    pub hover_thrust: f64,
    pub thrust_min: f64,
    pub thrust_max: f64,
    pub tilt_max_rad: f64,
    pub att_p: [f64; 3],
    pub rate_p: [f64; 3],
    pub rate_i: [f64; 3],
    pub rate_d: [f64; 3],
    pub rate_k: [f64; 3],
    pub rate_int_lim: [f64; 3],
    pub rate_max_rad: [f64; 3],
    pub yaw_rate_auto_max_rad: f64,
    pub land_speed: f64,
    pub takeoff_speed: f64,
    pub takeoff_alt: f64,
    pub alt_acceptance: f64,
    pub offboard_loss_s: f64,
    pub offboard_loss_action: i32,
    pub disarm_land_s: f64,
    pub disarm_preflight_s: f64,
    pub land_trigger_s: f64,
    pub land_vel_z_max: f64,
    pub land_vel_xy_max: f64,
    pub rtl_return_alt: f64,
    /// How long the estimator dead-reckons without GPS before its position is invalid.
    pub no_aid_timeout_s: f64,
}

impl FlightParams {
    pub fn from_store(p: &ParamStore) -> Self {
        let r = |n: &str| p.real(n);
        // Limits are clamp bounds: a negative one (PARAM_SET takes any finite value)
        // is a limit of 0, not a panic.
        let limit = |n: &str| p.real(n).max(0.0);
        Self {
            pos_p_xy: r("MPC_XY_P"),
            pos_p_z: r("MPC_Z_P"),
            vel_p_xy: r("MPC_XY_VEL_P_ACC"),
            vel_i_xy: r("MPC_XY_VEL_I_ACC"),
            vel_d_xy: r("MPC_XY_VEL_D_ACC"),
            vel_p_z: r("MPC_Z_VEL_P_ACC"),
            vel_i_z: r("MPC_Z_VEL_I_ACC"),
            vel_d_z: r("MPC_Z_VEL_D_ACC"),
            vel_max_xy: limit("MPC_XY_VEL_MAX"),
            vel_cruise_xy: r("MPC_XY_CRUISE"),
            vel_max_up: limit("MPC_Z_VEL_MAX_UP"),
            vel_max_down: limit("MPC_Z_VEL_MAX_DN"),
            hover_thrust: r("MPC_THR_HOVER"),
            thrust_min: r("MPC_THR_MIN"),
            thrust_max: r("MPC_THR_MAX"),
            tilt_max_rad: r("MPC_TILTMAX_AIR").to_radians(),
            att_p: [r("MC_ROLL_P"), r("MC_PITCH_P"), r("MC_YAW_P")],
            rate_p: [r("MC_ROLLRATE_P"), r("MC_PITCHRATE_P"), r("MC_YAWRATE_P")],
            rate_i: [r("MC_ROLLRATE_I"), r("MC_PITCHRATE_I"), r("MC_YAWRATE_I")],
            rate_d: [r("MC_ROLLRATE_D"), r("MC_PITCHRATE_D"), r("MC_YAWRATE_D")],
            rate_k: [r("MC_ROLLRATE_K"), r("MC_PITCHRATE_K"), r("MC_YAWRATE_K")],
            rate_int_lim: [limit("MC_RR_INT_LIM"), limit("MC_PR_INT_LIM"), limit("MC_YR_INT_LIM")],
            rate_max_rad: [
                limit("MC_ROLLRATE_MAX").to_radians(),
                limit("MC_PITCHRATE_MAX").to_radians(),
                limit("MC_YAWRATE_MAX").to_radians(),
            ],
            yaw_rate_auto_max_rad: r("MPC_YAWRAUTO_MAX").to_radians(),
            land_speed: limit("MPC_LAND_SPEED"),
            takeoff_speed: limit("MPC_TKO_SPEED"),
            takeoff_alt: r("MIS_TAKEOFF_ALT"),
            alt_acceptance: r("NAV_MC_ALT_RAD"),
            offboard_loss_s: r("COM_OF_LOSS_T"),
            offboard_loss_action: r("COM_OBL_RC_ACT") as i32,
            disarm_land_s: r("COM_DISARM_LAND"),
            disarm_preflight_s: r("COM_DISARM_PRFLT"),
            land_trigger_s: r("LNDMC_TRIG_TIME"),
            land_vel_z_max: r("LNDMC_Z_VEL_MAX"),
            land_vel_xy_max: r("LNDMC_XY_VEL_MAX"),
            rtl_return_alt: r("RTL_RETURN_ALT"),
            no_aid_timeout_s: limit("EKF2_NOAID_TOUT") * 1e-6,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn table_is_sorted_and_complete() {
        let store = ParamStore::default();
        assert!(store.entries().windows(2).all(|w| w[0].name < w[1].name));
        // Every name FlightParams reads exists (it panics otherwise).
        let _ = FlightParams::from_store(&store);
    }

    #[test]
    fn integers_travel_bytewise() {
        let mut store = ParamStore::default();
        let wire = ParamValue::Int(4).to_wire();
        store.set_from_wire("COM_OBL_RC_ACT", wire).unwrap();
        assert_eq!(store.get("COM_OBL_RC_ACT"), Some(ParamValue::Int(4)));
        assert_eq!(store.set_from_wire("MPC_XY_P", f32::NAN), Err(ParamSetError::NotFinite));
        assert_eq!(store.set_from_wire("NOPE", 1.0), Err(ParamSetError::Unknown));
    }
}

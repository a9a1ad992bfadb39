use super::*;

const FRAME_US: u64 = 33_333;

/// The codes the rig's review turns back into names (the contract's list).
#[test]
fn stage_codes_name_the_stages() {
    assert_eq!(Stage::WaitVehicle.name(), "WAIT_VEHICLE");
    assert_eq!(Stage::Lost.name(), "LOST");
    assert_eq!(Stage::SafeEnd.name(), "SAFE_END");
    assert_eq!(vision_contract::telemetry::stage_name(Stage::Descend.code()), "DESCEND");
}

#[test]
fn the_chase_creeps_ahead_of_a_fast_platform_along_its_track_and_no_further_than_its_cap() {
    let g = GuidanceConfig { chase_creep_after_s: 1.0, chase_creep_accel_mps2: 1.0, chase_creep_max_mps: 3.0, ..GuidanceConfig::default() };
    let at = |speed: f64| PlatformEstimate {
        pos: Vector2::new(10.0, 5.0),
        vel: Vector2::new(0.6, 0.8) * speed,
        accel: Vector2::zeros(),
        pos_sigma_m: 1.0,
        vel_sigma_mps: 0.1,
        accel_sigma_mps2: 0.1,
        since_measurement_s: 0.0,
    };
    let along = Vector2::new(0.6, 0.8);
    // From 1 s after the loss, ramping: 2 s later 2 m/s more and 2 m ahead; capped
    // at 3 m/s from 3 s on.
    let p = creep_ahead(&g, at(8.0), 3.0);
    assert!((p.vel - along * 10.0).norm() < 1e-9 && (p.pos - (Vector2::new(10.0, 5.0) + along * 2.0)).norm() < 1e-9, "{p:?}");
    let p = creep_ahead(&g, at(8.0), 6.0);
    assert!((p.vel - along * 11.0).norm() < 1e-9 && (p.pos - (Vector2::new(10.0, 5.0) + along * (4.5 + 6.0))).norm() < 1e-9, "{p:?}");
    // Not in the first second, not behind a slow platform, not when off.
    assert_eq!(creep_ahead(&g, at(8.0), 0.9).pos, Vector2::new(10.0, 5.0));
    assert_eq!(creep_ahead(&g, at(2.0), 5.0).vel, at(2.0).vel);
    let off = GuidanceConfig { chase_creep_accel_mps2: 0.0, ..g.clone() };
    assert_eq!(creep_ahead(&off, at(8.0), 5.0).pos, Vector2::new(10.0, 5.0));
}

/// A scripted world: the vehicle does what it is told (its height follows the
/// vertical command) and the pad is seen when the script says.
struct Sim {
    mission: Mission,
    t: u64,
    height: f64,
    /// The vehicle's horizontal position and velocity (NED; it flies its last
    /// setpoint at once, turned into NED with its yaw at receipt, and turns at the
    /// commanded yaw rate) and the still pad's.
    pos: Vector2<f64>,
    vel: Vector2<f64>,
    yaw: f64,
    sink: f64,
    pad: Vector2<f64>,
    status: VehicleStatus,
    log: Vec<Action>,
    /// How late the vehicle's telemetry is (the link's latency).
    telemetry_age_us: u64,
    /// What the wind adds to the vehicle's velocity over its setpoint (NED, m/s).
    drift: Vector2<f64>,
    /// Where the autopilot's local frame has the vehicle, less where the agent has it.
    local_from_agent_xy: Vector2<f64>,
}

impl Sim {
    fn new(config: AgentConfig) -> Self {
        Self {
            mission: Mission::new(&config),
            t: 0,
            height: 0.0,
            pos: Vector2::zeros(),
            vel: Vector2::zeros(),
            yaw: 0.0,
            sink: 0.0,
            pad: Vector2::new(0.2, -0.1),
            status: VehicleStatus::default(),
            log: Vec::new(),
            telemetry_age_us: 0,
            drift: Vector2::zeros(),
            local_from_agent_xy: Vector2::zeros(),
        }
    }

    fn frame(&mut self, seen: bool) -> Vec<Action> {
        self.t += FRAME_US;
        self.status.last_heartbeat_us = Some(self.t);
        let vehicle = VehicleSample {
            time_us: self.t,
            ned_from_body: UnitQuaternion::from_euler_angles(0.0, 0.0, self.yaw),
            pos_in_ned: Vector3::new(self.pos.x, self.pos.y, -self.height),
            vel_in_ned: Vector3::new(self.vel.x, self.vel.y, self.sink),
            telemetry_age_us: self.telemetry_age_us,
            local_from_agent_xy: self.local_from_agent_xy,
        };
        let rel = self.pad - self.pos;
        let rel_in_heading = nalgebra::Rotation2::new(-self.yaw) * rel;
        let pad = seen.then(|| PadRelative {
            pos_in_heading: Vector3::new(rel_in_heading.x, rel_in_heading.y, self.height),
            pos_in_ned: Vector3::new(rel.x, rel.y, self.height),
            camera_height_m: self.height,
        });
        let out = self.mission.update(&FrameInput::in_time(self.t, self.status, Some(vehicle), pad));
        for a in &out {
            match a {
                Action::Arm => self.status.armed = true,
                Action::SetOffboard => self.status.offboard = true,
                Action::Disarm | Action::ForceDisarm => self.status.armed = false,
                Action::VelocityBody { forward, right, down, yaw_rate, .. } => {
                    let dt = FRAME_US as f64 * 1e-6;
                    self.height = (self.height - down * dt).max(0.0);
                    self.sink = if self.height > 0.0 { *down } else { 0.0 };
                    self.vel = nalgebra::Rotation2::new(self.yaw) * Vector2::new(*forward, *right) + self.drift;
                    self.yaw += yaw_rate * dt;
                    if self.height > 0.0 {
                        self.pos += self.vel * dt;
                    }
                }
                _ => {}
            }
        }
        self.status.on_ground = self.height <= 0.0 && self.status.armed;
        self.log.extend(out.clone());
        out
    }

    fn run_until(&mut self, stage: Stage, seen: bool, max_s: f64) -> f64 {
        let start = self.t;
        while self.mission.stage() != stage {
            assert!(((self.t - start) as f64) * 1e-6 < max_s, "never reached {stage:?}; in {:?}", self.mission.stage());
            self.frame(seen);
        }
        (self.t - start) as f64 * 1e-6
    }
}

#[test]
fn streams_before_arming_then_arms_then_offboard() {
    let mut sim = Sim::new(AgentConfig::default());
    sim.run_until(Stage::Arming, false, 5.0);
    let first_arm = sim.log.iter().position(|a| *a == Action::Arm);
    let setpoints_before = sim.log.iter().take(first_arm.unwrap_or(sim.log.len())).filter(|a| matches!(a, Action::VelocityBody { .. })).count();
    assert!(setpoints_before >= 25, "{setpoints_before} setpoints before arming");
    sim.run_until(Stage::Climb, false, 5.0);
    assert!(sim.status.armed && sim.status.offboard);
}

#[test]
fn the_two_two_second_rules_then_landing_and_disarm() {
    let mut sim = Sim::new(AgentConfig::default());
    sim.run_until(Stage::Search, false, 20.0);
    assert!((sim.height - 4.0).abs() < 0.35, "searching at {}", sim.height);
    sim.run_until(Stage::Follow, true, 1.0);
    let follow = sim.run_until(Stage::Approach, true, 5.0);
    assert!((follow - 2.0).abs() < 0.1, "followed {follow} s before going to 2 m");
    let approach = sim.run_until(Stage::Descend, true, 10.0);
    assert!(approach >= 2.0, "approached {approach} s");
    assert!((sim.height - 2.0).abs() < 0.35);
    sim.run_until(Stage::Landed, true, 20.0);
    assert_eq!(sim.mission.outcome(), Some(Outcome::Landed));
    assert!(sim.log.contains(&Action::Disarm) || sim.log.contains(&Action::ForceDisarm));
    assert!(!sim.status.armed);
}

#[test]
fn one_disarm_on_touchdown_then_a_forced_one_only_after_the_retry_period() {
    let mut sim = Sim::new(AgentConfig::default());
    sim.run_until(Stage::Search, false, 20.0);
    sim.run_until(Stage::Touchdown, true, 40.0);
    let disarms = |log: &[Action]| log.iter().filter(|a| matches!(a, Action::Disarm | Action::ForceDisarm)).count();
    assert_eq!(disarms(&sim.log), 1, "one disarm on touchdown");
    // The vehicle's status says armed for a while yet (the telemetry's round trip).
    let touchdown_at = sim.t;
    let mut later = Vec::new();
    while sim.t < touchdown_at + COMMAND_RETRY_US + FRAME_US {
        sim.status.armed = true;
        let t = sim.t;
        later.extend(sim.frame(true).into_iter().filter(|a| matches!(a, Action::Disarm | Action::ForceDisarm)).map(|a| (t, a)));
    }
    assert_eq!(later.len(), 1, "{later:?}");
    assert_eq!(later[0].1, Action::ForceDisarm);
    assert!(later[0].0 + FRAME_US >= touchdown_at + COMMAND_RETRY_US, "retried {} us after touchdown", later[0].0 - touchdown_at);
}

#[test]
fn a_short_gap_does_not_reset_the_count_but_a_loss_climbs_and_resumes() {
    // The paper's loss: the last velocity kept (the default chases the prediction).
    let mut config = AgentConfig::default();
    config.guidance.mode = GuidanceMode::Pid;
    let mut sim = Sim::new(config);
    sim.run_until(Stage::Search, false, 20.0);
    sim.run_until(Stage::Follow, true, 1.0);
    for _ in 0..20 {
        sim.frame(true);
    }
    // One missed frame: still following, counter kept.
    sim.frame(false);
    assert_eq!(sim.mission.stage(), Stage::Follow);
    let rest = sim.run_until(Stage::Approach, true, 3.0);
    assert!(rest < 1.5, "{rest}");
    // A real loss: keep the last horizontal velocity and climb.
    let before = sim.mission.last_horizontal;
    let grace = sim.run_until(Stage::Lost, false, 1.0);
    assert!(grace >= 0.25 && grace < 0.35, "lost after {grace} s");
    let h0 = sim.height;
    for _ in 0..30 {
        sim.frame(false);
    }
    assert_eq!(sim.mission.stage(), Stage::Lost);
    assert!(sim.height > h0 + 0.45, "climbed from {h0} to {}", sim.height);
    assert_eq!(sim.mission.last_horizontal, before);
    sim.frame(true);
    assert_eq!(sim.mission.stage(), Stage::Approach);
}

#[test]
fn losing_the_pad_for_good_ends_safely_with_land() {
    let mut config = AgentConfig::default();
    config.mission.lost_timeout_s = 3.0;
    let mut sim = Sim::new(config);
    sim.run_until(Stage::Search, false, 20.0);
    sim.run_until(Stage::Follow, true, 1.0);
    sim.run_until(Stage::SafeEnd, false, 5.0);
    assert_eq!(sim.mission.outcome(), Some(Outcome::SafeEnd(SafeEndReason::PadLost)));
    assert!(sim.log.contains(&Action::Land));
}

#[test]
fn a_pad_never_seen_and_a_vehicle_gone_end_safely() {
    let mut config = AgentConfig::default();
    config.mission.search_timeout_s = 2.0;
    let mut sim = Sim::new(config);
    sim.run_until(Stage::SafeEnd, false, 30.0);
    assert_eq!(sim.mission.outcome(), Some(Outcome::SafeEnd(SafeEndReason::PadNeverFound)));

    let mut sim = Sim::new(AgentConfig::default());
    sim.run_until(Stage::Climb, false, 5.0);
    // Heartbeats stop.
    let last = sim.t;
    let mut out = Vec::new();
    for i in 1..200 {
        let t = last + i * FRAME_US;
        let status = VehicleStatus { last_heartbeat_us: Some(last), ..sim.status };
        out = sim.mission.update(&FrameInput::in_time(t, status, None, None));
        if sim.mission.outcome().is_some() {
            break;
        }
    }
    assert_eq!(sim.mission.outcome(), Some(Outcome::SafeEnd(SafeEndReason::VehicleLost)));
    assert!(!out.contains(&Action::Land));
}

#[test]
fn follow_mission_tracks_at_its_height_and_never_lands() {
    let mut config = AgentConfig::default();
    config.mission.kind = MissionKind::Follow;
    let mut sim = Sim::new(config);
    sim.run_until(Stage::Search, false, 20.0);
    assert!((sim.height - 1.0).abs() < 0.35);
    sim.run_until(Stage::Follow, true, 1.0);
    for _ in 0..600 {
        sim.frame(true);
    }
    assert_eq!(sim.mission.stage(), Stage::Follow);
    assert!((sim.height - 1.0).abs() < 0.1);
    // Guidance brought it over the pad (which lies ahead and left of the start).
    assert!((sim.pos - sim.pad).norm() < 0.03, "{:?} against the pad at {:?}", sim.pos, sim.pad);
}

/// Takes the scripted vehicle to the start of the final descent over a still pad.
fn to_descend(config: AgentConfig) -> Sim {
    let mut sim = Sim::new(config);
    sim.run_until(Stage::Search, false, 20.0);
    sim.run_until(Stage::Descend, true, 20.0);
    sim
}

#[test]
fn the_gate_holds_the_descent_while_the_touchdown_would_miss_the_centre() {
    let mut sim = to_descend(AgentConfig::default());
    // The pad jumps 0.5 m aside. The innovation gate first takes it for an outlier;
    // once the filter restarts on it (7 frames), the descent stops...
    sim.pad += Vector2::new(0.0, 0.5);
    let mut held_at = None;
    for i in 0..15 {
        let out = sim.frame(true);
        if out.iter().any(|a| matches!(a, Action::VelocityBody { down, .. } if *down == 0.0)) {
            held_at = Some(i);
            break;
        }
    }
    assert!(held_at.is_some_and(|i| i >= 6), "held at frame {held_at:?}");
    assert_eq!(sim.mission.stage(), Stage::Descend);
    // ... and goes on once guidance has the vehicle over the centre: it lands there.
    sim.run_until(Stage::Landed, true, 30.0);
    assert!((sim.pos - sim.pad).norm() < 0.05, "landed {:?} off", sim.pos - sim.pad);
    assert_eq!(sim.mission.aborts(), 0);
}

#[test]
fn below_the_commit_height_a_failing_gate_aborts_and_climbs_and_counts() {
    let mut sim = to_descend(AgentConfig::default());
    sim.run_until(Stage::Commit, true, 20.0);
    // The deck swerves 0.6 m while the pad is still in view: no landing on its edge.
    sim.pad += Vector2::new(0.6, 0.0);
    let mut out = Vec::new();
    for _ in 0..10 {
        out = sim.frame(true);
        if sim.mission.stage() != Stage::Commit {
            break;
        }
    }
    assert_eq!(sim.mission.stage(), Stage::Approach, "{out:?}");
    assert_eq!(sim.mission.aborts(), 1);
    assert!(out.iter().any(|a| matches!(a, Action::VelocityBody { down, .. } if *down < 0.0)), "{out:?}");
    assert!(out.iter().any(|a| *a == Action::Value(vision_contract::telemetry::ABORTS_VALUE, 1.0)));
    // It comes down again and lands on the centre.
    sim.run_until(Stage::Landed, true, 40.0);
    assert!((sim.pos - sim.pad).norm() < 0.05);
    // The paper's agent, without the gate, would have landed on what it saw.
    let mut config = AgentConfig::default();
    config.gate.enabled = false;
    let mut sim = to_descend(config);
    sim.run_until(Stage::Commit, true, 20.0);
    sim.pad += Vector2::new(0.5, 0.0);
    for _ in 0..10 {
        sim.frame(true);
    }
    assert!(matches!(sim.mission.stage(), Stage::Commit | Stage::Touchdown | Stage::Landed), "{:?}", sim.mission.stage());
}

#[test]
fn a_loss_mid_descent_resumes_the_descent_without_the_two_second_stages() {
    let mut sim = to_descend(AgentConfig::default());
    sim.run_until(Stage::Lost, false, 1.0);
    sim.frame(true);
    assert_eq!(sim.mission.stage(), Stage::Descend, "resumed where it was");
    // The paper's flow goes back to APPROACH and its 2 s hold.
    let mut config = AgentConfig::default();
    config.guidance.resume_without_hold = false;
    let mut sim = to_descend(config);
    sim.run_until(Stage::Lost, false, 1.0);
    sim.frame(true);
    assert_eq!(sim.mission.stage(), Stage::Approach);
}

#[test]
fn a_follow_stage_interrupted_late_keeps_the_hold_it_served() {
    let mut sim = Sim::new(AgentConfig::default());
    sim.run_until(Stage::Search, false, 20.0);
    sim.run_until(Stage::Follow, true, 1.0);
    for _ in 0..45 {
        sim.frame(true); // 1.5 s of the 2 s hold
    }
    sim.run_until(Stage::Lost, false, 1.0);
    sim.frame(true);
    assert_eq!(sim.mission.stage(), Stage::Follow);
    let rest = sim.run_until(Stage::Approach, true, 3.0);
    assert!(rest < 1.0, "waited {rest} s more instead of the 0.5 s left");
}

#[test]
fn when_lost_it_chases_the_predicted_platform() {
    let mut sim = Sim::new(AgentConfig::default());
    sim.run_until(Stage::Search, false, 20.0);
    sim.run_until(Stage::Follow, true, 1.0);
    // The pad drives north at 2 m/s and the vehicle follows it.
    for _ in 0..150 {
        sim.pad.x += 2.0 * FRAME_US as f64 * 1e-6;
        sim.frame(true);
    }
    // Gone from view: the vehicle keeps after it, where the filter says it goes.
    for _ in 0..30 {
        sim.pad.x += 2.0 * FRAME_US as f64 * 1e-6;
        sim.frame(false);
    }
    assert_eq!(sim.mission.stage(), Stage::Lost);
    assert!((sim.vel.x - 2.0).abs() < 0.3 && (sim.pos - sim.pad).norm() < 0.3, "{:?} {:?} {:?}", sim.vel, sim.pos, sim.pad);
}

#[test]
fn setpoints_stay_under_the_vehicles_speed_limit() {
    let mut sim = Sim::new(AgentConfig::default());
    sim.status.xy_speed_limit_mps = Some(3.0);
    sim.run_until(Stage::Search, false, 20.0);
    sim.pad = Vector2::new(1.5, 1.5);
    let mut fastest: f64 = 0.0;
    for _ in 0..60 {
        sim.pad.x += 5.0 * FRAME_US as f64 * 1e-6;
        for a in sim.frame(true) {
            if let Action::VelocityBody { forward, right, .. } = a {
                fastest = fastest.max(forward.hypot(right));
            }
        }
    }
    assert!(fastest > 2.9 && fastest <= 3.0 + 1e-9, "fastest setpoint {fastest} m/s");
}

/// The intercepting guidance's integral term (m/s, NED).
fn integral_term(sim: &Sim) -> Vector2<f64> {
    sim.mission.integral * sim.mission.config.guidance.ki
}

/// A pad running off at 5 m/s from a vehicle held to 3 m/s, the error rule off (any
/// error integrates): how much the integral term grows from the first setpoint at
/// the limit to the end, two seconds later.
fn integral_growth_at_the_speed_limit(hold_when_saturated: bool) -> f64 {
    let mut config = AgentConfig::default();
    config.guidance.integral_max_error_m = 0.0;
    config.guidance.integral_hold_when_saturated = hold_when_saturated;
    let mut sim = Sim::new(config);
    sim.status.xy_speed_limit_mps = Some(3.0);
    sim.run_until(Stage::Search, false, 20.0);
    sim.pad = sim.pos + Vector2::new(0.5, 0.0);
    let mut at_limit = None;
    for _ in 0..60 {
        sim.pad.x += 5.0 * FRAME_US as f64 * 1e-6;
        let out = sim.frame(true);
        let clipped = out.iter().any(|a| matches!(a, Action::VelocityBody { forward, right, .. } if forward.hypot(*right) > 3.0 - 1e-9));
        if clipped && at_limit.is_none() {
            at_limit = Some(integral_term(&sim).norm());
        }
    }
    let at_limit = at_limit.expect("no setpoint reached the speed limit");
    integral_term(&sim).norm() - at_limit
}

#[test]
fn a_command_clipped_at_the_speed_limit_does_not_wind_the_integral_up() {
    let held = integral_growth_at_the_speed_limit(true);
    assert!(held.abs() < 1e-9, "the integral term grew {held:.3} m/s at the limit");
    // Without the rule the error of a pad it cannot catch winds it up.
    let free = integral_growth_at_the_speed_limit(false);
    assert!(free > 0.3, "without the rule the integral term grew only {free:.3} m/s");
}

/// A still pad 3 m to the north of a vehicle searching at 4 m: how far past the pad
/// (north of it) the vehicle flies while it closes in.
fn overshoot_of_a_3_m_step(integral_max_error_m: f64) -> f64 {
    let mut config = AgentConfig::default();
    config.guidance.integral_max_error_m = integral_max_error_m;
    let mut sim = Sim::new(config);
    sim.run_until(Stage::Search, false, 20.0);
    sim.pad = sim.pos + Vector2::new(3.0, 0.0);
    let mut past: f64 = 0.0;
    for _ in 0..300 {
        sim.frame(true);
        past = past.max(sim.pos.x - sim.pad.x);
    }
    past
}

#[test]
fn a_large_error_is_closed_without_winding_the_integral_up() {
    let held = overshoot_of_a_3_m_step(0.3);
    let free = overshoot_of_a_3_m_step(0.0);
    assert!(held < 0.1, "{held:.3} m past the pad with the error rule");
    assert!(free > 2.0 * held && free > 0.1, "{free:.3} m past the pad without the rule ({held:.3} m with)");
}

/// The wind pushes the vehicle 0.2 m/s west: the position gain alone (1.33/s at the
/// 1 m follow height) leaves it 0.15 m downwind. Followed (not landed on) for 40 s,
/// the integral closes over kp/ki, 9 s. The integral term and the distance left.
fn in_a_steady_drift(integral_max_error_m: f64) -> (Vector2<f64>, f64) {
    let mut config = AgentConfig::default();
    config.mission.kind = MissionKind::Follow;
    config.guidance.integral_max_error_m = integral_max_error_m;
    // The integral alone against the drift: the shortfall fed back would cut it to a
    // third, under the error rule's limit.
    config.guidance.velocity_shortfall_gain = 0.0;
    let mut sim = Sim::new(config);
    sim.drift = Vector2::new(0.0, -0.2);
    sim.run_until(Stage::Search, false, 20.0);
    sim.pad = sim.pos;
    for _ in 0..1200 {
        sim.frame(true);
    }
    (integral_term(&sim), (sim.pos - sim.pad).norm())
}

/// The last value of `name` the mission sent (NAMED_VALUE_FLOAT).
fn last_value(sim: &Sim, name: &str) -> Option<f64> {
    sim.log.iter().rev().find_map(|a| match a {
        Action::Value(n, v) if *n == name => Some(*v),
        _ => None,
    })
}

#[test]
fn the_shortfall_fed_back_is_recorded_and_the_observer_only_when_it_is_on() {
    let follow_in_drift = |config: AgentConfig| {
        let mut sim = Sim::new(config);
        sim.drift = Vector2::new(0.0, -0.2);
        sim.run_until(Stage::Search, false, 20.0);
        sim.pad = sim.pos;
        for _ in 0..300 {
            sim.frame(true);
        }
        sim
    };
    let mut config = AgentConfig::default();
    config.mission.kind = MissionKind::Follow;
    let sim = follow_in_drift(config.clone());
    // The wind takes 0.2 m/s west off what the vehicle is told: the feedback adds east.
    let east = last_value(&sim, "sf_ve").expect("no shortfall recorded");
    assert!(east > 0.05 && last_value(&sim, "sf_vn").is_some_and(|n| n.abs() < 0.05), "sf_ve {east}");
    assert_eq!(last_value(&sim, "dob_ve"), None, "the observer is off by default");

    config.guidance.velocity_shortfall_gain = 0.0;
    config.guidance.disturbance_tau_s = 0.3;
    let sim = follow_in_drift(config);
    assert_eq!(last_value(&sim, "sf_ve"), None, "no shortfall with its gain at 0");
    assert!(last_value(&sim, "dob_ve").is_some(), "the observer's term is recorded when it is on");
}

#[test]
fn the_landing_target_is_where_the_autopilots_own_frame_has_the_pad() {
    // The autopilot's position has drifted 0.4 m north, 0.2 m west of the integrated
    // one the agent flies in: its precision landing wants the pad in its own frame.
    let mut sim = Sim::new(AgentConfig::default());
    sim.local_from_agent_xy = Vector2::new(0.4, -0.2);
    sim.run_until(Stage::Search, false, 20.0);
    for _ in 0..60 {
        sim.frame(true);
    }
    let target = sim.log.iter().rev().find_map(|a| match a {
        Action::LandingTarget { pos_in_ned, .. } => Some(*pos_in_ned),
        _ => None,
    });
    let target = target.expect("no LANDING_TARGET");
    let in_local = sim.pad + sim.local_from_agent_xy;
    assert!((target.xy() - in_local).norm() < 0.02, "LANDING_TARGET at {:?}, the pad at {in_local:?} in the autopilot's frame", target.xy());
}

#[test]
fn a_small_steady_error_is_integrated_away() {
    let (term, off) = in_a_steady_drift(0.3);
    assert!((term - Vector2::new(0.0, 0.2)).norm() < 0.03, "integral term {term:?} against a 0.2 m/s drift");
    assert!(off < 0.05, "{off:.3} m from the pad");
    // An error over the limit is not integrated: the drift holds the vehicle off.
    let (term, off) = in_a_steady_drift(0.1);
    assert!(term.norm() < 0.01 && off > 0.12, "integral term {term:?}, {off:.3} m from the pad with a 0.1 m limit");
}

#[test]
fn late_telemetry_holds_the_descent_until_it_comes_in_time_again() {
    let mut sim = to_descend(AgentConfig::default());
    for _ in 0..5 {
        sim.frame(true);
    }
    // The link slows down: the telemetry is 0.8 s late.
    sim.telemetry_age_us = 800_000;
    let h0 = sim.height;
    for _ in 0..60 {
        let out = sim.frame(true);
        assert!(out.iter().any(|a| matches!(a, Action::VelocityBody { down, .. } if *down == 0.0)), "{out:?}");
    }
    assert_eq!(sim.mission.stage(), Stage::Descend);
    assert!((sim.height - h0).abs() < 1e-9, "went from {h0} to {} m", sim.height);
    // In time again: down it goes, and lands.
    sim.telemetry_age_us = 0;
    sim.run_until(Stage::Landed, true, 30.0);
    assert!((sim.pos - sim.pad).norm() < 0.05);
}

/// Sees a pad that seems to move at 9 m/s for three frames (a bad pose: the filter
/// has barely started), then never again; returns how far from where the pad was
/// last seen the vehicle is 3 s later.
fn after_a_phantom(config: AgentConfig) -> f64 {
    let mut sim = Sim::new(config);
    sim.run_until(Stage::Search, false, 20.0);
    for _ in 0..3 {
        sim.pad.x += 0.3;
        sim.frame(true);
    }
    let last_seen = sim.pad;
    sim.run_until(Stage::Lost, false, 1.0);
    for _ in 0..90 {
        sim.frame(false);
    }
    assert_eq!(sim.mission.stage(), Stage::Lost);
    (sim.pos - last_seen).norm()
}

#[test]
fn the_chase_seeks_where_the_pad_was_when_the_filter_does_not_know_its_velocity() {
    let off = after_a_phantom(AgentConfig::default());
    assert!(off < 0.5, "{off:.2} m from where the pad was last seen");
    // Chasing whatever the filter says, it would have flown off after the phantom.
    let mut config = AgentConfig::default();
    config.guidance.chase_min_track_s = 0.0;
    config.guidance.chase_max_vel_sigma_mps = 100.0;
    let off = after_a_phantom(config);
    assert!(off > 3.0, "{off:.2} m from where the pad was last seen, chasing the phantom");
}

#[test]
fn a_long_loss_ends_the_chase_where_the_prediction_is_no_longer_worth_following() {
    let mut sim = Sim::new(AgentConfig::default());
    sim.run_until(Stage::Search, false, 20.0);
    sim.run_until(Stage::Follow, true, 1.0);
    for _ in 0..150 {
        sim.pad.x += 2.0 * FRAME_US as f64 * 1e-6;
        sim.frame(true);
    }
    // Lost for 9 s: it chases at the platform's speed at first, then holds.
    let mut speeds = Vec::new();
    for _ in 0..270 {
        sim.frame(false);
        speeds.push(sim.vel.norm());
    }
    assert_eq!(sim.mission.stage(), Stage::Lost);
    assert!((speeds[60] - 2.0).abs() < 0.3, "chasing at {:.2} m/s 2 s after the loss", speeds[60]);
    let sigma = sim.mission.filter.predict_ahead(sim.t, sim.mission.config.guidance.lost_accel_horizon_s).unwrap().pos_sigma_m;
    assert!(sigma > sim.mission.config.guidance.chase_max_sigma_m, "{sigma}");
    assert!(speeds[269] < 0.3, "still at {:.2} m/s after 9 s", speeds[269]);
}

/// A platform driving at `speed` on `track_deg` (from north, clockwise) for 12 s,
/// followed (a follow mission: the point pad of the script cannot be landed on and
/// driven on): the vehicle's final yaw (degrees) and its distance from the pad.
fn chase_on_track(mut config: AgentConfig, speed: f64, track_deg: f64) -> (f64, f64) {
    config.mission.kind = MissionKind::Follow;
    let mut sim = Sim::new(config);
    sim.pad = Vector2::zeros();
    sim.run_until(Stage::Search, false, 20.0);
    sim.run_until(Stage::Follow, true, 1.0);
    let along = nalgebra::Rotation2::new(track_deg.to_radians()) * Vector2::x();
    for _ in 0..360 {
        sim.pad += along * speed * FRAME_US as f64 * 1e-6;
        sim.frame(true);
    }
    (sim.yaw.to_degrees(), (sim.pad - sim.pos).norm())
}

#[test]
fn the_wide_axis_turns_along_a_fast_track_by_the_nearer_way_and_tracking_holds() {
    // The webcam's wide axis is the body's right: along a track to the north the
    // heading is east or west; to the north-east (45 deg), the nearer is -45 deg.
    for (track_deg, want_yaw_deg) in [(0.0, -90.0), (45.0, -45.0), (100.0, 10.0), (-30.0, 60.0)] {
        let (yaw, off) = chase_on_track(yawing(), 4.0, track_deg);
        let error = (yaw - want_yaw_deg + 90.0).rem_euclid(180.0) - 90.0;
        assert!(error.abs() < 3.0, "track {track_deg} deg: yaw {yaw:.1} deg, want {want_yaw_deg} (mod 180)");
        assert!(yaw.abs() <= 91.0, "track {track_deg} deg: turned {yaw:.1} deg, the longer way");
        assert!(off < 0.3, "track {track_deg} deg: {off:.2} m off the pad while turning");
    }
}

#[test]
fn in_a_turn_the_heading_keeps_up_with_the_track() {
    // 4 m/s on a 10 m circle: the track turns at 0.4 rad/s, which a heading closed
    // on its error alone (gain 1/s) lags by 23 deg.
    let mut config = yawing();
    config.mission.kind = MissionKind::Follow;
    let mut sim = Sim::new(config);
    sim.pad = Vector2::zeros();
    sim.run_until(Stage::Search, false, 20.0);
    sim.run_until(Stage::Follow, true, 1.0);
    let (speed, radius) = (4.0, 10.0);
    let mut angle: f64 = 0.0;
    let centre = Vector2::new(0.0, radius);
    let mut worst: f64 = 0.0;
    for frame in 0..600 {
        angle += speed / radius * FRAME_US as f64 * 1e-6;
        // Clockwise seen from above (north, then east): the track's heading is `angle`.
        sim.pad = centre + Vector2::new(angle.sin(), -angle.cos()) * radius;
        sim.frame(true);
        if frame > 300 {
            // The wide axis (the body's right) along the track: yaw = track - 90 deg.
            let error = (angle - std::f64::consts::FRAC_PI_2 - sim.yaw + std::f64::consts::FRAC_PI_2).rem_euclid(std::f64::consts::PI) - std::f64::consts::FRAC_PI_2;
            worst = worst.max(error.abs());
        }
    }
    assert!(worst.to_degrees() < 8.0, "the wide axis {:.1} deg off the track", worst.to_degrees());
}

/// The default agent with yaw along the track turned on (it is off by default).
fn yawing() -> AgentConfig {
    let mut config = AgentConfig::default();
    config.guidance.yaw_along_track = true;
    config
}

#[test]
fn no_yaw_for_a_slow_platform_nor_for_the_paper_nor_by_default() {
    let (yaw, _) = chase_on_track(yawing(), 1.0, 0.0);
    assert_eq!(yaw, 0.0);
    let mut paper = yawing();
    paper.guidance.mode = GuidanceMode::Pid;
    let (yaw, _) = chase_on_track(paper, 4.0, 0.0);
    assert_eq!(yaw, 0.0);
    let (yaw, _) = chase_on_track(AgentConfig::default(), 4.0, 0.0);
    assert_eq!(yaw, 0.0);
}

#[test]
fn the_wide_axis_comes_from_the_cameras_mount_and_size() {
    let path = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../fixtures/cameras/logitech-640x480.toml");
    let mut camera = vision_contract::camera::CameraModel::load(&path).unwrap();
    let mut mission = Mission::new(&AgentConfig::default());
    mission.set_camera(&camera.body_from_camera(), camera.width, camera.height);
    assert!((mission.wide_axis_in_body_rad - std::f64::consts::FRAC_PI_2).abs() < 1e-9, "{}", mission.wide_axis_in_body_rad);
    // Held in portrait, its wide axis is the image's y: the body's back.
    mission.set_camera(&camera.body_from_camera(), camera.height, camera.width);
    assert!((mission.wide_axis_in_body_rad.abs() - std::f64::consts::PI).abs() < 1e-9, "{}", mission.wide_axis_in_body_rad);
    // Mounted turned by 90 degrees about its axis: the image's x lies along the body.
    camera.mount.yaw_deg = 90.0;
    mission.set_camera(&camera.body_from_camera(), camera.width, camera.height);
    let along_body = (mission.wide_axis_in_body_rad + std::f64::consts::FRAC_PI_2).rem_euclid(std::f64::consts::PI) - std::f64::consts::FRAC_PI_2;
    assert!(along_body.abs() < 1e-9, "{}", mission.wide_axis_in_body_rad);
}

#[test]
fn a_large_error_is_closed_at_the_speed_the_vehicle_can_still_stop_from() {
    let (gain, accel) = (1.5, 4.0);
    // Linear up to a / kp^2 (1.78 m), and the same on either side of it.
    let linear_m = accel / (gain * gain);
    for d in [0.1, 1.0, linear_m] {
        let v = closing_velocity(&Vector2::new(d, 0.0), gain, accel);
        assert!((v.x - gain * d).abs() < 1e-9, "{d} m: {v}");
    }
    let just_past = closing_velocity(&Vector2::new(linear_m + 1e-6, 0.0), gain, accel);
    assert!((just_past.x - gain * linear_m).abs() < 1e-4, "{just_past}");
    // Far off: faster than linear would dare near the pad, slower than linear far
    // off, and never faster than the vehicle could stop from in the distance left.
    for d in [3.0, 6.0, 12.0] {
        let v = closing_velocity(&Vector2::new(0.0, -d), gain, accel);
        assert!(v.x == 0.0 && v.y < 0.0, "{v}");
        assert!(v.norm() < gain * d && v.norm() * v.norm() / (2.0 * accel) <= d, "{d} m: {v}");
    }
    // Off (0) it is the gain at every distance.
    assert_eq!(closing_velocity(&Vector2::new(12.0, 0.0), gain, 0.0), Vector2::new(18.0, 0.0));
}

/// A follow mission that has climbed over a still pad at the origin and follows it.
fn following_a_pad_below(mut config: AgentConfig) -> Sim {
    config.mission.kind = MissionKind::Follow;
    let mut sim = Sim::new(config);
    sim.pad = Vector2::zeros();
    sim.run_until(Stage::Search, false, 20.0);
    sim.run_until(Stage::Follow, true, 1.0);
    sim
}

/// Follows a pad at 1 m on a clockwise circle (north, then east) and returns the
/// last setpoint's acceleration (heading frame) and the centre's direction in it.
fn follow_circle(config: AgentConfig, speed: f64, radius: f64) -> (Option<Vector2<f64>>, Vector2<f64>) {
    let mut sim = following_a_pad_below(config);
    let centre = Vector2::new(0.0, radius);
    let mut angle: f64 = 0.0;
    let mut accel = None;
    for _ in 0..450 {
        angle += speed / radius * FRAME_US as f64 * 1e-6;
        sim.pad = centre + Vector2::new(angle.sin(), -angle.cos()) * radius;
        for a in sim.frame(true) {
            if let Action::VelocityBody { accel: a, .. } = a {
                accel = a;
            }
        }
    }
    let to_centre = nalgebra::Rotation2::new(-sim.yaw) * (centre - sim.pad).normalize();
    (accel, to_centre)
}

#[test]
fn the_platforms_acceleration_goes_out_with_the_setpoint_when_configured() {
    // 4 m/s on a 10 m circle: 1.6 m/s^2 towards the centre.
    let mut config = AgentConfig::default();
    config.guidance.accel_feedforward_max_mps2 = 6.0;
    let (accel, to_centre) = follow_circle(config.clone(), 4.0, 10.0);
    let accel = accel.expect("an acceleration with the setpoint");
    assert!((accel.norm() - 1.6).abs() < 0.25 && accel.normalize().dot(&to_centre) > 0.97, "{accel} against {to_centre}");
    // Capped at the configured limit: 8 m/s on 10 m is 6.4 m/s^2.
    config.guidance.accel_feedforward_max_mps2 = 3.0;
    let (accel, _) = follow_circle(config, 8.0, 10.0);
    assert!(accel.is_some_and(|a| a.norm() <= 3.0 + 1e-9), "{accel:?}");
    // A filter that doubts its acceleration more than the limit (1 m/s^2 is under
    // the jerk model's steady doubt) feeds forward less of it.
    let mut doubting = AgentConfig::default();
    doubting.guidance.accel_feedforward_max_mps2 = 6.0;
    doubting.guidance.accel_feedforward_max_sigma_mps2 = 1.0;
    let (faded, _) = follow_circle(doubting, 4.0, 10.0);
    assert!(faded.is_some_and(|a| a.norm() < 1.6 - 0.25), "{faded:?}");
    // Not by default, nor for the paper's PID.
    assert_eq!(follow_circle(AgentConfig::default(), 4.0, 10.0).0, None);
    let mut paper = AgentConfig::default();
    paper.guidance.mode = GuidanceMode::Pid;
    paper.guidance.accel_feedforward_max_mps2 = 6.0;
    assert_eq!(follow_circle(paper, 4.0, 10.0).0, None);
}

/// The along-track gap (vehicle ahead: positive) 0.6 s and 6 s after a pad under a
/// vehicle following it at 1 m starts speeding up at 2 m/s^2 (to the north).
fn gap_after_speed_up(config: AgentConfig) -> (f64, f64) {
    let mut sim = following_a_pad_below(config);
    for _ in 0..60 {
        sim.frame(true);
    }
    let (mut speed, mut gaps) = (0.0_f64, Vec::new());
    for frame in 1..=180 {
        let dt = FRAME_US as f64 * 1e-6;
        speed = (speed + 2.0 * dt).min(6.0);
        sim.pad.x += speed * dt;
        sim.frame(true);
        if frame == 18 || frame == 180 {
            gaps.push(sim.pos.x - sim.pad.x);
        }
    }
    (gaps[0], gaps[1])
}

#[test]
fn the_view_leads_a_speed_up_by_the_lean_it_will_take() {
    // The vehicle that follows a rover speeding up at 2 m/s^2 leans 11.5 deg and its
    // camera looks 0.2 m behind it at 1 m: the lead puts it ahead of the pad by a
    // share of that (the offset fades below 1.5 m) as soon as the filter sees the
    // acceleration, and gives it back as the low-passed attitude takes over (the
    // test's vehicle never leans: the lead fades to none).
    // The shortfall measured against the lagged command (on a slow platform) answers the
    // speed-up later: off, so that only the lead differs.
    let mut without = AgentConfig::default();
    without.guidance.velocity_shortfall_lag_s = 0.0;
    let mut config = without.clone();
    config.guidance.view_accel_lead = true;
    let (early, late) = gap_after_speed_up(config);
    let (early_without, late_without) = gap_after_speed_up(without);
    assert!(early > early_without + 0.03, "ahead by {early:.3} m with the lead, {early_without:.3} m without");
    assert!((late - late_without).abs() < 0.03, "{late:.3} m with the lead once the speed-up is old, {late_without:.3} m without");
}

/// The view offset's height (`view_faded_height`) and its rate per metre, linear and
/// smooth: the rate fed forward is the height's own slope, and the smooth fade ends
/// with no slope, so the aim point stops moving where the offset ends.
#[test]
fn the_view_offset_fades_with_the_height_and_its_rate_is_its_slope() {
    for smooth in [false, true] {
        let mut config = AgentConfig::default();
        config.guidance.view_fade_smooth = smooth;
        let mission = Mission::new(&config);
        let (none, full) = (config.guidance.view_none_height_m, config.guidance.view_full_height_m);
        assert_eq!(mission.view_faded_height(Some(none - 0.1)), (0.0, 0.0));
        assert_eq!(mission.view_faded_height(Some(full + 1.0)), (full + 1.0, 1.0));
        for k in 1..20 {
            let h = none + (full - none) * k as f64 / 20.0;
            let (g, per_m) = mission.view_faded_height(Some(h));
            let slope = (mission.view_faded_height(Some(h + 1e-6)).0 - mission.view_faded_height(Some(h - 1e-6)).0) / 2e-6;
            assert!(g > 0.0 && g < h && (per_m - slope).abs() < 1e-5, "smooth {smooth} at {h}: {g} {per_m} against {slope}");
        }
        let (_, at_end) = mission.view_faded_height(Some(none + 1e-4));
        if smooth {
            assert!(at_end < 1e-3, "the smooth fade ends moving at {at_end} per m");
        } else {
            assert!((at_end - none / (full - none)).abs() < 1e-3, "{at_end}");
        }
    }
}

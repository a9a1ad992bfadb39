//! The paper's flowchart as a state machine fed one frame at a time, with simulated
//! time from the frames' capture times and no I/O: stream setpoints, arm, OFFBOARD,
//! climb, search, follow at 4 m, after 2 s of continuous detection go to 2 m, after
//! 2 s more descend and land, disarm on touchdown; when the pad is lost keep the last
//! horizontal velocity and climb, and resume when it is found again. Timeouts end the
//! mission safely.

use nalgebra::{UnitQuaternion, Vector2, Vector3};

use crate::config::{AgentConfig, GuidanceConfig, GuidanceMode, MissionKind};
use crate::estimate::{Fold, Measurement, PadFilter, PadRelative, PlatformEstimate, VehicleSample};
use crate::pid::{Pid, PidGains};

mod touchdown;
mod velocity_trim;
use touchdown::TouchdownSense;
use velocity_trim::{DisturbanceObserver, ShortfallFeedback, VelocityTrim};

/// A missed detection shorter than this is not a loss: one noisy frame does not reset
/// the paper's 2-second counters.
const LOSS_GRACE_US: u64 = 250_000;
/// Commands are repeated this often until the vehicle reports them done.
const COMMAND_RETRY_US: u64 = 1_000_000;
/// Standard gravity, m/s^2: the lean a horizontal acceleration takes is atan(a / g).
const GRAVITY_MPS2: f64 = 9.80665;

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Stage {
    WaitVehicle,
    Prestream,
    Arming,
    EnterOffboard,
    Climb,
    Search,
    /// Land mission: following at the search height. Follow mission: tracking.
    Follow,
    Approach,
    Descend,
    /// Below the commit height: land on whatever the camera sees.
    Commit,
    Lost,
    Touchdown,
    Landed,
    SafeEnd,
}

impl Stage {
    pub fn code(self) -> f64 {
        self as u8 as f64
    }

    /// The name the rig's reviews show (the code indexes the contract's list).
    pub fn name(self) -> &'static str {
        vision_contract::telemetry::STAGES[self as usize]
    }
}

/// Why a mission ended safely instead of landing.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum SafeEndReason {
    PadLost,
    PadNeverFound,
    VehicleLost,
    CameraLost,
}

impl SafeEndReason {
    /// The agent's exit status for it.
    pub fn exit_code(self) -> u8 {
        match self {
            SafeEndReason::PadLost | SafeEndReason::PadNeverFound => 3,
            SafeEndReason::VehicleLost => 4,
            SafeEndReason::CameraLost => 5,
        }
    }
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Outcome {
    Landed,
    SafeEnd(SafeEndReason),
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Severity {
    Info,
    Warning,
    Critical,
}

/// What the mission wants sent.
#[derive(Debug, Clone, PartialEq)]
pub enum Action {
    /// SET_POSITION_TARGET_LOCAL_NED in MAV_FRAME_BODY_NED: velocities forward, right,
    /// down (m/s) and the yaw rate (rad/s, clockwise seen from above; 0 but while the
    /// intercepting guidance turns the camera along a fast platform's track). `accel`,
    /// when set, is the horizontal acceleration fed forward (m/s^2, forward and right):
    /// the platform's own, so that the vehicle leans into a turn or a speed change as
    /// the platform does instead of after its velocity has fallen behind.
    VelocityBody { forward: f64, right: f64, down: f64, yaw_rate: f64, accel: Option<Vector2<f64>> },
    Arm,
    Disarm,
    /// Disarm even though the autopilot does not think it has landed (PX4's forced
    /// disarm): the agent felt the touchdown itself.
    ForceDisarm,
    SetOffboard,
    Land,
    /// LANDING_TARGET in MAV_FRAME_LOCAL_NED (the vehicle's local frame).
    LandingTarget { pos_in_ned: Vector3<f64>, angle_x: f64, angle_y: f64, distance: f64 },
    Value(&'static str, f64),
    Status(Severity, String),
}

/// The vehicle as the mission needs it, from its telemetry.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct VehicleStatus {
    pub last_heartbeat_us: Option<u64>,
    pub armed: bool,
    pub offboard: bool,
    pub on_ground: bool,
    /// The vehicle's horizontal speed limit (its MPC_XY_VEL_MAX), once it has said.
    pub xy_speed_limit_mps: Option<f64>,
}

/// One frame's worth of input.
#[derive(Debug, Clone)]
pub struct FrameInput {
    pub time_us: u64,
    pub status: VehicleStatus,
    /// The vehicle at the capture time, when its telemetry has arrived (run on past
    /// late telemetry: see its `telemetry_age_us`).
    pub vehicle: Option<VehicleSample>,
    /// The pad relative to the vehicle, when a bundle was seen in this frame (a frozen
    /// camera's repeated image sees nothing).
    pub pad: Option<PadRelative>,
    /// Pad positions placed with the telemetry of their own capture times (this frame's
    /// when its telemetry came in time, earlier frames' whose telemetry came late), in
    /// capture order: what the platform filter is fed.
    pub measurements: Vec<Measurement>,
}

impl FrameInput {
    /// A frame whose telemetry came in time: its sighting, if any, is its measurement.
    pub fn in_time(time_us: u64, status: VehicleStatus, vehicle: Option<VehicleSample>, pad: Option<PadRelative>) -> Self {
        let measurements = match (vehicle, pad) {
            (Some(vehicle), Some(pad)) => vec![Measurement { time_us, vehicle, pad }],
            _ => Vec::new(),
        };
        Self { time_us, status, vehicle, pad, measurements }
    }
}

pub struct Mission {
    config: AgentConfig,
    stage: Stage,
    stage_since_us: u64,
    /// The stage a loss interrupted, to resume.
    resume: Stage,
    last_seen_us: Option<u64>,
    /// Start of the current run of continuous detection.
    seen_since_us: Option<u64>,
    last_command_us: Option<u64>,
    last_time_us: Option<u64>,
    last_horizontal: Vector2<f64>,
    /// Where the vehicle holds while it climbs and searches (local NED).
    hold_xy: Option<Vector2<f64>>,
    /// The agent's own sense of touchdown in the final descent.
    touchdown: TouchdownSense,
    /// What the vehicle falls short of the commanded velocity by, added back.
    velocity_trim: VelocityTrim,
    shortfall_feedback: ShortfallFeedback,
    disturbance: DisturbanceObserver,
    pid: [Pid; 2],
    filter: PadFilter,
    /// The intercepting guidance's integral of the position error (local NED, m s).
    integral: Vector2<f64>,
    /// The ground offset of the camera's view per metre of height (NED, horizontal),
    /// from the attitude, low-passed.
    view_slope: Vector2<f64>,
    /// The same slope of the view a vehicle flying the platform's estimated
    /// acceleration would have, low-passed as `view_slope` is.
    accel_view_slope: Vector2<f64>,
    /// Hold already served in the stage a loss interrupted, credited when it resumes.
    hold_credit_s: f64,
    /// Landings abandoned below the commit height because the gate failed.
    aborts: u32,
    /// Measurements the estimator's innovation gate rejected.
    rejected: u32,
    /// The direction of the image's wide axis in the body's horizontal plane (rad from
    /// the body's forward axis, clockwise seen from above): what yaw along the track
    /// turns along it.
    wide_axis_in_body_rad: f64,
    /// The yaw rate last commanded: the vehicle turns the body-frame velocity into NED
    /// with its yaw at receipt, which is this much further on than the frame's.
    last_yaw_rate: f64,
    /// This frame's acceleration feed-forward (heading frame), when guidance gives one.
    accel_feedforward: Option<Vector2<f64>>,
    /// This frame's error to the intercepting guidance's aim point (NED), when it ran:
    /// recorded beside the integral so that a record shows what wound it up.
    aim_error: Option<Vector2<f64>>,
    /// This frame's shortfall feedback and disturbance observer terms (NED, m/s), when
    /// the intercepting guidance ran: recorded, so a record shows what each added.
    feedback_terms: Option<(Vector2<f64>, Vector2<f64>)>,
    outcome: Option<Outcome>,
}

/// What the landing gate sees at one frame.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct GateCheck {
    /// The horizontal distance from the pad's centre the vehicle would touch down at:
    /// the error now, carried forward by the relative velocity over the time to
    /// touchdown (at most the vehicle's lag twice: guidance corrects it after that),
    /// plus the configured standard deviations of the estimate.
    pub predicted_error_m: f64,
    pub time_to_touchdown_s: f64,
}

/// The chase's prediction moved ahead along the track by the creep since
/// `chase_creep_after_s` after the loss (`chase_creep_accel_mps2`, up to
/// `chase_creep_max_mps`): the surplus speed ramps up, the lead is its integral.
fn creep_ahead(g: &GuidanceConfig, mut platform: PlatformEstimate, lost_s: f64) -> PlatformEstimate {
    let speed = platform.vel.norm();
    let (a, max) = (g.chase_creep_accel_mps2, g.chase_creep_max_mps);
    if a <= 0.0 || max <= 0.0 || speed <= g.behind_speed_mps {
        return platform;
    }
    let along = platform.vel / speed;
    let ramp_s = max / a;
    let t = (lost_s - g.chase_creep_after_s).max(0.0);
    let (surplus, lead) = if t < ramp_s { (a * t, 0.5 * a * t * t) } else { (max, 0.5 * a * ramp_s * ramp_s + max * (t - ramp_s)) };
    platform.pos += along * lead;
    platform.vel += along * surplus;
    platform
}

impl Mission {
    pub fn new(config: &AgentConfig) -> Self {
        Self {
            config: config.clone(),
            stage: Stage::WaitVehicle,
            stage_since_us: 0,
            resume: Stage::Follow,
            last_seen_us: None,
            seen_since_us: None,
            last_command_us: None,
            last_time_us: None,
            last_horizontal: Vector2::zeros(),
            hold_xy: None,
            touchdown: TouchdownSense::default(),
            velocity_trim: VelocityTrim::default(),
            shortfall_feedback: ShortfallFeedback::default(),
            disturbance: DisturbanceObserver::default(),
            pid: [Pid::default(), Pid::default()],
            filter: config.estimator.filter(),
            integral: Vector2::zeros(),
            view_slope: Vector2::zeros(),
            accel_view_slope: Vector2::zeros(),
            hold_credit_s: 0.0,
            aborts: 0,
            rejected: 0,
            // The fixture webcam's (and any camera looking down with its image's x
            // axis to the body's right, the rig's camera mount without rotation).
            wide_axis_in_body_rad: std::f64::consts::FRAC_PI_2,
            last_yaw_rate: 0.0,
            accel_feedforward: None,
            aim_error: None,
            feedback_terms: None,
            outcome: None,
        }
    }

    /// Tell the mission which way the image's wide axis lies on the body, from the
    /// camera's mount and size (the longer of its image axes), for yaw along the track.
    pub fn set_camera(&mut self, body_from_camera: &nalgebra::Isometry3<f64>, width_px: u32, height_px: u32) {
        let wide_in_camera = if width_px >= height_px { Vector3::x() } else { Vector3::y() };
        let wide_in_body = body_from_camera.rotation * wide_in_camera;
        if wide_in_body.xy().norm() > 1e-6 {
            self.wide_axis_in_body_rad = wide_in_body.y.atan2(wide_in_body.x);
        }
    }

    /// The rotation from local NED into the heading frame the vehicle will use for this
    /// frame's setpoint: its yaw now, carried on by the yaw rate commanded last over
    /// the lookahead (the setpoint's time to act).
    fn heading_from_ned(&self, vehicle: &VehicleSample) -> UnitQuaternion<f64> {
        let yaw = vehicle.ned_from_body.euler_angles().2 + self.last_yaw_rate * self.config.guidance.lookahead_s;
        UnitQuaternion::from_euler_angles(0.0, 0.0, -yaw)
    }

    /// Beyond the paper: the yaw rate that turns the image's wide axis along the
    /// platform's track (either way along it: the nearer), 0 for a slow platform.
    fn yaw_rate_along_track(&self, input: &FrameInput, platform: Option<&PlatformEstimate>) -> f64 {
        let g = &self.config.guidance;
        let (Some(vehicle), Some(platform)) = (input.vehicle, platform) else { return 0.0 };
        if !g.yaw_along_track || g.mode != GuidanceMode::Intercept || platform.vel.norm() < g.yaw_min_speed_mps {
            return 0.0;
        }
        let track = platform.vel.y.atan2(platform.vel.x);
        let wide_axis_in_ned = vehicle.ned_from_body.euler_angles().2 + self.wide_axis_in_body_rad;
        // The wide axis is a line, not a direction: its error to the track modulo pi.
        let pi = std::f64::consts::PI;
        let error = (track - wide_axis_in_ned + pi / 2.0).rem_euclid(pi) - pi / 2.0;
        // In a turn the track itself turns (speed x acceleration / speed squared): fed
        // forward, the heading keeps up with it instead of lagging by rate/gain.
        let track_rate = (platform.vel.x * platform.accel.y - platform.vel.y * platform.accel.x) / platform.vel.norm_squared();
        (track_rate + g.yaw_gain * error).clamp(-g.yaw_rate_max_radps, g.yaw_rate_max_radps)
    }

    /// The approach height for a platform at `speed`: higher for a fast one, whose
    /// tracking error needs the wider view.
    fn approach_height(&self, speed: f64) -> f64 {
        let m = &self.config.mission;
        let g = &self.config.guidance;
        if g.mode != GuidanceMode::Intercept {
            return m.approach_height_m;
        }
        (m.approach_height_m + g.approach_height_per_mps * (speed - g.behind_speed_mps).max(0.0)).min(m.search_height_m)
    }

    pub fn stage(&self) -> Stage {
        self.stage
    }

    pub fn outcome(&self) -> Option<Outcome> {
        self.outcome
    }

    /// The platform's estimated position and velocity (local NED) at `time_us`.
    pub fn platform_estimate(&self, time_us: u64) -> Option<(Vector2<f64>, Vector2<f64>)> {
        self.filter.estimate(time_us)
    }

    /// Landings abandoned so far (the gate failed below the commit height).
    pub fn aborts(&self) -> u32 {
        self.aborts
    }

    fn enter(&mut self, stage: Stage, now: u64, out: &mut Vec<Action>) {
        if stage != self.stage {
            self.hold_credit_s = 0.0;
            out.push(Action::Status(Severity::Info, format!("agent: {} -> {}", self.stage.name(), stage.name())));
            if stage == Stage::Commit {
                self.touchdown = TouchdownSense::default();
            }
            if stage == Stage::Lost {
                // A hold in the search holds where the pad was lost, not where the
                // vehicle took off.
                self.hold_xy = None;
            }
            self.stage = stage;
            self.stage_since_us = now;
            self.last_command_us = None;
        }
    }

    /// On the deck: the disarm goes now, and again (forced) only a retry period later if
    /// the vehicle still says it is armed: its status comes a telemetry round trip after
    /// the command, so the next frame's would still read armed.
    fn touch_down(&mut self, disarm: Action, now: u64, out: &mut Vec<Action>) {
        self.enter(Stage::Touchdown, now, out);
        out.push(disarm);
        self.last_command_us = Some(now);
    }

    fn safe_end(&mut self, reason: SafeEndReason, now: u64, out: &mut Vec<Action>) {
        out.push(Action::Status(Severity::Critical, format!("agent: safe end: {reason:?}")));
        if reason != SafeEndReason::VehicleLost {
            out.push(Action::Land);
        }
        self.enter(Stage::SafeEnd, now, out);
        self.outcome = Some(Outcome::SafeEnd(reason));
    }

    /// The camera is gone (the runtime's watchdog): end safely.
    pub fn camera_lost(&mut self, now: u64) -> Vec<Action> {
        let mut out = Vec::new();
        if self.outcome.is_none() {
            self.safe_end(SafeEndReason::CameraLost, now, &mut out);
        }
        out
    }

    /// How long the pad has been seen without a loss, up to now.
    fn seen_for_s(&self, now: u64) -> f64 {
        match (self.seen_since_us, self.last_seen_us) {
            (Some(since), Some(last)) if now.saturating_sub(last) <= LOSS_GRACE_US * 2 => last.saturating_sub(since) as f64 * 1e-6,
            _ => 0.0,
        }
    }

    fn command_due(&mut self, now: u64) -> bool {
        let due = self.last_command_us.is_none_or(|t| now >= t + COMMAND_RETRY_US);
        if due {
            self.last_command_us = Some(now);
        }
        due
    }

    /// Height of the camera above the pad: measured when seen, else from the filter's
    /// pad height and the vehicle's altitude, else the altitude above home.
    fn height(&self, input: &FrameInput) -> Option<f64> {
        if let Some(p) = input.pad {
            return Some(p.camera_height_m);
        }
        let v = input.vehicle?;
        Some(match self.filter.z_in_ned {
            Some(pad_z) => pad_z - v.pos_in_ned.z,
            None => -v.pos_in_ned.z,
        })
    }

    fn vertical(&self, height: Option<f64>, target: f64) -> f64 {
        let m = &self.config.mission;
        match height {
            Some(h) => (m.height_gain * (h - target)).clamp(-m.max_climb_mps, m.max_sink_mps),
            None => 0.0,
        }
    }

    /// Velocity back to the hold point (wind would push a zero-velocity hover away),
    /// in the heading frame.
    fn hold(&mut self, input: &FrameInput) -> Vector2<f64> {
        let Some(v) = input.vehicle else { return Vector2::zeros() };
        let hold = *self.hold_xy.get_or_insert(v.pos_in_ned.xy());
        let to_hold = (hold - v.pos_in_ned.xy()) * 0.5;
        let h = (self.heading_from_ned(&v) * Vector3::new(to_hold.x, to_hold.y, 0.0)).xy();
        let limit = 2.0;
        if h.norm() > limit { h * (limit / h.norm()) } else { h }
    }

    /// The paper's PID on the horizontal error, plus (beyond the paper) the platform's
    /// estimated velocity, both in the heading frame.
    fn track(&mut self, input: &FrameInput, dt: f64) -> Vector2<f64> {
        let p = &self.config.pid;
        let gains = PidGains {
            kp: p.kp,
            ki: p.ki,
            kd: p.kd,
            integral_limit: p.integral_limit_mps,
            derivative_cutoff_hz: p.derivative_cutoff_hz,
            output_limit: p.max_speed_mps,
        };
        let Some(pad) = input.pad else { return self.last_horizontal };
        let e = pad.pos_in_heading;
        let mut v = Vector2::new(self.pid[0].update(&gains, e.x, dt), self.pid[1].update(&gains, e.y, dt));
        if p.output == crate::config::PidOutput::Increment {
            // The paper: the effort changes the velocity the vehicle has now.
            if let Some(vehicle) = input.vehicle {
                let yaw = vehicle.ned_from_body.euler_angles().2;
                v += (UnitQuaternion::from_euler_angles(0.0, 0.0, -yaw) * vehicle.vel_in_ned).xy();
            }
        }
        if p.platform_velocity_feedforward {
            if let (Some((_, vel_ned)), Some(vehicle)) = (self.filter.estimate(input.time_us), input.vehicle) {
                let yaw = vehicle.ned_from_body.euler_angles().2;
                let ff = UnitQuaternion::from_euler_angles(0.0, 0.0, -yaw) * Vector3::new(vel_ned.x, vel_ned.y, 0.0);
                v += ff.xy();
            }
        }
        let n = v.norm();
        if n > p.max_speed_mps {
            v *= p.max_speed_mps / n;
        }
        v
    }

    /// The intercepting guidance's position gain at `height` and platform `speed`.
    fn scheduled_gain(&self, height: Option<f64>, speed: f64) -> f64 {
        let g = &self.config.guidance;
        let h = height.unwrap_or(g.high_height_m);
        let share = ((h - g.low_height_m) / (g.high_height_m - g.low_height_m)).clamp(0.0, 1.0);
        (g.kp_low + (g.kp_high - g.kp_low) * share) * (1.0 + g.kp_per_speed * speed)
    }

    /// The horizontal speed the vehicle may be asked for: the configured limit, lowered
    /// to the vehicle's own MPC_XY_VEL_MAX when it has said.
    fn speed_limit(&self, input: &FrameInput) -> f64 {
        let own = self.config.guidance.max_speed_mps;
        input.status.xy_speed_limit_mps.filter(|v| v.is_finite() && *v > 0.0).map_or(own, |v| own.min(v))
    }

    /// Beyond the paper: fly to where the platform will be when this frame's setpoint
    /// acts, with its velocity and acceleration fed forward, and close the remaining
    /// error with a gain scheduled by height and speed; a fast platform is approached
    /// from behind, along its track. `platform` is the estimate at the setpoint's time.
    /// In the heading frame.
    fn intercept(&mut self, input: &FrameInput, platform: &PlatformEstimate, height: Option<f64>, dt: f64, integrate: bool) -> Vector2<f64> {
        let g = self.config.guidance.clone();
        let Some(vehicle) = input.vehicle else { return self.last_horizontal };
        let vehicle_xy = vehicle.pos_in_ned.xy() + vehicle.vel_in_ned.xy() * g.lookahead_s;
        let speed = platform.vel.norm();
        // Where the camera looks, off the body: its axis (the body's down, the paper's
        // camera) meets the pad's plane this far away.
        let axis = vehicle.ned_from_body * Vector3::z();
        if axis.z > 0.5 {
            let slope = axis.xy() / axis.z;
            self.view_slope += (slope - self.view_slope) * low_pass_share(dt, g.view_tau_s);
        }
        // The view the platform's acceleration will take the vehicle to, low-passed the
        // same way: its change, not yet in the attitude's low-pass, leads it.
        self.accel_view_slope += (accel_view_slope(&platform.accel) - self.accel_view_slope) * low_pass_share(dt, g.view_tau_s);
        let aim = self.aim_point(&vehicle_xy, platform, height);
        let error = aim - vehicle_xy;
        self.aim_error = Some(error);
        // The platform's acceleration goes out as the setpoint's own (the vehicle leans
        // with the platform at once) or, without, as velocity lead over the vehicle's lag.
        let fed_forward = g.accel_feedforward_max_mps2 > 0.0;
        let lead = if fed_forward { Vector2::zeros() } else { platform.accel * g.vehicle_lag_s };
        let closing = closing_velocity(&error, self.scheduled_gain(height, speed), g.close_accel_mps2);
        let limit = self.speed_limit(input);
        // The offset shrinks as the vehicle sinks; the aim point moves with it.
        let view_rate = if g.view_rate_feedforward {
            let (_, per_m) = self.view_faded_height(height);
            self.view_slope_now(platform) * (per_m * vehicle.vel_in_ned.z)
        } else {
            Vector2::zeros()
        };
        let without_integral = platform.vel + view_rate + lead + closing;
        // Whether the integral may take this frame's error in is judged on the command
        // it has built so far, before the speed limit clips it.
        if integrate && g.ki > 0.0 && integral_may_grow(&g, &error, &(without_integral + self.integral * g.ki), limit) {
            let bound = g.integral_limit_mps / g.ki;
            self.integral = (self.integral + error * dt).map(|v| v.clamp(-bound, bound));
        }
        let mut v = without_integral + self.integral * g.ki;
        let may_grow = (v + self.velocity_trim.trim()).norm() < limit;
        v += self.velocity_trim.update(input.time_us, g.velocity_trim_tau_s, g.velocity_trim_max_mps, &vehicle.vel_in_ned.xy(), &v, may_grow);
        let shortfall = self.shortfall_feedback.update(&g, input.time_us, &vehicle, &v, speed);
        let disturbance = self.disturbance.update(&g, input.time_us, &vehicle);
        v += shortfall + disturbance;
        self.feedback_terms = Some((shortfall, disturbance));
        if v.norm() > limit {
            v *= limit / v.norm();
        }
        self.disturbance.sent(&v);
        let heading_from_ned = self.heading_from_ned(&vehicle);
        if fed_forward {
            // A filter that has only just (re)started knows its acceleration poorly: a
            // few frames of a pad passing under, fed forward, tilt the vehicle away
            // from it. Fed forward in full while its doubt is under the limit, fading to
            // none at twice that.
            let limit = g.accel_feedforward_max_sigma_mps2;
            let trust = if limit > 0.0 { (2.0 - platform.accel_sigma_mps2 / limit).clamp(0.0, 1.0) } else { 1.0 };
            let a = platform.accel * trust;
            let a = if a.norm() > g.accel_feedforward_max_mps2 { a * (g.accel_feedforward_max_mps2 / a.norm()) } else { a };
            self.accel_feedforward = Some((heading_from_ned * Vector3::new(a.x, a.y, 0.0)).xy());
        }
        (heading_from_ned * Vector3::new(v.x, v.y, 0.0)).xy()
    }

    /// Where guidance wants the vehicle: over the pad, moved against the camera's view
    /// offset (so that the pad is where the camera looks) and, behind a fast platform
    /// while off its track, back along it.
    fn aim_point(&self, vehicle_xy: &Vector2<f64>, platform: &PlatformEstimate, height: Option<f64>) -> Vector2<f64> {
        let g = &self.config.guidance;
        let (faded_height, _) = self.view_faded_height(height);
        let mut aim = platform.pos - self.view_slope_now(platform) * faded_height;
        let speed = platform.vel.norm();
        if speed > g.behind_speed_mps && g.behind_m > 0.0 {
            let along = platform.vel / speed;
            let from_aim = vehicle_xy - aim;
            let off_track = (from_aim - along * from_aim.dot(&along)).norm();
            aim -= along * (g.behind_m * (off_track / g.behind_m).min(1.0));
        }
        aim
    }

    /// The height the view offset is scaled by (the height, faded to none low down, times
    /// `view_centring`) and its rate per metre of height.
    fn view_faded_height(&self, height: Option<f64>) -> (f64, f64) {
        let g = &self.config.guidance;
        let h = height.unwrap_or(0.0).max(0.0);
        let band = g.view_full_height_m - g.view_none_height_m;
        let s = ((h - g.view_none_height_m) / band).clamp(0.0, 1.0);
        let inside = s > 0.0 && s < 1.0;
        let (fade, fade_per_m) = if g.view_fade_smooth {
            (s * s * (3.0 - 2.0 * s), if inside { 6.0 * s * (1.0 - s) / band } else { 0.0 })
        } else {
            (s, if inside { 1.0 / band } else { 0.0 })
        };
        (h * fade * g.view_centring, (fade + h * fade_per_m) * g.view_centring)
    }

    /// Where the camera looks per metre of height: the attitude's view, low-passed (a
    /// fast tilt fed back would chase itself); with `view_accel_lead`, plus what the
    /// platform's acceleration has changed since: a rover that speeds up or turns tilts
    /// the vehicle that follows it at once, before the low-pass knows.
    fn view_slope_now(&self, platform: &PlatformEstimate) -> Vector2<f64> {
        let lead = if self.config.guidance.view_accel_lead { accel_view_slope(&platform.accel) - self.accel_view_slope } else { Vector2::zeros() };
        self.view_slope + lead
    }

    /// The platform at the time this frame's setpoint acts. The acceleration is trusted
    /// for `lost_accel_horizon_s` past the last measurement at most: with measurements
    /// held back by late telemetry, or none for a while, the prediction reaches further
    /// than the lookahead, and a turn's acceleration squared over seconds is no place.
    fn platform_at_setpoint(&self, now: u64) -> Option<PlatformEstimate> {
        let g = &self.config.guidance;
        self.filter.predict_ahead(now + (g.lookahead_s * 1e6) as u64, g.lost_accel_horizon_s)
    }

    /// Whether the vehicle's telemetry at this frame is too late to go lower on.
    fn telemetry_late(&self, input: &FrameInput) -> bool {
        input.vehicle.is_none_or(|v| v.telemetry_age_us as f64 * 1e-6 > self.config.mission.max_telemetry_age_s)
    }

    /// The landing gate's view: where the vehicle would touch down relative to the pad.
    pub fn gate_check(&self, input: &FrameInput, height: Option<f64>) -> Option<GateCheck> {
        let vehicle = input.vehicle?;
        let g = &self.config.guidance;
        let platform = self.platform_at_setpoint(input.time_us)?;
        let time_to_touchdown_s = height.unwrap_or(0.0).max(0.0) / self.config.mission.descend_speed_mps;
        let vehicle_xy = vehicle.pos_in_ned.xy() + vehicle.vel_in_ned.xy() * g.lookahead_s;
        // Against where guidance aims: the view offset it keeps shrinks with the height
        // and is gone at touchdown.
        let error = self.aim_point(&vehicle_xy, &platform, height) - vehicle_xy;
        let relative_vel = platform.vel - vehicle.vel_in_ned.xy();
        let carried = error + relative_vel * time_to_touchdown_s.min(2.0 * g.vehicle_lag_s);
        Some(GateCheck { predicted_error_m: carried.norm() + self.config.gate.sigma * platform.pos_sigma_m, time_to_touchdown_s })
    }

    /// Runs the flowchart for one frame.
    pub fn update(&mut self, input: &FrameInput) -> Vec<Action> {
        let mut out = Vec::new();
        let now = input.time_us;
        // Set again by this frame's intercepting guidance, if it runs.
        self.accel_feedforward = None;
        self.aim_error = None;
        self.feedback_terms = None;
        let dt = self.last_time_us.map_or(1.0 / 30.0, |t| now.saturating_sub(t) as f64 * 1e-6);
        self.last_time_us = Some(now);
        if self.outcome.is_some() {
            if self.stage == Stage::Landed && input.status.armed && self.command_due(now) {
                out.push(Action::Disarm);
            }
            return out;
        }
        let m = self.config.mission.clone();

        // The vehicle's heartbeat keeps the mission alive.
        let vehicle_gone = match input.status.last_heartbeat_us {
            Some(t) => now.saturating_sub(t) as f64 * 1e-6 > m.vehicle_timeout_s,
            None => self.stage != Stage::WaitVehicle,
        };
        if vehicle_gone && self.stage != Stage::WaitVehicle {
            self.safe_end(SafeEndReason::VehicleLost, now, &mut out);
            return out;
        }

        // The platform filter takes the pad where the telemetry of each capture time
        // puts it.
        for measurement in &input.measurements {
            let sigma = self.config.estimator.measurement_sigma(measurement.pad.camera_height_m);
            if let Fold::Rejected { .. } = self.filter.update(measurement.time_us, &measurement.pad_in_ned(), sigma) {
                self.rejected += 1;
            }
        }
        // Detection bookkeeping, with the grace for single missed frames.
        if let (Some(pad), Some(vehicle)) = (input.pad, input.vehicle) {
            if self.last_seen_us.is_none_or(|t| now.saturating_sub(t) > LOSS_GRACE_US) {
                self.seen_since_us = Some(now);
            }
            self.last_seen_us = Some(now);
            let (pos_in_agent, _) = self.filter.estimate(now).unwrap_or((vehicle.pos_in_ned.xy(), Vector2::zeros()));
            // In the autopilot's local frame, where its precision landing looks for it.
            let pos = pos_in_agent + vehicle.local_from_agent_xy;
            let distance = pad.pos_in_ned.norm();
            out.push(Action::LandingTarget {
                pos_in_ned: Vector3::new(pos.x, pos.y, self.filter.z_in_ned.unwrap_or(vehicle.pos_in_ned.z + pad.pos_in_ned.z)),
                angle_x: pad.pos_in_heading.y.atan2(pad.pos_in_heading.z),
                angle_y: pad.pos_in_heading.x.atan2(pad.pos_in_heading.z),
                distance,
            });
        }
        let seen_recently = self.last_seen_us.is_some_and(|t| now.saturating_sub(t) <= LOSS_GRACE_US);
        let continuous_s = match (seen_recently, self.seen_since_us) {
            (true, Some(t)) => now.saturating_sub(t) as f64 * 1e-6,
            _ => 0.0,
        };
        let since_stage_s = now.saturating_sub(self.stage_since_us) as f64 * 1e-6;
        let height = self.height(input);
        let follow_mission = m.kind == MissionKind::Follow;
        let intercepting = self.config.guidance.mode == GuidanceMode::Intercept;
        let gate_on = self.config.gate.enabled && !follow_mission;
        let cruise_height = if follow_mission { m.follow_height_m } else { m.search_height_m };

        let mut horizontal = Vector2::zeros();
        let mut down = 0.0;
        let mut yaw_rate = 0.0;
        let mut stream = true;
        match self.stage {
            Stage::WaitVehicle => {
                stream = false;
                if input.status.last_heartbeat_us.is_some() && input.vehicle.is_some() {
                    self.enter(Stage::Prestream, now, &mut out);
                    stream = true;
                }
            }
            Stage::Prestream => {
                if since_stage_s >= m.prestream_s {
                    self.enter(Stage::Arming, now, &mut out);
                }
            }
            Stage::Arming => {
                if input.status.armed {
                    self.enter(Stage::EnterOffboard, now, &mut out);
                } else if self.command_due(now) {
                    out.push(Action::Arm);
                }
            }
            Stage::EnterOffboard => {
                if input.status.offboard {
                    self.enter(Stage::Climb, now, &mut out);
                } else if self.command_due(now) {
                    out.push(Action::SetOffboard);
                }
            }
            Stage::Climb => {
                horizontal = self.hold(input);
                down = self.vertical(height, cruise_height);
                if height.is_some_and(|h| (h - cruise_height).abs() < m.height_tolerance_m) {
                    let next = if seen_recently { Stage::Follow } else { Stage::Search };
                    self.enter(next, now, &mut out);
                }
            }
            Stage::Search => {
                horizontal = self.hold(input);
                down = self.vertical(height, cruise_height);
                if seen_recently {
                    self.enter(Stage::Follow, now, &mut out);
                } else if since_stage_s > m.search_timeout_s {
                    self.safe_end(SafeEndReason::PadNeverFound, now, &mut out);
                }
            }
            Stage::Follow | Stage::Approach | Stage::Descend | Stage::Commit => {
                let committed = self.stage == Stage::Commit;
                if !seen_recently && !committed {
                    if self.stage == Stage::Descend && height.is_some_and(|h| h < m.commit_height_m) {
                        self.enter(Stage::Commit, now, &mut out);
                    } else {
                        let resume_here = intercepting && self.config.guidance.resume_without_hold;
                        let served = since_stage_s.min(self.seen_for_s(now));
                        self.resume = if self.stage == Stage::Descend && !resume_here { Stage::Approach } else { self.stage };
                        out.push(Action::Status(Severity::Warning, "agent: pad lost, climbing".into()));
                        self.enter(Stage::Lost, now, &mut out);
                        if resume_here {
                            self.hold_credit_s = served;
                        }
                    }
                }
                let credit = self.hold_credit_s;
                let held = continuous_s + credit >= m.detect_hold_s && since_stage_s + credit >= m.detect_hold_s;
                horizontal = match (intercepting, self.platform_at_setpoint(now)) {
                    // Below the commit height unseen: the prediction still knows where the
                    // pad goes, which the last velocity does not.
                    (true, Some(platform)) => self.intercept(input, &platform, height, dt, seen_recently),
                    _ if committed => self.last_horizontal,
                    _ => self.track(input, dt),
                };
                yaw_rate = self.yaw_rate_along_track(input, self.platform_at_setpoint(now).as_ref());
                let gate = if gate_on { self.gate_check(input, height) } else { None };
                if let Some(check) = gate {
                    out.push(Action::Value("gate_err", check.predicted_error_m));
                }
                let funnel = self.config.gate.funnel_per_m * height.unwrap_or(0.0).max(0.0);
                let telemetry_late = self.telemetry_late(input);
                let gate_open = !telemetry_late && gate.is_none_or(|c| c.predicted_error_m <= self.config.gate.max_error_m + funnel);
                match self.stage {
                    Stage::Follow => {
                        down = self.vertical(height, cruise_height);
                        if !follow_mission && held {
                            self.enter(Stage::Approach, now, &mut out);
                        }
                    }
                    Stage::Approach => {
                        let speed = self.platform_at_setpoint(now).map_or(0.0, |p| p.vel.norm());
                        let approach_height = self.approach_height(speed);
                        down = self.vertical(height, approach_height);
                        let there = height.is_some_and(|h| (h - approach_height).abs() < m.height_tolerance_m);
                        if held && there && !telemetry_late {
                            self.enter(Stage::Descend, now, &mut out);
                        }
                    }
                    Stage::Descend => {
                        // The gate: sink only while the touchdown would be on the centre;
                        // otherwise hold the height and let guidance close the error.
                        down = if gate_open { m.descend_speed_mps } else { 0.0 };
                        if height.is_some_and(|h| h < m.commit_height_m) {
                            self.enter(Stage::Commit, now, &mut out);
                        }
                    }
                    Stage::Commit => {
                        down = m.descend_speed_mps;
                        // The autopilot's land detector, or the agent's own sense: on a
                        // platform faster than PX4's LNDMC_XY_VEL_MAX the detector never
                        // fires, and every second on the deck is a second to slide off.
                        let stalled = self.touchdown.on_deck(input.vehicle.map(|v| v.vel_in_ned.z), now);
                        let sinking = self.touchdown.sinking();
                        // Abort only on what the camera sees: unseen this low is the
                        // normal end of a descent (the camera is too close to the tags),
                        // and once the vehicle has stopped sinking it is on the deck.
                        let abort = input.pad.is_some() && sinking && gate.is_some_and(|c| c.predicted_error_m > self.config.gate.abort_error_m + funnel);
                        if input.status.on_ground {
                            self.touch_down(Action::Disarm, now, &mut out);
                        } else if stalled {
                            self.touch_down(Action::ForceDisarm, now, &mut out);
                        } else if abort {
                            // Never onto the deck's edge: climb back to the approach height
                            // and try again from there.
                            self.aborts += 1;
                            let error = gate.map_or(0.0, |c| c.predicted_error_m);
                            out.push(Action::Status(Severity::Warning, format!("agent: landing aborted, predicted touchdown {error:.2} m off the centre; climbing")));
                            self.enter(Stage::Approach, now, &mut out);
                            down = -m.lost_climb_speed_mps;
                        }
                    }
                    _ => {
                        // Just lost: climb, with the last horizontal velocity (the paper)
                        // or after the predicted platform (intercepting).
                        if !intercepting {
                            horizontal = self.last_horizontal;
                        }
                        down = -m.lost_climb_speed_mps;
                    }
                }
            }
            Stage::Lost => {
                // The chase goes on: after where the platform is predicted to be
                // (intercepting), else the last velocity (the paper); climbing widens
                // the camera's view.
                let g = &self.config.guidance;
                let ahead = self.filter.predict_ahead(now + (g.lookahead_s * 1e6) as u64, g.lost_accel_horizon_s);
                // Only a prediction worth following: one that has tracked the platform a
                // while, knows its velocity and still knows roughly where it is. A
                // phantom's velocity (a few frames' worth of a filter, a bad pose) is not
                // followed, and a prediction past its validity holds where it is.
                let last_measured = self.filter.last_measurement_us().and_then(|t| self.filter.predict_full(t));
                let velocity_known = self.filter.track_span_s() >= g.chase_min_track_s && last_measured.is_some_and(|e| e.vel_sigma_mps <= g.chase_max_vel_sigma_mps);
                horizontal = match (intercepting, ahead, last_measured) {
                    (true, Some(platform), _) if velocity_known && platform.pos_sigma_m <= g.chase_max_sigma_m => {
                        self.hold_xy = None;
                        let ahead = creep_ahead(g, platform, since_stage_s);
                        self.intercept(input, &ahead, height, dt, false)
                    }
                    (true, _, Some(last)) if !velocity_known => {
                        // Its velocity unknown, the platform is sought where it was last
                        // measured, not where a velocity of a few frames would fling it.
                        self.hold_xy = None;
                        let still = PlatformEstimate { vel: Vector2::zeros(), accel: Vector2::zeros(), ..last };
                        self.intercept(input, &still, height, dt, false)
                    }
                    (true, _, _) => self.hold(input),
                    _ => self.last_horizontal,
                };
                if velocity_known {
                    yaw_rate = self.yaw_rate_along_track(input, ahead.as_ref());
                }
                down = if height.is_some_and(|h| h < m.max_height_m) { -m.lost_climb_speed_mps } else { 0.0 };
                if seen_recently {
                    out.push(Action::Status(Severity::Info, "agent: pad found again".into()));
                    for pid in &mut self.pid {
                        pid.reset();
                    }
                    let resume = self.resume;
                    let credit = self.hold_credit_s;
                    self.enter(resume, now, &mut out);
                    self.hold_credit_s = credit;
                } else if since_stage_s > m.lost_timeout_s {
                    self.safe_end(SafeEndReason::PadLost, now, &mut out);
                    return out;
                }
            }
            Stage::Touchdown => {
                horizontal = self.last_horizontal;
                down = m.descend_speed_mps;
                if !input.status.armed {
                    self.enter(Stage::Landed, now, &mut out);
                    self.outcome = Some(Outcome::Landed);
                    stream = false;
                } else if self.command_due(now) {
                    out.push(Action::ForceDisarm);
                }
            }
            Stage::Landed | Stage::SafeEnd => stream = false,
        }
        if stream {
            self.last_horizontal = horizontal;
            self.last_yaw_rate = yaw_rate;
            out.push(Action::VelocityBody { forward: horizontal.x, right: horizontal.y, down, yaw_rate, accel: self.accel_feedforward });
            out.push(Action::Value("cmd_vx", horizontal.x));
            out.push(Action::Value("cmd_vy", horizontal.y));
            out.push(Action::Value("cmd_vz", down));
        }
        out.push(Action::Value(vision_contract::telemetry::STAGE_VALUE, self.stage.code()));
        out.push(Action::Value("detected", input.pad.is_some() as u8 as f64));
        if let Some(h) = height {
            out.push(Action::Value("height", h));
        }
        if let Some(v) = input.vehicle {
            out.push(Action::Value("tm_age", v.telemetry_age_us as f64 * 1e-6));
        }
        if let Some(p) = input.pad {
            out.push(Action::Value("err_x", p.pos_in_heading.x));
            out.push(Action::Value("err_y", p.pos_in_heading.y));
        }
        if let Some(e) = self.filter.predict_full(now) {
            out.push(Action::Value("pad_vn", e.vel.x));
            out.push(Action::Value("pad_ve", e.vel.y));
            out.push(Action::Value("pad_sigma", e.pos_sigma_m));
            out.push(Action::Value("pad_sig_a", e.accel_sigma_mps2));
        }
        out.push(Action::Value(vision_contract::telemetry::ABORTS_VALUE, self.aborts as f64));
        out.push(Action::Value("rejected", self.rejected as f64));
        if let Some(e) = self.aim_error {
            // The intercepting guidance's error and its integral's term (m/s, NED).
            out.push(Action::Value("aim_err", e.norm()));
            out.push(Action::Value("int_vn", self.integral.x * self.config.guidance.ki));
            out.push(Action::Value("int_ve", self.integral.y * self.config.guidance.ki));
            if self.config.guidance.velocity_trim_tau_s > 0.0 {
                out.push(Action::Value("trim_vn", self.velocity_trim.trim().x));
                out.push(Action::Value("trim_ve", self.velocity_trim.trim().y));
            }
        }
        if let Some((shortfall, disturbance)) = self.feedback_terms {
            if self.config.guidance.velocity_shortfall_gain > 0.0 {
                out.push(Action::Value("sf_vn", shortfall.x));
                out.push(Action::Value("sf_ve", shortfall.y));
            }
            if self.config.guidance.disturbance_tau_s > 0.0 {
                out.push(Action::Value("dob_vn", disturbance.x));
                out.push(Action::Value("dob_ve", disturbance.y));
            }
        }
        out
    }
}

/// The share of the way a first-order low-pass with time constant `tau_s` moves
/// towards its input over `dt_s`: none over no time, all of it with no time constant.
fn low_pass_share(dt_s: f64, tau_s: f64) -> f64 {
    if dt_s <= 0.0 {
        return 0.0;
    }
    (dt_s / (tau_s.max(0.0) + dt_s)).clamp(0.0, 1.0)
}

/// Where the camera's axis meets the ground per metre of height (NED, horizontal) on
/// a vehicle flying the platform's acceleration `accel`: its thrust leans along the
/// acceleration, its down axis (the camera's) against it, by atan(a / g).
fn accel_view_slope(accel: &Vector2<f64>) -> Vector2<f64> {
    -accel / GRAVITY_MPS2
}

/// The velocity that closes a position `error` at `gain` (1/s), and beyond the distance
/// where that would ask more than `max_accel_mps2` to stop in time, at the speed from
/// which the vehicle can still stop on the point at that deceleration (the square-root
/// law of a double integrator, as ArduPilot's `sqrt_controller`): a platform metres
/// ahead after it passed under is caught up with at the vehicle's acceleration, not at
/// a gain tuned for centimetres. Continuous in the error and its slope. 0: linear only.
/// Anti-windup by conditional integration: the intercepting guidance's integral takes in
/// `error` (to the aim point) only while it is small (`integral_max_error_m`; a large
/// one is closed by the position gain, and integrated it overshoots) and, with
/// `integral_hold_when_saturated`, not while `command` (before the speed limit clips it)
/// is over `speed_limit` unless the error points against it, so that the growth brings
/// it back under.
fn integral_may_grow(g: &crate::config::GuidanceConfig, error: &Vector2<f64>, command: &Vector2<f64>, speed_limit: f64) -> bool {
    if g.integral_max_error_m > 0.0 && error.norm() > g.integral_max_error_m {
        return false;
    }
    let saturated = command.norm() > speed_limit;
    !(g.integral_hold_when_saturated && saturated && error.dot(command) >= 0.0)
}

fn closing_velocity(error: &Vector2<f64>, gain: f64, max_accel_mps2: f64) -> Vector2<f64> {
    let distance = error.norm();
    let linear_m = if gain > 0.0 { max_accel_mps2 / (gain * gain) } else { f64::INFINITY };
    if max_accel_mps2 <= 0.0 || distance <= linear_m {
        return error * gain;
    }
    error * ((2.0 * max_accel_mps2 * (distance - linear_m / 2.0)).sqrt() / distance)
}

#[cfg(test)]
mod tests;

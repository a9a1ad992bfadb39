//! The agent's configuration file (TOML): the paper's numbers as defaults.

use std::path::Path;

use serde::{Deserialize, Serialize};

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, schemars::JsonSchema)]
#[serde(deny_unknown_fields, default)]
pub struct AgentConfig {
    pub mission: MissionConfig,
    pub pid: PidConfig,
    pub detector: DetectorConfig,
    pub estimator: EstimatorConfig,
    pub guidance: GuidanceConfig,
    pub gate: GateConfig,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, schemars::JsonSchema)]
#[serde(rename_all = "lowercase")]
pub enum MissionKind {
    /// The paper's flowchart: follow, descend in two stages, land, disarm.
    Land,
    /// The paper's tracking test: follow the platform at a set height, never land.
    Follow,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, schemars::JsonSchema)]
#[serde(deny_unknown_fields, default)]
pub struct MissionConfig {
    pub kind: MissionKind,
    /// Height above the pad while searching and following (the paper: 4 m).
    pub search_height_m: f64,
    /// The second stage (the paper: 2 m).
    pub approach_height_m: f64,
    /// Follow-only missions track at this height (the paper's test: 1 m).
    pub follow_height_m: f64,
    /// Continuous detection needed before each stage down (the paper: 2 s).
    pub detect_hold_s: f64,
    /// How close to a stage's height counts as there.
    pub height_tolerance_m: f64,
    pub descend_speed_mps: f64,
    /// Below this height above the pad a loss no longer climbs: it lands on.
    pub commit_height_m: f64,
    /// Climb speed while the pad is lost, and the height it climbs to at most.
    pub lost_climb_speed_mps: f64,
    pub max_height_m: f64,
    /// The pad lost this long ends the mission safely (LAND).
    pub lost_timeout_s: f64,
    /// Never seen at all within this long after reaching the search height: safe end.
    pub search_timeout_s: f64,
    /// No heartbeat from the vehicle this long: safe end.
    pub vehicle_timeout_s: f64,
    /// The vehicle's attitude and position this much older than the frame: the descent
    /// holds (where the vehicle is, and so where the pad is, is no longer known well
    /// enough to go lower) until they come in time again.
    pub max_telemetry_age_s: f64,
    /// Wall-clock seconds without any frame before the camera counts as gone.
    pub camera_timeout_s: f64,
    /// Setpoints streamed before arming and switching to OFFBOARD (PX4's rule).
    pub prestream_s: f64,
    /// Gain of the height controller, 1/s, and its speed limits.
    pub height_gain: f64,
    pub max_climb_mps: f64,
    pub max_sink_mps: f64,
}

impl Default for MissionConfig {
    fn default() -> Self {
        Self {
            kind: MissionKind::Land,
            search_height_m: 4.0,
            approach_height_m: 2.0,
            follow_height_m: 1.0,
            detect_hold_s: 2.0,
            height_tolerance_m: 0.3,
            descend_speed_mps: 0.5,
            commit_height_m: 0.35,
            lost_climb_speed_mps: 0.5,
            max_height_m: 8.0,
            lost_timeout_s: 15.0,
            search_timeout_s: 60.0,
            vehicle_timeout_s: 3.0,
            max_telemetry_age_s: 0.5,
            camera_timeout_s: 5.0,
            prestream_s: 1.0,
            height_gain: 1.0,
            max_climb_mps: 1.5,
            max_sink_mps: 1.0,
        }
    }
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, schemars::JsonSchema)]
#[serde(deny_unknown_fields, default)]
pub struct PidConfig {
    /// The paper's first row: kp 0.50, ki 0.0015, kd 0.05.
    pub kp: f64,
    pub ki: f64,
    pub kd: f64,
    /// Limit of the integral term's contribution, m/s.
    pub integral_limit_mps: f64,
    /// Cut-off of the derivative's low-pass filter.
    pub derivative_cutoff_hz: f64,
    /// Limit of the horizontal velocity setpoint.
    pub max_speed_mps: f64,
    /// Beyond the paper (its future work): feed the platform's estimated velocity
    /// forward. Off, the agent is the paper's pure PID.
    pub platform_velocity_feedforward: bool,
    /// What the PID's output is: `increment`, the paper's reading ("the position error
    /// and the velocity effort are linearly correlated ... when right above the marker
    /// the drone moves at the speed of the target": the setpoint is the current
    /// velocity plus the effort), or `absolute` (the effort is the setpoint).
    pub output: PidOutput,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, schemars::JsonSchema)]
#[serde(rename_all = "lowercase")]
pub enum PidOutput {
    Increment,
    Absolute,
}

impl Default for PidConfig {
    fn default() -> Self {
        Self {
            kp: 0.5,
            ki: 0.0015,
            kd: 0.05,
            integral_limit_mps: 1.0,
            derivative_cutoff_hz: 5.0,
            max_speed_mps: 5.0,
            platform_velocity_feedforward: true,
            output: PidOutput::Absolute,
        }
    }
}

/// The AprilTag detector's settings and the paper's outlier rules.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize, schemars::JsonSchema)]
#[serde(deny_unknown_fields, default)]
pub struct DetectorConfig {
    /// Quad decimation (AprilTag's quad_decimate). 2 halves the quad search's
    /// resolution; corners are still refined on the full image.
    pub decimation: f32,
    pub threads: u8,
    pub max_hamming: usize,
    pub min_decision_margin: f32,
    /// Smallest grey-level step the quad search segments on. AprilTag's default of 5
    /// makes sensor noise cost ten times the detection itself; printed tags under dusk
    /// light still differ by 40 levels.
    pub min_white_black_diff: u8,
    /// Beyond the paper: search each frame first in a window around the last frame's
    /// tags, and the whole frame only when that window misses one of them (or nothing
    /// was seen last). Off, every frame is searched whole, as the paper does.
    pub roi: bool,
    /// The window's margin on each side, as a share of the longer side of the box
    /// around the last frame's tag corners: the motion a frame may bring, which grows
    /// with the tags' size in the image as the vehicle comes down.
    pub roi_margin: f64,
    /// And pixels added to that margin on each side (rotation, blur, a dropped frame).
    pub roi_margin_px: f64,
}

impl Default for DetectorConfig {
    fn default() -> Self {
        Self { decimation: 2.0, threads: 1, max_hamming: 1, min_decision_margin: 20.0, min_white_black_diff: 20, roi: true, roi_margin: 0.1, roi_margin_px: 16.0 }
    }
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, schemars::JsonSchema)]
#[serde(deny_unknown_fields, default)]
pub struct EstimatorConfig {
    /// How the platform moves between frames: `constant_velocity` (the first filter)
    /// or `constant_acceleration` (turns and speed changes).
    pub model: crate::estimate::MotionModel,
    /// Process noise: white-noise acceleration (m/s^2) of the constant-velocity model.
    pub platform_accel_noise: f64,
    /// Process noise: white-noise jerk (m/s^3) of the constant-acceleration model.
    pub platform_jerk_noise: f64,
    /// Measurement noise of the pad's position, metres, and what each metre of the
    /// camera's height adds to it (a bundle's pose is less sure from higher up).
    pub position_noise_m: f64,
    pub position_noise_per_height: f64,
    /// The innovation gate: a measurement this many standard deviations (Mahalanobis,
    /// two axes) from the prediction is an outlier. 0 gates nothing.
    pub gate_sigma: f64,
    /// Consecutive outliers after which the filter restarts on the measurements.
    pub max_rejections: u32,
    /// A bundle pose is placed in NED at once when the vehicle's telemetry is at most
    /// this much older than its capture time (the telemetry's own period); with older
    /// telemetry (a slow or lossy link) it waits for the telemetry of its own time.
    pub max_telemetry_lag_s: f64,
    /// A bundle pose still waiting for its telemetry this long after its capture is
    /// dropped: too old to say where the platform is.
    pub max_measurement_age_s: f64,
    /// Where the vehicle's horizontal position, which places each bundle pose in NED,
    /// comes from: `velocity` (the reported velocity integrated: the frame the
    /// velocity setpoints act in) or `telemetry` (the reported position, the paper).
    pub vehicle_position: crate::estimate::VehiclePosition,
}

impl Default for EstimatorConfig {
    fn default() -> Self {
        Self {
            model: crate::estimate::MotionModel::ConstantAcceleration,
            platform_accel_noise: 0.5,
            platform_jerk_noise: 3.0,
            position_noise_m: 0.02,
            position_noise_per_height: 0.005,
            gate_sigma: 5.0,
            max_rejections: 6,
            // One period of the built-in vehicle's 30 Hz LOCAL_POSITION_NED, and a little:
            // at 50 ms a link 20-50 ms late (faults-link-jitter-reorder-duplicate)
            // placed most poses with an attitude held 37 ms, which the lean since threw
            // 0.1-0.2 m at 4 m: the pad lost five times, 54 s to land, or not at all.
            max_telemetry_lag_s: 0.034,
            max_measurement_age_s: 0.6,
            vehicle_position: crate::estimate::VehiclePosition::Velocity,
        }
    }
}

impl EstimatorConfig {
    /// The filter this configuration describes.
    pub fn filter(&self) -> crate::estimate::PadFilter {
        let noise = match self.model {
            crate::estimate::MotionModel::ConstantVelocity => self.platform_accel_noise,
            crate::estimate::MotionModel::ConstantAcceleration => self.platform_jerk_noise,
        };
        let gate = if self.gate_sigma > 0.0 { self.gate_sigma * self.gate_sigma } else { f64::INFINITY };
        crate::estimate::PadFilter::new(self.model, noise, gate, self.max_rejections)
    }

    /// The queue that places bundle poses with the telemetry of their capture times.
    pub fn sighting_queue(&self) -> crate::estimate::SightingQueue {
        crate::estimate::SightingQueue::new(self.max_telemetry_lag_s, self.max_measurement_age_s)
    }

    /// The standard deviation of a pad position measured from `camera_height_m`.
    pub fn measurement_sigma(&self, camera_height_m: f64) -> f64 {
        self.position_noise_m + self.position_noise_per_height * camera_height_m.max(0.0)
    }
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, schemars::JsonSchema)]
#[serde(rename_all = "lowercase")]
pub enum GuidanceMode {
    /// The paper's PID on the measured error (`[pid]`), with the platform's velocity
    /// fed forward when `pid.platform_velocity_feedforward` is on.
    Pid,
    /// Beyond the paper: fly to where the platform will be, its velocity and
    /// acceleration fed forward, gains scheduled by height and speed (`[guidance]`).
    Intercept,
}

/// The intercepting guidance (`mode = "intercept"`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, schemars::JsonSchema)]
#[serde(deny_unknown_fields, default)]
pub struct GuidanceConfig {
    pub mode: GuidanceMode,
    /// From a frame's capture to its setpoint taking effect (camera latency, processing,
    /// the link): both the platform and the vehicle are predicted this far ahead.
    pub lookahead_s: f64,
    /// The vehicle's velocity response time: the platform's acceleration is fed forward
    /// as this much velocity lead.
    pub vehicle_lag_s: f64,
    /// Position gain (1/s) at `high_height_m` and above, and at `low_height_m` and
    /// below; in between, interpolated. Low down the camera sees less, so the error
    /// must close faster.
    pub kp_high: f64,
    pub kp_low: f64,
    pub high_height_m: f64,
    pub low_height_m: f64,
    /// How much each m/s of platform speed adds to the gain (a share of it).
    pub kp_per_speed: f64,
    /// Integral gain (1/s^2) on the position error, for what feed-forward misses
    /// (a biased pose, a vehicle that lags its setpoint in wind), and its limit (m/s).
    pub ki: f64,
    pub integral_limit_mps: f64,
    /// Anti-windup (conditional integration): the integral takes in the error only
    /// while it is under this (metres, to the aim point). A larger error is the
    /// vehicle catching up or blown downwind, which the position gain closes; taken
    /// in, it winds the integral up and the vehicle overshoots, holding upwind of the
    /// pad for seconds (PX4 SITL's fast-straight-2mps touched down 0.12-0.14 m off; at
    /// 0.3 m 0.04-0.06 m). 0, the default: at any error. Off by default because on
    /// the unseen seeds of fixtures/sweeps/fast-ladder.toml it landed fewer (21 of 30
    /// at 0.3 m, 22 at 0.5 m, against 23): behind an 8 m/s rover the integral wound
    /// up while catching up is what makes up the vehicle's drag along the track, and
    /// without it 2 or 3 of the 6 runs at 8 m/s lost the pad for good (README, "Fast
    /// platforms").
    pub integral_max_error_m: f64,
    /// Anti-windup too: the integral does not grow while the velocity command, before
    /// the speed limit clips it, is over the limit, unless the growth brings the command
    /// back under it (the error points against the command). Off by default, as the
    /// first intercepting guidance: its 14 m/s limit (or the vehicle's MPC_XY_VEL_MAX)
    /// is not reached in the fixtures, so it changes none of their runs.
    pub integral_hold_when_saturated: bool,
    /// Horizontal speed limit; the vehicle's MPC_XY_VEL_MAX (read over MAVLink)
    /// lowers it when the vehicle offers the parameter.
    pub max_speed_mps: f64,
    /// Above this platform speed the vehicle closes in from behind, along the track:
    /// the aim point lies `behind_m` behind the pad while the vehicle is off the
    /// track by `behind_m` or more, and slides onto the pad as it lines up.
    pub behind_speed_mps: f64,
    pub behind_m: f64,
    /// Keep the pad where the camera looks rather than under the body: a tilted vehicle
    /// (speeding up, or leaning into the wind and its own drag at speed) looks beside
    /// itself by its height times the tilt's tangent, and a pad under the body drops
    /// out of the view. The share of that offset aimed off (0: under the body, 1: in
    /// the view's centre), from the attitude low-passed over `view_tau_s` (a fast tilt
    /// fed back would chase itself). The offset shrinks with the height: none at
    /// touchdown.
    pub view_centring: f64,
    pub view_tau_s: f64,
    /// The view offset is aimed off in full from `view_full_height_m` up and fades to
    /// none at `view_none_height_m`: low down the smaller bundles fill the view, and
    /// the touchdown wants the body, not the view, over the centre.
    pub view_full_height_m: f64,
    pub view_none_height_m: f64,
    /// The fade eases in and out (a smoothstep, not a straight line), so that the
    /// offset stops moving where it ends: ended along a straight line, the vehicle
    /// still drifting back over the deck as the offset shrinks overshoots behind the
    /// centre (calm air at 8 m/s: touchdowns 3.5 cm behind on average, 19 of 20 seeds
    /// behind).
    pub view_fade_smooth: bool,
    /// Feed the view offset's rate of change (its fade with the sink rate) forward with
    /// the platform's velocity, so that the vehicle follows the shrinking offset
    /// without a lag. Both on since session 16: the built-in ladder 23 → 28 of 30
    /// within 10 cm, calm 8 m/s 20 of 20 at 0.038 m (was 0.044); in gusts within the
    /// grids' spread (README, "Fast platforms").
    pub view_rate_feedforward: bool,
    /// Beyond the first intercepting guidance: lead the view offset by the change in
    /// the platform's acceleration the attitude's low-pass has not yet seen (a speed-up
    /// or a turn tilts the vehicle that follows it at once, and the pad leaves a
    /// fixed camera's view before the low-passed attitude says so).
    pub view_accel_lead: bool,
    /// After a loss, follow the predicted path for this long at most with the
    /// platform's last acceleration, then with its last velocity. Every prediction
    /// (the lookahead's included) trusts the acceleration this long at most.
    pub lost_accel_horizon_s: f64,
    /// The chase after a loss follows the prediction while it is worth following: the
    /// filter tracked the platform for `chase_min_track_s` at least, the
    /// platform's velocity was known within `chase_max_vel_sigma_mps` at the last
    /// measurement, and the predicted position is still known within
    /// `chase_max_sigma_m` (the constant-acceleration filter's uncertainty grows fast:
    /// 10 m is about 5 s after the last measurement). A filter that barely started or
    /// does not know the velocity is not followed but sought where it last measured the
    /// platform; a prediction past `chase_max_sigma_m` is not followed at all: the
    /// vehicle holds where it is, climbing.
    pub chase_min_track_s: f64,
    pub chase_max_sigma_m: f64,
    pub chase_max_vel_sigma_mps: f64,
    /// The creep below starts this long after the loss: a pad lost for a moment is
    /// found again where the prediction says.
    pub chase_creep_after_s: f64,
    /// Beyond the paper: behind a platform faster than `behind_speed_mps`, the chase
    /// creeps ahead of the prediction along the track, faster by
    /// `chase_creep_accel_mps2` more each second (1 by default; 0 is off), up to
    /// `chase_creep_max_mps`. A vehicle leaning into a fast chase looks behind itself,
    /// and a pad lost in a speed-up is further on than the velocity at the loss says;
    /// overtaking the prediction brings either into view. With the airframe's drag and
    /// the touchdown sense of session 14 it lands at least as often as off on every
    /// grid measured, and loses the pad for good far less (README "Fast platforms").
    pub chase_creep_accel_mps2: f64,
    pub chase_creep_max_mps: f64,
    /// Resume an interrupted stage where it was when the pad is found again, without
    /// waiting out its 2-second hold once more.
    pub resume_without_hold: bool,
    /// Beyond the paper: turn the image's wide axis along the platform's track while
    /// the platform is faster than `yaw_min_speed_mps` (the paper never yaws). A fast
    /// platform's error, and the vehicle's lean into its own drag, lie along the track;
    /// the fixture webcam sees +-28.1 deg across its heading and +-21.8 deg along it.
    /// The heading error (to the nearer of the two headings that put the wide axis
    /// along the track) is closed at `yaw_gain` (1/s), at most `yaw_rate_max_radps`,
    /// with the track's own turn rate fed forward. Off by default: on the built-in
    /// vehicle's ladder (fixtures/sweeps/fast-ladder.toml) it passed 17 of 30 runs
    /// against 24 without (README, "Fast platforms").
    pub yaw_along_track: bool,
    pub yaw_min_speed_mps: f64,
    pub yaw_gain: f64,
    pub yaw_rate_max_radps: f64,
    /// Beyond the paper: the approach height grows by this much per m/s of platform
    /// speed above `behind_speed_mps` (the view grows with the height), up to
    /// `mission.search_height_m`.
    pub approach_height_per_mps: f64,
    /// Beyond the paper: send the platform's estimated acceleration as the setpoint's
    /// acceleration feed-forward (SET_POSITION_TARGET_LOCAL_NED afx/afy; PX4 and the
    /// built-in vehicle add it to their velocity loop's output), at most this much
    /// (m/s^2); the velocity lead `vehicle_lag_s` is then not added. 0: no
    /// feed-forward, the lead only (the first intercepting guidance). In a turn the
    /// lead alone left the vehicle 0.45 m outside a 4 m/s rover's 10 m arc. The
    /// setpoint is in BODY_NED: the built-in vehicle turns its acceleration into NED
    /// with the yaw, as its velocity; PX4 v1.16 with the whole attitude
    /// (mavlink_receiver.cpp), so there a tilt of t adds a * sin(t) vertically, which
    /// its height loop takes out (not flown on PX4).
    pub accel_feedforward_max_mps2: f64,
    /// The acceleration is fed forward in full while the filter's standard deviation
    /// of it is under this (m/s^2), fading to none at twice this: a filter that has
    /// just started on a pad passing under knows its acceleration poorly (10-14 m/s^2
    /// of doubt in the fast follow test, 3.7 once tracking with a white-noise jerk of
    /// 10 m/s^3). 0: in full always.
    pub accel_feedforward_max_sigma_mps2: f64,
    /// Beyond the paper: an error so large that closing it at the scheduled gain would
    /// need more than this deceleration (m/s^2) to stop on the pad is closed at the
    /// speed from which the vehicle can still stop at it (the square-root law): a
    /// platform that passed under and is metres ahead is caught up with at the
    /// vehicle's acceleration. 0: the linear gain at every distance.
    pub close_accel_mps2: f64,
    /// Beyond the paper: trim out the vehicle's shortfall against the commanded
    /// velocity by integrating it (the command of each frame against the velocity at
    /// the next) with this time constant (s), up to `velocity_trim_max_mps`; 0: off.
    /// An autopilot holds its drag at speed with a slow integrator (PX4's
    /// MPC_XY_VEL_I_ACC: 4.5 s against its P), so behind an 8 m/s platform the vehicle
    /// flies 0.3-0.4 m/s short for seconds and the descent drifts back over the deck.
    pub velocity_trim_tau_s: f64,
    pub velocity_trim_max_mps: f64,
    /// Beyond the paper: the shortfall now (this frame's command against the vehicle's
    /// velocity) fed back at this gain on top of the command, at most
    /// `velocity_trim_max_mps`: the vehicle's velocity loop made this much stiffer
    /// against a gust's change in drag, which its integrator takes seconds to meet.
    /// 0: off. On (2, low-passed over 0.3 s) since session 15: at 8 m/s over 20
    /// unseen seeds it took the landings within 10 cm from 11 to 20 of 20 in calm air
    /// and from 2 to 12 of 20 in 15-30 km/h gusts (README, "Fast platforms"); a cap of
    /// 2 m/s, a gain of 3 or a low-pass of 0.1 s landed fewer.
    pub velocity_shortfall_gain: f64,
    /// The low-pass (s) on the shortfall fed back: without it, on a vehicle that flies
    /// its setpoint at once, a gain over 1 sets the setpoints ringing.
    pub velocity_shortfall_tau_s: f64,
    /// No shortfall is fed back on telemetry older than this (s): a velocity that late
    /// in the loop sets the vehicle swinging about the pad.
    pub velocity_shortfall_max_telemetry_age_s: f64,
    /// On a slow platform the shortfall is the command of this long ago (s) against the
    /// velocity now, about the vehicle's own lag in following it (the built-in
    /// vehicle's best fit: 0.5 s). Against the command now, the command's own change,
    /// which the vehicle has not yet had time to follow, counts as shortfall; fed back at
    /// a gain, that leads the vehicle's velocity, and with 100 ms more in the loop (a
    /// slow link, an attached vehicle on a loaded machine) the vehicle swung ±0.25 m
    /// about a still pad and lost it low down: 0 of 3 seeds landed, against 3 of 3 with
    /// the lag up to 200 ms. Behind a fast platform in gusts that lead helps, so the lag
    /// fades out with the platform's speed (`velocity_shortfall_lag_until_mps`); even
    /// so, 12 of 40 gust seeds at 8 m/s land within 10 cm with it, 19 without (the runs
    /// part over the still pad in the gusts, before the platform moves).
    /// docs/fast-platforms.md, "The shortfall and the loop's delay".
    pub velocity_shortfall_lag_s: f64,
    /// The platform speed (m/s) at which that lag has faded to none, linearly from a
    /// still platform; 0 keeps it at every speed.
    pub velocity_shortfall_lag_until_mps: f64,
    /// Beyond the paper: a disturbance observer. The vehicle's velocity is modelled as
    /// following the setpoint sent with `vehicle_velocity_tau_s` (its velocity loop:
    /// 1 / MPC_XY_VEL_P_ACC); the acceleration that model does not explain (a gust's
    /// drag, turbulence), low-passed over this time constant (s), is taken out of the
    /// next setpoint, at most `velocity_trim_max_mps`. Unlike the shortfall it does not
    /// answer the vehicle's own lag behind a changing command. 0: off.
    pub disturbance_tau_s: f64,
    pub vehicle_velocity_tau_s: f64,
}

impl Default for GuidanceConfig {
    fn default() -> Self {
        Self {
            mode: GuidanceMode::Intercept,
            lookahead_s: 0.1,
            vehicle_lag_s: 0.3,
            kp_high: 0.8,
            kp_low: 1.4,
            high_height_m: 4.0,
            low_height_m: 0.6,
            kp_per_speed: 0.03,
            ki: 0.15,
            integral_limit_mps: 1.5,
            integral_max_error_m: 0.0,
            integral_hold_when_saturated: false,
            max_speed_mps: 14.0,
            behind_speed_mps: 3.0,
            behind_m: 1.5,
            view_centring: 1.0,
            view_tau_s: 1.0,
            view_full_height_m: 1.5,
            view_none_height_m: 0.4,
            view_fade_smooth: true,
            view_rate_feedforward: true,
            view_accel_lead: false,
            lost_accel_horizon_s: 1.0,
            chase_min_track_s: 0.1,
            chase_max_sigma_m: 10.0,
            chase_max_vel_sigma_mps: 2.0,
            chase_creep_after_s: 0.0,
            chase_creep_accel_mps2: 1.0,
            chase_creep_max_mps: 3.0,
            resume_without_hold: true,
            yaw_along_track: false,
            yaw_min_speed_mps: 1.5,
            yaw_gain: 1.0,
            yaw_rate_max_radps: 0.6,
            approach_height_per_mps: 0.0,
            accel_feedforward_max_mps2: 0.0,
            accel_feedforward_max_sigma_mps2: 0.0,
            close_accel_mps2: 0.0,
            velocity_trim_tau_s: 0.0,
            velocity_trim_max_mps: 1.0,
            velocity_shortfall_gain: 2.0,
            velocity_shortfall_tau_s: 0.3,
            velocity_shortfall_max_telemetry_age_s: 0.1,
            velocity_shortfall_lag_s: 0.5,
            velocity_shortfall_lag_until_mps: 3.0,
            disturbance_tau_s: 0.0,
            vehicle_velocity_tau_s: 0.55,
        }
    }
}

/// The landing gate: descend only while the predicted touchdown error is small.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, schemars::JsonSchema)]
#[serde(deny_unknown_fields, default)]
pub struct GateConfig {
    /// Off, the agent descends on its stage timers alone and lands on whatever the
    /// camera sees below the commit height (the paper).
    pub enabled: bool,
    /// The predicted touchdown error (metres from the pad's centre) the descent waits
    /// for: the current error brought forward to touchdown, plus `sigma` standard
    /// deviations of the estimate.
    pub max_error_m: f64,
    pub sigma: f64,
    /// What each metre of height adds to both thresholds: a funnel, since higher up
    /// there is time to close an error (and turbulence moves the vehicle by more than
    /// the touchdown's tolerance every few seconds).
    pub funnel_per_m: f64,
    /// Below the commit height a gate failing by this much more (metres) aborts: the
    /// vehicle climbs back to the approach height rather than land off the centre.
    pub abort_error_m: f64,
}

impl Default for GateConfig {
    fn default() -> Self {
        Self { enabled: true, max_error_m: 0.08, sigma: 1.0, funnel_per_m: 0.15, abort_error_m: 0.2 }
    }
}

impl AgentConfig {
    pub fn load(path: &Path) -> crate::Result<Self> {
        let text = std::fs::read_to_string(path).map_err(|e| crate::Error::Config(format!("{}: {}{e}", path.display(), vision_contract::error::text_hint(&e))))?;
        let config: AgentConfig = toml::from_str(&text).map_err(|e| crate::Error::Config(format!("{}: {e}", path.display())))?;
        config.validate(path)?;
        Ok(config)
    }

    pub fn validate(&self, file: &Path) -> crate::Result<()> {
        let bad = |field: &str, expected: &str| Err(crate::Error::Config(format!("{}: field `{field}`: expected {expected}", file.display())));
        let m = &self.mission;
        let positive = [
            ("mission.search_height_m", m.search_height_m),
            ("mission.approach_height_m", m.approach_height_m),
            ("mission.follow_height_m", m.follow_height_m),
            ("mission.height_tolerance_m", m.height_tolerance_m),
            ("mission.descend_speed_mps", m.descend_speed_mps),
            ("mission.lost_climb_speed_mps", m.lost_climb_speed_mps),
            ("mission.max_height_m", m.max_height_m),
            ("mission.lost_timeout_s", m.lost_timeout_s),
            ("mission.search_timeout_s", m.search_timeout_s),
            ("mission.vehicle_timeout_s", m.vehicle_timeout_s),
            ("mission.max_telemetry_age_s", m.max_telemetry_age_s),
            ("estimator.max_measurement_age_s", self.estimator.max_measurement_age_s),
            ("guidance.chase_max_sigma_m", self.guidance.chase_max_sigma_m),
            ("guidance.chase_max_vel_sigma_mps", self.guidance.chase_max_vel_sigma_mps),
            ("mission.camera_timeout_s", m.camera_timeout_s),
            ("mission.height_gain", m.height_gain),
            ("mission.max_climb_mps", m.max_climb_mps),
            ("mission.max_sink_mps", m.max_sink_mps),
            ("pid.derivative_cutoff_hz", self.pid.derivative_cutoff_hz),
            ("pid.max_speed_mps", self.pid.max_speed_mps),
            ("estimator.platform_accel_noise", self.estimator.platform_accel_noise),
            ("estimator.platform_jerk_noise", self.estimator.platform_jerk_noise),
            ("estimator.position_noise_m", self.estimator.position_noise_m),
            ("guidance.kp_high", self.guidance.kp_high),
            ("guidance.kp_low", self.guidance.kp_low),
            ("guidance.high_height_m", self.guidance.high_height_m),
            ("guidance.max_speed_mps", self.guidance.max_speed_mps),
            ("guidance.vehicle_velocity_tau_s", self.guidance.vehicle_velocity_tau_s),
            ("gate.max_error_m", self.gate.max_error_m),
            ("gate.abort_error_m", self.gate.abort_error_m),
        ];
        for (field, v) in positive {
            if !(v.is_finite() && v > 0.0) {
                return bad(field, "a number above 0");
            }
        }
        for (field, v) in [
            ("mission.detect_hold_s", m.detect_hold_s),
            ("mission.commit_height_m", m.commit_height_m),
            ("mission.prestream_s", m.prestream_s),
            ("pid.kp", self.pid.kp),
            ("pid.ki", self.pid.ki),
            ("pid.kd", self.pid.kd),
            ("pid.integral_limit_mps", self.pid.integral_limit_mps),
            ("estimator.position_noise_per_height", self.estimator.position_noise_per_height),
            ("estimator.gate_sigma", self.estimator.gate_sigma),
            ("estimator.max_telemetry_lag_s", self.estimator.max_telemetry_lag_s),
            ("guidance.lookahead_s", self.guidance.lookahead_s),
            ("guidance.vehicle_lag_s", self.guidance.vehicle_lag_s),
            ("guidance.low_height_m", self.guidance.low_height_m),
            ("guidance.kp_per_speed", self.guidance.kp_per_speed),
            ("guidance.ki", self.guidance.ki),
            ("guidance.integral_limit_mps", self.guidance.integral_limit_mps),
            ("guidance.integral_max_error_m", self.guidance.integral_max_error_m),
            ("guidance.behind_speed_mps", self.guidance.behind_speed_mps),
            ("guidance.behind_m", self.guidance.behind_m),
            ("guidance.lost_accel_horizon_s", self.guidance.lost_accel_horizon_s),
            ("guidance.chase_min_track_s", self.guidance.chase_min_track_s),
            ("guidance.chase_creep_after_s", self.guidance.chase_creep_after_s),
            ("guidance.chase_creep_accel_mps2", self.guidance.chase_creep_accel_mps2),
            ("guidance.chase_creep_max_mps", self.guidance.chase_creep_max_mps),
            ("guidance.view_centring", self.guidance.view_centring),
            ("guidance.view_tau_s", self.guidance.view_tau_s),
            ("guidance.view_none_height_m", self.guidance.view_none_height_m),
            ("guidance.yaw_min_speed_mps", self.guidance.yaw_min_speed_mps),
            ("guidance.yaw_gain", self.guidance.yaw_gain),
            ("guidance.yaw_rate_max_radps", self.guidance.yaw_rate_max_radps),
            ("guidance.approach_height_per_mps", self.guidance.approach_height_per_mps),
            ("guidance.accel_feedforward_max_mps2", self.guidance.accel_feedforward_max_mps2),
            ("guidance.accel_feedforward_max_sigma_mps2", self.guidance.accel_feedforward_max_sigma_mps2),
            ("guidance.close_accel_mps2", self.guidance.close_accel_mps2),
            ("guidance.velocity_trim_tau_s", self.guidance.velocity_trim_tau_s),
            ("guidance.velocity_trim_max_mps", self.guidance.velocity_trim_max_mps),
            ("guidance.velocity_shortfall_gain", self.guidance.velocity_shortfall_gain),
            ("guidance.velocity_shortfall_tau_s", self.guidance.velocity_shortfall_tau_s),
            ("guidance.velocity_shortfall_max_telemetry_age_s", self.guidance.velocity_shortfall_max_telemetry_age_s),
            ("guidance.velocity_shortfall_lag_s", self.guidance.velocity_shortfall_lag_s),
            ("guidance.velocity_shortfall_lag_until_mps", self.guidance.velocity_shortfall_lag_until_mps),
            ("guidance.disturbance_tau_s", self.guidance.disturbance_tau_s),
            ("gate.sigma", self.gate.sigma),
            ("gate.funnel_per_m", self.gate.funnel_per_m),
        ] {
            if !(v.is_finite() && v >= 0.0) {
                return bad(field, "a number of 0 or more");
            }
        }
        if m.approach_height_m > m.search_height_m {
            return bad("mission.approach_height_m", "a height no higher than mission.search_height_m");
        }
        if m.search_height_m > m.max_height_m || m.follow_height_m > m.max_height_m {
            return bad("mission.max_height_m", "a ceiling above the search and follow heights");
        }
        if self.guidance.low_height_m >= self.guidance.high_height_m {
            return bad("guidance.low_height_m", "a height below guidance.high_height_m");
        }
        if self.guidance.view_none_height_m >= self.guidance.view_full_height_m {
            return bad("guidance.view_none_height_m", "a height below guidance.view_full_height_m");
        }
        if self.gate.abort_error_m < self.gate.max_error_m {
            return bad("gate.abort_error_m", "an error no smaller than gate.max_error_m");
        }
        if !(self.detector.decimation.is_finite() && (1.0..=8.0).contains(&self.detector.decimation)) {
            return bad("detector.decimation", "1 to 8");
        }
        if self.detector.threads == 0 {
            return bad("detector.threads", "at least 1");
        }
        // Up to 10 times the box (a window of 21 boxes across) and 10,000 px: beyond
        // that the window is the whole frame, and a larger number is a typo.
        if !(self.detector.roi_margin.is_finite() && (0.0..=10.0).contains(&self.detector.roi_margin)) {
            return bad("detector.roi_margin", "a share of the tags' box from 0 to 10");
        }
        if !(self.detector.roi_margin_px.is_finite() && (0.0..=10_000.0).contains(&self.detector.roi_margin_px)) {
            return bad("detector.roi_margin_px", "pixels from 0 to 10000");
        }
        Ok(())
    }
}

pub fn schema() -> serde_json::Value {
    serde_json::to_value(schemars::schema_for!(AgentConfig)).unwrap_or_default()
}

impl Default for AgentConfig {
    fn default() -> Self {
        Self {
            mission: MissionConfig::default(),
            pid: PidConfig::default(),
            detector: DetectorConfig::default(),
            estimator: EstimatorConfig::default(),
            guidance: GuidanceConfig::default(),
            gate: GateConfig::default(),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn roi_margins_out_of_range_name_the_field() {
        let file = Path::new("agent.toml");
        for (text, field) in [
            ("[detector]\nroi_margin = -0.1\n", "detector.roi_margin"),
            ("[detector]\nroi_margin = 11.0\n", "detector.roi_margin"),
            ("[detector]\nroi_margin = nan\n", "detector.roi_margin"),
            ("[detector]\nroi_margin_px = -1.0\n", "detector.roi_margin_px"),
            ("[detector]\nroi_margin_px = inf\n", "detector.roi_margin_px"),
        ] {
            let config: AgentConfig = toml::from_str(text).unwrap();
            let message = config.validate(file).unwrap_err().to_string();
            assert!(message.starts_with("agent.toml: field `") && message.contains(&format!("`{field}`")), "{text}: {message}");
        }
        let config: AgentConfig = toml::from_str("[detector]\nroi = false\nroi_margin = 0.0\nroi_margin_px = 0.0\n").unwrap();
        config.validate(file).unwrap();
        assert!(!config.detector.roi);
        assert!(toml::from_str::<AgentConfig>("[detector]\nroi = \"yes\"\n").is_err());
    }
}

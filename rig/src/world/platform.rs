//! The platform: a rover carrying the landing pad along a path of straight lines, arcs
//! and waypoints, with a speed profile limited by what a rover can really do.

use nalgebra::{Vector2, Vector3};
use serde::{Deserialize, Serialize};

use super::frames::wrap_pi;

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, schemars::JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct PlatformConfig {
    /// Where the pad's centre starts, metres north and east of the take-off point.
    #[serde(default)]
    #[schemars(range(min = -10000, max = 10000))]
    pub start_north_m: f64,
    #[serde(default)]
    #[schemars(range(min = -10000, max = 10000))]
    pub start_east_m: f64,
    /// Initial heading, degrees clockwise from north.
    #[serde(default)]
    #[schemars(range(min = -360, max = 360))]
    pub heading_deg: f64,
    /// Height of the pad's surface above the ground.
    #[serde(default = "default_deck_height")]
    #[schemars(range(min = 0, max = 5))]
    pub deck_height_m: f64,
    /// Side of the square pad (the deck is the pad).
    #[serde(default = "default_pad_size")]
    #[schemars(range(min = 0, max = 20))]
    pub pad_size_m: f64,
    /// The rover waits this long before it starts to drive (from the world's start;
    /// with `start`, 0).
    #[serde(default)]
    #[schemars(range(min = 0, max = 3600))]
    pub start_delay_s: f64,
    /// Start on an event of the flight instead of a fixed time, so that a scenario
    /// gives the same encounter on every backend (PX4 boots for seconds before it can
    /// arm; the built-in vehicle does not).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub start: Option<PlatformStart>,
    #[serde(default = "default_accel")]
    #[schemars(range(min = 0, max = 20))]
    pub max_accel_mps2: f64,
    #[serde(default = "default_decel")]
    #[schemars(range(min = 0, max = 20))]
    pub max_decel_mps2: f64,
    #[serde(default = "default_lateral")]
    #[schemars(range(min = 0, max = 20))]
    pub max_lateral_accel_mps2: f64,
    #[serde(default)]
    pub path: Vec<Segment>,
}

/// What starts the rover.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, schemars::JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct PlatformStart {
    /// The event: the vehicle arms, leaves the ground, or the agent reaches a stage.
    pub on: StartEvent,
    /// With `on = "agent_stage"`: the stage's name, as the agent reports it
    /// (`vision_contract::telemetry::STAGES`, e.g. "SEARCH" or "FOLLOW").
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub stage: Option<String>,
    /// Seconds after the event.
    #[serde(default)]
    pub delay_s: f64,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, schemars::JsonSchema)]
#[serde(rename_all = "snake_case")]
pub enum StartEvent {
    /// The vehicle's HEARTBEAT says armed.
    Armed,
    /// No foot of the vehicle touches the ground or the deck any more.
    Airborne,
    /// The agent's `stage` telemetry (NAMED_VALUE_FLOAT) names the stage.
    AgentStage,
}

fn default_deck_height() -> f64 {
    0.3
}
fn default_pad_size() -> f64 {
    0.8
}
fn default_accel() -> f64 {
    1.0
}
fn default_decel() -> f64 {
    1.5
}
fn default_lateral() -> f64 {
    1.5
}

impl Default for PlatformConfig {
    fn default() -> Self {
        Self {
            start_north_m: 0.0,
            start_east_m: 0.0,
            heading_deg: 0.0,
            deck_height_m: default_deck_height(),
            pad_size_m: default_pad_size(),
            start_delay_s: 0.0,
            start: None,
            max_accel_mps2: default_accel(),
            max_decel_mps2: default_decel(),
            max_lateral_accel_mps2: default_lateral(),
            path: Vec::new(),
        }
    }
}

/// One piece of the rover's path, driven in order from where the last one ended.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, schemars::JsonSchema)]
#[serde(tag = "kind", rename_all = "lowercase", deny_unknown_fields)]
pub enum Segment {
    Straight {
        #[schemars(range(min = 0, max = 100000))]
        length_m: f64,
        #[schemars(range(min = 0, max = 50))]
        speed_mps: f64,
    },
    /// Positive `angle_deg` turns right (clockwise seen from above).
    Arc {
        #[schemars(range(min = 0, max = 10000))]
        radius_m: f64,
        #[schemars(range(min = -3600, max = 3600))]
        angle_deg: f64,
        #[schemars(range(min = 0, max = 50))]
        speed_mps: f64,
    },
    /// Legs through absolute points `[north, east]`, within 10 km of the take-off
    /// point; one speed for all legs or one per leg, each 0 to 50 m/s.
    Waypoints { points: Vec<[f64; 2]>, speeds_mps: Vec<f64> },
}

/// A resolved piece of path, parameterised by distance travelled.
#[derive(Debug, Clone, Copy, PartialEq)]
enum Piece {
    Line { start: Vector2<f64>, heading: f64, length: f64, speed: f64 },
    Arc { centre: Vector2<f64>, radius: f64, start_angle: f64, sweep: f64, speed: f64 },
}

impl Piece {
    fn length(&self) -> f64 {
        match *self {
            Piece::Line { length, .. } => length,
            Piece::Arc { radius, sweep, .. } => radius * sweep.abs(),
        }
    }

    fn speed_limit(&self, lateral_accel: f64) -> f64 {
        match *self {
            Piece::Line { speed, .. } => speed,
            Piece::Arc { radius, speed, .. } => speed.min((lateral_accel * radius).sqrt()),
        }
    }

    /// Position, heading and curvature (1/m, positive right) at distance `s` along it.
    fn at(&self, s: f64) -> (Vector2<f64>, f64, f64) {
        match *self {
            Piece::Line { start, heading, .. } => {
                (start + Vector2::new(heading.cos(), heading.sin()) * s, heading, 0.0)
            }
            Piece::Arc { centre, radius, start_angle, sweep, .. } => {
                let dir = sweep.signum();
                let angle = start_angle + dir * s / radius;
                let pos = centre + Vector2::new(angle.cos(), angle.sin()) * radius;
                // Moving clockwise (dir > 0) around the centre in N-E axes means heading
                // is the radial angle plus 90 degrees.
                let heading = wrap_pi(angle + dir * std::f64::consts::FRAC_PI_2);
                (pos, heading, dir / radius)
            }
        }
    }

    fn end(&self) -> (Vector2<f64>, f64) {
        let (p, h, _) = self.at(self.length());
        (p, h)
    }
}

/// Where the platform is now.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PlatformState {
    /// Centre of the pad's surface in NED.
    pub pad_centre_in_ned: Vector3<f64>,
    pub heading: f64,
    pub vel_in_ned: Vector3<f64>,
    /// Yaw rate, rad/s, positive clockwise seen from above.
    pub yaw_rate: f64,
    pub speed_mps: f64,
}

#[derive(Debug, Clone)]
pub struct Platform {
    pieces: Vec<Piece>,
    /// Cumulative distance at the start of each piece.
    starts: Vec<f64>,
    total_length: f64,
    config: PlatformConfig,
    distance_m: f64,
    speed_mps: f64,
    elapsed_s: f64,
    /// When the rover drives off (simulated seconds since the world's start): the
    /// fixed delay, or None until the start event has come.
    departs_at_s: Option<f64>,
    pub state: PlatformState,
}

impl Platform {
    pub fn new(config: &PlatformConfig) -> Self {
        let start = Vector2::new(config.start_north_m, config.start_east_m);
        let heading = config.heading_deg.to_radians();
        let pieces = resolve_path(start, heading, &config.path, config.max_lateral_accel_mps2);
        let mut starts = Vec::with_capacity(pieces.len());
        let mut total = 0.0;
        for p in &pieces {
            starts.push(total);
            total += p.length();
        }
        let mut platform = Self {
            pieces,
            starts,
            total_length: total,
            config: config.clone(),
            distance_m: 0.0,
            speed_mps: 0.0,
            elapsed_s: 0.0,
            departs_at_s: config.start.is_none().then_some(config.start_delay_s),
            state: PlatformState {
                pad_centre_in_ned: Vector3::new(start.x, start.y, -config.deck_height_m),
                heading,
                vel_in_ned: Vector3::zeros(),
                yaw_rate: 0.0,
                speed_mps: 0.0,
            },
        };
        platform.update_state();
        platform
    }

    pub fn config(&self) -> &PlatformConfig {
        &self.config
    }

    pub fn path_length_m(&self) -> f64 {
        self.total_length
    }

    /// The rover has driven its whole path and stands still at its end.
    pub fn arrived(&self) -> bool {
        !self.pieces.is_empty() && self.distance_m >= self.total_length - 1e-9 && self.speed_mps == 0.0
    }

    /// The speed the rover may have now so that it can still slow down for every slower
    /// piece ahead and stop at the end of the path.
    fn allowed_speed(&self) -> f64 {
        let a_lat = self.config.max_lateral_accel_mps2;
        let a_dec = self.config.max_decel_mps2.max(1e-6);
        let to_end = (self.total_length - self.distance_m).max(0.0);
        let mut allowed = (2.0 * a_dec * to_end).sqrt();
        for (piece, &start) in self.pieces.iter().zip(&self.starts) {
            if start + piece.length() <= self.distance_m {
                continue;
            }
            let ahead = (start - self.distance_m).max(0.0);
            let limit = piece.speed_limit(a_lat).max(0.0);
            allowed = allowed.min((limit * limit + 2.0 * a_dec * ahead).sqrt());
        }
        allowed
    }

    /// The start event came now: the rover drives off `start.delay_s` later; the
    /// departure time, or None when it was already set.
    pub fn start_event(&mut self) -> Option<f64> {
        if self.departs_at_s.is_some() {
            return None;
        }
        let at = self.elapsed_s + self.config.start.as_ref().map_or(0.0, |s| s.delay_s);
        self.departs_at_s = Some(at);
        Some(at)
    }

    /// When the rover drives off, once known.
    pub fn departs_at_s(&self) -> Option<f64> {
        self.departs_at_s
    }

    pub fn step(&mut self, dt: f64) {
        self.elapsed_s += dt;
        if self.departs_at_s.is_some_and(|at| self.elapsed_s >= at) && !self.pieces.is_empty() {
            let target = self.allowed_speed();
            let dv = (target - self.speed_mps)
                .clamp(-self.config.max_decel_mps2 * dt, self.config.max_accel_mps2 * dt);
            self.speed_mps = (self.speed_mps + dv).max(0.0);
            self.distance_m = (self.distance_m + self.speed_mps * dt).min(self.total_length);
        }
        self.update_state();
    }

    fn update_state(&mut self) {
        let Some(index) = self.piece_index() else { return };
        let piece = self.pieces[index];
        let (pos, heading, curvature) = piece.at(self.distance_m - self.starts[index]);
        let v = self.speed_mps;
        self.state = PlatformState {
            pad_centre_in_ned: Vector3::new(pos.x, pos.y, -self.config.deck_height_m),
            heading,
            vel_in_ned: Vector3::new(heading.cos() * v, heading.sin() * v, 0.0),
            yaw_rate: v * curvature,
            speed_mps: v,
        };
    }

    fn piece_index(&self) -> Option<usize> {
        if self.pieces.is_empty() {
            return None;
        }
        let i = self.starts.partition_point(|&s| s <= self.distance_m);
        Some(i.saturating_sub(1).min(self.pieces.len() - 1))
    }

    /// Velocity of a point on the deck (given in NED), including the rover's turning.
    pub fn vel_of_point_in_ned(&self, point_in_ned: &Vector3<f64>) -> Vector3<f64> {
        let r = point_in_ned - self.state.pad_centre_in_ned;
        // omega = yaw_rate about down: omega x r = (-w r_e, w r_n, 0).
        self.state.vel_in_ned + Vector3::new(-self.state.yaw_rate * r.y, self.state.yaw_rate * r.x, 0.0)
    }

    /// A point's position in the pad's frame (x along the heading, y to its right).
    pub fn point_in_pad(&self, point_in_ned: &Vector3<f64>) -> Vector2<f64> {
        let r = point_in_ned.xy() - self.state.pad_centre_in_ned.xy();
        let (s, c) = self.state.heading.sin_cos();
        Vector2::new(c * r.x + s * r.y, -s * r.x + c * r.y)
    }

    pub fn is_over_pad(&self, point_in_ned: &Vector3<f64>) -> bool {
        let p = self.point_in_pad(point_in_ned);
        let half = 0.5 * self.config.pad_size_m;
        p.x.abs() <= half && p.y.abs() <= half
    }
}

fn resolve_path(start: Vector2<f64>, heading: f64, path: &[Segment], lateral_accel: f64) -> Vec<Piece> {
    let mut pieces = Vec::new();
    let (mut pos, mut heading) = (start, heading);
    for segment in path {
        match segment {
            Segment::Straight { length_m, speed_mps } => {
                pieces.push(Piece::Line { start: pos, heading, length: *length_m, speed: *speed_mps });
            }
            Segment::Arc { radius_m, angle_deg, speed_mps } => {
                let dir = angle_deg.signum();
                // The centre lies to the right of the heading for a right turn.
                let to_centre = heading + dir * std::f64::consts::FRAC_PI_2;
                let centre = pos + Vector2::new(to_centre.cos(), to_centre.sin()) * *radius_m;
                let start_angle = wrap_pi(to_centre + std::f64::consts::PI);
                pieces.push(Piece::Arc {
                    centre,
                    radius: *radius_m,
                    start_angle,
                    sweep: angle_deg.to_radians(),
                    speed: *speed_mps,
                });
            }
            Segment::Waypoints { points, speeds_mps } => {
                let speed_of = |leg: usize| speeds_mps.get(leg).or(speeds_mps.last()).copied().unwrap_or(0.0);
                let mut corners: Vec<Vector2<f64>> = vec![pos];
                corners.extend(points.iter().map(|p| Vector2::new(p[0], p[1])));
                pieces.extend(polyline_with_fillets(&corners, heading, &speed_of, lateral_accel));
            }
        }
        if let Some(last) = pieces.last() {
            (pos, heading) = last.end();
        }
    }
    pieces
}

/// Legs between corners, each corner rounded with an arc a rover at the leg's speed can
/// drive (radius v^2 / a_lat), shrunk where the legs are too short for it.
fn polyline_with_fillets(
    corners: &[Vector2<f64>],
    initial_heading: f64,
    speed_of: &dyn Fn(usize) -> f64,
    lateral_accel: f64,
) -> Vec<Piece> {
    let mut pieces = Vec::new();
    let legs: Vec<(Vector2<f64>, Vector2<f64>)> =
        corners.windows(2).map(|w| (w[0], w[1])).filter(|(a, b)| (b - a).norm() > 1e-9).collect();
    // The rover turns in place towards the first waypoint, whatever its heading was.
    let _ = initial_heading;
    let mut cursor = corners[0];
    for (i, (a, b)) in legs.iter().enumerate() {
        let leg = b - a;
        let leg_heading = leg.y.atan2(leg.x);
        let speed = speed_of(i);
        let mut leg_end = *b;
        if let Some((c, d)) = legs.get(i + 1) {
            let next = d - c;
            let next_heading = next.y.atan2(next.x);
            let turn = wrap_pi(next_heading - leg_heading);
            if turn.abs() > 1e-6 {
                let half_turn_tan = (turn.abs() / 2.0).tan();
                let wanted = speed * speed / lateral_accel.max(1e-6);
                let max_tangent = 0.5 * leg.norm().min(next.norm());
                let radius = wanted.min(max_tangent / half_turn_tan).max(1e-3);
                let tangent = radius * half_turn_tan;
                leg_end = b - leg.normalize() * tangent;
                let line_len = (leg_end - cursor).norm();
                pieces.push(Piece::Line { start: cursor, heading: leg_heading, length: line_len, speed });
                let dir = turn.signum();
                let to_centre = leg_heading + dir * std::f64::consts::FRAC_PI_2;
                let centre = leg_end + Vector2::new(to_centre.cos(), to_centre.sin()) * radius;
                let arc = Piece::Arc {
                    centre,
                    radius,
                    start_angle: wrap_pi(to_centre + std::f64::consts::PI),
                    sweep: turn,
                    speed: speed_of(i + 1).min(speed),
                };
                pieces.push(arc);
                cursor = arc.end().0;
                continue;
            }
        }
        let line_len = (leg_end - cursor).norm();
        pieces.push(Piece::Line { start: cursor, heading: leg_heading, length: line_len, speed });
        cursor = leg_end;
    }
    pieces
}

#[cfg(test)]
mod tests {
    use super::*;

    fn drive(config: &PlatformConfig, seconds: f64) -> (Platform, f64) {
        let mut p = Platform::new(config);
        let dt = 0.001;
        let mut max_accel: f64 = 0.0;
        let mut last_vel = p.state.vel_in_ned;
        for _ in 0..(seconds / dt) as usize {
            p.step(dt);
            let accel = (p.state.vel_in_ned - last_vel).norm() / dt;
            max_accel = max_accel.max(accel);
            last_vel = p.state.vel_in_ned;
        }
        (p, max_accel)
    }

    #[test]
    fn straight_keeps_its_speed_and_stops_at_the_end() {
        let config = PlatformConfig {
            path: vec![Segment::Straight { length_m: 20.0, speed_mps: 1.0 }],
            ..Default::default()
        };
        let mut p = Platform::new(&config);
        let dt = 0.001;
        let mut speeds = Vec::new();
        for i in 0..30_000 {
            p.step(dt);
            if i % 1000 == 0 {
                speeds.push(p.state.speed_mps);
            }
        }
        // Between 2 s and 18 s it cruises at the set speed.
        for s in &speeds[2..18] {
            assert!((s - 1.0).abs() < 1e-9, "{speeds:?}");
        }
        assert!((p.state.pad_centre_in_ned.x - 20.0).abs() < 1e-6);
        assert_eq!(p.state.speed_mps, 0.0);
    }

    #[test]
    fn arc_turns_right_and_respects_lateral_acceleration() {
        let config = PlatformConfig {
            path: vec![
                Segment::Straight { length_m: 5.0, speed_mps: 3.0 },
                Segment::Arc { radius_m: 2.0, angle_deg: 90.0, speed_mps: 3.0 },
                Segment::Straight { length_m: 5.0, speed_mps: 3.0 },
            ],
            max_lateral_accel_mps2: 1.5,
            ..Default::default()
        };
        let (p, max_accel) = drive(&config, 40.0);
        // Ends heading east, 2 m right of the line's end and 5 m further.
        let end = p.state.pad_centre_in_ned;
        assert!((end.x - 7.0).abs() < 1e-6 && (end.y - 7.0).abs() < 1e-6, "{end:?}");
        assert!((p.state.heading - std::f64::consts::FRAC_PI_2).abs() < 1e-9);
        // Combined acceleration stays within what the rover can do (plus numerics).
        assert!(max_accel < 1.5 + 1.5 + 0.1, "max accel {max_accel}");
    }

    #[test]
    fn waypoints_are_rounded_and_reached() {
        let config = PlatformConfig {
            path: vec![Segment::Waypoints { points: vec![[10.0, 0.0], [10.0, 10.0]], speeds_mps: vec![2.0] }],
            ..Default::default()
        };
        let (p, _) = drive(&config, 40.0);
        let end = p.state.pad_centre_in_ned;
        assert!((end.x - 10.0).abs() < 1e-6 && (end.y - 10.0).abs() < 1e-6, "{end:?}");
    }
}

//! The kinematic check of a plan: can a car in the given ego state (at rest when none is given)
//! drive these waypoints, within comfort and physical limits?
//!
//! From the waypoints (0.5 s apart, x forward / y left from the car at t = 0) the check derives, by
//! finite differences:
//! - the speed of each segment `k` (waypoint k−1 → k, the origin before the first), sampled at the
//!   segment's middle time, after the ego speed at t = 0;
//! - the longitudinal acceleration between consecutive speed samples (the first from the ego speed),
//!   and the jerk between consecutive accelerations (the first from the ego acceleration);
//! - the heading of each segment (its direction of travel; the car points along x at t = 0) and, per
//!   step, the heading change, the curvature (heading change over the distance driven) and the
//!   lateral acceleration (speed × yaw rate).
//!
//! A segment shorter than [`KinematicLimits::min_heading_step_m`] has no direction of its own (at a
//! standstill the waypoints' rounding dominates): it keeps the previous heading.
//!
//! Default limits ([`KinematicLimits::default`]) and where they come from:
//! - longitudinal acceleration 2.40 m/s², deceleration 4.05 m/s², longitudinal jerk 4.13 m/s³,
//!   lateral acceleration 4.89 m/s², yaw rate 0.95 rad/s: nuPlan's comfort thresholds
//!   (`ego_is_comfortable`: `max_lon_accel`, `min_lon_accel`, `max_abs_lon_jerk`,
//!   `max_abs_lat_accel`, `max_abs_yaw_rate`), also used by NAVSIM's PDM score. They are close to
//!   ISO 15622 (adaptive cruise control: 2.0 m/s² up, 3.5 m/s² down, 2.5 m/s³) and ISO 11270 (lane
//!   keeping: 3 m/s² lateral), which are stricter because they bound an assistance system;
//! - heading change per step: the yaw-rate limit × the step's duration (0.475 rad ≈ 27° per 0.5 s);
//! - curvature 0.2 1/m: a passenger car's smallest turning radius is about 5 m (a 10–11 m turning
//!   circle);
//! - speed 36.1 m/s (130 km/h), the highest general motorway limit in most of Europe;
//! - a 1 g stop (9.8 m/s²) is past the physical braking limit of road tyres, far past comfort.
//!
//! [`clamp`] makes a trajectory that keeps within the limits while following the model's speed
//! profile and headings as closely as they allow (greedy, step by step); it is returned *beside*
//! the model's, never in its place, with its own check.

use serde::{Deserialize, Serialize};

use super::ego::EgoState;
use super::types::{Plan, Waypoint};

/// Limits of the check; every field is a flag of `serve`, `plan` and `eval`.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct KinematicLimits {
    pub max_speed_mps: f64,
    pub max_acceleration_mps2: f64,
    /// A positive number: braking harder than this is a violation.
    pub max_deceleration_mps2: f64,
    pub max_jerk_mps3: f64,
    pub max_lateral_acceleration_mps2: f64,
    /// Bounds the heading change of each step (× its duration).
    pub max_yaw_rate_rps: f64,
    pub max_curvature_per_m: f64,
    /// Segments shorter than this keep the previous heading (not a limit: a noise floor).
    pub min_heading_step_m: f64,
}

impl Default for KinematicLimits {
    fn default() -> Self {
        Self::DEFAULT
    }
}

impl KinematicLimits {
    /// The documented defaults (module docs: sources).
    pub const DEFAULT: KinematicLimits = KinematicLimits {
        max_speed_mps: 36.1,
        max_acceleration_mps2: 2.40,
        max_deceleration_mps2: 4.05,
        max_jerk_mps3: 4.13,
        max_lateral_acceleration_mps2: 4.89,
        max_yaw_rate_rps: 0.95,
        max_curvature_per_m: 0.2,
        min_heading_step_m: 0.25,
    };

    /// Every limit positive and finite.
    pub fn validate(&self) -> Result<(), KinematicsError> {
        let fields = [
            ("max_speed_mps", self.max_speed_mps),
            ("max_acceleration_mps2", self.max_acceleration_mps2),
            ("max_deceleration_mps2", self.max_deceleration_mps2),
            ("max_jerk_mps3", self.max_jerk_mps3),
            (
                "max_lateral_acceleration_mps2",
                self.max_lateral_acceleration_mps2,
            ),
            ("max_yaw_rate_rps", self.max_yaw_rate_rps),
            ("max_curvature_per_m", self.max_curvature_per_m),
            ("min_heading_step_m", self.min_heading_step_m),
        ];
        match fields.iter().find(|(_, v)| !(v.is_finite() && *v > 0.0)) {
            Some(&(name, value)) => Err(KinematicsError::Limit { name, value }),
            None => Ok(()),
        }
    }
}

#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum KinematicsError {
    #[error("kinematic limit {name} must be a positive number, got {value}")]
    Limit { name: &'static str, value: f64 },
    #[error("waypoint {step}: {reason}")]
    Waypoint { step: usize, reason: String },
    /// An infeasible plan under [`InfeasiblePolicy::Reject`].
    #[error("the plan is kinematically {summary}")]
    Rejected { summary: String },
}

/// What a violation is about.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum ViolationKind {
    Speed,
    LongitudinalAcceleration,
    LongitudinalJerk,
    LateralAcceleration,
    Curvature,
    HeadingChange,
}

impl ViolationKind {
    pub const ALL: [ViolationKind; 6] = [
        ViolationKind::Speed,
        ViolationKind::LongitudinalAcceleration,
        ViolationKind::LongitudinalJerk,
        ViolationKind::LateralAcceleration,
        ViolationKind::Curvature,
        ViolationKind::HeadingChange,
    ];

    pub fn as_str(self) -> &'static str {
        match self {
            ViolationKind::Speed => "speed",
            ViolationKind::LongitudinalAcceleration => "longitudinal_acceleration",
            ViolationKind::LongitudinalJerk => "longitudinal_jerk",
            ViolationKind::LateralAcceleration => "lateral_acceleration",
            ViolationKind::Curvature => "curvature",
            ViolationKind::HeadingChange => "heading_change",
        }
    }

    pub fn unit(self) -> &'static str {
        match self {
            ViolationKind::Speed => "m/s",
            ViolationKind::LongitudinalAcceleration | ViolationKind::LateralAcceleration => "m/s^2",
            ViolationKind::LongitudinalJerk => "m/s^3",
            ViolationKind::Curvature => "1/m",
            ViolationKind::HeadingChange => "rad",
        }
    }
}

/// One limit exceeded: the value (signed where the quantity has a sign), the limit it passed (with
/// the same sign), and where.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Violation {
    pub kind: ViolationKind,
    /// The waypoint (1-based) that ends the interval where it happens.
    pub step: usize,
    /// The time of the finite difference, seconds after the frame.
    pub t: f64,
    pub value: f64,
    pub limit: f64,
    pub unit: String,
}

/// Where the check started from.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum InitialState {
    /// The request's ego state.
    Ego,
    /// No ego state was given: the car is taken to stand still.
    Rest,
}

/// `plan.checks`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PlanChecks {
    pub feasible: bool,
    pub initial_state: InitialState,
    pub violations: Vec<Violation>,
    pub limits: KinematicLimits,
}

impl PlanChecks {
    /// The kinds violated, each once, in [`ViolationKind::ALL`] order.
    pub fn kinds(&self) -> Vec<ViolationKind> {
        let mut kinds: Vec<ViolationKind> = self.violations.iter().map(|v| v.kind).collect();
        kinds.sort();
        kinds.dedup();
        kinds
    }

    /// One line for logs and error messages: "infeasible: speed 40.10 m/s > 36.10 at waypoint 3; …".
    pub fn summary(&self) -> String {
        if self.feasible {
            return "feasible".into();
        }
        let parts: Vec<String> = self
            .violations
            .iter()
            .map(|v| {
                let cmp = if v.value < 0.0 && v.limit < 0.0 {
                    "<"
                } else {
                    ">"
                };
                format!(
                    "{} {:.2} {} {cmp} {:.2} at waypoint {}",
                    v.kind.as_str(),
                    v.value,
                    v.unit,
                    v.limit,
                    v.step
                )
            })
            .collect();
        format!("infeasible: {}", parts.join("; "))
    }
}

/// `plan.clamped`: a trajectory within the limits, beside the model's.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ClampedPlan {
    pub waypoints: Vec<Waypoint>,
    /// Its own check (greedy clamping can leave a violation where limits conflict).
    pub checks: PlanChecks,
}

/// What to do with a plan that fails the check.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum InfeasiblePolicy {
    /// Return it as it is, flagged in `plan.checks`.
    #[default]
    Pass,
    /// Also return a clamped trajectory in `plan.clamped`.
    Clamp,
    /// Refuse it: the request fails with `infeasible_plan`.
    Reject,
}

impl std::str::FromStr for InfeasiblePolicy {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        match s.trim().to_ascii_lowercase().as_str() {
            "pass" => Ok(InfeasiblePolicy::Pass),
            "clamp" => Ok(InfeasiblePolicy::Clamp),
            "reject" => Ok(InfeasiblePolicy::Reject),
            other => Err(format!(
                "unknown policy {other:?} (expected pass, clamp or reject)"
            )),
        }
    }
}

/// The check's configuration, as a pipeline carries it.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct PlanCheckConfig {
    pub limits: KinematicLimits,
    pub on_infeasible: InfeasiblePolicy,
}

/// Checks `plan`'s waypoints (if it has any) from `ego`, fills `plan.checks` (and `plan.clamped`
/// under [`InfeasiblePolicy::Clamp`]); under [`InfeasiblePolicy::Reject`] an infeasible plan is an
/// error that lists its violations. Waypoints that cannot be checked (not finite, times out of
/// order) leave a warning instead.
pub fn apply(
    plan: &mut Plan,
    ego: Option<&EgoState>,
    config: &PlanCheckConfig,
) -> Result<(), KinematicsError> {
    let Some(waypoints) = plan.waypoints.as_deref() else {
        return Ok(());
    };
    let checks = match check(waypoints, ego, &config.limits) {
        Ok(checks) => checks,
        Err(e) => {
            plan.warnings.push(format!("kinematic check skipped: {e}"));
            return Ok(());
        }
    };
    let feasible = checks.feasible;
    if !feasible && config.on_infeasible == InfeasiblePolicy::Clamp {
        if let Ok(clamped) = clamp(waypoints, ego, &config.limits) {
            plan.clamped = Some(clamped);
        }
    }
    let summary = checks.summary();
    plan.checks = Some(checks);
    if !feasible && config.on_infeasible == InfeasiblePolicy::Reject {
        return Err(KinematicsError::Rejected { summary });
    }
    Ok(())
}

/// Relative slack on every comparison, so that a clamped trajectory exactly at a limit passes.
const SLACK: f64 = 1e-9;

fn exceeds(value: f64, limit: f64) -> bool {
    value.abs() > limit * (1.0 + SLACK) + SLACK
}

/// The finite-difference samples of a trajectory (see the module docs).
struct Profile {
    /// Sample times: 0, then each segment's middle.
    times: Vec<f64>,
    /// Ego speed, then each segment's speed.
    speeds: Vec<f64>,
    /// 0 (the car's heading at the frame), then each segment's direction, unwrapped.
    headings: Vec<f64>,
    /// 0, then each segment's length.
    lengths: Vec<f64>,
}

fn profile(waypoints: &[Waypoint], v0: f64, min_step_m: f64) -> Result<Profile, KinematicsError> {
    let n = waypoints.len();
    let mut p = Profile {
        times: Vec::with_capacity(n + 1),
        speeds: Vec::with_capacity(n + 1),
        headings: Vec::with_capacity(n + 1),
        lengths: Vec::with_capacity(n + 1),
    };
    p.times.push(0.0);
    p.speeds.push(v0);
    p.headings.push(0.0);
    p.lengths.push(0.0);
    let (mut t0, mut x0, mut y0) = (0.0, 0.0, 0.0);
    for (i, w) in waypoints.iter().enumerate() {
        let step = i + 1;
        if !(w.t.is_finite() && w.x.is_finite() && w.y.is_finite()) {
            return Err(KinematicsError::Waypoint {
                step,
                reason: "not finite".into(),
            });
        }
        let dt = w.t - t0;
        if dt <= 0.0 {
            return Err(KinematicsError::Waypoint {
                step,
                reason: format!("t = {} does not come after {t0}", w.t),
            });
        }
        let (dx, dy) = (w.x - x0, w.y - y0);
        let length = dx.hypot(dy);
        let previous = p.headings[i];
        let heading = if length >= min_step_m {
            previous + wrap(dy.atan2(dx) - previous)
        } else {
            previous
        };
        p.times.push((t0 + w.t) / 2.0);
        p.speeds.push(length / dt);
        p.headings.push(heading);
        p.lengths.push(length);
        (t0, x0, y0) = (w.t, w.x, w.y);
    }
    Ok(p)
}

/// An angle in (−π, π].
fn wrap(a: f64) -> f64 {
    let a = a.rem_euclid(std::f64::consts::TAU);
    if a > std::f64::consts::PI {
        a - std::f64::consts::TAU
    } else {
        a
    }
}

/// The per-step quantities between sample `k − 1` and sample `k`.
struct StepValues {
    dt: f64,
    acceleration: f64,
    /// Time of the acceleration sample (middle of the interval).
    acceleration_t: f64,
    heading_change: f64,
    /// Distance driven over the interval: half of each adjacent segment.
    arc: f64,
}

fn step_values(p: &Profile, k: usize) -> StepValues {
    let dt = p.times[k] - p.times[k - 1];
    StepValues {
        dt,
        acceleration: (p.speeds[k] - p.speeds[k - 1]) / dt,
        acceleration_t: (p.times[k] + p.times[k - 1]) / 2.0,
        heading_change: p.headings[k] - p.headings[k - 1],
        arc: (p.lengths[k - 1] + p.lengths[k]) / 2.0,
    }
}

/// Checks `waypoints` from `ego` (at rest when `None`) against `limits`.
pub fn check(
    waypoints: &[Waypoint],
    ego: Option<&EgoState>,
    limits: &KinematicLimits,
) -> Result<PlanChecks, KinematicsError> {
    limits.validate()?;
    let rest = EgoState::at_rest();
    let state = ego.unwrap_or(&rest);
    let p = profile(waypoints, state.speed_mps, limits.min_heading_step_m)?;
    let mut violations = Vec::new();
    let mut flag = |kind: ViolationKind, step: usize, t: f64, value: f64, limit: f64| {
        if exceeds(value, limit) {
            violations.push(Violation {
                kind,
                step,
                t,
                value,
                limit: limit.copysign(value),
                unit: kind.unit().into(),
            });
        }
    };
    let (mut a_prev, mut a_prev_t) = (state.acceleration_mps2, 0.0);
    for k in 1..p.times.len() {
        let s = step_values(&p, k);
        flag(
            ViolationKind::Speed,
            k,
            p.times[k],
            p.speeds[k],
            limits.max_speed_mps,
        );
        let a_limit = if s.acceleration < 0.0 {
            limits.max_deceleration_mps2
        } else {
            limits.max_acceleration_mps2
        };
        flag(
            ViolationKind::LongitudinalAcceleration,
            k,
            s.acceleration_t,
            s.acceleration,
            a_limit,
        );
        let jerk = (s.acceleration - a_prev) / (s.acceleration_t - a_prev_t);
        flag(
            ViolationKind::LongitudinalJerk,
            k,
            (s.acceleration_t + a_prev_t) / 2.0,
            jerk,
            limits.max_jerk_mps3,
        );
        (a_prev, a_prev_t) = (s.acceleration, s.acceleration_t);
        flag(
            ViolationKind::HeadingChange,
            k,
            s.acceleration_t,
            s.heading_change,
            limits.max_yaw_rate_rps * s.dt,
        );
        if s.arc >= limits.min_heading_step_m {
            flag(
                ViolationKind::Curvature,
                k,
                s.acceleration_t,
                s.heading_change / s.arc,
                limits.max_curvature_per_m,
            );
            let lateral = (s.arc / s.dt) * (s.heading_change / s.dt);
            flag(
                ViolationKind::LateralAcceleration,
                k,
                s.acceleration_t,
                lateral,
                limits.max_lateral_acceleration_mps2,
            );
        }
    }
    Ok(PlanChecks {
        feasible: violations.is_empty(),
        initial_state: if ego.is_some() {
            InitialState::Ego
        } else {
            InitialState::Rest
        },
        violations,
        limits: *limits,
    })
}

/// The model's trajectory pulled within `limits`, step by step: each segment's speed follows the
/// model's as far as acceleration, speed and jerk allow (in that priority where they conflict), each
/// heading change follows the model's as far as yaw rate, curvature and lateral acceleration allow.
pub fn clamp(
    waypoints: &[Waypoint],
    ego: Option<&EgoState>,
    limits: &KinematicLimits,
) -> Result<ClampedPlan, KinematicsError> {
    limits.validate()?;
    let rest = EgoState::at_rest();
    let state = ego.unwrap_or(&rest);
    let model = profile(waypoints, state.speed_mps, limits.min_heading_step_m)?;
    let n = waypoints.len();
    let mut speeds = vec![state.speed_mps];
    let mut headings = vec![0.0];
    let mut lengths = vec![0.0];
    let (mut a_prev, mut a_prev_t) = (state.acceleration_mps2, 0.0);
    let (mut t0, mut x, mut y) = (0.0, 0.0, 0.0);
    let mut out = Vec::with_capacity(n);
    for k in 1..=n {
        let dt = model.times[k] - model.times[k - 1];
        let acceleration_t = (model.times[k] + model.times[k - 1]) / 2.0;
        let s_prev = speeds[k - 1];
        // Intervals of acceleration, by priority: comfort, then speed in [0, max], then jerk.
        let mut lo = -limits.max_deceleration_mps2;
        let mut hi = limits.max_acceleration_mps2;
        for (l, h) in [
            (-s_prev / dt, (limits.max_speed_mps - s_prev) / dt),
            (
                a_prev - limits.max_jerk_mps3 * (acceleration_t - a_prev_t),
                a_prev + limits.max_jerk_mps3 * (acceleration_t - a_prev_t),
            ),
        ] {
            let (nl, nh) = (lo.max(l), hi.min(h));
            if nl <= nh {
                (lo, hi) = (nl, nh);
            }
        }
        let wanted = (model.speeds[k] - s_prev) / dt;
        let a = wanted.clamp(lo, hi);
        (a_prev, a_prev_t) = (a, acceleration_t);
        let speed = (s_prev + a * dt).max(0.0);
        let segment_dt = waypoints[k - 1].t - t0;
        let length = speed * segment_dt;
        let heading_prev = headings[k - 1];
        let heading = if length >= limits.min_heading_step_m {
            let arc = (lengths[k - 1] + length) / 2.0;
            let mut bound = limits.max_yaw_rate_rps * dt;
            bound = bound.min(limits.max_curvature_per_m * arc);
            if arc > 0.0 {
                bound = bound.min(limits.max_lateral_acceleration_mps2 * dt * dt / arc);
            }
            let wanted = wrap(model.headings[k] - heading_prev);
            heading_prev + wanted.clamp(-bound, bound)
        } else {
            heading_prev
        };
        x += length * heading.cos();
        y += length * heading.sin();
        t0 = waypoints[k - 1].t;
        out.push(Waypoint { t: t0, x, y });
        speeds.push(speed);
        headings.push(heading);
        lengths.push(length);
    }
    let checks = check(&out, ego, limits)?;
    Ok(ClampedPlan {
        waypoints: out,
        checks,
    })
}

#[cfg(test)]
mod tests;

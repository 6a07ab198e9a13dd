//! The kinematic check's flags, shared by `serve`, `plan` and `eval`; defaults and their sources
//! are in `plan::kinematics`.

use std::path::Path;

use anyhow::Context;
use clap::Args;

use crate::plan::ego::EgoState;
use crate::plan::kinematics::{InfeasiblePolicy, KinematicLimits, PlanCheckConfig};

const DEFAULTS: KinematicLimits = KinematicLimits::DEFAULT;

#[derive(Debug, Clone, Args)]
pub struct KinematicArgs {
    /// Kinematic check: highest speed, m/s (130 km/h).
    #[arg(long, default_value_t = DEFAULTS.max_speed_mps)]
    pub max_speed_mps: f64,
    /// Kinematic check: strongest acceleration, m/s² (nuPlan comfort).
    #[arg(long, default_value_t = DEFAULTS.max_acceleration_mps2)]
    pub max_acceleration_mps2: f64,
    /// Kinematic check: strongest braking, m/s², a positive number (nuPlan comfort).
    #[arg(long, default_value_t = DEFAULTS.max_deceleration_mps2)]
    pub max_deceleration_mps2: f64,
    /// Kinematic check: largest longitudinal jerk, m/s³ (nuPlan comfort).
    #[arg(long, default_value_t = DEFAULTS.max_jerk_mps3)]
    pub max_jerk_mps3: f64,
    /// Kinematic check: largest lateral acceleration, m/s² (nuPlan comfort).
    #[arg(long, default_value_t = DEFAULTS.max_lateral_acceleration_mps2)]
    pub max_lateral_acceleration_mps2: f64,
    /// Kinematic check: largest yaw rate, rad/s; bounds each step's heading change (nuPlan comfort).
    #[arg(long, default_value_t = DEFAULTS.max_yaw_rate_rps)]
    pub max_yaw_rate_rps: f64,
    /// Kinematic check: largest curvature, 1/m (a car's ≈ 5 m smallest turning radius).
    #[arg(long, default_value_t = DEFAULTS.max_curvature_per_m)]
    pub max_curvature_per_m: f64,
    /// Kinematic check: segments shorter than this keep the previous heading, m.
    #[arg(long, default_value_t = DEFAULTS.min_heading_step_m)]
    pub min_heading_step_m: f64,
}

impl Default for KinematicArgs {
    fn default() -> Self {
        Self {
            max_speed_mps: DEFAULTS.max_speed_mps,
            max_acceleration_mps2: DEFAULTS.max_acceleration_mps2,
            max_deceleration_mps2: DEFAULTS.max_deceleration_mps2,
            max_jerk_mps3: DEFAULTS.max_jerk_mps3,
            max_lateral_acceleration_mps2: DEFAULTS.max_lateral_acceleration_mps2,
            max_yaw_rate_rps: DEFAULTS.max_yaw_rate_rps,
            max_curvature_per_m: DEFAULTS.max_curvature_per_m,
            min_heading_step_m: DEFAULTS.min_heading_step_m,
        }
    }
}

impl KinematicArgs {
    pub fn limits(&self) -> anyhow::Result<KinematicLimits> {
        let limits = KinematicLimits {
            max_speed_mps: self.max_speed_mps,
            max_acceleration_mps2: self.max_acceleration_mps2,
            max_deceleration_mps2: self.max_deceleration_mps2,
            max_jerk_mps3: self.max_jerk_mps3,
            max_lateral_acceleration_mps2: self.max_lateral_acceleration_mps2,
            max_yaw_rate_rps: self.max_yaw_rate_rps,
            max_curvature_per_m: self.max_curvature_per_m,
            min_heading_step_m: self.min_heading_step_m,
        };
        limits.validate()?;
        Ok(limits)
    }
}

/// The check's limits and what an infeasible plan gets (`serve`, `plan`).
#[derive(Debug, Clone, Args)]
pub struct PlanCheckArgs {
    #[command(flatten)]
    pub limits: KinematicArgs,
    /// An infeasible plan: pass (flagged in plan.checks), clamp (a clamped trajectory beside the
    /// model's in plan.clamped) or reject (an `infeasible_plan` error).
    #[arg(long, default_value = "pass")]
    pub on_infeasible: InfeasiblePolicy,
}

impl PlanCheckArgs {
    pub fn config(&self) -> anyhow::Result<PlanCheckConfig> {
        Ok(PlanCheckConfig {
            limits: self.limits.limits()?,
            on_infeasible: self.on_infeasible,
        })
    }
}

/// `--ego`: inline JSON (starting with `{`) or the path of a JSON file; validated.
pub fn read_ego(arg: &str) -> anyhow::Result<EgoState> {
    let text = if arg.trim_start().starts_with('{') {
        arg.to_string()
    } else {
        std::fs::read_to_string(Path::new(arg)).with_context(|| format!("reading --ego {arg}"))?
    };
    let ego: EgoState = serde_json::from_str(&text).context("--ego is not a valid ego state")?;
    Ok(ego.validate()?)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn ego_from_inline_json_is_validated() {
        let ego = read_ego(r#"{"speed_mps": 5, "acceleration_mps2": 0, "yaw_rate_rps": 0}"#)
            .expect("valid");
        assert_eq!(ego.speed_mps, 5.0);
        let e = read_ego(r#"{"speed_mps": -5, "acceleration_mps2": 0, "yaw_rate_rps": 0}"#)
            .expect_err("negative speed");
        assert!(e.to_string().contains("ego.speed_mps"), "{e}");
    }
}

//! The kinematic side of `eval`: how many plans fail the check ([`super::kinematics`]), by which
//! limits, and per emotion — an urgent command must not buy an infeasible plan.
//!
//! Each prediction is checked from its sample's ego state (the ground truth's or dataset's `ego`;
//! at rest without one), with waypoints 0.5 s apart. `violations` counts, per kind, the plans with at
//! least one violation of that kind (a plan counts once per kind however many steps break it).

use std::collections::{BTreeMap, HashMap};

use serde::{Deserialize, Serialize};

use super::ego::EgoState;
use super::eval::{GroundTruth, Prediction, WAYPOINT_SPACING_S};
use super::kinematics::{check, KinematicLimits, ViolationKind};
use super::types::{Emotion, Waypoint};

/// Counts over a set of plans.
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
pub struct FeasibilityCounts {
    /// Plans checked.
    pub plans: usize,
    pub infeasible: usize,
    /// `infeasible / plans` in %; `None` without plans.
    pub infeasible_pct: Option<f64>,
    /// Plans with at least one violation of each kind (kinds never violated are absent).
    pub violations: BTreeMap<ViolationKind, usize>,
}

impl FeasibilityCounts {
    fn add(&mut self, kinds: &[ViolationKind]) {
        self.plans += 1;
        if !kinds.is_empty() {
            self.infeasible += 1;
        }
        for kind in kinds {
            *self.violations.entry(*kind).or_default() += 1;
        }
        self.infeasible_pct = Some(100.0 * self.infeasible as f64 / self.plans as f64);
    }
}

/// `kinematics` of the eval report.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct FeasibilityReport {
    pub limits: KinematicLimits,
    pub all: FeasibilityCounts,
    /// By the emotion the model inferred (`unknown` where the prediction has none).
    pub by_emotion: BTreeMap<String, FeasibilityCounts>,
    /// Plans that could not be checked (non-finite waypoints: reported by the L2 scoring too).
    pub unchecked: usize,
}

/// Checks every prediction whose token is in the ground truth (the first line of each token, as
/// the L2 scoring takes it).
pub fn feasibility(
    predictions: &[(usize, Prediction)],
    truths: &[(usize, GroundTruth)],
    limits: &KinematicLimits,
) -> FeasibilityReport {
    let mut ego_of: HashMap<&str, Option<&EgoState>> = HashMap::new();
    for (_, gt) in truths {
        ego_of.entry(gt.token.as_str()).or_insert(gt.ego.as_ref());
    }
    let mut report = FeasibilityReport {
        limits: *limits,
        all: FeasibilityCounts::default(),
        by_emotion: BTreeMap::new(),
        unchecked: 0,
    };
    let mut seen = std::collections::HashSet::new();
    for (_, pred) in predictions {
        let Some(ego) = ego_of.get(pred.token.as_str()) else {
            continue;
        };
        if !seen.insert(pred.token.as_str()) {
            continue;
        }
        let checks = match check(&waypoints(&pred.trajectory), *ego, limits) {
            Ok(checks) => checks,
            Err(_) => {
                report.unchecked += 1;
                continue;
            }
        };
        let kinds = checks.kinds();
        report.all.add(&kinds);
        let emotion = pred.emotion.map_or("unknown", Emotion::as_str);
        report
            .by_emotion
            .entry(emotion.to_string())
            .or_default()
            .add(&kinds);
    }
    report
}

fn waypoints(trajectory: &[[f64; 2]]) -> Vec<Waypoint> {
    trajectory
        .iter()
        .enumerate()
        .map(|(k, p)| Waypoint {
            t: WAYPOINT_SPACING_S * (k + 1) as f64,
            x: p[0],
            y: p[1],
        })
        .collect()
}

/// The report as a markdown table: one row for all plans, one per emotion.
pub fn markdown_table(report: &FeasibilityReport) -> String {
    let mut out = String::from("| Plans | N | Infeasible (%) |");
    for kind in ViolationKind::ALL {
        out.push_str(&format!(" {} |", kind.as_str()));
    }
    out.push_str("\n|---|---:|---:|");
    out.push_str(&"---:|".repeat(ViolationKind::ALL.len()));
    out.push('\n');
    let rows = std::iter::once(("all", &report.all))
        .chain(report.by_emotion.iter().map(|(e, c)| (e.as_str(), c)));
    for (name, counts) in rows {
        let pct = counts
            .infeasible_pct
            .map_or("–".to_string(), |p| format!("{p:.1}"));
        out.push_str(&format!("| {name} | {} | {pct} |", counts.plans));
        for kind in ViolationKind::ALL {
            out.push_str(&format!(
                " {} |",
                counts.violations.get(&kind).copied().unwrap_or(0)
            ));
        }
        out.push('\n');
    }
    out.push_str(&format!(
        "\nKinematic check from each sample's ego state (at rest without one); violation columns count plans. {} plan(s) could not be checked.\n",
        report.unchecked
    ));
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    fn gt(token: &str, ego: Option<EgoState>) -> GroundTruth {
        GroundTruth {
            token: token.into(),
            trajectory: vec![[0.0, 0.0]; 6],
            mask: None,
            objects: None,
            ego,
            labels: Default::default(),
        }
    }

    fn pred(token: &str, emotion: Option<Emotion>, trajectory: Vec<[f64; 2]>) -> Prediction {
        Prediction {
            token: token.into(),
            trajectory,
            emotion,
            intent: Default::default(),
        }
    }

    #[test]
    fn counts_infeasible_plans_by_kind_and_emotion() {
        let cruising = EgoState {
            speed_mps: 10.0,
            ..EgoState::at_rest()
        };
        let straight: Vec<[f64; 2]> = (1..=6).map(|k| [5.0 * k as f64, 0.0]).collect();
        let mut swerve = straight.clone();
        swerve[0][1] = 33.0;
        let truths = vec![
            (1, gt("a", Some(cruising.clone()))),
            (2, gt("b", Some(cruising))),
            // Without ego the same straight line is a launch from rest: infeasible.
            (3, gt("c", None)),
        ];
        let predictions = vec![
            (1, pred("a", Some(Emotion::Normal), straight.clone())),
            (2, pred("b", Some(Emotion::Urgent), swerve)),
            (3, pred("c", None, straight.clone())),
            // Not in the ground truth, and a duplicate: neither is counted.
            (4, pred("zzz", None, straight.clone())),
            (5, pred("a", Some(Emotion::Urgent), straight)),
        ];
        let report = feasibility(&predictions, &truths, &KinematicLimits::default());
        assert_eq!(report.all.plans, 3);
        assert_eq!(report.all.infeasible, 2);
        assert!((report.all.infeasible_pct.unwrap_or(0.0) - 200.0 / 3.0).abs() < 1e-9);
        assert_eq!(report.by_emotion["normal"].infeasible, 0);
        assert_eq!(report.by_emotion["urgent"].infeasible, 1);
        assert_eq!(
            report.by_emotion["urgent"].violations[&ViolationKind::Speed],
            1
        );
        assert_eq!(
            report.by_emotion["unknown"].violations[&ViolationKind::LongitudinalAcceleration],
            1
        );
        let table = markdown_table(&report);
        assert!(table.contains("| urgent | 1 | 100.0 |"), "{table}");
        let json = serde_json::to_value(&report).expect("serialisable");
        assert_eq!(json["by_emotion"]["urgent"]["violations"]["speed"], 1);
    }
}

//! Open-loop planning evaluation (shared/EVAL.md): L2 and collision rate at 1 s, 2 s, 3 s and their
//! average, in the `uniad` ("at" the horizon) or `stp3` (average up to the horizon) convention.
//!
//! Per waypoint k, each metric is first averaged over the samples valid at k (mask true, both
//! trajectories long enough); the figure at horizon h is that value at the waypoint of time h
//! (`uniad`) or the mean of the values of the waypoints up to h (`stp3`, as ST-P3/VAD). Collision uses
//! the box protocol by default: the ego box at each predicted waypoint, heading along the path,
//! against the ground-truth boxes of other agents at that time ([`super::geometry`]); or UniAD's
//! occupancy-grid protocol ([`super::occupancy`]). Samples whose ground truth
//! has no `objects` cannot be checked and are left out of the collision figures (counted in
//! `collision_samples`). Every line that cannot be scored is a [`Problem`] with its line number.

use std::collections::HashMap;

use serde::de::DeserializeOwned;
use serde::{Deserialize, Serialize};

use super::ego::EgoState;
use super::feasibility::FeasibilityReport;
use super::geometry::{path_headings, OrientedBox};
use super::intent::{IntentLabels, IntentReport, ModelIntent};
use super::occupancy::sample_collisions;
use super::types::Emotion;

/// nuScenes keyframes are 2 Hz: waypoint k (0-based) is at 0.5·(k + 1) s.
pub const WAYPOINT_SPACING_S: f64 = 0.5;
/// Waypoint counts up to the 1 s, 2 s and 3 s horizons.
pub const HORIZON_WAYPOINTS: [usize; 3] = [2, 4, 6];

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "lowercase")]
pub enum Convention {
    #[default]
    Uniad,
    Stp3,
}

impl std::str::FromStr for Convention {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        match s.to_ascii_lowercase().as_str() {
            "uniad" => Ok(Convention::Uniad),
            "stp3" | "st-p3" | "vad" => Ok(Convention::Stp3),
            other => Err(format!(
                "unknown convention {other:?} (expected uniad or stp3)"
            )),
        }
    }
}

/// How a waypoint's collision is decided (EVAL.md).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "lowercase")]
pub enum CollisionProtocol {
    /// The ego box at the waypoint, heading along the path, against the ground-truth boxes
    /// (separating axes): the paper's description.
    #[default]
    Box,
    /// UniAD / ST-P3: the unrotated, 0.5 m-shifted ego footprint on a 0.5 m occupancy grid of the
    /// ground-truth boxes; waypoints where the ground truth collides are not counted.
    Occupancy,
}

impl std::str::FromStr for CollisionProtocol {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        match s.to_ascii_lowercase().as_str() {
            "box" => Ok(CollisionProtocol::Box),
            "occupancy" | "grid" => Ok(CollisionProtocol::Occupancy),
            other => Err(format!(
                "unknown collision protocol {other:?} (expected box or occupancy)"
            )),
        }
    }
}

impl std::fmt::Display for CollisionProtocol {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(match self {
            CollisionProtocol::Box => "box",
            CollisionProtocol::Occupancy => "occupancy",
        })
    }
}

/// One ground-truth sample (EVAL.md).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct GroundTruth {
    pub token: String,
    pub trajectory: Vec<[f64; 2]>,
    #[serde(default)]
    pub mask: Option<Vec<bool>>,
    /// Other agents' boxes, one list per waypoint time.
    #[serde(default)]
    pub objects: Option<Vec<Vec<OrientedBox>>>,
    /// The car's state at the sample's frame: where the kinematic check starts (at rest without).
    #[serde(default)]
    pub ego: Option<EgoState>,
    /// What the command asked for and how it sounded (optional; [`super::intent`]).
    #[serde(flatten)]
    pub labels: IntentLabels,
}

/// One predicted sample.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Prediction {
    pub token: String,
    pub trajectory: Vec<[f64; 2]>,
    /// The emotion the model inferred, for the feasibility figures per emotion.
    #[serde(default)]
    pub emotion: Option<Emotion>,
    /// The meta action and arousal the model inferred ([`super::intent`]).
    #[serde(flatten)]
    pub intent: ModelIntent,
}

/// A line or sample that could not be scored, and why.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Problem {
    pub file: String,
    /// 1-based line number in `file`.
    pub line: Option<usize>,
    pub token: Option<String>,
    pub message: String,
}

/// Figures at the three horizons and their mean; `None` where no sample could be scored.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize, Default)]
pub struct Horizons {
    #[serde(rename = "1s")]
    pub s1: Option<f64>,
    #[serde(rename = "2s")]
    pub s2: Option<f64>,
    #[serde(rename = "3s")]
    pub s3: Option<f64>,
    pub avg: Option<f64>,
}

impl Horizons {
    pub fn values(&self) -> [Option<f64>; 4] {
        [self.s1, self.s2, self.s3, self.avg]
    }
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct EvalReport {
    pub convention: Convention,
    /// The collision protocol used.
    pub protocol: CollisionProtocol,
    /// Samples scored for L2.
    pub samples: usize,
    /// Samples scored for collision (their ground truth has `objects`).
    pub collision_samples: usize,
    pub l2: Horizons,
    /// Collision rate in %.
    pub collision: Horizons,
    /// Occupancy protocol: (sample, waypoint) pairs left uncounted because the ground truth collides.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub gt_collisions_excluded: Option<usize>,
    /// Share of kinematically infeasible plans and their violations, per emotion.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub kinematics: Option<FeasibilityReport>,
    /// Meta-action / emotion accuracy, figures per commanded emotion, arousal correlation: when the
    /// ground truth is labelled.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub intent: Option<IntentReport>,
    pub problems: Vec<Problem>,
}

/// Reads JSON Lines; blank lines are skipped, a line that does not parse is a problem.
pub fn read_jsonl<T: DeserializeOwned>(text: &str, file: &str) -> (Vec<(usize, T)>, Vec<Problem>) {
    let mut rows = Vec::new();
    let mut problems = Vec::new();
    for (i, line) in text.lines().enumerate() {
        if line.trim().is_empty() {
            continue;
        }
        match serde_json::from_str::<T>(line) {
            Ok(row) => rows.push((i + 1, row)),
            Err(e) => problems.push(Problem {
                file: file.into(),
                line: Some(i + 1),
                token: None,
                message: format!("malformed line: {e}"),
            }),
        }
    }
    (rows, problems)
}

/// Per-sample metrics at each waypoint, `None` where the waypoint is not valid.
struct SampleMetrics {
    l2: Vec<Option<f64>>,
    collided: Option<Vec<Option<bool>>>,
    /// Waypoints excluded by the occupancy protocol.
    excluded: usize,
}

/// Scores predictions against ground truth (both with their line numbers); `problems` so far (from
/// reading) are carried into the report.
pub fn evaluate(
    predictions: &[(usize, Prediction)],
    truths: &[(usize, GroundTruth)],
    convention: Convention,
    protocol: CollisionProtocol,
    files: (&str, &str),
    mut problems: Vec<Problem>,
) -> EvalReport {
    let (pred_file, gt_file) = files;
    let gt_by_token = index_by_token(truths, |g| &g.token, gt_file, &mut problems);
    let pred_by_token = index_by_token(predictions, |p| &p.token, pred_file, &mut problems);
    let mut scored = Vec::new();
    for (i, (line, pred)) in predictions.iter().enumerate() {
        if pred_by_token.get(pred.token.as_str()) != Some(&i) {
            continue; // a duplicate, already reported
        }
        let problem = |message: String| Problem {
            file: pred_file.into(),
            line: Some(*line),
            token: Some(pred.token.clone()),
            message,
        };
        let Some(&gt_index) = gt_by_token.get(pred.token.as_str()) else {
            problems.push(problem("token not in the ground truth".into()));
            continue;
        };
        match sample_metrics(pred, &truths[gt_index].1, protocol) {
            Ok(m) => scored.push(m),
            Err(message) => problems.push(problem(message)),
        }
    }
    for (i, (line, gt)) in truths.iter().enumerate() {
        if gt_by_token.get(gt.token.as_str()) == Some(&i)
            && !pred_by_token.contains_key(gt.token.as_str())
        {
            problems.push(Problem {
                file: gt_file.into(),
                line: Some(*line),
                token: Some(gt.token.clone()),
                message: "no prediction for this token".into(),
            });
        }
    }
    let l2_rows: Vec<&[Option<f64>]> = scored.iter().map(|m| m.l2.as_slice()).collect();
    let collision_rows: Vec<Vec<Option<f64>>> = scored
        .iter()
        .filter_map(|m| m.collided.as_ref())
        .map(|c| {
            c.iter()
                .map(|v| v.map(|hit| if hit { 100.0 } else { 0.0 }))
                .collect()
        })
        .collect();
    let collision_refs: Vec<&[Option<f64>]> = collision_rows.iter().map(Vec::as_slice).collect();
    EvalReport {
        convention,
        protocol,
        samples: scored.len(),
        collision_samples: collision_rows.len(),
        l2: horizons(&l2_rows, convention),
        collision: horizons(&collision_refs, convention),
        gt_collisions_excluded: (protocol == CollisionProtocol::Occupancy)
            .then(|| scored.iter().map(|m| m.excluded).sum()),
        kinematics: None,
        intent: None,
        problems,
    }
}

/// Token → index (in `rows`) of its first occurrence; later duplicates are problems.
fn index_by_token<'a, T>(
    rows: &'a [(usize, T)],
    token: impl Fn(&T) -> &String,
    file: &str,
    problems: &mut Vec<Problem>,
) -> HashMap<&'a str, usize> {
    let mut index: HashMap<&str, usize> = HashMap::new();
    for (i, (line, row)) in rows.iter().enumerate() {
        let t = token(row);
        if let Some(&first) = index.get(t.as_str()) {
            problems.push(Problem {
                file: file.into(),
                line: Some(*line),
                token: Some(t.clone()),
                message: format!(
                    "duplicate token (first at line {}); this line is ignored",
                    rows[first].0
                ),
            });
        } else {
            index.insert(t.as_str(), i);
        }
    }
    index
}

fn sample_metrics(
    pred: &Prediction,
    gt: &GroundTruth,
    protocol: CollisionProtocol,
) -> Result<SampleMetrics, String> {
    let n = gt.trajectory.len();
    if pred.trajectory.len() != n {
        return Err(format!(
            "{} predicted waypoints where the ground truth has {n}",
            pred.trajectory.len()
        ));
    }
    if let Some(p) = pred
        .trajectory
        .iter()
        .position(|p| !(p[0].is_finite() && p[1].is_finite()))
    {
        return Err(format!("predicted waypoint {} is not finite", p + 1));
    }
    let mask = match &gt.mask {
        Some(m) if m.len() != n => {
            return Err(format!("mask has {} entries for {n} waypoints", m.len()))
        }
        Some(m) => m.clone(),
        None => vec![true; n],
    };
    let l2 = (0..n)
        .map(|k| {
            mask[k].then(|| {
                let (p, g) = (pred.trajectory[k], gt.trajectory[k]);
                (p[0] - g[0]).hypot(p[1] - g[1])
            })
        })
        .collect();
    let mut excluded = 0;
    let collided = match &gt.objects {
        None => None,
        Some(objects) if objects.len() != n => {
            return Err(format!(
                "objects has {} lists for {n} waypoints",
                objects.len()
            ))
        }
        Some(objects) if protocol == CollisionProtocol::Occupancy => {
            let (hits, n) = sample_collisions(&pred.trajectory, &gt.trajectory, objects, &mask);
            excluded = n;
            Some(hits)
        }
        Some(objects) => {
            let yaws = path_headings(&pred.trajectory);
            Some(
                (0..n)
                    .map(|k| {
                        mask[k].then(|| {
                            let ego = OrientedBox::ego(pred.trajectory[k], yaws[k]);
                            objects[k].iter().any(|o| ego.intersects(o))
                        })
                    })
                    .collect(),
            )
        }
    };
    Ok(SampleMetrics {
        l2,
        collided,
        excluded,
    })
}

/// Per-waypoint means over valid samples, then the convention's figure at each horizon.
fn horizons(rows: &[&[Option<f64>]], convention: Convention) -> Horizons {
    let per_waypoint: Vec<Option<f64>> = (0..HORIZON_WAYPOINTS[2])
        .map(|k| mean(rows.iter().filter_map(|r| r.get(k).copied().flatten())))
        .collect();
    let at = |count: usize| match convention {
        Convention::Uniad => per_waypoint[count - 1],
        Convention::Stp3 => mean(per_waypoint[..count].iter().flatten().copied()),
    };
    let [s1, s2, s3] = HORIZON_WAYPOINTS.map(at);
    let avg = match (s1, s2, s3) {
        (Some(a), Some(b), Some(c)) => Some((a + b + c) / 3.0),
        _ => None,
    };
    Horizons { s1, s2, s3, avg }
}

fn mean(values: impl Iterator<Item = f64>) -> Option<f64> {
    let (sum, n) = values.fold((0.0, 0usize), |(s, n), v| (s + v, n + 1));
    (n > 0).then(|| sum / n as f64)
}

/// The paper's Table I layout: one row per model, L2 (m) and collision rate (%) at 1 s / 2 s / 3 s /
/// average; the convention and protocol are stated under the table.
pub fn markdown_table(rows: &[(&str, &EvalReport)]) -> String {
    let mut out = String::from(
        "| Model | L2 1s (m) | L2 2s (m) | L2 3s (m) | L2 Avg. (m) | Col. 1s (%) | Col. 2s (%) | Col. 3s (%) | Col. Avg. (%) |\n\
         |---|---:|---:|---:|---:|---:|---:|---:|---:|\n",
    );
    for (name, report) in rows {
        let cells: Vec<String> = report
            .l2
            .values()
            .into_iter()
            .chain(report.collision.values())
            .map(|v| v.map_or("–".to_string(), |v| format!("{v:.2}")))
            .collect();
        out.push_str(&format!("| {name} | {} |\n", cells.join(" | ")));
    }
    if let Some((_, first)) = rows.first() {
        let convention = match first.convention {
            Convention::Uniad => "uniad (value at each horizon)",
            Convention::Stp3 => "stp3 (mean up to each horizon)",
        };
        let protocol = match first.protocol {
            CollisionProtocol::Box => "box (ego box at each waypoint vs. ground-truth boxes)".to_string(),
            CollisionProtocol::Occupancy => format!(
                "occupancy (UniAD: shifted ego footprint on a 0.5 m grid; {} waypoint(s) where the ground truth collides not counted)",
                first.gt_collisions_excluded.unwrap_or(0)
            ),
        };
        out.push_str(&format!(
            "\nConvention: {convention}; collision protocol: {protocol}; {} samples ({} with objects), {} problem(s).\n",
            first.samples,
            first.collision_samples,
            first.problems.len()
        ));
    }
    out
}

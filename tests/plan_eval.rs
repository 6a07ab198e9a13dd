//! Open-loop evaluation on hand-computed cases (EVAL.md), both conventions.
//!
//! Sample A: prediction straight along +x (every heading 0), L2 per waypoint 0, .3, 0, .4, 0, 1.2.
//! Its objects: at t = 1 s a car over the ego box (certain collision); at t = 2 s a car whose near
//! edge is 1 cm beside the ego box (near miss); at t = 3 s a 2 m square rotated 45° whose corner
//! reaches into the ego box (it would miss unrotated).
//! Sample B: prediction offset by (0.3, 0.4) everywhere (L2 0.5), last two waypoints masked; a
//! certain collision at t = 2.5 s that the mask removes.

use echovla::plan::eval::{
    evaluate, markdown_table, read_jsonl, CollisionProtocol, Convention, GroundTruth, Prediction,
};

const GT: &str = r#"{"token": "A", "trajectory": [[1,0],[2,0],[3,0],[4,0],[5,0],[6,0]], "objects": [[], [{"x": 3.0, "y": 0.5, "length": 4.0, "width": 2.0, "yaw": 0.0}], [], [{"x": 4.4, "y": 1.935, "length": 4.0, "width": 2.0, "yaw": 0.0}], [], [{"x": 10.4, "y": 0.0, "length": 2.0, "width": 2.0, "yaw": 0.7853981633974483}]]}
{"token": "B", "trajectory": [[2,0],[4,0],[6,0],[8,0],[10,0],[12,0]], "mask": [true, true, true, true, false, false], "objects": [[], [], [], [], [{"x": 10.3, "y": 0.4, "length": 4.0, "width": 2.0, "yaw": 0.0}], []]}
{"token": "C", "trajectory": [[1,0],[2,0],[3,0],[4,0],[5,0],[6,0]]}

{"token": "D", "trajectory": [[1,0],[2,0],[3,0],[4,0],[5,0],[6,0]]}
"#;

const PRED: &str = r#"{"token": "A", "trajectory": [[1,0],[2.3,0],[3,0],[4.4,0],[5,0],[7.2,0]]}
{"token": "B", "trajectory": [[2.3,0.4],[4.3,0.4],[6.3,0.4],[8.3,0.4],[10.3,0.4],[12.3,0.4]]}
{not json
{"token": "C", "trajectory": [[1,0],[2,0],[3,0],[4,0],[5,0]]}
{"token": "zzz", "trajectory": [[1,0],[2,0],[3,0],[4,0],[5,0],[6,0]]}
{"token": "A", "trajectory": [[9,9],[9,9],[9,9],[9,9],[9,9],[9,9]]}
"#;

fn run(convention: Convention) -> echovla::plan::eval::EvalReport {
    run_with(convention, CollisionProtocol::Box)
}

fn run_with(
    convention: Convention,
    protocol: CollisionProtocol,
) -> echovla::plan::eval::EvalReport {
    let (gts, mut problems) = read_jsonl::<GroundTruth>(GT, "gt.jsonl");
    let (preds, pred_problems) = read_jsonl::<Prediction>(PRED, "pred.jsonl");
    problems.extend(pred_problems);
    evaluate(
        &preds,
        &gts,
        convention,
        protocol,
        ("pred.jsonl", "gt.jsonl"),
        problems,
    )
}

fn close(actual: Option<f64>, expected: f64) {
    let a = actual.expect("a figure");
    assert!((a - expected).abs() < 1e-12, "{a} vs {expected}");
}

#[test]
fn uniad_convention() {
    let r = run(Convention::Uniad);
    assert_eq!((r.samples, r.collision_samples), (2, 2));
    // Per-waypoint L2 means: .25 .4 .25 .45 0 1.2.
    close(r.l2.s1, 0.4);
    close(r.l2.s2, 0.45);
    close(r.l2.s3, 1.2);
    close(r.l2.avg, (0.4 + 0.45 + 1.2) / 3.0);
    // Per-waypoint collision %: 0 50 0 0 0 100.
    close(r.collision.s1, 50.0);
    close(r.collision.s2, 0.0);
    close(r.collision.s3, 100.0);
    close(r.collision.avg, 50.0);
}

#[test]
fn stp3_convention() {
    let r = run(Convention::Stp3);
    close(r.l2.s1, 0.325);
    close(r.l2.s2, 0.3375);
    close(r.l2.s3, 0.425);
    close(r.l2.avg, (0.325 + 0.3375 + 0.425) / 3.0);
    close(r.collision.s1, 25.0);
    close(r.collision.s2, 12.5);
    close(r.collision.s3, 25.0);
    close(r.collision.avg, (25.0 + 12.5 + 25.0) / 3.0);
}

#[test]
fn problems_have_line_numbers() {
    let r = run(Convention::Uniad);
    let found: Vec<(String, Option<usize>, &str)> = r
        .problems
        .iter()
        .map(|p| (p.file.clone(), p.line, p.message.as_str()))
        .collect();
    let has = |file: &str, line: usize, text: &str| {
        found
            .iter()
            .any(|(f, l, m)| f == file && *l == Some(line) && m.contains(text))
    };
    assert!(has("pred.jsonl", 3, "malformed line"), "{found:?}");
    assert!(
        has(
            "pred.jsonl",
            4,
            "5 predicted waypoints where the ground truth has 6"
        ),
        "{found:?}"
    );
    assert!(has("pred.jsonl", 5, "not in the ground truth"), "{found:?}");
    assert!(
        has("pred.jsonl", 6, "duplicate token (first at line 1)"),
        "{found:?}"
    );
    // Line 4 of the ground truth is blank: D is on line 5.
    assert!(has("gt.jsonl", 5, "no prediction"), "{found:?}");
    assert_eq!(r.problems.len(), 5, "{found:?}");
}

#[test]
fn unmasked_collision_counts_and_missing_objects_are_left_out() {
    // Without B's mask its t = 2.5 s collision counts; C (no objects) is scored for L2 only.
    let gt = GT.replace(r#""mask": [true, true, true, true, false, false], "#, "");
    let gt = gt.replace(r#"{"token": "C", "trajectory": [[1,0],[2,0],[3,0],[4,0],[5,0],[6,0]]}"#, r#"{"token": "C", "trajectory": [[1,0],[2,0],[3,0],[4,0],[5,0],[6,0]], "mask": [true,true,true,true,true,true]}"#);
    let pred = PRED.replace(
        r#"{"token": "C", "trajectory": [[1,0],[2,0],[3,0],[4,0],[5,0]]}"#,
        r#"{"token": "C", "trajectory": [[1,0],[2,0],[3,0],[4,0],[5,0],[6,0]]}"#,
    );
    let (gts, _) = read_jsonl::<GroundTruth>(&gt, "gt.jsonl");
    let (preds, _) = read_jsonl::<Prediction>(&pred, "pred.jsonl");
    let r = evaluate(
        &preds,
        &gts,
        Convention::Stp3,
        CollisionProtocol::Box,
        ("p", "g"),
        Vec::new(),
    );
    assert_eq!((r.samples, r.collision_samples), (3, 2));
    // Collision % per waypoint: 0 50 0 0 50 50.
    close(r.collision.s3, 150.0 / 6.0);
}

#[test]
fn report_json_and_table() {
    let r = run(Convention::Uniad);
    let json = serde_json::to_value(&r).expect("a report serialises");
    assert_eq!(json["convention"], "uniad");
    assert_eq!(json["samples"], 2);
    close(json["l2"]["1s"].as_f64(), 0.4);
    assert!(json["collision"].get("avg").is_some());
    assert_eq!(json["problems"].as_array().map(Vec::len), Some(5));
    let table = markdown_table(&[("Ours", &r)]);
    let row = table
        .lines()
        .find(|l| l.starts_with("| Ours"))
        .expect("a row for the model");
    assert_eq!(
        row,
        "| Ours | 0.40 | 0.45 | 1.20 | 0.68 | 50.00 | 0.00 | 100.00 | 50.00 |"
    );
    assert!(table.contains("Convention: uniad"), "{table}");
}

#[test]
fn nothing_to_score_gives_empty_figures() {
    let r = evaluate(
        &[],
        &[],
        Convention::Uniad,
        CollisionProtocol::Box,
        ("p", "g"),
        Vec::new(),
    );
    assert_eq!(r.samples, 0);
    assert_eq!(r.l2.s1, None);
    assert_eq!(r.collision.avg, None);
    assert!(markdown_table(&[("x", &r)]).contains("| x | – |"));
}

#[test]
fn occupancy_protocol_excludes_waypoints_where_the_ground_truth_collides() {
    // A at t = 1 s: the car covers the ground truth's footprint too, so UniAD's protocol does not
    // count the prediction's collision there. At t = 2 s the near miss stays a miss (the footprint
    // is not wider than the box). At t = 3 s the footprint, 14 cells ahead, reaches the diamond's
    // cells (centre 9.25 m, ±0.25 m). B's objects are masked.
    let r = run_with(Convention::Uniad, CollisionProtocol::Occupancy);
    assert_eq!(r.protocol, CollisionProtocol::Occupancy);
    assert_eq!(r.gt_collisions_excluded, Some(1));
    close(r.collision.s1, 0.0);
    close(r.collision.s2, 0.0);
    close(r.collision.s3, 100.0);
    close(r.collision.avg, 100.0 / 3.0);
    // L2 does not depend on the protocol.
    assert_eq!(r.l2, run(Convention::Uniad).l2);
    let json = serde_json::to_value(&r).expect("a report serialises");
    assert_eq!(json["protocol"], "occupancy");
    assert_eq!(json["gt_collisions_excluded"], 1);
    let table = markdown_table(&[("Ours", &r)]);
    assert!(table.contains("collision protocol: occupancy"), "{table}");
    // The box protocol's report says which protocol it used, without the occupancy count.
    let boxed = serde_json::to_value(run(Convention::Uniad)).expect("serialises");
    assert_eq!(boxed["protocol"], "box");
    assert!(boxed.get("gt_collisions_excluded").is_none());
}

//! CoT parsing (COT_FORMAT.md): the canonical format, every listed variant, failures, and properties.

use echovla::plan::{render_canonical, Emotion, Frame, Plan, PlanParser, Waypoint};
use proptest::prelude::*;

const CANONICAL: &str = r#"Audio analysis: The user says "turn left at the next intersection and speed up", fast and loud.
Emotion: urgent
Arousal: 0.82
Meta action: turn left, accelerate
Trajectory: [(+2.14, +0.03), (+4.51, +0.29), (+6.98, +1.01), (+9.30, +2.18), (+11.37, +3.86), (+13.01, +5.97)]"#;

fn xy(plan: &Plan) -> Vec<(f64, f64)> {
    plan.waypoints
        .as_ref()
        .unwrap_or_else(|| panic!("no waypoints: {:?}", plan.error))
        .iter()
        .map(|w| (w.x, w.y))
        .collect()
}

#[test]
fn canonical_format() {
    let plan = PlanParser::default().parse(CANONICAL);
    assert_eq!(
        plan.audio_analysis.as_deref(),
        Some(r#"The user says "turn left at the next intersection and speed up", fast and loud."#)
    );
    assert_eq!(plan.emotion, Some(Emotion::Urgent));
    assert_eq!(plan.arousal, Some(0.82));
    assert_eq!(plan.meta_action.as_deref(), Some("turn left, accelerate"));
    assert_eq!(plan.error, None);
    assert!(plan.warnings.is_empty(), "{:?}", plan.warnings);
    assert_eq!(plan.reasoning, "");
    assert_eq!(plan.frame, Frame::XForwardYLeft);
    let w = plan.waypoints.expect("canonical trajectory");
    assert_eq!(w.len(), 6);
    assert_eq!(
        w[0],
        Waypoint {
            t: 0.5,
            x: 2.14,
            y: 0.03
        }
    );
    assert_eq!(
        w[5],
        Waypoint {
            t: 3.0,
            x: 13.01,
            y: 5.97
        }
    );
}

#[test]
fn json_field_names() {
    let plan = PlanParser::default().parse(CANONICAL);
    let json = serde_json::to_value(&plan).expect("a plan serialises");
    for key in [
        "reasoning",
        "audio_analysis",
        "emotion",
        "arousal",
        "meta_action",
        "waypoints",
        "warnings",
        "frame",
    ] {
        assert!(json.get(key).is_some(), "missing {key} in {json}");
    }
    assert_eq!(json["emotion"], "urgent");
    assert_eq!(json["frame"], "x_forward_y_left");
    assert_eq!(json["waypoints"][1]["t"], 1.0);
    let back: Plan = serde_json::from_value(json).expect("a plan deserialises");
    assert_eq!(back, plan);
}

#[test]
fn trajectory_variants() {
    let expected = vec![(1.5, -0.25), (3.0, 0.0), (4.75, 0.5)];
    let variants = [
        "Trajectory: [(1.5, -0.25), (3.0, 0.0), (4.75, 0.5)]",
        "Waypoints: [(+1.50,-0.25),(+3.00,+0.00),(+4.75,+0.50),]",
        "Planned trajectory: [ (1.5 , -0.25) , (3 , 0) , (4.75 , 0.5) ]",
        "Future trajectory: [PT, (+1.50, -0.25), (+3.00, 0.0), (+4.75, +0.50)]",
        "Trajectory: [PT, (+1.50, -0.25, +0.01), (+3.00, 0.0, 0.0), (+4.75, +0.50, +0.10)]",
        "Trajectory: [[1.5, -0.25], [3.0, 0.0], [4.75, 0.5]]",
        r#"Trajectory: [{"x": 1.5, "y": -0.25}, {"x": 3.0, "y": 0.0}, {"x": 4.75, "y": 0.5}]"#,
        "Trajectory:\n[(1.5, -0.25), (3.0, 0.0), (4.75, 0.5)]",
        "Trajectory:\n\n[(1.5, -0.25),\n (3.0, 0.0),\n (4.75, 0.5)]",
        "**Trajectory:** [(1.5, -0.25), (3.0, 0.0), (4.75, 0.5)]",
        "- trajectory: [(1.5, -0.25), (3.0, 0.0), (4.75, 0.5)]",
        "TRAJECTORY: [(1.5, -0.25), (3.0, 0.0), (4.75, 0.5)]",
    ];
    let parser = PlanParser::default().with_expected_waypoints(Some(3));
    for text in variants {
        let plan = parser.parse(text);
        assert_eq!(xy(&plan), expected, "{text}");
        assert!(plan.warnings.is_empty(), "{text}: {:?}", plan.warnings);
        let t: Vec<f64> = plan.waypoints.iter().flatten().map(|w| w.t).collect();
        assert_eq!(t, vec![0.5, 1.0, 1.5]);
    }
}

#[test]
fn gpt_driver_frame_is_converted() {
    // GPT-Driver: x right, y forward; "Planned Trajectory:" with the list on the next line.
    let text = "Thoughts:\n - Notable objects: none\nPlanned Trajectory:\n[(0.10,2.50), (-0.30,5.00), (-1.00,7.40)]";
    let parser = PlanParser::new(Frame::XRightYForward, 0.5)
        .expect("valid settings")
        .with_expected_waypoints(Some(3));
    let plan = parser.parse(text);
    assert_eq!(xy(&plan), vec![(2.5, -0.1), (5.0, 0.3), (7.4, 1.0)]);
    assert_eq!(plan.frame, Frame::XForwardYLeft);
    assert_eq!(plan.source_frame, Frame::XRightYForward);
    assert_eq!(plan.reasoning, "Thoughts:\n - Notable objects: none");
}

#[test]
fn waypoint_spacing_sets_times() {
    let parser = PlanParser::new(Frame::XForwardYLeft, 0.25).expect("valid settings");
    let plan = parser.parse("Trajectory: [(1, 0), (2, 0)]");
    let t: Vec<f64> = plan.waypoints.iter().flatten().map(|w| w.t).collect();
    assert_eq!(t, vec![0.25, 0.5]);
    assert_eq!(plan.warnings, vec!["2 waypoints where 6 were expected"]);
    assert!(PlanParser::new(Frame::XForwardYLeft, 0.0).is_err());
    assert!(PlanParser::new(Frame::XForwardYLeft, f64::NAN).is_err());
}

#[test]
fn emotion_synonyms() {
    for (word, emotion) in [
        ("normal", Emotion::Normal),
        ("Calm", Emotion::Normal),
        ("neutral", Emotion::Normal),
        ("URGENT", Emotion::Urgent),
        ("hurried", Emotion::Urgent),
        ("anxious", Emotion::Urgent),
        ("rushed", Emotion::Urgent),
        ("hesitant", Emotion::Hesitant),
        ("uncertain", Emotion::Hesitant),
        ("hesitating", Emotion::Hesitant),
        ("unsure", Emotion::Hesitant),
    ] {
        let plan = PlanParser::default().parse(&format!("Emotion: {word}."));
        assert_eq!(plan.emotion, Some(emotion), "{word}");
    }
    let plan = PlanParser::default().parse("Emotion: the user sounds rushed (high arousal)");
    assert_eq!(plan.emotion, Some(Emotion::Urgent));
    let plan = PlanParser::default().parse("Emotion: ecstatic");
    assert_eq!(plan.emotion, None);
    assert!(
        plan.warnings[0].contains("unrecognised emotion"),
        "{:?}",
        plan.warnings
    );
}

#[test]
fn arousal_forms() {
    let parse = |s: &str| PlanParser::default().parse(&format!("Arousal: {s}"));
    assert_eq!(parse("0.35").arousal, Some(0.35));
    assert_eq!(parse("0.35 (calm)").arousal, Some(0.35));
    assert_eq!(parse("82%").arousal, Some(0.82));
    let high = parse("1.7");
    assert_eq!(high.arousal, Some(1.0));
    assert!(high.warnings[0].contains("clamped"));
    let bad = parse("high");
    assert_eq!(bad.arousal, None);
    assert!(bad.warnings[0].contains("unreadable arousal"));
}

#[test]
fn reasoning_is_kept_in_order() {
    let text = "Let me look at the scene.\nThe light is green.\nEmotion: calm\nSo I keep going.\nTrajectory: [(1, 0), (2, 0), (3, 0), (4, 0), (5, 0), (6, 0)]\nDone.";
    let plan = PlanParser::default().parse(text);
    assert_eq!(
        plan.reasoning,
        "Let me look at the scene.\nThe light is green.\nSo I keep going.\nDone."
    );
    assert_eq!(plan.emotion, Some(Emotion::Normal));
    assert!(plan.waypoints.is_some());
}

#[test]
fn several_trajectories_last_complete_wins() {
    let text = "Trajectory: [(1, 0), (2, 0), (3, 0), (4, 0), (5, 0), (6, 0)]\nOn second thought:\nTrajectory: [(1, 1), (2, 2), (3, 3), (4, 4), (5, 5), (6, 6)]\nTrajectory: [(9, 9), (9, 9";
    let plan = PlanParser::default().parse(text);
    assert_eq!(xy(&plan)[0], (1.0, 1.0));
    assert_eq!(plan.error, None);
    assert!(
        plan.warnings
            .iter()
            .any(|w| w.starts_with("3 trajectories")),
        "{:?}",
        plan.warnings
    );
    assert!(
        plan.warnings
            .iter()
            .any(|w| w.contains("line 4") && w.contains("not closed")),
        "{:?}",
        plan.warnings
    );
}

#[test]
fn failures_say_why() {
    let cases = [
        ("Emotion: urgent\nI would turn left.", "no trajectory field"),
        ("Trajectory: none", "holds no list"),
        ("Trajectory: []", "empty"),
        ("Trajectory: [(1, 2), (3, 4), (5,", "not closed"),
        (
            "Trajectory: [(1, 2), (a, b), (3, 4), (5, c), (6), (7, 8)]",
            "3 of 6 waypoints unreadable",
        ),
    ];
    for (text, reason) in cases {
        let plan = PlanParser::default().parse(text);
        assert_eq!(plan.waypoints, None, "{text}");
        let error = plan.error.unwrap_or_default();
        assert!(error.contains(reason), "{text}: {error}");
    }
}

#[test]
fn render_canonical_matches_the_documented_example() {
    let plan = PlanParser::default().parse(CANONICAL);
    assert_eq!(render_canonical(&plan).trim_end(), CANONICAL);
    let zero = Plan {
        waypoints: Some(vec![Waypoint {
            t: 0.5,
            x: -0.001,
            y: 0.004,
        }]),
        ..Plan::default()
    };
    assert_eq!(render_canonical(&zero), "Trajectory: [(+0.00, +0.00)]\n");
}

fn sentence() -> impl Strategy<Value = String> {
    // Words that never start a field line: free text cannot be mistaken for a field.
    proptest::collection::vec("[a-z]{1,8}", 1..8).prop_map(|w| format!("so {}", w.join(" ")))
}

fn hundredths() -> impl Strategy<Value = f64> {
    (-5000i64..5000).prop_map(|v| v as f64 / 100.0)
}

fn plan_strategy() -> impl Strategy<Value = Plan> {
    (
        proptest::option::of(sentence()),
        proptest::option::of(sentence()),
        proptest::option::of(prop_oneof![
            Just(Emotion::Normal),
            Just(Emotion::Urgent),
            Just(Emotion::Hesitant)
        ]),
        proptest::option::of((0i64..=100).prop_map(|v| v as f64 / 100.0)),
        proptest::option::of(sentence()),
        proptest::collection::vec((hundredths(), hundredths()), 1..10),
    )
        .prop_map(|(reasoning, audio, emotion, arousal, meta, points)| Plan {
            reasoning: reasoning.unwrap_or_default(),
            audio_analysis: audio,
            emotion,
            arousal,
            meta_action: meta,
            waypoints: Some(
                points
                    .iter()
                    .enumerate()
                    .map(|(i, &(x, y))| Waypoint {
                        t: 0.5 * (i + 1) as f64,
                        x,
                        y,
                    })
                    .collect(),
            ),
            ..Plan::default()
        })
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(500))]

    #[test]
    fn any_input_parses_without_panic(text in "\\PC*") {
        let plan = PlanParser::default().parse(&text);
        prop_assert!(plan.waypoints.is_some() != plan.error.is_some());
    }

    #[test]
    fn structured_noise_parses_without_panic(
        parts in proptest::collection::vec(prop_oneof![
            Just("Trajectory:".to_string()), Just("Emotion:".to_string()), Just("Arousal:".to_string()),
            Just("[".to_string()), Just("]".to_string()), Just("(".to_string()), Just(")".to_string()),
            Just(",".to_string()), Just("\n".to_string()), Just("PT".to_string()), Just("{\"x\":".to_string()),
            Just("}".to_string()), "[-+]?[0-9]{0,3}\\.?[0-9]{0,3}", "[a-zé ]{0,5}",
        ], 0..60)
    ) {
        let text = parts.concat();
        let plan = PlanParser::default().parse(&text);
        prop_assert!(plan.waypoints.is_some() != plan.error.is_some());
        if let Some(w) = &plan.waypoints {
            prop_assert!(w.iter().all(|p| p.x.is_finite() && p.y.is_finite()));
        }
    }

    #[test]
    fn canonical_render_round_trips(plan in plan_strategy()) {
        let n = plan.waypoints.as_ref().map_or(0, Vec::len);
        let parser = PlanParser::default().with_expected_waypoints(Some(n));
        let back = parser.parse(&render_canonical(&plan));
        prop_assert_eq!(back, plan);
    }
}

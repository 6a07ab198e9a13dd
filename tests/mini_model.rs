//! Issue 15: the bundled EchoVLA-mini (`models/echovla-mini`, trained on the synthetic world of
//! `training/`) is the default model, and on held-out samples (test-split phrasings and voices,
//! `tests/fixtures/mini/`) its plans parse, name the commanded meta action and go the commanded way:
//! a left turn ends left, a stop ends short, urgent goes farther than hesitant for the same command
//! and scene. This runs the whole pipeline (speech → audio tower, camera → vision tower, TMRoPE,
//! decoder, CoT parser) on weights that carry information, not noise.

mod common;

use std::ops::ControlFlow;
use std::sync::OnceLock;

use candle_core::Device;
use common::{mini_request, mini_samples};
use echovla::pipeline::{Pipeline, PlanOutput};
use echovla::plan::intent::same_meta_action;
use echovla::plan::Emotion;
use echovla::weights::LoadOptions;
use serde_json::Value;

fn mini() -> &'static Pipeline {
    static MINI: OnceLock<Pipeline> = OnceLock::new();
    MINI.get_or_init(|| {
        Pipeline::open(None, &Device::Cpu, &LoadOptions::default())
            .expect("the bundled model loads when no --model is given")
    })
}

fn plan(sample: &Value) -> PlanOutput {
    mini()
        .plan(&mini_request(sample), |_| ControlFlow::Continue(()))
        .expect("a plan")
}

fn end(out: &PlanOutput) -> (f64, f64) {
    let w = out.plan.waypoints.as_ref().expect("waypoints");
    let last = w.last().expect("six waypoints");
    (last.x, last.y)
}

fn path_length(out: &PlanOutput) -> f64 {
    let w = out.plan.waypoints.as_ref().expect("waypoints");
    let mut previous = (0.0, 0.0);
    w.iter()
        .map(|p| {
            let d = (p.x - previous.0).hypot(p.y - previous.1);
            previous = (p.x, p.y);
            d
        })
        .sum()
}

#[test]
fn no_model_flag_means_the_bundled_mini_model() {
    assert_eq!(mini().name, "echovla-mini");
    assert!(!mini().is_demo());
    // It was trained on the canonical CoT: a request that does not say decodes within that grammar.
    assert!(mini().constrain_cot_by_default);
}

/// The meta action and emotion of a CoT text (transformers' answer, stored with the fixture).
fn fields(text: &str) -> (Option<String>, Option<Emotion>) {
    let parser = echovla::plan::PlanParser::new(Default::default(), 0.5).expect("parser");
    let plan = parser.parse(text);
    (plan.meta_action, plan.emotion)
}

#[test]
fn held_out_plans_parse_and_say_what_transformers_says() {
    for s in mini_samples() {
        let out = plan(&s);
        let token = s["token"].as_str().unwrap_or("?");
        assert!(
            out.plan.error.is_none(),
            "{token}: {:?}\n{}",
            out.plan.error,
            out.generation.text
        );
        assert_eq!(
            out.plan.waypoints.as_ref().map(Vec::len),
            Some(6),
            "{token}"
        );
        // The port runs the trained weights as transformers does: same manoeuvre, same emotion.
        let (hf_meta, hf_emotion) = fields(s["hf_text"].as_str().expect("hf_text"));
        assert_eq!(
            out.plan.meta_action, hf_meta,
            "{token}: {}",
            out.generation.text
        );
        assert_eq!(
            out.plan.emotion, hf_emotion,
            "{token}: {}",
            out.generation.text
        );
        // The delivery is heard: every fixture's emotion is the one it was spoken with.
        let want = serde_json::from_value::<Emotion>(s["emotion"].clone()).expect("emotion");
        assert_eq!(out.plan.emotion, Some(want), "{token}");
        // Where transformers named the commanded meta action, so does the port.
        if s["model_meta_action_ok"] == true {
            let want = s["meta_action"].as_str().expect("meta_action");
            let got = out.plan.meta_action.clone().unwrap_or_default();
            assert!(
                same_meta_action(&got, want),
                "{token}: {got:?} for {want:?}"
            );
        }
    }
}

#[test]
fn plans_go_the_commanded_way() {
    let samples = mini_samples();
    let one = |r: &str| {
        let s = samples
            .iter()
            .find(|s| s["role"] == r)
            .unwrap_or_else(|| panic!("a {r} fixture"));
        (s, plan(s))
    };
    let (_, right) = one("right_turn_val");
    let (_, y) = end(&right);
    assert!(y < -1.0, "a right turn ends right: y = {y}");
    let (stop_sample, stop) = one("stop");
    let v0 = stop_sample["ego"]["speed_mps"].as_f64().expect("ego speed");
    let (stop_x, _) = end(&stop);
    assert!(
        stop_x < 0.6 * v0 * 3.0,
        "a stop ends short of where cruising would: {stop_x:.2} m at {v0} m/s"
    );
    // The left-turn triple: one scene and command, said normally, urgently and hesitantly.
    let left = |e: Emotion| {
        samples
            .iter()
            .find(|s| s["role"] == "left_turn" && s["emotion"] == e.as_str())
            .map(plan)
            .unwrap_or_else(|| panic!("a {e} left turn fixture"))
    };
    let (urgent, hesitant) = (left(Emotion::Urgent), left(Emotion::Hesitant));
    assert!(
        path_length(&urgent) > path_length(&hesitant),
        "urgent {:.2} m vs hesitant {:.2} m",
        path_length(&urgent),
        path_length(&hesitant)
    );
}

/// The canonical-CoT grammar admits the mini model's own format (its `Scene:` line first): where
/// its free answer parses, constrained decoding (its default) writes exactly the same.
#[test]
fn constrained_decoding_leaves_the_mini_models_plans_alone() {
    let with = |s: &Value, constrain: bool| {
        let mut req = mini_request(s);
        req.options.constrain_cot = Some(constrain);
        mini()
            .plan(&req, |_| ControlFlow::Continue(()))
            .expect("a plan")
    };
    for s in mini_samples().iter().take(2) {
        let free = with(s, false);
        let constrained = with(s, true);
        assert!(
            free.generation.text.starts_with("Scene: "),
            "{}",
            free.generation.text
        );
        assert_eq!(constrained.generation.text, free.generation.text);
    }
}

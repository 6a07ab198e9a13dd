//! Issue 12: `--quant q8_0|q4k` quantizes the decoder's matrices and the LM head at load. On the
//! bundled EchoVLA-mini (trained weights, so greedy decoding has margins to keep) the quantized
//! model decodes the held-out fixtures' plans (tests/fixtures/mini) nearly as the f32 one does; on
//! the tiny fixture model the matrices whose input width is not a multiple of the block size stay
//! f32, and the rest are quantized.

mod common;

use std::ops::ControlFlow;

use candle_core::Device;
use common::{fixture, mini_request, mini_samples};
use echovla::model::quant::Quant;
use echovla::pipeline::request::PlanRequest;
use echovla::pipeline::Pipeline;
use echovla::weights::LoadOptions;

fn open(model: Option<&str>, quant: Option<Quant>) -> Pipeline {
    let opts = LoadOptions {
        quant,
        ..Default::default()
    };
    Pipeline::open(model, &Device::Cpu, &opts).expect("the model loads")
}

fn requests() -> Vec<PlanRequest> {
    mini_samples().iter().map(mini_request).collect()
}

/// Generated ids, and the plan's (meta action, emotion).
fn generated(
    pipeline: &Pipeline,
    req: &PlanRequest,
) -> (Vec<u32>, (Option<String>, Option<String>)) {
    let out = pipeline
        .plan(req, |_| ControlFlow::Continue(()))
        .expect("a plan");
    let emotion = out.plan.emotion.map(|e| format!("{e:?}"));
    (
        out.generation.generated_ids,
        (out.plan.meta_action, emotion),
    )
}

/// The share of the f32 run's token positions where the quantized run has the same token (a
/// digit that flips, "0.26" for "0.25", costs one position, not the rest of the plan).
fn agreement(reference: &[u32], other: &[u32]) -> f64 {
    let same = reference.iter().zip(other).filter(|(a, b)| a == b).count();
    same as f64 / reference.len().max(other.len()).max(1) as f64
}

#[test]
fn quantized_mini_decodes_the_fixtures_as_f32_does() {
    let requests = requests();
    let float = open(None, None);
    let reference: Vec<_> = requests.iter().map(|r| generated(&float, r)).collect();
    drop(float);
    // (format, least mean token agreement, least share of plans with the same meta action and
    // emotion): q8_0 keeps ~8 bits, q4k ~4.5.
    for (quant, least_tokens, least_intent) in [(Quant::Q8_0, 0.9, 0.9), (Quant::Q4K, 0.6, 0.6)] {
        let model = open(None, Some(quant));
        let (quantized, all) = model.thinker.text.quantized_matrices();
        assert_eq!(
            quantized, all,
            "{quant}: every matrix of the mini is a multiple of the block"
        );
        let runs: Vec<_> = requests.iter().map(|r| generated(&model, r)).collect();
        let tokens: Vec<f64> = runs
            .iter()
            .zip(&reference)
            .map(|((ids, _), (want, _))| agreement(want, ids))
            .collect();
        let mean = tokens.iter().sum::<f64>() / tokens.len() as f64;
        let intent = runs
            .iter()
            .zip(&reference)
            .filter(|((_, got), (_, want))| got == want)
            .count() as f64
            / runs.len() as f64;
        eprintln!("{quant}: token agreement with f32 {mean:.3} {tokens:.2?}; same meta action and emotion {intent:.2}");
        assert!(
            mean >= least_tokens,
            "{quant}: token agreement {mean:.3} < {least_tokens}: {tokens:.2?}"
        );
        assert!(
            intent >= least_intent,
            "{quant}: same intent in {intent:.2} < {least_intent}"
        );
    }
}

#[test]
fn widths_off_the_block_stay_f32_and_the_demo_refuses() {
    let tiny = fixture("models/tiny-omni");
    let tiny = tiny.to_string_lossy();
    let hidden = open(Some(&tiny), None).thinker.text.config().hidden_size;
    assert_eq!(
        hidden % 32,
        0,
        "the fixture's width: a multiple of q8_0's block"
    );
    assert_ne!(hidden % 256, 0, "… and not of q4k's");
    let q8 = open(Some(&tiny), Some(Quant::Q8_0));
    let (quantized, all) = q8.thinker.text.quantized_matrices();
    assert!(
        quantized > 0,
        "q8_0 quantizes the tiny decoder: {quantized}/{all}"
    );
    let (quantized, _) = open(Some(&tiny), Some(Quant::Q4K))
        .thinker
        .text
        .quantized_matrices();
    assert_eq!(
        quantized, 0,
        "no input width of the tiny decoder is a multiple of 256"
    );

    let demo = Pipeline::open(
        Some("demo"),
        &Device::Cpu,
        &LoadOptions {
            quant: Some(Quant::Q8_0),
            ..Default::default()
        },
    );
    assert!(demo.is_err(), "--quant with the demo model is refused");
}

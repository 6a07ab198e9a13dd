//! The batching engine's sequence API reports its decode rate from the first token on: a sequence
//! is made when it is admitted, and may wait (queue, other sequences' prefill chunks, its own) long
//! before it decodes. The server once counted that wait as decoding (8.97 tok/s reported where the
//! tokens took 13.5 tok/s, benches/RESULTS.md).

mod common;

use std::time::Duration;

use candle_core::Device;
use echovla::pipeline::Pipeline;
use echovla::weights::LoadOptions;

#[test]
fn the_decode_rate_does_not_count_the_wait_before_the_prefill() {
    let p = Pipeline::open(None, &Device::Cpu, &LoadOptions::default()).expect("the bundled model");
    let sample = &common::mini_samples()[0];
    let mut request = common::mini_request(sample);
    request.options.generate.max_new_tokens = 12;
    request.options.generate.ignore_eos = true;
    let prepared = p
        .preprocessor
        .prepare_plan(&request)
        .expect("a prepared request");
    let mut seq = p.start_sequence(&prepared).expect("a sequence");
    // What a busy engine does to an admitted sequence before it gets its turn.
    let wait = Duration::from_millis(600);
    std::thread::sleep(wait);
    while !p
        .step(&mut [], Some(&mut seq), 0)
        .expect("a step")
        .prefill_done
        .expect("a chunk ran")
        .expect("a prefill chunk")
    {}
    let reason = loop {
        let step = p.step(&mut [&mut seq], None, 0).expect("a decode step");
        if let Some(reason) = step.tokens[0].as_ref().expect("a token").finish {
            break reason;
        }
    };
    let out = p.finish_sequence(seq, reason).expect("the output");
    let timings = &out.generation.timings;
    let n = out.generation.usage.completion_tokens;
    assert!(n >= 2, "{n} tokens");
    assert!(timings.decode_tokens_per_s > 0.0, "{timings:?}");
    // The seconds the reported rate stands for, against the sequence's whole life (wait included).
    let decode_s = (n - 1) as f64 / timings.decode_tokens_per_s;
    let total_s = timings.total_ms / 1e3;
    assert!(
        decode_s < total_s - wait.as_secs_f64() / 2.0,
        "decode {decode_s:.3} s of a {total_s:.3} s sequence that waited {wait:?} first: {timings:?}"
    );
}

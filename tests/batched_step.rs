//! The engine's step (`Pipeline::step`): a prompt prefilled in small chunks beside a sequence that
//! decodes gives both the tokens they get alone — the chunk's rows sit at the right positions in
//! the right cache, and the decoded sequence's rows do not feel them.

mod common;

use candle_core::Device;
use echovla::pipeline::prefix_cache::PrefixCache;
use echovla::pipeline::{Pipeline, Sequence};
use echovla::weights::LoadOptions;

// Enough for A to go on decoding while all of B's prompt goes through beside it.
const NEW_TOKENS: usize = 120;

fn sequence(p: &Pipeline, sample: &serde_json::Value) -> Sequence {
    let mut request = common::mini_request(sample);
    request.options.generate.max_new_tokens = NEW_TOKENS;
    request.options.generate.ignore_eos = true;
    let prepared = p
        .preprocessor
        .prepare_plan(&request)
        .expect("a prepared request");
    p.start_sequence(&prepared).expect("a sequence")
}

fn prefill_alone(p: &Pipeline, seq: &mut Sequence) {
    while p
        .step(&mut [], Some(seq), 0)
        .expect("a prefill chunk")
        .prefill_done
        != Some(true)
    {}
}

/// Steps `seqs` (all prefilled) until each has finished, appending each one's text.
fn decode_all(p: &Pipeline, seqs: &mut [&mut Sequence], texts: &mut [String]) {
    let mut done = vec![false; seqs.len()];
    while done.iter().any(|d| !d) {
        let mut live: Vec<&mut Sequence> = Vec::new();
        let mut index = Vec::new();
        for (i, s) in seqs.iter_mut().enumerate() {
            if !done[i] {
                live.push(s);
                index.push(i);
            }
        }
        let out = p.step(&mut live, None, 0).expect("a decode step");
        for (token, &i) in out.tokens.iter().zip(&index) {
            let token = token.as_ref().expect("a token");
            texts[i].push_str(&token.delta);
            done[i] |= token.finish.is_some();
        }
    }
}

#[test]
fn a_prompt_chunked_beside_a_decoding_sequence_changes_neither() {
    let mut p =
        Pipeline::open(None, &Device::Cpu, &LoadOptions::default()).expect("the bundled model");
    // Off: B's prompt, cached by its run alone, would be restored instead of prefilled.
    p.prefix_cache = PrefixCache::new(0);
    let samples = common::mini_samples();
    let (a, b) = (&samples[0], &samples[1]);

    let mut alone = vec![String::new(), String::new()];
    for (i, sample) in [a, b].into_iter().enumerate() {
        let mut seq = sequence(&p, sample);
        prefill_alone(&p, &mut seq);
        decode_all(&p, &mut [&mut seq], &mut alone[i..=i]);
    }
    assert!(!alone[0].is_empty() && alone[0] != alone[1], "{alone:?}");

    // A decodes while B's prompt goes through 7 rows per step beside it.
    let mut together = vec![String::new(), String::new()];
    let (mut sa, mut sb) = (sequence(&p, a), sequence(&p, b));
    prefill_alone(&p, &mut sa);
    let mut chunks = 0;
    loop {
        let out = p
            .step(&mut [&mut sa], Some(&mut sb), 7)
            .expect("a step with a chunk");
        chunks += 1;
        let token = out.tokens[0].as_ref().expect("A's token");
        together[0].push_str(&token.delta);
        assert!(token.finish.is_none(), "A ended before B's prompt did");
        if out.prefill_done == Some(true) {
            break;
        }
    }
    assert!(chunks > 2, "B's prompt took {chunks} chunks");
    decode_all(&p, &mut [&mut sa, &mut sb], &mut together);
    assert_eq!(together, alone);
}

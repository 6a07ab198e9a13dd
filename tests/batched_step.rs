//! The engine's step (`Pipeline::step`): a prompt prefilled in small chunks beside a sequence that
//! decodes gives both the tokens they get alone — the chunk's rows sit at the right positions in
//! the right cache, and the decoded sequence's rows do not feel them. A sequence whose rows cannot
//! be run fails alone: the others in its step go on with the tokens they get without it.

mod common;

use candle_core::Device;
use echovla::pipeline::prefix_cache::PrefixCache;
use echovla::pipeline::{Pipeline, Sequence};
use echovla::weights::LoadOptions;

// Enough for A to go on decoding while all of B's prompt goes through beside it.
const NEW_TOKENS: usize = 120;

fn sequence(p: &Pipeline, sample: &serde_json::Value) -> Sequence {
    sequence_of(p, sample, NEW_TOKENS)
}

fn sequence_of(p: &Pipeline, sample: &serde_json::Value, new_tokens: usize) -> Sequence {
    let mut request = common::mini_request(sample);
    request.options.generate.max_new_tokens = new_tokens;
    request.options.generate.ignore_eos = true;
    let prepared = p
        .preprocessor
        .prepare_plan(&request)
        .expect("a prepared request");
    p.start_sequence(&prepared).expect("a sequence")
}

fn prefill_alone(p: &Pipeline, seq: &mut Sequence) {
    while !p
        .step(&mut [], Some(seq), 0)
        .expect("a step")
        .prefill_done
        .expect("a chunk ran")
        .expect("a prefill chunk")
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
        if out.prefill_done.expect("B's chunk ran").expect("B's chunk") {
            break;
        }
    }
    assert!(chunks > 2, "B's prompt took {chunks} chunks");
    decode_all(&p, &mut [&mut sa, &mut sb], &mut together);
    assert_eq!(together, alone);
}

#[test]
fn a_sequence_that_cannot_be_stepped_fails_alone() {
    let mut p =
        Pipeline::open(None, &Device::Cpu, &LoadOptions::default()).expect("the bundled model");
    p.prefix_cache = PrefixCache::new(0);
    // Sequences of another model: their KV caches and prompt embeddings have the tiny fixture's
    // shapes, which no layer of the mini model can take (a corrupt sequence, as far as the step
    // can tell).
    let tiny_path = common::fixture("models/tiny-omni");
    let tiny = Pipeline::open(
        Some(&tiny_path.to_string_lossy()),
        &Device::Cpu,
        &LoadOptions::default(),
    )
    .expect("the tiny fixture");
    let samples = common::mini_samples();
    let (a, b) = (&samples[0], &samples[1]);
    let new_tokens = 16;

    let mut alone = vec![String::new(), String::new()];
    for (i, sample) in [a, b].into_iter().enumerate() {
        let mut seq = sequence_of(&p, sample, new_tokens);
        prefill_alone(&p, &mut seq);
        decode_all(&p, &mut [&mut seq], &mut alone[i..=i]);
    }

    let (mut sa, mut sb) = (
        sequence_of(&p, a, new_tokens),
        sequence_of(&p, b, new_tokens),
    );
    prefill_alone(&p, &mut sa);
    prefill_alone(&p, &mut sb);
    let mut foreign = sequence_of(&tiny, a, new_tokens);
    prefill_alone(&tiny, &mut foreign);
    let mut together = vec![String::new(), String::new()];

    // A decode step with the foreign sequence between A and B: it fails, they do not.
    let out = p
        .step(&mut [&mut sa, &mut foreign, &mut sb], None, 0)
        .expect("the step itself goes on");
    let (ta, tf, tb) = (&out.tokens[0], &out.tokens[1], &out.tokens[2]);
    match tf {
        Err(e) => eprintln!("the foreign sequence's own error: {e}"),
        Ok(t) => panic!("the foreign sequence stepped: {t:?}"),
    }
    together[0].push_str(&ta.as_ref().expect("A's token").delta);
    together[1].push_str(&tb.as_ref().expect("B's token").delta);

    // A foreign prompt chunk beside A: the chunk fails, A's token stands.
    let mut foreign_prompt = sequence_of(&tiny, b, new_tokens);
    let out = p
        .step(&mut [&mut sa], Some(&mut foreign_prompt), 7)
        .expect("the step itself goes on");
    let done = out.prefill_done.expect("the chunk was tried");
    match done {
        Err(e) => eprintln!("the foreign chunk's own error: {e}"),
        Ok(d) => panic!("the foreign chunk ran (done: {d})"),
    }
    together[0].push_str(&out.tokens[0].as_ref().expect("A's token").delta);

    decode_all(&p, &mut [&mut sa, &mut sb], &mut together);
    assert_eq!(together, alone);
}

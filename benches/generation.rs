//! Decoding costs: the per-token overhead of constrained decoding (canonical CoT grammar) on the demo
//! model's byte vocabulary and on the real 151k Qwen2 vocabulary, and one decoder step of the text
//! model without it.

use criterion::{criterion_group, criterion_main, Criterion};

use candle_core::Device;
use echovla::generate::constraint::{canonical_cot_regex, CompiledGrammar};
use echovla::generate::{Decoder, TokenConstraint};
use echovla::model::text::Positions3;
use echovla::pipeline::Pipeline;
use echovla::prompt::tokenizer::Tokenizer;

/// A canonical plan, used to walk the grammar through realistic states.
const PLAN: &str =
    "Audio analysis: The user says turn left, fast and loud.\nEmotion: urgent\nArousal: 0.82\n\
Meta action: turn left, accelerate\nTrajectory: [(+2.14, +0.03), (+4.51, +0.29), (+6.98, +1.01), \
(+9.30, +2.18), (+11.37, +3.86), (+13.01, +5.97)]";

/// Mask + advance over the whole plan, per token.
fn walk(grammar: &CompiledGrammar, ids: &[u32], vocab: usize) {
    let mut state = grammar.start();
    for &id in ids {
        let mask = state.allowed(vocab).expect("the grammar always masks");
        assert!(
            mask[id as usize],
            "the canonical plan leaves the grammar at {id}"
        );
        state.advance(id);
    }
}

fn bench(c: &mut Criterion) {
    let demo = Pipeline::demo(&Device::Cpu).expect("demo model");
    let ids = demo.tokenizer().encode(PLAN).expect("encode");
    let grammar = demo.cot_grammar().expect("grammar");
    let vocab = demo.thinker.text.config().vocab_size;
    let per_token = ids.len() as u32;
    c.bench_function(
        &format!("constraint/demo-bytes/{per_token}-token plan (mask+advance)"),
        |b| b.iter(|| walk(grammar, &ids, vocab)),
    );

    // One decoder step of the demo model (what the mask cost is added to).
    let prompt: Vec<u32> = demo
        .tokenizer()
        .encode("<|im_start|>user\nturn left<|im_end|>\n")
        .expect("encode");
    c.bench_function("decode/demo-model/prefill 14 tokens + one step", |b| {
        b.iter(|| {
            let mut cache = demo.thinker.text.new_cache();
            let embeds = demo.thinker.text.embed(&prompt).expect("embed");
            demo.thinker
                .prefill(&embeds, &Positions3::text(0, prompt.len()), &mut cache)
                .expect("prefill");
            let mut d = demo.thinker.decoder(&mut cache, 0);
            d.step(prompt[0]).expect("step")
        })
    });

    let dir = std::path::Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("tests/fixtures/tokenizers/qwen2-real");
    let real = Tokenizer::from_model_dir(&dir, None).expect("real tokenizer");
    let eos = real.special.im_end;
    let t = std::time::Instant::now();
    let grammar = CompiledGrammar::new(&canonical_cot_regex(6), &real, eos).expect("compile");
    eprintln!(
        "compiling the CoT grammar over 151k tokens: {:.2} s",
        t.elapsed().as_secs_f64()
    );
    let ids = real.encode(PLAN).expect("encode");
    let vocab = real.vocab_size();
    let mut group = c.benchmark_group("constraint/qwen2-151k");
    group.sample_size(20);
    group.bench_function(format!("{}-token plan (mask+advance)", ids.len()), |b| {
        b.iter(|| walk(&grammar, &ids, vocab))
    });
    group.finish();
}

criterion_group!(benches, bench);
criterion_main!(benches);

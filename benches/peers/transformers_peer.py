"""transformers' side of scripts/bench-peers.sh: one plan request on a thinker-only checkpoint, timed.

    python benches/peers/transformers_peer.py --model DIR --image I --audio A --dump F \
        --warmup-image I2 --warmup-audio A2 [--new-tokens 32] [--threads 2] --out result.json \
        [--text-dump G --text-new-tokens 64 --text-out text.json]

The request is the one echovla serves for POST /v1/plan (training/prompt.py's driving prompt, image then
audio then text). transformers' own processors build its inputs (the preprocessing time, checked against
echovla's), then the model gets exactly the tensors echovla built (`echovla plan --dump F` of the same
request: input_ids, pixel_values, image_grid_thw, input_features), so both compute on identical inputs.
A warm-up request on other media of the same sizes runs first (as echovla's server gets one), then:
- preprocess_ms: image and WAV read, Qwen2VLImageProcessor, WhisperFeatureExtractor, templating;
- encoders_prefill_ms: generate() called until its first token (audio + vision towers, decoder prefill);
- ttft_ms: both; decode_tok_s: (N - 1) tokens after the first over their time, greedy, EOS ignored;
- peak_rss_bytes: VmHWM of this process (torch and the weights included), read after the plan request.
With --text-dump (`echovla generate --dump G`: a text prompt), the same model then decodes from G's
input_ids alone, as llama.cpp and echovla do in the decode table: --text-new-tokens greedy tokens after
a warm-up, decode_tok_s counted the same way, the prompt logits checked against G's.
Checks (printed, and in the JSON): identical ids, pixels within one 8-bit step, mel features and the
last prompt position's logits against echovla's dump; how many greedy tokens agree is reported (random
weights have near-ties, so f32 rounding may part the two paths).
"""

import argparse
import json
import os
import sys
import time

import soundfile as sf
import torch
from PIL import Image
from safetensors import safe_open
from transformers import (AutoTokenizer, Qwen2_5OmniProcessor, Qwen2_5OmniThinkerConfig,
                          Qwen2_5OmniThinkerForConditionalGeneration, Qwen2VLImageProcessor, Qwen2VLVideoProcessor,
                          WhisperFeatureExtractor)

ROOT = os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", "..")
sys.path.insert(0, os.path.join(ROOT, "training"))
import data  # noqa: E402  (the inputs exactly as echovla builds them; checked by check_prompt.py)

CHAT_TEMPLATE = os.path.join(ROOT, "tests", "fixtures", "tokenizers", "qwen2-real", "chat_template.json")


def processor(model_dir):
    """Qwen2.5-Omni's processor with the classes' defaults: the mid checkpoint has no processor config,
    and echovla then uses the same defaults (checked below against its dump)."""
    with open(CHAT_TEMPLATE) as f:
        template = json.load(f)["chat_template"]
    return Qwen2_5OmniProcessor(image_processor=Qwen2VLImageProcessor(), video_processor=Qwen2VLVideoProcessor(),
                                feature_extractor=WhisperFeatureExtractor(feature_size=128),
                                tokenizer=AutoTokenizer.from_pretrained(model_dir), chat_template=template)


def load_model(model_dir):
    config = Qwen2_5OmniThinkerConfig.from_pretrained(model_dir)
    # The checkpoint has no lm_head.weight: echovla then ties the head to the embedding
    # (model/text.rs); transformers 4.57 and 5 read the flag at different levels, so set both.
    config.tie_word_embeddings = True
    config.text_config.tie_word_embeddings = True
    model, info = Qwen2_5OmniThinkerForConditionalGeneration.from_pretrained(
        model_dir, config=config, dtype=torch.float32, output_loading_info=True)
    # the audio tower's audio_bos_eos_token is not used by the thinker's forward (nor stored by echovla)
    missing = [k for k in info["missing_keys"] if not k.endswith(("lm_head.weight", "audio_bos_eos_token.weight"))]
    if missing or info["unexpected_keys"] or info["mismatched_keys"]:
        sys.exit(f"{model_dir}: the checkpoint does not match the thinker: {info}")
    return model.eval()


def build_inputs(proc, image_path, audio_path):
    """Model inputs from the files, as training/data.py builds them (= echovla's, = the processor's)."""
    pixel_values, grid = data.image_inputs(proc, image_path)
    wav, sr = sf.read(audio_path, dtype="float32", always_2d=False)
    if sr != 16000:
        sys.exit(f"{audio_path}: {sr} Hz; this bench takes 16 kHz WAVs (no resampler here)")
    if wav.ndim > 1:
        wav = wav.mean(axis=1)
    feats = data.audio_features(proc, wav)
    ids = data.prompt_ids(proc, None, grid, feats.shape[1])
    return {"ids": ids, "pixel_values": pixel_values, "grid": grid, "features": feats}


def model_kwargs(ids, pixel_values, grid, feats):
    n = feats.shape[1]
    return {"input_ids": torch.tensor([ids], dtype=torch.long),
            "attention_mask": torch.ones((1, len(ids)), dtype=torch.long),
            "pixel_values": pixel_values.float(), "image_grid_thw": grid.long(),
            "input_features": feats.float()[None], "feature_attention_mask": torch.ones((1, n), dtype=torch.long)}


class Stamps:
    """A generate() streamer that notes when each token arrives (the first put is the prompt)."""

    def __init__(self):
        self.times = []

    def put(self, value):
        self.times.append(time.perf_counter())

    def end(self):
        pass


def generate(model, kwargs, new_tokens):
    stamps = Stamps()
    t0 = time.perf_counter()
    with torch.no_grad():
        out = model.generate(**kwargs, max_new_tokens=new_tokens, min_new_tokens=new_tokens, do_sample=False,
                             streamer=stamps, output_logits=True, return_dict_in_generate=True)
    token_times = stamps.times[1:]
    assert len(token_times) == new_tokens, f"{len(token_times)} tokens streamed, {new_tokens} asked"
    return out, t0, token_times


def text_decode(model, dump_path, new_tokens):
    """Decode from a text prompt's ids (the thinker without media), after a warm-up of 2 tokens."""
    ref = load_dump(dump_path)
    kwargs = {"input_ids": ref["input_ids"][None].long(),
              "attention_mask": torch.ones((1, ref["input_ids"].shape[0]), dtype=torch.long)}
    generate(model, kwargs, 2)
    out, t_generate, token_times = generate(model, kwargs, new_tokens)
    want = ref["last_logits"].double()
    tokens = out.sequences[0, kwargs["input_ids"].shape[1]:].tolist()
    rust_tokens = ref["generated_ids"].tolist()
    return {
        "prompt_tokens": int(kwargs["input_ids"].shape[1]),
        "new_tokens": len(tokens),
        "prefill_ms": (token_times[0] - t_generate) * 1e3,
        "decode_tok_s": (len(token_times) - 1) / (token_times[-1] - token_times[0]),
        "prompt_logits_rel_l2": ((out.logits[0][0].double() - want).norm() / want.norm()).item(),
        "tokens_equal_prefix": next((i for i, (a, b) in enumerate(zip(tokens, rust_tokens)) if a != b),
                                    min(len(tokens), len(rust_tokens))),
    }


def load_dump(path):
    """A dump's tensors, of its logits only the last prompt position's: the whole [L, 151936] matrix
    (272 MB for the plan prompt) would count in this process's peak RSS."""
    with safe_open(path, "pt") as f:
        out = {k: f.get_tensor(k) for k in f.keys() if k != "logits"}
        out["last_logits"] = f.get_slice("logits")[-1:][0]
    return out


def vm_hwm_bytes():
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith("VmHWM:"):
                return int(line.split()[1]) * 1024
    raise RuntimeError("no VmHWM in /proc/self/status")


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--model", required=True)
    ap.add_argument("--image", required=True)
    ap.add_argument("--audio", required=True)
    ap.add_argument("--dump", required=True, help="echovla plan --dump of the same request")
    ap.add_argument("--warmup-image", required=True)
    ap.add_argument("--warmup-audio", required=True)
    ap.add_argument("--new-tokens", type=int, default=32)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--out", required=True)
    ap.add_argument("--text-dump", help="echovla generate --dump of a text prompt (decode table)")
    ap.add_argument("--text-new-tokens", type=int, default=64)
    ap.add_argument("--text-out")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)

    t = time.perf_counter()
    proc = processor(args.model)
    model = load_model(args.model)
    load_s = time.perf_counter() - t

    warm = build_inputs(proc, args.warmup_image, args.warmup_audio)
    generate(model, model_kwargs(warm["ids"], warm["pixel_values"], warm["grid"], warm["features"]), 2)

    rust = load_dump(args.dump)
    t_request = time.perf_counter()
    mine = build_inputs(proc, args.image, args.audio)
    preprocess_ms = (time.perf_counter() - t_request) * 1e3
    # identical inputs: echovla's own tensors (ours differ by at most one 8-bit pixel step; checked)
    kwargs = model_kwargs(rust["input_ids"].tolist(), rust["pixel_values"], rust["image_grid_thw"],
                          rust["input_features"])
    out, t_generate, token_times = generate(model, kwargs, args.new_tokens)

    tokens = out.sequences[0, kwargs["input_ids"].shape[1]:].tolist()
    same_shape = lambda a, b: tuple(a.shape) == tuple(b.shape)  # noqa: E731
    one_step = 1.0 / 255 / min(proc.image_processor.image_std) + 1e-6
    px = (mine["pixel_values"] - rust["pixel_values"]).abs().max().item() if same_shape(
        mine["pixel_values"], rust["pixel_values"]) else float("inf")
    mel = (mine["features"] - rust["input_features"]).abs().max().item() if same_shape(
        mine["features"], rust["input_features"]) else float("inf")
    logits = out.logits[0][0].double()
    ref = rust["last_logits"].double()
    dlogits = ((logits - ref).norm() / ref.norm()).item()
    rust_tokens = rust["generated_ids"].tolist()
    checks = {
        "input_ids == echovla": mine["ids"] == rust["input_ids"].tolist(),
        "image_grid_thw == echovla": mine["grid"].tolist() == rust["image_grid_thw"].tolist(),
        "pixel_values within one 8-bit step": px <= one_step,
        "input_features within 1e-4": mel < 1e-4,
        "prompt logits rel L2 < 1e-3": dlogits < 1e-3,
    }
    result = {
        "load_s": load_s,
        "prompt_tokens": int(kwargs["input_ids"].shape[1]),
        "new_tokens": len(tokens),
        "preprocess_ms": preprocess_ms,
        "encoders_prefill_ms": (token_times[0] - t_generate) * 1e3,
        "ttft_ms": (token_times[0] - t_request) * 1e3,
        "decode_tok_s": (len(token_times) - 1) / (token_times[-1] - token_times[0]),
        "peak_rss_bytes": vm_hwm_bytes(),
        "threads": torch.get_num_threads(),
        "torch": torch.__version__,
        "max_abs_pixel_diff": px, "max_abs_mel_diff": mel, "prompt_logits_rel_l2": dlogits,
        "tokens_equal_prefix": next((i for i, (a, b) in enumerate(zip(tokens, rust_tokens)) if a != b),
                                    min(len(tokens), len(rust_tokens))),
        "checks": checks,
    }
    with open(args.out, "w") as f:
        json.dump(result, f, indent=1)
    for k, ok in checks.items():
        print(f"transformers check: {k}: {'ok' if ok else 'MISMATCH'}", file=sys.stderr)
    if not all(checks.values()):
        print(f"transformers: some checks failed (|Δpixels| {px:.2e}, |Δmel| {mel:.2e}, logits rel L2 "
              f"{dlogits:.2e}, tokens equal for the first {result['tokens_equal_prefix']})", file=sys.stderr)
    if args.text_dump:
        with open(args.text_out, "w") as f:
            json.dump(text_decode(model, args.text_dump, args.text_new_tokens), f, indent=1)


if __name__ == "__main__":
    main()

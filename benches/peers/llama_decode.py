"""llama.cpp's side of scripts/bench-peers.sh, through llama-cpp-python (requirements-llama.txt).

    python benches/peers/llama_decode.py quantize F32.gguf OUT_DIR [--threads 2]
        -> OUT_DIR/mid-q8_0.gguf, mid-q4_k_m.gguf (llama.cpp's Q4_K_M mix), mid-q4_k.gguf (--pure Q4_K)
    python benches/peers/llama_decode.py decode MODEL.gguf --dump D --new-tokens N [--threads 2] --out R.json

decode: the prompt is the `input_ids` of D (`echovla generate --dump D`, the same token ids echovla
decodes from), prefilled once, then N greedy tokens (argmax of the last logits, EOS ignored), after one
warm-up round of 4 tokens. decode_tok_s is (N - 1) single-token llama_decode calls over their time,
as echovla's decode_tokens_per_s counts (the first token comes from the prefill). Also reported:
llama.cpp's own perf counter for those calls, and the rel L2 of the prompt's last logits against D's
(echovla's f32 logits on the same weights: the f32 file checks the conversion, the others show
the quantization error).
"""

import argparse
import ctypes
import json
import os
import sys
import time

import numpy as np
import llama_cpp

# Q4_K_M: llama.cpp's default 4-bit mix (Q6_K for the output/tied embedding, half of attn_v and
# ffn_down); Q4_K pure: every matrix in Q4_K, the format echovla's --quant q4k uses for each matrix.
FORMATS = {
    "q8_0": (llama_cpp.LLAMA_FTYPE_MOSTLY_Q8_0, False),
    "q4_k_m": (llama_cpp.LLAMA_FTYPE_MOSTLY_Q4_K_M, False),
    "q4_k": (llama_cpp.LLAMA_FTYPE_MOSTLY_Q4_K_M, True),
}


def read_safetensors(path, names):
    """The named tensors of a safetensors file as numpy arrays (this venv has no torch)."""
    dtypes = {"F32": np.float32, "I64": np.int64, "I32": np.int32, "U32": np.uint32}
    with open(path, "rb") as f:
        n = int.from_bytes(f.read(8), "little")
        header = json.loads(f.read(n))
        base = 8 + n
        out = {}
        for name in names:
            meta = header[name]
            start, end = meta["data_offsets"]
            f.seek(base + start)
            out[name] = np.frombuffer(f.read(end - start), dtype=dtypes[meta["dtype"]]).reshape(meta["shape"])
    return out


def quantize(args):
    os.makedirs(args.out_dir, exist_ok=True)
    for name, (ftype, pure) in FORMATS.items():
        params = llama_cpp.llama_model_quantize_default_params()
        params.nthread = args.threads
        params.ftype = ftype
        params.pure = pure  # every matrix, the tied embedding (the LM head) included, in Q4_K
        out = os.path.join(args.out_dir, f"mid-{name}.gguf")
        t = time.perf_counter()
        rc = llama_cpp.llama_model_quantize(args.f32.encode(), out.encode(), ctypes.byref(params))
        if rc != 0:
            sys.exit(f"llama_model_quantize {name}: {rc}")
        print(f"{out}: {os.path.getsize(out) / 1e6:.0f} MB in {time.perf_counter() - t:.1f} s")


def last_logits(llm, n_vocab):
    ptr = llama_cpp.llama_get_logits_ith(llm._ctx.ctx, -1)
    return np.ctypeslib.as_array(ptr, shape=(n_vocab,))


def greedy(llm, prompt, n_new, n_vocab):
    """Prefill `prompt` into an empty cache, then n_new greedy tokens; the decode calls' times."""
    llm.reset()
    t0 = time.perf_counter()
    llm.eval(prompt)
    t_prefill = time.perf_counter() - t0
    first_logits = last_logits(llm, n_vocab).astype(np.float64)
    tokens = [int(first_logits.argmax())]
    t1 = time.perf_counter()
    for _ in range(n_new - 1):
        llm.eval([tokens[-1]])
        tokens.append(int(last_logits(llm, n_vocab).argmax()))
    return tokens, t_prefill, time.perf_counter() - t1, first_logits


def decode(args):
    ref = read_safetensors(args.dump, ["input_ids", "logits"])
    prompt = ref["input_ids"].astype(np.int64).tolist()
    llm = llama_cpp.Llama(model_path=args.model, n_ctx=len(prompt) + args.new_tokens + 16, n_batch=512,
                          n_threads=args.threads, n_threads_batch=args.threads, logits_all=False,
                          verbose=False)
    n_vocab = llm.n_vocab()
    greedy(llm, prompt, 4, n_vocab)
    llama_cpp.llama_perf_context_reset(llm._ctx.ctx)
    tokens, prefill_s, decode_s, logits = greedy(llm, prompt, args.new_tokens, n_vocab)
    perf = llama_cpp.llama_perf_context(llm._ctx.ctx)
    want = ref["logits"][-1].astype(np.float64)
    result = {
        "model": os.path.basename(args.model),
        "file_bytes": os.path.getsize(args.model),
        "prompt_tokens": len(prompt),
        "new_tokens": len(tokens),
        "prefill_ms": prefill_s * 1e3,
        "decode_tok_s": (len(tokens) - 1) / decode_s,
        "llama_perf_decode_tok_s": perf.n_eval / (perf.t_eval_ms / 1e3) if perf.t_eval_ms > 0 else None,
        "prompt_logits_rel_l2_vs_echovla_f32": float(np.linalg.norm(logits - want) / np.linalg.norm(want)),
        "threads": args.threads,
        "llama_cpp_python": llama_cpp.__version__,
        "system_info": llama_cpp.llama_print_system_info().decode(),
        "tokens": tokens,
    }
    with open(args.out, "w") as f:
        json.dump(result, f, indent=1)


def main():
    ap = argparse.ArgumentParser()
    sub = ap.add_subparsers(dest="cmd", required=True)
    q = sub.add_parser("quantize")
    q.add_argument("f32")
    q.add_argument("out_dir")
    q.add_argument("--threads", type=int, default=2)
    d = sub.add_parser("decode")
    d.add_argument("model")
    d.add_argument("--dump", required=True)
    d.add_argument("--new-tokens", type=int, default=64)
    d.add_argument("--threads", type=int, default=2)
    d.add_argument("--out", required=True)
    args = ap.parse_args()
    quantize(args) if args.cmd == "quantize" else decode(args)


if __name__ == "__main__":
    main()

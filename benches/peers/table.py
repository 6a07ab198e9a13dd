"""The tables of scripts/bench-peers.sh from the JSON files its steps wrote (standard library only).

    python3 benches/peers/table.py DATA_DIR

Every figure comes from those files, written by this run; a missing file leaves its cells at "–".
"""

import json
import os
import sys


def load(d, name):
    path = os.path.join(d, name)
    if not os.path.isfile(path):
        return None
    with open(path) as f:
        return json.load(f)


def get(obj, *keys):
    for k in keys:
        if obj is None:
            return None
        obj = obj.get(k)
    return obj


def fmt(v, digits=2):
    return "–" if v is None else f"{v:.{digits}f}"


def ratio(a, b):
    return None if a is None or b in (None, 0) else a / b


def machine(d):
    model = flags = ""
    with open("/proc/cpuinfo") as f:
        for line in f:
            if line.startswith("model name") and not model:
                model = line.split(":", 1)[1].strip()
            if line.startswith("flags") and not flags:
                flags = line.split(":", 1)[1].split()
    wanted = ["avx512f", "avx512bw", "avx512dq", "avx512vl", "avx512_vnni", "avx_vnni", "avx512_bf16",
              "amx_int8", "amx_bf16"]
    have = [f for f in wanted if f in flags]
    started = load(d, "started.json") or {}
    return (f"{model}, {os.cpu_count()} cores, {' '.join(have)}; run started {started.get('date', '?')}, "
            f"load average then {started.get('loadavg', '?')}")


def plan_table(d):
    tf, ev = load(d, "transformers.json"), load(d, "echovla-plan.json")
    if tf is None and ev is None:
        print("\nPlan request: not run (PEERS_ONLY=decode).")
        return
    et = get(ev, "timings")
    ev_enc = None if et is None else (et["audio_encoder_ms"] + et["vision_encoder_ms"] + et["prefill_ms"]) / 1e3
    tf_enc = None if tf is None else tf["encoders_prefill_ms"] / 1e3
    rows = [
        ("preprocessing (s)", get(tf, "preprocess_ms"), get(et, "preprocess_ms"), 1e-3, "", 3),
        ("encoders + prefill (s)", tf_enc, ev_enc, 1, "≤ 0.8", 2),
        ("TTFT (s)", get(tf, "ttft_ms"), get(et, "ttft_ms"), 1e-3, "≤ 0.7", 2),
        ("f32 decode (tok/s)", get(tf, "decode_tok_s"), get(et, "decode_tokens_per_s"), 1, "≥ 1.1", 2),
        ("peak RSS (GB)", get(tf, "peak_rss_bytes"), get(ev, "peak_rss_bytes"), 1e-9, "≤ 1", 2),
    ]
    prompt = get(tf, "prompt_tokens") or get(ev, "usage", "prompt_tokens")
    new = get(tf, "new_tokens") or get(ev, "usage", "completion_tokens")
    print(f"\nPlan request on the mid thinker ({prompt} prompt tokens, {new} greedy tokens, "
          f"{get(tf, 'threads') or '?'} threads):\n")
    print("| | transformers | echovla | echovla / transformers | target |")
    print("|---|---:|---:|---:|---:|")
    for name, a, b, scale, target, digits in rows:
        a = None if a is None else a * scale
        b = None if b is None else b * scale
        print(f"| {name} | {fmt(a, digits)} | {fmt(b, digits)} | {fmt(ratio(b, a))}× | {target} |")
    if tf is not None:
        checks = tf["checks"]
        bad = [k for k, ok in checks.items() if not ok]
        print(f"\nSame inputs: {len(checks) - len(bad)} of {len(checks)} checks passed"
              f"{' (failed: ' + ', '.join(bad) + ')' if bad else ''}; prompt logits rel L2 "
              f"{tf['prompt_logits_rel_l2']:.1e}; greedy tokens equal for the first {tf['tokens_equal_prefix']}.")


def decode_table(d):
    tf = load(d, "transformers-text.json")
    tf_f32 = get(tf, "decode_tok_s")
    llama = {f: load(d, f"llama-{f}.json") for f in ("f32", "q8_0", "q4_k", "q4_k_m")}
    ev = {f: load(d, f"echovla-decode-{f}.json") for f in ("f32", "q8_0", "q4k")}
    rows = [("f32", "f32", "F32", "f32", "≥ 1.1× transformers"),
            ("q8_0", "q8_0", "Q8_0", "q8_0", "≥ 3× transformers, ≥ llama.cpp"),
            ("q4k", "q4_k", "Q4_K (pure)", "q4k", "≥ 5× transformers, ≥ llama.cpp"),
            ("q4k", "q4_k_m", "Q4_K_M (mix)", "q4k", "")]
    any_llama = next((v for v in llama.values() if v), None)
    if any_llama is None and not any(ev.values()):
        print("\nDecode: not run (PEERS_ONLY=plan).")
        return
    prompt = get(any_llama, "prompt_tokens") or get(tf, "prompt_tokens")
    new = get(any_llama, "new_tokens") or get(tf, "new_tokens")
    print(f"\nDecode on the mid decoder (12 × 1024, vocab 151 936; text prompt of {prompt} tokens, {new} "
          f"greedy tokens; tok/s of the decode steps only):\n")
    print(f"transformers f32: {fmt(tf_f32)} tok/s\n")
    print("| format | llama.cpp | tok/s | echovla tok/s | echovla / llama.cpp | echovla / transformers f32 "
          "| target | llama.cpp file | logits rel L2 (llama.cpp vs echovla f32) |")
    print("|---|---|---:|---:|---:|---:|---|---:|---:|")
    for ev_name, ll_name, ll_label, _, target in rows:
        e = get(ev[ev_name], "timings", "decode_tokens_per_s")
        ll = llama[ll_name]
        l_tok = get(ll, "decode_tok_s")
        size = get(ll, "file_bytes")
        rel = get(ll, "prompt_logits_rel_l2_vs_echovla_f32")
        print(f"| {ev_name} | {ll_label} | {fmt(l_tok)} | {fmt(e)} | {fmt(ratio(e, l_tok))}× | "
              f"{fmt(ratio(e, tf_f32))}× | {target} | {fmt(None if size is None else size / 1e6, 0)} MB | "
              f"{'–' if rel is None else f'{rel:.1e}'} |")
    if any_llama is not None:
        print(f"\nllama.cpp: llama-cpp-python {any_llama['llama_cpp_python']}, {any_llama['system_info'].strip()}")


def main():
    d = sys.argv[1]
    print(f"Machine: {machine(d)}")
    plan_table(d)
    decode_table(d)


if __name__ == "__main__":
    main()

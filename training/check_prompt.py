"""Check that the training inputs are exactly what echovla feeds the model for a plan request.

    python training/check_prompt.py --model models/echovla-mini --data /work/mini-data [--split test] [--n 3]

For n samples of the split (with and without an ego state), runs
`echovla plan --model M --image I --audio A [--ego JSON] --dump F --max-new-tokens 1` and asserts:
- input_ids are identical to training/data.py's (the ids the model was trained on), and to transformers'
  full Qwen2_5OmniProcessor call (text + images + audio, padding="max_length" audio features);
- image_grid_thw equal, pixel_values and input_features of the same shape; input_features equal to 1e-4,
  pixel_values to one 8-bit intensity step (JPEG decoders round a few pixels differently);
- the prompt logits of echovla and of transformers' model agree (< 5e-2, same next token).
Exit status 1 on any mismatch.
"""

import argparse
import json
import os
import subprocess
import sys
import tempfile

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

import torch  # noqa: E402
from PIL import Image  # noqa: E402
from safetensors.torch import load_file  # noqa: E402
from transformers import Qwen2_5OmniProcessor, Qwen2_5OmniThinkerForConditionalGeneration  # noqa: E402

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, HERE)
import data  # noqa: E402
from prompt import conversation  # noqa: E402

ECHOVLA = os.environ.get("ECHOVLA", os.path.join(HERE, "..", "target", "release", "echovla"))


def pick(rows, n):
    """Alternate samples with and without an ego state."""
    with_ego = [r for r in rows if "ego" in r]
    without = [r for r in rows if "ego" not in r]
    out = []
    while len(out) < n and (with_ego or without):
        src = with_ego if (len(out) % 2 == 0 and with_ego) or not without else without
        out.append(src.pop(0))
    return out


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--model", required=True)
    ap.add_argument("--data", required=True)
    ap.add_argument("--split", default="test")
    ap.add_argument("--n", type=int, default=3)
    args = ap.parse_args()
    torch.set_num_threads(2)
    proc = Qwen2_5OmniProcessor.from_pretrained(args.model)
    model = Qwen2_5OmniThinkerForConditionalGeneration.from_pretrained(args.model).eval()
    with open(os.path.join(args.data, f"{args.split}.jsonl")) as f:
        rows = [json.loads(line) for line in f]
    failures = 0
    for r in pick(rows, args.n):
        img, aud = os.path.join(args.data, r["image"]), os.path.join(args.data, r["audio"])
        with tempfile.TemporaryDirectory() as tmp:
            dump = os.path.join(tmp, "dump.safetensors")
            cmd = [ECHOVLA, "plan", "--model", args.model, "--image", img, "--audio", aud, "--dump", dump,
                   "--max-new-tokens", "1", "--json"]
            if "ego" in r:
                cmd += ["--ego", json.dumps(r["ego"])]
            subprocess.run(cmd, check=True, capture_output=True)
            rust = load_file(dump)

        pv, grid = data.image_inputs(proc, img)
        wav = data.load_wav(aud)
        feats = data.audio_features(proc, wav)
        ids = data.prompt_ids(proc, r.get("ego"), grid, feats.shape[1])

        # transformers' own, unabridged processor call
        text = proc.apply_chat_template(conversation("image", "audio", r.get("ego")), add_generation_prompt=True,
                                        tokenize=False)
        full = proc(text=[text], images=[Image.open(img).convert("RGB")], audio=[wav], return_tensors="pt")
        n_valid = int(full["feature_attention_mask"].sum())

        checks = {
            "input_ids == echovla": rust["input_ids"].tolist() == ids,
            "input_ids == processor": full["input_ids"][0].tolist() == ids,
            "image_grid_thw": rust["image_grid_thw"].tolist() == grid.tolist(),
            "pixel_values shape": tuple(rust["pixel_values"].shape) == tuple(pv.shape),
            "input_features shape": tuple(rust["input_features"].shape) == tuple(feats.shape),
            "valid audio frames == processor": n_valid == feats.shape[1],
        }
        dpx = (rust["pixel_values"] - pv).abs().max().item() if checks["pixel_values shape"] else float("inf")
        dfe = (rust["input_features"] - feats).abs().max().item() if checks["input_features shape"] else float("inf")
        dfull = (full["input_features"][0, :, :n_valid] - feats).abs().max().item()
        # JPEG decoders differ by ±1 intensity level at some pixels: one 8-bit step after normalisation
        checks["pixel_values ≈ (one 8-bit step)"] = dpx <= 1.0 / 255 / min(proc.image_processor.image_std) + 1e-6
        checks["input_features ≈ echovla"] = dfe < 1e-4
        checks["input_features == processor"] = dfull == 0.0
        with torch.no_grad():
            b = data.collate([{"ids": ids, "n_prompt": len(ids), "pixel_values": pv, "grid": grid,
                               "features": feats}], proc.tokenizer.pad_token_id)
            b.pop("labels")
            logits = model(**b, use_cache=False).logits[0]
        dlog = (logits - rust["logits"]).abs().max().item() if "logits" in rust else float("nan")
        checks["logits ≈ (5e-2)"] = dlog < 5e-2
        checks["next token"] = int(logits[-1].argmax()) == int(rust["logits"][-1].argmax())
        ok = all(checks.values())
        failures += not ok
        print(f"{r['token']} ego={'yes' if 'ego' in r else 'no '} ids={len(ids)} image={tuple(pv.shape)} "
              f"audio={tuple(feats.shape)} |Δpixels|={dpx:.2e} |Δmel|={dfe:.2e} |Δlogits|={dlog:.2e} "
              f"{'OK' if ok else 'MISMATCH ' + str([k for k, v in checks.items() if not v])}")
    print("all identical" if not failures else f"{failures} sample(s) differ")
    sys.exit(1 if failures else 0)


if __name__ == "__main__":
    main()

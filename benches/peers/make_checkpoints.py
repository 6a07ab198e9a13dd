"""The two checkpoints of scripts/bench-peers.sh, from the mid config that `cargo bench --bench
load_memory -- DIR` writes:

    python benches/peers/make_checkpoints.py DIR OUT [--seed 0]

- OUT/thinker: the mid thinker (DIR's config.json and tokenizer) in the thinker-only layout DIR has
  (`model.*`, `visual.*`, `audio_tower.*`, the LM head tied to the embedding), but with transformers'
  initialisation (normal(0, 0.02), norms at 1). DIR's own weights cannot serve for a comparison: the
  varmap that writes them leaves the embedding, every norm and the patch embedding at zero, so every
  logit is 0 and any two implementations "agree".
- OUT/qwen2: the same decoder tensors as a Qwen2ForCausalLM checkpoint (tied head, the mid's shapes,
  rope_theta and rms_norm_eps) for llama.cpp's convert_hf_to_gguf.py. On a text-only prompt the
  thinker's multimodal RoPE is the 1-D RoPE (all three position rows equal), so llama.cpp and echovla
  run the same function on the same weights.
"""

import argparse
import json
import os
import shutil

import torch
from safetensors import safe_open
from safetensors.torch import save_file
from transformers import Qwen2_5OmniThinkerConfig, Qwen2_5OmniThinkerForConditionalGeneration

TOKENIZER_FILES = ("tokenizer.json", "tokenizer_config.json")
# transformers 5's module names -> the thinker-only checkpoint's (as DIR and echovla have them)
RENAMES = (("model.language_model.", "model."), ("model.visual.", "visual."), ("model.audio_tower.", "audio_tower."))


def checkpoint_keys(path):
    with safe_open(path, "pt") as f:
        return set(f.keys())


def thinker_tensors(model):
    out = {}
    for name, t in model.state_dict().items():
        for old, new in RENAMES:
            if name.startswith(old):
                name = new + name[len(old):]
                break
        out[name] = t.contiguous()
    return out


def write_thinker(src, dst, seed):
    os.makedirs(dst, exist_ok=True)
    config = Qwen2_5OmniThinkerConfig.from_pretrained(src)
    torch.manual_seed(seed)
    model = Qwen2_5OmniThinkerForConditionalGeneration(config)
    wanted = checkpoint_keys(os.path.join(src, "model.safetensors"))
    tensors = {k: v for k, v in thinker_tensors(model).items() if k in wanted}
    if set(tensors) != wanted:
        raise SystemExit(f"{src}: tensors transformers does not make: {sorted(wanted - set(tensors))[:5]}")
    save_file(tensors, os.path.join(dst, "model.safetensors"))
    for f in ("config.json",) + TOKENIZER_FILES:
        shutil.copy(os.path.join(src, f), os.path.join(dst, f))
    return tensors, json.load(open(os.path.join(src, "config.json")))["text_config"], config.text_config


def write_qwen2(tensors, raw_text, text, dst):
    os.makedirs(dst, exist_ok=True)
    decoder = {k: v for k, v in tensors.items() if k.startswith("model.")}
    save_file(decoder, os.path.join(dst, "model.safetensors"))
    config = {
        "architectures": ["Qwen2ForCausalLM"], "model_type": "qwen2", "torch_dtype": "float32",
        "vocab_size": raw_text["vocab_size"], "hidden_size": raw_text["hidden_size"],
        "intermediate_size": raw_text["intermediate_size"], "num_hidden_layers": raw_text["num_hidden_layers"],
        "num_attention_heads": raw_text["num_attention_heads"],
        "num_key_value_heads": raw_text["num_key_value_heads"], "hidden_act": text.hidden_act,
        "max_position_embeddings": text.max_position_embeddings, "rms_norm_eps": text.rms_norm_eps,
        "rope_theta": raw_text["rope_parameters"]["rope_theta"], "tie_word_embeddings": True,
        "bos_token_id": 151643, "eos_token_id": 151645, "use_sliding_window": False,
    }
    with open(os.path.join(dst, "config.json"), "w") as f:
        json.dump(config, f, indent=1)
    return dst


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("src", help="the load_memory checkpoint (config.json, tokenizer)")
    ap.add_argument("out")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    torch.set_num_threads(2)
    tensors, raw_text, text = write_thinker(args.src, os.path.join(args.out, "thinker"), args.seed)
    write_qwen2(tensors, raw_text, text, os.path.join(args.out, "qwen2"))
    for f in TOKENIZER_FILES:
        shutil.copy(os.path.join(args.src, f), os.path.join(args.out, "qwen2", f))
    print(f"wrote {args.out}/thinker ({len(tensors)} tensors) and {args.out}/qwen2")


if __name__ == "__main__":
    main()

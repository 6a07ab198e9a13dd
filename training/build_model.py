"""EchoVLA-mini's tokenizer, processor and (randomly initialised) thinker, in the released HF layout.

    python training/build_model.py --out DIR [--seed 0]

- Tokenizer: a byte-level BPE (HF `tokenizers`) with Qwen2's pre-tokenizer (digits are single tokens),
  trained on the driving prompts and the CoT vocabulary of the synthetic world, followed by Qwen2.5-Omni's
  22 added tokens with Omni's names, in Omni's order (<|endoftext|>, <|im_start|>, <|im_end|>, <|AUDIO|>, …).
- Processor: Qwen2_5OmniProcessor = Qwen2VL image processor (max_pixels MAX_PIXELS: a 448×252 camera frame
  becomes 112×224 pixels, 8×16 patches, 32 image tokens) + Whisper features (128 mel bins) + the released
  Omni chat template.
- Model: Qwen2_5OmniThinkerForConditionalGeneration from a small Qwen2_5OmniThinkerConfig (DIMS).
"""

import argparse
import os
import shutil
import sys

import torch
from tokenizers import AddedToken, Regex, Tokenizer, decoders, models, normalizers, pre_tokenizers, trainers
from transformers import (
    Qwen2_5OmniProcessor,
    Qwen2_5OmniThinkerConfig,
    Qwen2_5OmniThinkerForConditionalGeneration,
    Qwen2TokenizerFast,
    Qwen2VLImageProcessorPil,
    Qwen2VLVideoProcessor,
    WhisperFeatureExtractor,
)

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, HERE)
# Reused, not modified: the fixture generator's Omni constants and tokenizer_config writer.
sys.path.insert(0, os.path.join(HERE, "..", "tests", "fixtures", "generator"))
from bpe import QWEN2_SPLIT, token_ids, write_released_tokenizer  # noqa: E402
from common import N_SPECIAL, OMNI_ADDED_TOKENS, OMNI_CHAT_TEMPLATE  # noqa: E402
from models import thinker_config  # noqa: E402

import world  # noqa: E402
from prompt import system_text, user_text  # noqa: E402

MIN_PIXELS = 3136
MAX_PIXELS = 31360  # 28·28·40: a 448×252 frame → 112×224 pixels, 8×16 patches, 32 image tokens
BASE_VOCAB = 960    # trained BPE size (the corpus saturates below it); + 22 added tokens

DIMS = {
    "text": dict(hidden_size=256, intermediate_size=768, num_hidden_layers=4, num_attention_heads=4,
                 num_key_value_heads=2, mrope_section=[8, 12, 12], vocab_size=None, tie=True),
    "vision": dict(depth=3, hidden_size=128, intermediate_size=256, num_heads=2, fullatt_block_indexes=[2]),
    "audio": dict(d_model=128, encoder_layers=3, encoder_attention_heads=2, encoder_ffn_dim=256, n_window=100),
}


def corpus():
    """Everything the model reads or writes, as text (no audio words: the model never sees them as text)."""
    lines = [system_text(), user_text(None)] * 20
    lines += ["system", "user", "assistant", "system\n", "user\n", "assistant\n"] * 50
    for v in world.EGO_SPEEDS + [0.0, 2.0, 5.0, 7.5, 15.0, 20.0, 30.0]:
        lines.append(user_text({"speed_mps": v, "acceleration_mps2": -0.4, "yaw_rate_rps": 0.01}))
        lines.append(user_text({"speed_mps": v, "acceleration_mps2": 0.0, "yaw_rate_rps": 0.0}))
    metas = [f"{lat}, {lon}" for lat in ["go straight", "turn left", "turn right", "change lanes to the left",
                                          "change lanes to the right", "pull over"]
             for lon in ["keep speed", "accelerate", "decelerate", "stop"]]
    scenes = [{"intersection_m": d, "light": light, "lead_m": None} for d in world.INTERSECTION_DISTANCES
              for light in world.LIGHT_TEXT] + [{"intersection_m": None, "light": "none", "lead_m": d}
                                               for d in world.LEAD_DISTANCES + [None]]
    for k, canonical in enumerate(world.CANONICAL.values()):
        for j, (emo, delivery) in enumerate(world.DELIVERY.items()):
            for i, meta in enumerate(metas[:: max(1, len(metas) // 6)]):
                scene = world.scene_text(scenes[(k + j + i) % len(scenes)], world.EGO_SPEEDS[i % 5], i % 4 == 0)
                lines.append(world.cot_text(scene, canonical, emo, 0.37, meta, [(12.34, -0.56)] * 6))
    for meta in metas:
        lines.append(f"Meta action: {meta}\n")
    lines += [f"Trajectory: [(+{i}.{i}0, -0.{i}5), (-{i}.00, +{i}.{i}{i})]" for i in range(10)] * 5
    return lines


def build_tokenizer():
    tok = Tokenizer(models.BPE(dropout=None, unk_token=None, continuing_subword_prefix="", end_of_word_suffix="",
                               fuse_unk=False, byte_fallback=False))
    tok.normalizer = normalizers.NFC()
    tok.pre_tokenizer = pre_tokenizers.Sequence([
        pre_tokenizers.Split(Regex(QWEN2_SPLIT), behavior="isolated", invert=False),
        pre_tokenizers.ByteLevel(add_prefix_space=False, trim_offsets=False, use_regex=False),
    ])
    tok.decoder = decoders.ByteLevel(add_prefix_space=False, trim_offsets=False, use_regex=False)
    tok.post_processor = None
    trainer = trainers.BpeTrainer(vocab_size=BASE_VOCAB, min_frequency=2, show_progress=False,
                                  initial_alphabet=pre_tokenizers.ByteLevel.alphabet(), special_tokens=[])
    tok.train_from_iterator(corpus(), trainer=trainer)
    base = tok.get_vocab_size()
    for i, t in enumerate(OMNI_ADDED_TOKENS):
        at = AddedToken(t, special=i < N_SPECIAL, normalized=False, lstrip=False, rstrip=False, single_word=False)
        (tok.add_special_tokens if i < N_SPECIAL else tok.add_tokens)([at])
    for i, t in enumerate(OMNI_ADDED_TOKENS):
        assert tok.token_to_id(t) == base + i
    assert len(tok.encode("user").ids) == 1, "the chat role 'user' must be one token (user_token_id)"
    return tok


def make_processor(tok_dir):
    return Qwen2_5OmniProcessor(
        image_processor=Qwen2VLImageProcessorPil(min_pixels=MIN_PIXELS, max_pixels=MAX_PIXELS),
        video_processor=Qwen2VLVideoProcessor(),
        feature_extractor=WhisperFeatureExtractor(feature_size=128, chunk_length=300, return_attention_mask=True,
                                                  padding_value=0.0, dither=0.0),
        tokenizer=Qwen2TokenizerFast.from_pretrained(tok_dir),
        chat_template=OMNI_CHAT_TEMPLATE,
    )


def build(out_dir, seed=0):
    tok = build_tokenizer()
    ids = token_ids(tok)
    dims = {k: dict(v) for k, v in DIMS.items()}
    dims["text"]["vocab_size"] = (tok.get_vocab_size() + 63) // 64 * 64  # padded, as released vocabularies are
    torch.manual_seed(seed)
    config = Qwen2_5OmniThinkerConfig(**thinker_config(dims, ids))
    model = Qwen2_5OmniThinkerForConditionalGeneration(config)
    if os.path.isdir(out_dir):
        shutil.rmtree(out_dir)
    os.makedirs(out_dir)
    tmp = out_dir.rstrip("/") + ".tok"
    write_released_tokenizer(tok, tmp)
    processor = make_processor(tmp)
    shutil.rmtree(tmp)
    return model, processor


def save(model, processor, out_dir):
    model.save_pretrained(out_dir, safe_serialization=True)
    processor.save_pretrained(out_dir)


if __name__ == "__main__":
    ap = argparse.ArgumentParser()
    ap.add_argument("--out", required=True)
    ap.add_argument("--seed", type=int, default=0)
    a = ap.parse_args()
    m, p = build(a.out, a.seed)
    save(m, p, a.out)
    n = sum(t.numel() for t in m.parameters())
    print(f"{a.out}: {n / 1e6:.2f} M parameters, vocab {m.config.text_config.vocab_size}")

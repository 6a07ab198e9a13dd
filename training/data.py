"""Model inputs of a manifest row, exactly as echovla builds them for POST /v1/plan (see check_prompt.py).

The prompt text comes from the Omni chat template (processor.apply_chat_template) over prompt.conversation;
the placeholders are expanded as Qwen2_5OmniProcessor does (one <|IMAGE|> per merged patch, one <|AUDIO|>
per audio-tower output frame). Audio features: WhisperFeatureExtractor on the 16 kHz clip followed by 800
zero samples, cut to ceil(len/160) frames — bit-identical to the processor's padding="max_length" (30000
frames) on the valid frames, at 1/400 of its cost.
"""

import io
import math

import numpy as np
import soundfile as sf
import torch
from PIL import Image

from prompt import conversation

IGNORE = -100


def audio_tokens(n_frames):
    # as transformers' Qwen2.5-Omni _get_feat_extract_output_lengths
    return ((n_frames - 1) // 2 + 1 - 2) // 2 + 1


def load_wav(path):
    wav, sr = sf.read(path, dtype="float32", always_2d=False)
    if wav.ndim > 1:
        wav = wav.mean(axis=1)
    assert sr == 16000, f"{path}: {sr} Hz (the synthetic data is 16 kHz)"
    return wav


def audio_features(processor, wav):
    n = math.ceil(len(wav) / processor.feature_extractor.hop_length)
    padded = np.concatenate([wav, np.zeros(800, np.float32)])
    f = processor.feature_extractor(padded, sampling_rate=16000, padding="longest", return_attention_mask=True,
                                    return_tensors="pt")["input_features"][0, :, :n]
    return f  # [128, n]


def image_inputs(processor, path):
    img = Image.open(path).convert("RGB")
    out = processor.image_processor(images=[img], return_tensors="pt")
    return out["pixel_values"], out["image_grid_thw"]


def rendered_image_inputs(processor, scene, seed):
    """A fresh picture of `scene` (render.py, seeded: other horizon, colours, car paint and noise) through
    the same JPEG round trip as synth.py's files, then the processor: the training images' augmentation."""
    import render
    buf = io.BytesIO()
    render.save_jpeg(buf, render.render(scene, np.random.default_rng(seed)))
    buf.seek(0)
    return image_inputs(processor, buf)[0]


def _render_view(job):
    scene, seed = job
    return rendered_image_inputs(_VIEW_PROCESSOR, scene, seed).half()


_VIEW_PROCESSOR = None


def rendered_views(processor, scenes, k, seed, workers=2):
    """k fresh pictures of each scene (rendered_image_inputs, seeded by (seed, scene index, view)), as half
    pixel values: rendered once before training so that a run sees several pictures of each scene without
    paying the rendering at every step. Returns a list (per scene) of k tensors."""
    global _VIEW_PROCESSOR
    import multiprocessing as mp
    jobs = [(sc, int(np.random.SeedSequence([seed, i, j]).generate_state(1)[0]))
            for i, sc in enumerate(scenes) for j in range(k)]
    _VIEW_PROCESSOR = processor  # inherited by the forked workers
    with mp.get_context("fork").Pool(workers, initializer=torch.set_num_threads, initargs=(1,)) as pool:
        flat = pool.map(_render_view, jobs, chunksize=64)
    return [flat[i * k:(i + 1) * k] for i in range(len(scenes))]


def prompt_ids(processor, ego, grid_thw, n_frames):
    text = processor.apply_chat_template(conversation("image", "audio", ego), add_generation_prompt=True,
                                         tokenize=False)
    merge = processor.image_processor.merge_size ** 2
    n_img = int(grid_thw.prod()) // merge
    n_aud = audio_tokens(n_frames)
    assert text.count("<|IMAGE|>") == 1 and text.count("<|AUDIO|>") == 1
    text = text.replace("<|IMAGE|>", "<|IMAGE|>" * n_img).replace("<|AUDIO|>", "<|AUDIO|>" * n_aud)
    return processor.tokenizer(text, add_special_tokens=False)["input_ids"]


def answer_ids(processor, target):
    return processor.tokenizer(target + "<|im_end|>", add_special_tokens=False)["input_ids"]


def pad_ids(items, pad_id):
    """items: dicts with ids and n_prompt. Right-padded input_ids, attention mask and labels (the ids from
    n_prompt on, IGNORE elsewhere), each [B, T]."""
    T = max(len(it["ids"]) for it in items)
    B = len(items)
    input_ids = torch.full((B, T), pad_id, dtype=torch.long)
    attn = torch.zeros((B, T), dtype=torch.long)
    labels = torch.full((B, T), IGNORE, dtype=torch.long)
    for i, it in enumerate(items):
        ids = torch.tensor(it["ids"], dtype=torch.long)
        input_ids[i, : len(ids)] = ids
        attn[i, : len(ids)] = 1
        labels[i, it["n_prompt"]: len(ids)] = ids[it["n_prompt"]:]
    return input_ids, attn, labels


def collate(items, pad_id):
    """items: dicts with ids (prompt+answer), n_prompt, pixel_values, grid, features ([128, n])."""
    input_ids, attn, labels = pad_ids(items, pad_id)
    F = max(it["features"].shape[1] for it in items)
    B = len(items)
    feats = torch.zeros((B, 128, F), dtype=torch.float32)
    fmask = torch.zeros((B, F), dtype=torch.long)
    for i, it in enumerate(items):
        n = it["features"].shape[1]
        feats[i, :, :n] = it["features"].float()
        fmask[i, :n] = 1
    return {
        "input_ids": input_ids, "attention_mask": attn, "labels": labels,
        "pixel_values": torch.cat([it["pixel_values"].float() for it in items]),
        "image_grid_thw": torch.cat([it["grid"] for it in items]),
        "input_features": feats, "feature_attention_mask": fmask,
    }

"""Audio-tower pretraining: CTC over the espeak-ng phonemes of the spoken command (training only).

The towers start from random weights. Trained end to end on the CoT targets only, the audio tower learns
the prosody (emotion) fast but the *words* poorly, and what it learns of them are the training sentences,
not their words: a new phrasing of a known command is not understood. Before the full fine-tune,
pretrain_audio() trains the audio tower alone (~1 % of the model's compute per sample) to transcribe each
training clip into its phonemes with a CTC head on the tower's output frames — the very embeddings the
decoder later reads — so every frame carries what was said there, in any voice, and a new sentence of
known words reads as those words. The CTC head (and the loss) can stay on during the fine-tune
(train.py --ctc); it is not part of the checkpoint.

Targets: `espeak-ng -v en-us -q -x --sep=_` of the phrasing (ASCII phoneme mnemonics, stress marks dropped),
the same for every voice: the tower learns an accent-independent transcription. Inputs: the cached mel
features of the training samples (all three emotions), with SpecAugment-style masking.
"""

import math
import random
import re
import subprocess
import time

import torch

_PH_CACHE = {}


def phonemes(text):
    if text not in _PH_CACHE:
        out = subprocess.run(["espeak-ng", "-v", "en-us", "-q", "-x", "--sep=_", text], check=True,
                             capture_output=True, text=True).stdout
        ph = []
        for word in out.split():
            for p in word.split("_"):
                p = p.replace("'", "").replace(",", "").replace(":", "")
                if p:
                    ph.append(p)
        _PH_CACHE[text] = ph
    return _PH_CACHE[text]


def inventory(texts):
    return sorted({p for t in texts for p in phonemes(t)})


def words(text):
    return re.findall(r"[a-z']+", text.lower())


def word_inventory(texts):
    return sorted({w for t in texts for w in words(t)})


class CTCHead(torch.nn.Module):
    """Linear heads over the audio tower's output frames: CTC over blank (0) + the phoneme inventory, and
    word spotting (a per-frame logit per word of the training phrasings, max over the frames, binary
    cross-entropy against the words said: which words occur, each found somewhere in the clip)."""

    def __init__(self, dim, symbols, vocab):
        super().__init__()
        self.symbols = list(symbols)
        self.index = {p: i + 1 for i, p in enumerate(self.symbols)}
        self.proj = torch.nn.Linear(dim, len(self.symbols) + 1)
        self.vocab = list(vocab)
        self.windex = {w: i for i, w in enumerate(self.vocab)}
        self.spot = torch.nn.Linear(dim, len(self.vocab))

    def bow_loss(self, seqs, texts):
        logits = torch.stack([self.spot(s.float()).max(0).values for s in seqs])
        y = torch.zeros_like(logits)
        for i, t in enumerate(texts):
            for w in words(t):
                if w in self.windex:
                    y[i, self.windex[w]] = 1.0
        return torch.nn.functional.binary_cross_entropy_with_logits(logits, y) * len(self.vocab) / 8

    @torch.no_grad()
    def spotted(self, seq):
        return {self.vocab[i] for i in (self.spot(seq.float()).max(0).values > 0).nonzero().flatten().tolist()}

    def targets(self, text):
        return [self.index[p] for p in phonemes(text) if p in self.index]

    def loss(self, seqs, texts):
        """seqs: per-sample [T_i, dim] tower outputs; texts: their phrasings. Mean CTC per target symbol."""
        lens = torch.tensor([s.shape[0] for s in seqs])
        x = torch.nn.utils.rnn.pad_sequence(list(seqs))  # [T, B, dim]
        logp = self.proj(x.float()).log_softmax(-1)
        tg = [self.targets(t) for t in texts]
        tl = torch.tensor([len(t) for t in tg])
        flat = torch.tensor([p for t in tg for p in t])
        return torch.nn.functional.ctc_loss(logp, flat, lens, tl, blank=0, reduction="mean", zero_infinity=True)

    @torch.no_grad()
    def decode(self, seq):
        best = self.proj(seq.float()).argmax(-1).tolist()
        out, prev = [], 0
        for b in best:
            if b != prev and b != 0:
                out.append(self.symbols[b - 1])
            prev = b
        return out


def edit_distance(a, b):
    d = list(range(len(b) + 1))
    for i, x in enumerate(a, 1):
        prev, d[0] = d[0], i
        for j, y in enumerate(b, 1):
            cur = min(d[j] + 1, d[j - 1] + 1, prev + (x != y))
            prev, d[j] = d[j], cur
    return d[-1]


def spec_augment(feats, rng, n_freq=2, max_freq=16, n_time=2, max_time=12):
    """feats [128, n] (a copy is masked): a few frequency bands and time spans set to the clip's minimum."""
    f = feats.clone()
    lo = f.min()
    for _ in range(n_freq):
        w = rng.randrange(max_freq + 1)
        s = rng.randrange(max(1, f.shape[0] - w))
        f[s:s + w, :] = lo
    for _ in range(n_time):
        w = rng.randrange(max_time + 1)
        s = rng.randrange(max(1, f.shape[1] - w))
        f[:, s:s + w] = lo
    return f


def freq_warp(feats, rng, max_warp=0.12):
    """feats [128, n]: the mel axis stretched by a random factor in 1 ± max_warp (linear interpolation) — a
    cheap vocal-tract-length perturbation: a voice with other formants, so the tower hears words, not the
    training voices' spectra."""
    a = 1.0 + rng.uniform(-max_warp, max_warp)
    n = feats.shape[0]
    src = (torch.arange(n, dtype=torch.float32) / a).clamp(0, n - 1)
    lo = src.floor().long()
    hi = (lo + 1).clamp(max=n - 1)
    w = (src - lo).unsqueeze(1)
    f = feats.float()
    return f[lo] * (1 - w) + f[hi] * w


def tower_outputs(model, feats_list):
    """The audio tower on a list of [128, n] features: per-clip [T_i, out_dim] (as the decoder receives)."""
    F = max(f.shape[1] for f in feats_list)
    B = len(feats_list)
    x = torch.zeros((B, 128, F))
    m = torch.zeros((B, F), dtype=torch.long)
    for i, f in enumerate(feats_list):
        x[i, :, : f.shape[1]] = f.float()
        m[i, : f.shape[1]] = 1
    out = model.model.get_audio_features(x, m, None, return_dict=True).last_hidden_state
    _, n_out = model.model.audio_tower._get_feat_extract_output_lengths(m.sum(-1))
    return out.split(n_out.tolist())


def per(model, head, feats_list, texts, batch=32, words_too=False):
    """Phoneme error rate (greedy CTC) of clips [and the fraction whose spotted words are exactly right]."""
    model.eval()
    errs = total = exact = 0
    with torch.no_grad():
        for k in range(0, len(feats_list), batch):
            seqs = tower_outputs(model, feats_list[k:k + batch])
            for s, t in zip(seqs, texts[k:k + batch]):
                ref = [p for p in phonemes(t) if p in head.index]
                errs += edit_distance(head.decode(s), ref)
                total += len(ref)
                exact += head.spotted(s) == {w for w in words(t) if w in head.windex}
    model.train()
    if words_too:
        return errs / max(1, total), exact / max(1, len(feats_list))
    return errs / max(1, total)


def timed_training(params, n_items, minutes, batch, lr, warmup, rng, batch_loss, fields, step_key, log=None,
                   end_fields=None):
    """The towers' pretraining loop (this one's and pretrain_vision's): AdamW on `params` over shuffled batches
    of item indices for `minutes` of wall clock, the lr warmed up over `warmup` steps then cosine over the time,
    gradients clipped at 1. batch_loss(idx) -> (loss, extra); every 20 steps a log entry {step_key: step,
    **fields(step, loss, extra, loss_ema, lr, elapsed_s)}; end_fields() -> fields added to the last entry.
    Returns the log entries."""
    opt = torch.optim.AdamW(params, lr=lr, betas=(0.9, 0.98), weight_decay=0.01)
    t0 = time.time()
    budget = minutes * 60
    order, step, ema, entries = [], 0, None, []

    def emit(e):
        entries.append(e)
        if log:
            log(e)

    while time.time() - t0 < budget:
        if len(order) < batch:
            perm = list(range(n_items))
            rng.shuffle(perm)
            order += perm
        idx, order = order[:batch], order[batch:]
        u = min(1.0, (time.time() - t0) / budget)
        cur = lr * (step + 1) / warmup if step < warmup else lr * (0.05 + 0.95 * 0.5 * (1 + math.cos(math.pi * u)))
        for g in opt.param_groups:
            g["lr"] = cur
        loss, extra = batch_loss(idx)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(params, 1.0)
        opt.step()
        step += 1
        ema = loss.item() if ema is None else 0.95 * ema + 0.05 * loss.item()
        if step % 20 == 0 or step == 1:
            emit({step_key: step, **fields(step, loss, extra, ema, cur, round(time.time() - t0, 1))})
    e = {step_key: step, "loss_ema": round(ema, 4), "elapsed_s": round(time.time() - t0, 1), "end": True}
    emit({**e, **(end_fields() if end_fields else {})})
    return entries


def pretrain_audio(model, head, feats, texts, minutes, batch=32, lr=2e-3, warmup=50, seed=0, log=None,
                   val=None, every=100, bow=1.0, warp=False):
    """Train the audio tower + CTC head for `minutes` of wall clock (cosine over the time). Returns the log.
    warp: also perturb each clip's mel axis (freq_warp) before the SpecAugment masks."""
    rng = random.Random(seed)
    params = list(model.model.audio_tower.parameters()) + list(head.parameters())

    def batch_loss(idx):
        seqs = tower_outputs(model, [spec_augment(freq_warp(feats[i], rng) if warp else feats[i], rng) for i in idx])
        ctc = head.loss(seqs, [texts[i] for i in idx])
        spot = head.bow_loss(seqs, [texts[i] for i in idx])
        return ctc + bow * spot, (ctc, spot)

    def fields(step, loss, parts, ema, cur, elapsed):
        ctc, spot = parts
        e = {"ctc": round(ctc.item(), 4), "spot": round(spot.item(), 4), "loss_ema": round(ema, 4), "lr": cur,
             "elapsed_s": elapsed}
        if val is not None and step % every == 0:
            e["val_per"], e["val_words_exact"] = (round(v, 4) for v in per(model, head, *val, words_too=True))
        return e

    model.train()
    return timed_training(params, len(feats), minutes, batch, lr, warmup, rng, batch_loss, fields, "pretrain_step",
                          log)

"""Train EchoVLA-mini from scratch on the synthetic CoT data; one seeded command.

    python training/train.py --data /work/mini-data --out models/echovla-mini --run training/runs/main \
        --steps 1400 --budget-min 48

AdamW, linear warmup then cosine decay over --steps. --budget-min is a wall-clock limit for preprocessing +
training: when the time runs out first, training stops, and the cosine has followed the elapsed fraction
(see lr_at), so the run still ends annealed. Loss: cross-entropy on the answer tokens and the closing
<|im_end|> only. The fixed prompt prefix (system prompt) runs once per batch (shared_prefix.py: the same
forward and gradients, ~30 % less compute). At the end: save_pretrained (thinker-only HF layout,
safetensors) + the processor files into --out, greedy-decode --val-n validation
samples with transformers' generate, write RUN/metrics.json, RUN/loss.png, RUN/log.jsonl.
"""

import argparse
import hashlib
import json
import math
import os
import random
import sys
import time

# Passive OpenMP waits: on a loaded 2-core machine spinning threads make elementwise ops ~50× slower.
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

import numpy as np  # noqa: E402
import torch  # noqa: E402

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, HERE)
import build_model  # noqa: E402
import data  # noqa: E402
import drills  # noqa: E402
import metrics  # noqa: E402
import pretrain_audio  # noqa: E402
import pretrain_vision  # noqa: E402
import shared_prefix  # noqa: E402


# Auxiliary heads (training only, not in the checkpoint): the towers start from random weights and the
# decoder's loss reaches them only through attention, which a 2-core hour does not wait for. A linear head
# on the mean audio embedding predicts the command and the emotion, one on the mean image embedding the
# scene facts; their cross-entropy is added to the loss (weight --aux).
AUX_AUDIO = [("maneuver", None), ("emotion", ["normal", "urgent", "hesitant"])]
AUX_IMAGE = [("intersection_m", [None, 6.0, 10.0, 14.0]), ("light", ["none", "green", "red"]),
             ("lead_m", [None, 12.0, 20.0, 30.0])]


def aux_labels(row):
    import world
    return {"maneuver": world.MANEUVERS.index(row["maneuver"]),
            "emotion": ["normal", "urgent", "hesitant"].index(row["emotion"]),
            "intersection_m": AUX_IMAGE[0][1].index(row["scene"]["intersection_m"]),
            "light": AUX_IMAGE[1][1].index(row["scene"]["light"]),
            "lead_m": AUX_IMAGE[2][1].index(row["scene"]["lead_m"])}


def read_jsonl(path):
    with open(path) as f:
        return [json.loads(line) for line in f if line.strip()]


def preprocess(processor, root, rows, images):
    items = []
    for r in rows:
        if r["image"] not in images:
            pv, grid = data.image_inputs(processor, os.path.join(root, r["image"]))
            images[r["image"]] = (pv.half(), grid)
        pv, grid = images[r["image"]]
        feats = data.audio_features(processor, data.load_wav(os.path.join(root, r["audio"])))
        p = data.prompt_ids(processor, r.get("ego"), grid, feats.shape[1])
        a = data.answer_ids(processor, r["target"])
        items.append({"ids": p + a, "n_prompt": len(p), "pixel_values": pv, "grid": grid,
                      "features": feats.half(), "prompt_ids": p})
    return items


def lr_at(step, steps, warmup, peak, time_frac=0.0, floor=0.05):
    """Linear warmup, then cosine to floor·peak. Progress is the further along of step/steps and the spent
    fraction of the wall-clock budget, so a run that a slow machine stops early still ends annealed (a run
    that reaches --steps first is bit-reproducible)."""
    if step < warmup:
        return peak * (step + 1) / warmup
    u = max((step - warmup) / max(1, steps - warmup), time_frac)
    u = min(1.0, u)
    return peak * (floor + (1 - floor) * 0.5 * (1 + math.cos(math.pi * u)))


@torch.no_grad()
def greedy(model, processor, item, max_new_tokens=170):
    b = data.collate([{**item, "ids": item["prompt_ids"], "n_prompt": len(item["prompt_ids"])}],
                     processor.tokenizer.pad_token_id)
    b.pop("labels")
    out = model.generate(**b, max_new_tokens=max_new_tokens, do_sample=False,
                         eos_token_id=processor.tokenizer.convert_tokens_to_ids("<|im_end|>"),
                         pad_token_id=processor.tokenizer.pad_token_id)
    return processor.tokenizer.decode(out[0, b["input_ids"].shape[1]:], skip_special_tokens=True)


def evaluate(model, processor, rows, items, n):
    model.eval()
    idx = list(range(len(rows)))[:n]
    texts = [greedy(model, processor, items[i]) for i in idx]
    model.train()
    return metrics.score([rows[i] for i in idx], texts), [(rows[i]["token"], texts[k]) for k, i in enumerate(idx)]


def plot_loss(log, path):
    try:
        import matplotlib
        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        return
    steps = [e["step"] for e in log]
    fig, ax = plt.subplots(figsize=(7, 4))
    ax.plot(steps, [e["loss"] for e in log], label="train loss (answer tokens)")
    ax.set_yscale("log")
    ax.set_xlabel("step")
    ax.set_ylabel("cross-entropy")
    ax.grid(alpha=0.3)
    ax2 = ax.twinx()
    ax2.plot(steps, [e["lr"] for e in log], color="tab:orange", alpha=0.5, label="lr")
    ax2.set_ylabel("learning rate")
    fig.legend(loc="upper right")
    fig.tight_layout()
    fig.savefig(path, dpi=110)


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--data", required=True)
    ap.add_argument("--out", required=True)
    ap.add_argument("--run", required=True)
    ap.add_argument("--steps", type=int, default=1400)
    ap.add_argument("--batch", type=int, default=8)
    ap.add_argument("--lr", type=float, default=1.5e-3)
    ap.add_argument("--warmup", type=int, default=60)
    ap.add_argument("--weight-decay", type=float, default=0.01)
    ap.add_argument("--budget-min", type=float, default=48.0)
    ap.add_argument("--train-n", type=int, default=0, help="use only the first N training samples (0: all)")
    ap.add_argument("--val-n", type=int, default=48)
    ap.add_argument("--aux", type=float, default=1.0, help="weight of the auxiliary tower losses (0: off)")
    ap.add_argument("--pretrain-min", type=float, default=0.0,
                    help="minutes of audio-tower CTC pretraining before the fine-tune (pretrain_audio.py; in --budget-min)")
    ap.add_argument("--pretrain-batch", type=int, default=32)
    ap.add_argument("--pretrain-vision-min", type=float, default=0.0,
                    help="minutes of vision-tower pretraining on the scene facts before the fine-tune (pretrain_vision.py)")
    ap.add_argument("--pretrain-lr", type=float, default=2e-3)
    ap.add_argument("--warp", action="store_true", help="mel-axis warping of the pretraining clips (pretrain_audio.freq_warp)")
    ap.add_argument("--ctc", type=float, default=0.0, help="weight of the CTC loss during the fine-tune (0: off)")
    ap.add_argument("--rerender", type=float, default=0.0,
                    help="probability that a training sample's picture is a fresh rendering of its scene")
    ap.add_argument("--views", type=int, default=0,
                    help="extra pictures of each training scene rendered before training; a scene's samples "
                         "cycle through its original and these (data.rendered_views; cached beside the data)")
    ap.add_argument("--views-seed", type=int, default=0,
                    help="seed of the --views renderings (part of the data, like synth.py's seed: runs of other "
                         "--seed values share them and their cache)")
    ap.add_argument("--drills", type=int, default=0,
                    help="text-only planner drills per step, loss on the meta action and trajectory (drills.py)")
    ap.add_argument("--drill-focus", type=float, default=0.0,
                    help="probability that a drill is a decision case picked by its last loss (drills.py)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--threads", type=int, default=2)
    args = ap.parse_args()
    if args.rerender > 0 and args.views > 0:
        ap.error("--rerender and --views both replace a sample's picture: choose one")
    if not 0.0 <= args.drill_focus <= 1.0 or (args.drill_focus > 0 and args.drills == 0):
        ap.error("--drill-focus is a probability in [0, 1] and needs --drills N")
    for split in ("train", "val"):
        manifest = os.path.join(args.data, f"{split}.jsonl")
        if not os.path.isfile(manifest):
            ap.error(f"--data {args.data}: no {split}.jsonl there (make the data with synth.py --out DIR)")

    t_start = time.time()
    torch.set_num_threads(args.threads)
    random.seed(args.seed)
    np.random.seed(args.seed)
    torch.manual_seed(args.seed)
    os.makedirs(args.run, exist_ok=True)

    model, processor = build_model.build(args.out, args.seed)
    train_rows = read_jsonl(os.path.join(args.data, "train.jsonl"))
    if args.train_n:
        train_rows = train_rows[: args.train_n]
    val_rows = read_jsonl(os.path.join(args.data, "val.jsonl"))
    # validation: whole triples first, so the per-emotion figures share scenes
    # keyed by what the cached token ids depend on: the targets and the tokenizer (both change with the CoT)
    key = hashlib.sha1("\n".join(r["target"] for r in train_rows + val_rows).encode())
    key.update(processor.tokenizer.backend_tokenizer.to_str().encode())
    cache = os.path.join(args.data, f"cache-{build_model.MAX_PIXELS}-{len(train_rows)}-{key.hexdigest()[:10]}.pt")
    if os.path.exists(cache):
        train, val = torch.load(cache)
    else:
        images = {}
        train = preprocess(processor, args.data, train_rows, images)
        val = preprocess(processor, args.data, val_rows, images)
        torch.save((train, val), cache)
    first = {}  # training image path -> its pixel values as preprocessed
    for it, r in zip(train, train_rows):
        first.setdefault(r["image"], it["pixel_values"])
    views = {}  # training image path -> [original, view 1 .. view K] pixel values, used in turn
    if args.views > 0:
        scene_of = {r["image"]: r["scene"] for r in train_rows}
        paths = sorted(scene_of)
        vcache = os.path.join(args.data, f"views-{build_model.MAX_PIXELS}-{len(paths)}-{args.views}-{args.views_seed}.pt")
        if os.path.exists(vcache):
            extra = torch.load(vcache)
        else:
            extra = data.rendered_views(processor, [scene_of[p] for p in paths], args.views, args.views_seed)
            torch.save(extra, vcache)
        views = {p: [first[p]] + extra[i] for i, p in enumerate(paths)}
    view_turn = {}
    drill_maker = (drills.Drills(processor.tokenizer, train_rows, args.seed, args.drill_focus)
                   if args.drills > 0 else None)
    val_clips = ([v["features"] for v in val], [r["phrasing"] for r in val_rows])  # the tower's own check
    val_all, val = val, val[: args.val_n]
    t_prep = time.time() - t_start
    n_params = sum(p.numel() for p in model.parameters())
    lens = [len(it["ids"]) for it in train]
    print(f"{len(train)} train / {len(val)} val samples, {n_params / 1e6:.2f} M parameters, "
          f"sequence {min(lens)}..{max(lens)} tokens (mean {np.mean(lens):.0f}), preprocessing {t_prep:.0f} s",
          flush=True)

    for it, r in zip(train, train_rows):
        it["aux"] = aux_labels(r)
    hidden = model.config.text_config.hidden_size
    train_texts = sorted({r["phrasing"] for r in train_rows})
    ctc_head = pretrain_audio.CTCHead(hidden, pretrain_audio.inventory(train_texts),
                                      pretrain_audio.word_inventory(train_texts))
    heads = torch.nn.ModuleDict({"audio": torch.nn.Linear(hidden, len(__import__("world").MANEUVERS) + 3),
                                 "image": torch.nn.Linear(hidden, 4 + 3 + 4), "ctc": ctc_head})
    logf = open(os.path.join(args.run, "log.jsonl"), "w")
    pre_log, t_pre = [], 0.0

    def plog(e):
        logf.write(json.dumps(e) + "\n")
        logf.flush()
        print(json.dumps(e), flush=True)

    vis_log, t_vis = [], 0.0
    if args.pretrain_vision_min > 0:
        t0 = time.time()
        facts = [k for k, _ in AUX_IMAGE]
        label_of = {r["image"]: [it["aux"][k] for k in facts] for it, r in zip(train, train_rows)}
        paths = sorted(first)
        pictures = [views[p] if views else [first[p]] for p in paths]
        val_first = {}
        for it, r in zip(val_all, val_rows):
            val_first.setdefault(r["image"], (it["pixel_values"], [aux_labels(r)[k] for k in facts]))
        val_px = torch.stack([v[0] for v in val_first.values()])
        val_y = torch.tensor([v[1] for v in val_first.values()])
        vis_log = pretrain_vision.pretrain_vision(
            model, heads["image"], pictures, torch.tensor([label_of[p] for p in paths]), train[0]["grid"],
            args.pretrain_vision_min, seed=args.seed, log=plog, val=(val_px, val_y), every=200)
        t_vis = time.time() - t0
        print(f"vision pretraining {t_vis:.0f} s, validation pictures with every scene fact right: "
              f"{vis_log[-1]['val_all_right']}", flush=True)
    if args.pretrain_min > 0:
        t0 = time.time()
        pre_log = pretrain_audio.pretrain_audio(
            model, ctc_head, [it["features"] for it in train], [r["phrasing"] for r in train_rows],
            args.pretrain_min, batch=args.pretrain_batch, lr=args.pretrain_lr, seed=args.seed, log=plog,
            val=(val_clips[0][:60], val_clips[1][:60]), every=200, warp=args.warp)
        t_pre = time.time() - t0
        print(f"audio pretraining {t_pre:.0f} s, validation phoneme error rate, words exactly spotted: "
              f"{pretrain_audio.per(model, ctc_head, *val_clips, words_too=True)}", flush=True)
    decay = [p for n, p in model.named_parameters() if p.dim() >= 2 and "embed" not in n] + list(heads.parameters())
    no_decay = [p for n, p in model.named_parameters() if not (p.dim() >= 2 and "embed" not in n)]
    opt = torch.optim.AdamW([{"params": decay, "weight_decay": args.weight_decay},
                             {"params": no_decay, "weight_decay": 0.0}], lr=args.lr, betas=(0.9, 0.98), eps=1e-8)
    pad = processor.tokenizer.pad_token_id
    vision_bos = processor.tokenizer.convert_tokens_to_ids("<|vision_bos|>")
    rng = random.Random(args.seed)
    order = []
    log = []
    model.train()
    t_train = time.time()
    budget_train_s = args.budget_min * 60 - (t_train - t_start)
    step = 0
    seen = 0
    run_loss = None
    aux_ema = {}
    while step < args.steps:
        if time.time() - t_start > args.budget_min * 60:
            print(f"wall-clock budget reached at step {step}", flush=True)
            break
        if len(order) < args.batch:
            perm = list(range(len(train)))
            rng.shuffle(perm)
            order += perm
        batch_idx, order = order[: args.batch], order[args.batch:]
        items = [train[i] for i in batch_idx]
        if args.rerender > 0:
            # the vision tower saw each of the 4000 training pictures six times and learned them, not the
            # lead car (test scene line: a car seen on 34 of 60 clear roads); a new picture each time
            items = [dict(it, pixel_values=data.rendered_image_inputs(processor, train_rows[i]["scene"],
                                                                      rng.randrange(2 ** 32)))
                     if rng.random() < args.rerender else it for i, it in zip(batch_idx, items)]
        if views:
            picked = []
            for i, it in zip(batch_idx, items):
                path = train_rows[i]["image"]
                n = view_turn.get(path, 0)
                view_turn[path] = n + 1
                picked.append(dict(it, pixel_values=views[path][n % len(views[path])]))
            items = picked
        b = data.collate(items, pad)
        labels = b.pop("labels")
        for g in opt.param_groups:
            g["lr"] = lr_at(step, args.steps, args.warmup, args.lr, (time.time() - t_train) / budget_train_s)
        P = shared_prefix.common_prefix_len([train[i] for i in batch_idx], vision_bos)
        pooled = {}
        logits = shared_prefix.forward_logits(model, b, P, pooled)
        labels = labels[:, P:]
        ce = torch.nn.functional.cross_entropy
        lm_loss = ce(logits[:, :-1].reshape(-1, logits.shape[-1]).float(), labels[:, 1:].reshape(-1),
                     ignore_index=data.IGNORE)
        aux_loss = torch.zeros(())
        if args.aux > 0:
            y = {k: torch.tensor([train[i]["aux"][k] for i in batch_idx]) for k in train[batch_idx[0]]["aux"]}
            a = heads["audio"](pooled["audio"])
            im = heads["image"](pooled["image"])
            nm = len(__import__("world").MANEUVERS)
            parts = {"maneuver": ce(a[:, :nm], y["maneuver"]), "emotion": ce(a[:, nm:], y["emotion"]),
                     "intersection": ce(im[:, :4], y["intersection_m"]), "light": ce(im[:, 4:7], y["light"]),
                     "lead": ce(im[:, 7:], y["lead_m"])}
            if args.ctc > 0:
                said = [train_rows[i]["phrasing"] for i in batch_idx]
                parts["ctc"] = args.ctc / args.aux * ctc_head.loss(pooled["audio_seq"], said)
                parts["spot"] = args.ctc / args.aux * ctc_head.bow_loss(pooled["audio_seq"], said)
            aux_loss = sum(parts.values())
            aux_ema = {k: v.item() if k not in aux_ema else 0.9 * aux_ema[k] + 0.1 * v.item() for k, v in parts.items()}
        drill_loss = torch.zeros(())
        if drill_maker is not None:
            d_ids, d_attn, d_labels, made = drill_maker.batch(args.drills, pad)
            if step == 0:
                whole = processor.tokenizer(made[0]["text"], add_special_tokens=False)["input_ids"]
                assert whole == made[0]["ids"], "a drill's two parts tokenize differently from its text"
            drill_loss, per_drill = drills.loss(model, d_ids, d_attn, d_labels)
            drill_maker.record(made, per_drill)
        loss = lm_loss + args.aux * aux_loss + drill_loss
        opt.zero_grad(set_to_none=True)
        loss.backward()
        gn = torch.nn.utils.clip_grad_norm_(list(model.parameters()) + list(heads.parameters()), 1.0)
        opt.step()
        step += 1
        seen += len(batch_idx)
        run_loss = lm_loss.item() if run_loss is None else 0.9 * run_loss + 0.1 * lm_loss.item()
        if step % 10 == 0 or step == 1:
            e = {"step": step, "samples": seen, "loss": round(lm_loss.item(), 5), "loss_ema": round(run_loss, 5),
                 "aux_loss": round(aux_loss.item(), 4), "drill_loss": round(drill_loss.item(), 5),
                 "aux_ema": {k: round(v, 3) for k, v in aux_ema.items()},
                 "grad_norm": round(float(gn), 4), "lr": opt.param_groups[0]["lr"],
                 "elapsed_s": round(time.time() - t_start, 1),
                 "s_per_sample": round((time.time() - t_train) / seen, 4)}
            log.append(e)
            logf.write(json.dumps(e) + "\n")
            logf.flush()
            print(json.dumps(e), flush=True)
        if step % 300 == 0:
            build_model.save(model, processor, args.out)
    train_s = time.time() - t_train
    model.generation_config.eos_token_id = processor.tokenizer.convert_tokens_to_ids("<|im_end|>")
    model.generation_config.pad_token_id = pad
    build_model.save(model, processor, args.out)
    plot_loss(log, os.path.join(args.run, "loss.png"))

    t_eval = time.time()
    report, samples = evaluate(model, processor, val_rows, val, args.val_n)
    eval_s = time.time() - t_eval
    val_per = (pretrain_audio.per(model, ctc_head, *val_clips, words_too=True)
               if (args.pretrain_min > 0 or args.ctc > 0) else None)
    out = {
        "args": vars(args), "parameters": n_params, "train_samples": len(train), "steps": step,
        "samples_seen": seen, "epochs": round(seen / len(train), 3), "final_loss_ema": run_loss,
        "preprocess_s": round(t_prep, 1), "audio_pretrain_s": round(t_pre, 1),
        "audio_pretrain_steps": pre_log[-1]["pretrain_step"] if pre_log else 0,
        "vision_pretrain_s": round(t_vis, 1),
        "vision_pretrain_steps": vis_log[-1]["vision_step"] if vis_log else 0,
        "vision_pretrain_val_all_right": vis_log[-1].get("val_all_right") if vis_log else None,
        "val_phoneme_error_rate_words_exact_end": val_per,
        "train_s": round(train_s, 1), "val_decode_s": round(eval_s, 1),
        "total_s": round(time.time() - t_start, 1), "torch": torch.__version__, "val": report,
    }
    with open(os.path.join(args.run, "metrics.json"), "w") as f:
        json.dump(out, f, indent=2)
    with open(os.path.join(args.run, "val_outputs.jsonl"), "w") as f:
        for tok, text in samples:
            f.write(json.dumps({"token": tok, "text": text}) + "\n")
    if "all" in report:  # --val-n 0 decodes nothing
        print(json.dumps(report["all"], indent=1))
    print(f"total {out['total_s']:.0f} s", flush=True)


if __name__ == "__main__":
    main()

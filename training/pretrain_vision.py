"""Vision-tower pretraining: the vision tower alone learns the scene facts before the fine-tune starts.

In the fine-tune the decoder's loss reaches the vision tower only through attention, and the auxiliary
image head (train.py, weight --aux) is a small part of the loss: runs of one recipe read the scene line
right on 80 % (mini20) to 96 % (mini19) of the test answers. The scene facts are few (an intersection at
6/10/14 m or none, its light, a lead car at 12/20/30 m or none), and the tower is small: a few minutes of
its own, batches of pictures with no decoder, give it outputs from which those facts can be read.

The head is train.py's auxiliary image head (a linear layer on the mean of the tower's output tokens, the
embeddings the decoder reads), so the fine-tune goes on with the same head. The pictures are each training
scene's original and its --views renderings, drawn uniformly.

Runs mini22 and mini23 (`--pretrain-vision-min 3`, training/README.md): scene line right on 88 % and 100 % of
the test answers; not shipped (their L2 0.78 / 0.95 m against the shipped mini19's 0.67 m), default off.
"""

import random

import torch

import pretrain_audio

# the image head's output slices: train.py's AUX_IMAGE order (intersection 4, light 3, lead 4)
SLICES = {"intersection_m": slice(0, 4), "light": slice(4, 7), "lead_m": slice(7, 11)}


def pooled_outputs(model, pixels, grid):
    """Mean output token of the vision tower per picture: pixels [B, patches, dim], grid [1, 3]."""
    B = pixels.shape[0]
    out = model.model.get_image_features(pixels.reshape(-1, pixels.shape[-1]).float(), grid.repeat(B, 1),
                                         return_dict=True).pooler_output
    return torch.stack([o.mean(0) for o in out])


def loss_and_hits(head, pooled, labels):
    """Summed cross-entropy of the three scene facts, and per picture whether all three are right."""
    logits = head(pooled)
    ce = torch.nn.functional.cross_entropy
    loss = sum(ce(logits[:, s], labels[:, k]) for k, s in enumerate(SLICES.values()))
    right = torch.stack([logits[:, s].argmax(-1) == labels[:, k] for k, s in enumerate(SLICES.values())]).all(0)
    return loss, right


def accuracy(model, head, pixels, grid, labels, batch=64):
    model.eval()
    hits = 0
    with torch.no_grad():
        for k in range(0, len(pixels), batch):
            _, right = loss_and_hits(head, pooled_outputs(model, pixels[k:k + batch], grid), labels[k:k + batch])
            hits += int(right.sum())
    model.train()
    return hits / max(1, len(pixels))


def pretrain_vision(model, head, pictures, labels, grid, minutes, batch=64, lr=2e-3, warmup=30, seed=0,
                    log=None, val=None, every=100):
    """Train the vision tower + `head` for `minutes` of wall clock (cosine over the time). pictures: a list
    of per-scene lists of pixel values [patches, dim] (the original and its views), labels [scenes, 3]
    (AUX_IMAGE class indices), grid: the pictures' common [1, 3] grid. val: (pixels [N, patches, dim],
    labels [N, 3]). Returns the log entries."""
    rng = random.Random(f"vision/{seed}")
    params = list(model.model.visual.parameters()) + list(head.parameters())

    def batch_loss(idx):
        px = torch.stack([rng.choice(pictures[i]) for i in idx])
        return loss_and_hits(head, pooled_outputs(model, px, grid), labels[idx])

    def fields(step, loss, right, ema, cur, elapsed):
        e = {"loss": round(loss.item(), 4), "loss_ema": round(ema, 4),
             "batch_all_right": round(right.float().mean().item(), 3), "lr": cur, "elapsed_s": elapsed}
        if val is not None and step % every == 0:
            e["val_all_right"] = round(accuracy(model, head, val[0], grid, val[1]), 4)
        return e

    def end_fields():
        return {"val_all_right": round(accuracy(model, head, val[0], grid, val[1]), 4)} if val is not None else {}

    model.train()
    return pretrain_audio.timed_training(params, len(pictures), minutes, batch, lr, warmup, rng, batch_loss, fields,
                                         "vision_step", log, end_fields)

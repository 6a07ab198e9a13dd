"""Planner drills: text-only chain-of-thoughts of the synthetic world, with the loss on the decision lines.

Run mini19's test answers that heard, saw and felt everything right (267 of 300: scene line, command,
emotion and meta action all right) still missed by 0.42 m on average, 0.37 m of its 0.67 m L2: the
decoder wrote the waypoints of a neighbouring case (a lead car at 30 m for one at 20 m, the plan of
another speed). The waypoints are a function of the lines above them (scene, speed, command, emotion),
a table of ~2000 cases that 12000 samples in two epochs show about a dozen times each.

A drill is one assistant turn, `<|im_start|>assistant\\n` + a CoT drawn like a training triple (the
world's scene and command distribution, an ego speed or the assumed one, an emotion, an arousal taken
from training samples of that emotion) whose meta action and trajectory come from the same planner and
modulation as synth.py's targets. It has no picture and no audio, so the loss covers only what follows
from the text: the `Meta action:` and `Trajectory:` lines and <|im_end|>. The scene, audio-analysis,
emotion and arousal lines are context, not targets (they must come from the media, which a drill has
not got). A drill costs a short decoder pass, no tower.

Run mini20 (`--drills 8`, training/README.md): against a same-day control without drills (mini21), better
waypoints where both read every line right (L2 0.27 against 0.60 m), the same meta action; not shipped,
default off.
"""

import random

import torch

import data
import synth
import world
from data import IGNORE

DECISION = "Meta action:"


class Drills:
    def __init__(self, tokenizer, train_rows, seed):
        self.tok = tokenizer
        self.rng = random.Random(f"drills/{seed}")
        self.arousal = {e: [r["arousal"] for r in train_rows if r["emotion"] == e] for e in synth.EMOTIONS}
        self.decisions = {}  # (scene facts, maneuver, speed, emotion) -> (meta action, waypoints)

    def _decision(self, scene, maneuver, speed, emotion):
        key = (scene["intersection_m"], scene["light"], scene["lead_m"], maneuver, speed, emotion)
        if key not in self.decisions:
            points, meta, constrained = world.plan(scene, maneuver, speed)
            self.decisions[key] = (meta, synth.emotion_trajectory(points, constrained, emotion))
        return self.decisions[key]

    def _ids(self, text):
        return self.tok(text, add_special_tokens=False)["input_ids"]

    def sample(self):
        """One drill: {"ids", "n_prompt"} (the loss starts at n_prompt, the `Meta action:` line)."""
        rng = self.rng
        maneuver = rng.choice(world.MANEUVERS)
        scene = world.sample_scene(rng, maneuver)
        with_ego = rng.random() < 0.75
        speed = rng.choice(world.EGO_SPEEDS) if with_ego else world.DEFAULT_SPEED
        emotion = rng.choice(synth.EMOTIONS)
        meta, traj = self._decision(scene, maneuver, speed, emotion)
        text = world.cot_text(world.scene_text(scene, speed, not with_ego), world.CANONICAL[maneuver], emotion,
                              rng.choice(self.arousal[emotion]), meta, traj)
        cut = text.index(DECISION)
        # tokenized in two parts: Qwen2's pre-tokenizer splits at the newline before the decision lines, so
        # the parts' ids are the whole text's (checked in the first batch by train.py)
        head = self._ids("<|im_start|>assistant\n" + text[:cut])
        return {"ids": head + self._ids(text[cut:] + "<|im_end|>"), "n_prompt": len(head),
                "text": "<|im_start|>assistant\n" + text + "<|im_end|>"}

    def batch(self, n, pad_id):
        drills = [self.sample() for _ in range(n)]
        return (*data.pad_ids(drills, pad_id), drills)


def loss(model, ids, attn, labels):
    """Cross-entropy of the drills' decision tokens: the thinker's decoder and LM head over text alone
    (text-only positions: the same index on the three rope axes, as transformers' get_rope_index gives)."""
    inner = model.model
    B, T = ids.shape
    pos = torch.arange(T).view(1, 1, T).expand(3, B, T)
    out = inner.language_model(inputs_embeds=inner.get_input_embeddings()(ids), position_ids=pos,
                               attention_mask=attn, use_cache=False, return_dict=True)
    logits = model.lm_head(out.last_hidden_state)
    return torch.nn.functional.cross_entropy(logits[:, :-1].reshape(-1, logits.shape[-1]).float(),
                                             labels[:, 1:].reshape(-1), ignore_index=IGNORE)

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

`focus` (train.py `--drill-focus F`): with probability F a drill is not drawn from the world's
distribution but picked among all decision cases (every scene the world draws × command × speed, stated or
assumed × emotion: 2340), weighted by the case's last drill loss (a running mean; a case never drilled
weighs as much as the first drills' loss, so every case comes up early). The world's rare cases — about
0.2 % of the draws each, like a lane change at a red light — come up a dozen times per run under the
world's distribution, and the decoder wrote their neighbours' waypoints. Run mini25 (`--drill-focus 0.5`,
training/README.md) ran on a slow host and did not learn the scene; not shipped, default off.
"""

import random

import torch

import data
import synth
import world
from data import IGNORE

DECISION = "Meta action:"


def all_cases():
    """Every decision case of a drill: (scene, maneuver, speed, assumed, emotion)."""
    speeds = [(v, False) for v in world.EGO_SPEEDS] + [(world.DEFAULT_SPEED, True)]
    return [(scene, m, v, assumed, e) for scene in world.all_scenes() for m in world.MANEUVERS
            for v, assumed in speeds for e in synth.EMOTIONS]


class Drills:
    def __init__(self, tokenizer, train_rows, seed, focus=0.0):
        self.tok = tokenizer
        self.rng = random.Random(f"drills/{seed}")
        self.focus = focus
        self.cases = all_cases() if focus > 0 else []
        self.case_loss = [None] * len(self.cases)  # running mean of each case's drill loss (None: not drilled)
        self.first_loss = None  # the first batch's mean drill loss: the weight of a case not yet drilled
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

    def _focused_case(self):
        """A decision case weighted by its last loss (index into self.cases)."""
        unseen = self.first_loss if self.first_loss is not None else 1.0
        weights = [unseen if w is None else w for w in self.case_loss]
        return self.rng.choices(range(len(self.cases)), weights=weights)[0]

    def sample(self):
        """One drill: {"ids", "n_prompt", "case"} (the loss starts at n_prompt, the `Meta action:` line; case:
        its index in self.cases when the focus picked it, else None)."""
        rng = self.rng
        case = None
        if self.focus > 0 and rng.random() < self.focus:
            case = self._focused_case()
            scene, maneuver, speed, assumed, emotion = self.cases[case]
            with_ego = not assumed
        else:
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
                "text": "<|im_start|>assistant\n" + text + "<|im_end|>", "case": case}

    def batch(self, n, pad_id):
        drills = [self.sample() for _ in range(n)]
        return (*data.pad_ids(drills, pad_id), drills)

    def record(self, drills, per_drill):
        """Feed the focus the drills' losses (per_drill: one value per drill, as loss() returns)."""
        if self.focus <= 0:
            return
        if self.first_loss is None:
            self.first_loss = sum(per_drill) / len(per_drill)
        for d, value in zip(drills, per_drill):
            if d["case"] is not None:
                old = self.case_loss[d["case"]]
                self.case_loss[d["case"]] = value if old is None else 0.5 * (old + value)


def loss(model, ids, attn, labels):
    """Cross-entropy of the drills' decision tokens: the thinker's decoder and LM head over text alone
    (text-only positions: the same index on the three rope axes, as transformers' get_rope_index gives).
    Returns (the mean over all decision tokens, each drill's mean as a list of floats)."""
    inner = model.model
    B, T = ids.shape
    pos = torch.arange(T).view(1, 1, T).expand(3, B, T)
    out = inner.language_model(inputs_embeds=inner.get_input_embeddings()(ids), position_ids=pos,
                               attention_mask=attn, use_cache=False, return_dict=True)
    logits = model.lm_head(out.last_hidden_state)
    target = labels[:, 1:]
    each = torch.nn.functional.cross_entropy(logits[:, :-1].reshape(-1, logits.shape[-1]).float(),
                                             target.reshape(-1), ignore_index=IGNORE, reduction="none").view(B, -1)
    counted = (target != IGNORE).float()
    summed = (each * counted).sum(1)
    return summed.sum() / counted.sum(), (summed / counted.sum(1).clamp(min=1)).tolist()

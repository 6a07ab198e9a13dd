"""Held-out samples for the Rust tests, the README example and the hand-made "unseen" commands.

    python training/make_fixtures.py --model models/echovla-mini --data /work/mini-data4 \
        --fixtures tests/fixtures/mini --examples models/echovla-mini/examples --unseen-out training/runs/mini19/unseen

1. tests/fixtures/mini/: ≤ 12 samples of the *test* split (phrasings and voices never trained on), chosen
   by a fixed rule: for each role (a left turn triple — normal, urgent, hesitant of the same scene and
   command —, a right turn, a stop, a go-straight, a lane change to the left, a pull-over), the first test
   sample (in manifest order) with that ground truth whose greedy plan by the shipped model (transformers)
   has the right meta action and a parseable trajectory (if none of the first MAX_TRIES has, the first
   one, flagged model_meta_action_ok: false). The model's transformers output is stored beside the ground truth, so a Rust
   test can also compare text. samples.jsonl: token, image, audio, ego?, emotion, meta_action, command,
   trajectory (GT), arousal (acoustic), hf_text (the model's greedy answer under transformers), role.
2. models/echovla-mini/examples/: one camera frame + an urgent "turn left" WAV (a train-split voice, a new scene).
3. Five hand-made commands with phrasings and voices that occur nowhere in the data, run through the model;
   their plans go to UNSEEN_OUT/results.json.
"""

import argparse
import json
import os
import shutil
import sys

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

import torch  # noqa: E402
from transformers import Qwen2_5OmniProcessor, Qwen2_5OmniThinkerForConditionalGeneration  # noqa: E402

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, HERE)
import metrics  # noqa: E402
import synth  # noqa: E402
import train  # noqa: E402

UNSEEN = [
    # phrasing, maneuver, scene, ego speed, voice (none of these voices or phrasings is in the data)
    ("Take the next left, now!", "left", {"intersection_m": 10.0, "light": "green", "lead_m": None}, 8.0, "en-gb-x-gbclan"),
    ("Right turn here, please.", "right", {"intersection_m": 6.0, "light": "none", "lead_m": None}, 6.0, "en-gb-x-gbcwmd+f4"),
    ("Whoa, stop the car!", "stop", {"intersection_m": None, "light": "none", "lead_m": 30.0}, 10.0, "en-us+m6"),
    ("Could you move over to the left lane?", "lane_left", {"intersection_m": None, "light": "none", "lead_m": None}, 10.0, "en-gb-x-gbclan+f5"),
    ("Let's go a bit quicker.", "speed_up", {"intersection_m": None, "light": "none", "lead_m": None}, 6.0, "en-us+m6"),
]

MAX_TRIES = 6
ROLES = [
    ("left_turn", lambda r: r["meta_action"].startswith("turn left"), 3),
    ("right_turn", lambda r: r["meta_action"].startswith("turn right"), 1),
    ("stop", lambda r: r["command"] == "stop" and r["meta_action"].endswith("stop"), 1),
    ("straight", lambda r: r["meta_action"] == "go straight, keep speed", 1),
    ("lane_left", lambda r: r["meta_action"].startswith("change lanes to the left"), 1),
    ("pull_over", lambda r: r["meta_action"].startswith("pull over"), 1),
]


def plan_text(model, proc, root, row):
    item = train.preprocess(proc, root, [row], {})[0]
    return train.greedy(model, proc, item)


def copy_sample(row, root, out, role, text):
    for key in ("image", "audio"):
        # always copied: a file left from older data under the same name would not match the row
        # (val-00003/4's WAVs and val-00004.jpg had stayed from the data set of commit 6c0147d)
        shutil.copy(os.path.join(root, row[key]), os.path.join(out, os.path.basename(row[key])))
    keep = {k: row[k] for k in ("token", "emotion", "meta_action", "command", "trajectory", "arousal", "objects",
                                "phrasing", "voice", "scene", "planned_speed_mps") if k in row}
    if "ego" in row:
        keep["ego"] = row["ego"]
    keep.update({"image": os.path.basename(row["image"]), "audio": os.path.basename(row["audio"]), "role": role,
                 "hf_text": text})
    return keep


# Validation split (held out too, but training phrasings and voices): turns the shipped model gets right,
# so the Rust tests can check "a left turn ends left" on the model where the test-split turns fail.
ROLES_VAL = [
    ("left_turn_val", lambda r: r["meta_action"].startswith("turn left"), 1),
    ("right_turn_val", lambda r: r["meta_action"].startswith("turn right"), 1),
]


def fixtures(model, proc, root, out, split="test", roles=None, append=False):
    rows = train.read_jsonl(os.path.join(root, f"{split}.jsonl"))
    os.makedirs(out, exist_ok=True)
    if not append:  # the media of earlier fixtures go: samples.jsonl is rewritten and names only the new ones
        for name in os.listdir(out):
            if name.endswith((".wav", ".jpg")):
                os.remove(os.path.join(out, name))
    chosen = []
    for role, want, size in roles or ROLES:
        first = None
        tried = 0
        for i in range(0, len(rows), 3):
            triple = rows[i:i + 3]
            if not want(triple[0]):
                continue
            group = triple if size == 3 else triple[:1]
            texts = [plan_text(model, proc, root, r) for r in group]
            first = first or (group, texts)
            tried += 1
            # the model's answer names the ground truth's meta action and its trajectory parses (the Rust
            # tests require both of every fixture)
            ok = all(p["meta_action"] == r["meta_action"] and p["trajectory"]
                     for p, r in zip(map(metrics.parse, texts), group))
            if ok or tried == MAX_TRIES:
                break
        if first is None:
            print(role, "no test sample has this ground truth", flush=True)
            continue
        if not ok:  # none of the first MAX_TRIES (or of all candidates): keep the first, flagged
            group, texts = first
        chosen += [{**copy_sample(r, root, out, role, t), "model_meta_action_ok": ok} for r, t in zip(group, texts)]
        print(role, [r["token"] for r in group], "ok" if ok else "model wrong", flush=True)
    with open(os.path.join(out, "samples.jsonl"), "a" if append else "w") as f:
        for c in chosen:
            f.write(json.dumps(c) + "\n")
    return chosen


def unseen(model, proc, tmp_root, out):
    os.makedirs(os.path.join(tmp_root, "unseen", "images"), exist_ok=True)
    os.makedirs(os.path.join(tmp_root, "unseen", "audio"), exist_ok=True)
    os.makedirs(os.path.join(tmp_root, "unseen", "conversations"), exist_ok=True)
    results = []
    for k, (phrase, man, scene, speed, voice) in enumerate(UNSEEN):
        rows = synth.make_triple((tmp_root, "unseen", k, 1234, {
            "maneuver": man, "scene": scene, "phrasing": phrase, "voice": voice, "ego_speed": speed,
            "rate": 160, "pitch": 50}))
        for r in rows:
            text = plan_text(model, proc, tmp_root, r)
            p = metrics.parse(text)
            results.append({"token": r["token"], "phrasing": phrase, "voice": voice, "emotion": r["emotion"],
                            "expected_meta_action": r["meta_action"], "meta_action": p["meta_action"],
                            "expected_emotion": r["emotion"], "predicted_emotion": p["emotion"],
                            "gt_trajectory": r["trajectory"], "trajectory": p["trajectory"], "text": text,
                            "image": r["image"], "audio": r["audio"], "ego": r.get("ego")})
            print(phrase, r["emotion"], "->", p["meta_action"], p["emotion"], p["trajectory"] and p["trajectory"][-1],
                  flush=True)
    os.makedirs(out, exist_ok=True)
    with open(os.path.join(out, "results.json"), "w") as f:
        json.dump(results, f, indent=1)
    for r in results:  # keep the inputs beside the results (small), for the Rust side to replay
        for key in ("image", "audio"):
            dst = os.path.join(out, os.path.basename(r[key]))
            if not os.path.exists(dst):
                shutil.copy(os.path.join(tmp_root, r[key]), dst)
    return results


def example(tmp_root, out):
    """An urgent left turn at a green light, 8 m/s (a train voice, a scene drawn for this example)."""
    rows = synth.make_triple((tmp_root, "example", 0, 4321, {
        "maneuver": "left", "scene": {"intersection_m": 10.0, "light": "green", "lead_m": None},
        "phrasing": "Turn left at the intersection.", "voice": "en-us", "ego_speed": 8.0, "rate": 165, "pitch": 50}))
    os.makedirs(out, exist_ok=True)
    urgent = [r for r in rows if r["emotion"] == "urgent"][0]
    shutil.copy(os.path.join(tmp_root, urgent["image"]), os.path.join(out, "front_camera.jpg"))
    shutil.copy(os.path.join(tmp_root, urgent["audio"]), os.path.join(out, "turn_left_urgent.wav"))
    with open(os.path.join(out, "expected.json"), "w") as f:
        json.dump({"ego": urgent["ego"], "emotion": "urgent", "meta_action": urgent["meta_action"],
                   "trajectory": urgent["trajectory"], "target": urgent["target"]}, f, indent=1)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--model", required=True)
    ap.add_argument("--data", required=True)
    ap.add_argument("--fixtures", required=True)
    ap.add_argument("--examples", required=True)
    ap.add_argument("--unseen-out", required=True)
    ap.add_argument("--tmp", default="/tmp/echovla-mini-handmade")
    a = ap.parse_args()
    torch.set_num_threads(2)
    proc = Qwen2_5OmniProcessor.from_pretrained(a.model)
    model = Qwen2_5OmniThinkerForConditionalGeneration.from_pretrained(a.model).eval()
    for sub in ("example", "unseen"):
        for d in ("images", "audio", "conversations"):
            os.makedirs(os.path.join(a.tmp, sub, d), exist_ok=True)
    example(a.tmp, a.examples)
    fixtures(model, proc, a.data, a.fixtures)
    fixtures(model, proc, a.data, a.fixtures, "val", ROLES_VAL, append=True)
    unseen(model, proc, a.tmp, a.unseen_out)


if __name__ == "__main__":
    main()

"""EchoVLA-mini synthetic data: camera picture + spoken command (3 emotional variants) + CoT target.

    python training/synth.py --out /work/mini-data --n 4500 --seed 0 [--jobs 2] [--echovla target/release/echovla]

--n is the number of training samples; val and test get --n-val / --n-test (defaults n/25 and n/15).
Every sample set is a *triple*: one scene, command, voice and ego state spoken normal / urgent / hesitant
(urgent and hesitant by `echovla augment`, seeded), so N samples are N/3 triples.

Per sample: the picture (render.py), the WAV (espeak-ng → 16 kHz PCM16 by sox → `echovla augment`),
its acoustic arousal (`echovla arousal`), the base plan (world.plan), the emotion modulation
(`echovla modulate --no-noise`) and the canonical CoT text (shared/COT_FORMAT.md).

Writes DIR/{train,val,test}.jsonl — the `echovla eval --server URL --dataset` format (EVAL.md) plus extra
fields — and DIR/<split>/{images,audio,conversations}/. Test phrasings and voices never occur in train/val.
Deterministic: the same --seed gives the same files (each triple draws from its own seeded RNG).
"""

import argparse
import json
import os
import random
import subprocess
import sys
import tempfile
from multiprocessing import Pool

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import render  # noqa: E402
import world  # noqa: E402
from prompt import user_text  # noqa: E402

ECHOVLA = os.environ.get("ECHOVLA", os.path.join(os.path.dirname(__file__), "..", "target", "release", "echovla"))
EMOTIONS = ["normal", "urgent", "hesitant"]


def run(cmd, stdin=None):
    return subprocess.run(cmd, input=stdin, check=True, capture_output=True, text=True).stdout


def speak(text, voice, rate, pitch, out_wav):
    """espeak-ng, then sox to 16 kHz mono 16-bit (the rate the model's feature extractor wants)."""
    with tempfile.TemporaryDirectory() as tmp:
        raw = os.path.join(tmp, "raw.wav")
        run(["espeak-ng", "-v", voice, "-s", str(rate), "-p", str(pitch), "-w", raw, text])
        run(["sox", "-D", raw, "-r", "16000", "-c", "1", "-b", "16", out_wav, "pad", "0.15", "0.15"])


def augment(src, emotion, seed, out_wav):
    with tempfile.TemporaryDirectory() as tmp:
        f32 = os.path.join(tmp, "v.wav")
        run([ECHOVLA, "augment", "--audio", src, "--emotion", emotion, "--seed", str(seed), "--out", f32])
        run(["sox", "-D", f32, "-r", "16000", "-c", "1", "-b", "16", out_wav])


def arousal(wav):
    return json.loads(run([ECHOVLA, "arousal", "--audio", wav, "--json"]))["arousal"]


def modulate(points, emotion):
    if emotion == "normal":
        return points
    out = run([ECHOVLA, "modulate", "--emotion", emotion, "--no-noise"],
              stdin=json.dumps({"waypoints": [list(p) for p in points], "duration": world.HORIZON_S}))
    return [tuple(p) for p in json.loads(out)["waypoints"]]


def emotion_trajectory(points, constrained, emotion):
    """The target's six waypoints: world.plan's path stretched by the emotion's length factor, then the
    paper's modulation (rounded to the CoT's centimetres)."""
    f = world.EMOTION_LENGTH[emotion]
    if constrained:
        f = min(f, 1.0)  # a red light, a close lead vehicle or a stop: an urgent voice does not go farther
    return [(round(x, 2), round(y, 2)) for x, y in modulate(points(f), emotion)[1:]]


def draw_triple(split, index, seed, **overrides):
    """All random choices of one triple, from its own RNG; `overrides` replace drawn values afterwards
    (hand-made samples: maneuver, scene, phrasing, voice, rate, pitch, ego_speed)."""
    rng = random.Random(f"{seed}/{split}/{index}")
    maneuver = rng.choice(world.MANEUVERS)
    scene = world.sample_scene(rng, maneuver)
    test = split == "test"
    voices = world.TEST_VOICES if test else world.TRAIN_VOICES
    with_ego = rng.random() < 0.75
    # (the test split draws exactly as before the phrasing/voice pools of train grew: same seed, same test set)
    d = {
        "maneuver": maneuver, "scene": scene,
        "phrasing": rng.choice(world.TEST_PHRASINGS[maneuver]) if test else world.train_phrasing(rng, maneuver),
        "voice": rng.choice(voices),
        "rate": rng.choice(world.RATES if test else world.TRAIN_RATES),
        "pitch": rng.choice(world.PITCHES if test else world.TRAIN_PITCHES),
        "ego_speed": rng.choice(world.EGO_SPEEDS) if with_ego else None,
        "img_seed": rng.randrange(2**31), "aug_seed": rng.randrange(2**31),
    }
    d.update(overrides)
    return d


def make_triple(args):
    out, split, index, seed, overrides = args
    d = draw_triple(split, index, seed, **(overrides or {}))
    base = f"{split}-{index:05d}" if isinstance(index, int) else f"{split}-{index}"
    sdir = os.path.join(out, split)
    img_rel = f"{split}/images/{base}.jpg"
    render.save_jpeg(os.path.join(out, img_rel), render.render(d["scene"], np.random.default_rng(d["img_seed"])))
    normal_rel = f"{split}/audio/{base}-normal.wav"
    speak(d["phrasing"], d["voice"], d["rate"], d["pitch"], os.path.join(out, normal_rel))

    speed = d["ego_speed"] if d["ego_speed"] is not None else world.DEFAULT_SPEED
    ego = None
    if d["ego_speed"] is not None:
        ego = {"speed_mps": d["ego_speed"], "acceleration_mps2": 0.0, "yaw_rate_rps": 0.0}
    points, meta, constrained = world.plan(d["scene"], d["maneuver"], speed)
    rows = []
    for k, emo in enumerate(EMOTIONS):
        audio_rel = normal_rel if emo == "normal" else f"{split}/audio/{base}-{emo}.wav"
        if emo != "normal":
            augment(os.path.join(out, normal_rel), emo, d["aug_seed"] + k, os.path.join(out, audio_rel))
        a = arousal(os.path.join(out, audio_rel))
        traj = emotion_trajectory(points, constrained, emo)
        canonical = world.CANONICAL[d["maneuver"]]
        target = world.cot_text(world.scene_text(d["scene"], speed, ego is None), canonical, emo, a, meta, traj)
        token = f"{base}-{emo}"
        conv_rel = f"{split}/conversations/{token}.json"
        rows.append({
            "token": token, "image": img_rel, "audio": audio_rel,
            "trajectory": [[x, y] for x, y in traj], "objects": world.objects_per_waypoint(d["scene"]),
            **({"ego": ego} if ego else {}),
            "emotion": emo, "meta_action": meta, "arousal": round(a, 4), "command": canonical,
            "maneuver": d["maneuver"], "phrasing": d["phrasing"], "voice": d["voice"], "rate_wpm": d["rate"],
            "pitch": d["pitch"], "scene": d["scene"], "planned_speed_mps": speed, "conversation": conv_rel,
            "target": target,
        })
        conv = [
            {"role": "system", "content": [{"type": "text", "text": prompt_system()}]},
            {"role": "user", "content": [
                {"type": "image", "image": os.path.relpath(os.path.join(out, img_rel), os.path.join(sdir, "conversations"))},
                {"type": "audio", "audio": os.path.relpath(os.path.join(out, audio_rel), os.path.join(sdir, "conversations"))},
                {"type": "text", "text": user_text(ego)},
            ]},
        ]
        with open(os.path.join(out, conv_rel), "w") as fh:
            json.dump(conv, fh, indent=1)
    return rows


_SYSTEM = None


def prompt_system():
    global _SYSTEM
    if _SYSTEM is None:
        from prompt import system_text
        _SYSTEM = system_text()
    return _SYSTEM


def write_split(out, split, n_triples, seed, jobs):
    for sub in ("images", "audio", "conversations"):
        os.makedirs(os.path.join(out, split, sub), exist_ok=True)
    tasks = [(out, split, i, seed, None) for i in range(n_triples)]
    with Pool(jobs) as pool:
        results = pool.map(make_triple, tasks, chunksize=4)
    with open(os.path.join(out, f"{split}.jsonl"), "w") as fh:
        for rows in results:
            for r in rows:
                fh.write(json.dumps(r) + "\n")
    return sum(len(r) for r in results)


def retarget(manifest):
    """Prepends `world.scene_text` to each row's target unless it has one (rows keep every other field)."""
    with open(manifest) as fh:
        rows = [json.loads(line) for line in fh if line.strip()]
    changed = 0
    for r in rows:
        if not r["target"].startswith("Scene:"):
            line = world.scene_text(r["scene"], r["planned_speed_mps"], "ego" not in r)
            r["target"] = f"{line}\n{r['target']}"
            changed += 1
    with open(manifest + ".tmp", "w") as fh:
        for r in rows:
            fh.write(json.dumps(r) + "\n")
    os.replace(manifest + ".tmp", manifest)
    return changed


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", required=True)
    ap.add_argument("--n", type=int, help="training samples (a multiple of 3: triples)")
    ap.add_argument("--n-val", type=int)
    ap.add_argument("--n-test", type=int)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--jobs", type=int, default=2)
    ap.add_argument("--splits", default="train,val,test")
    ap.add_argument("--retarget", action="store_true",
                    help="only prepend the scene line to the targets of an existing --out (data made before the "
                         "CoT had one); the result equals a fresh run's")
    args = ap.parse_args()
    if args.retarget:
        for split in args.splits.split(","):
            print(f"{split}: {retarget(os.path.join(args.out, f'{split}.jsonl'))} targets rewritten", flush=True)
        return
    if args.n is None:
        ap.error("--n is required (except with --retarget)")
    sizes = {"train": args.n, "val": args.n_val or max(3, args.n // 25), "test": args.n_test or max(3, args.n // 15)}
    os.makedirs(args.out, exist_ok=True)
    for split in args.splits.split(","):
        n = write_split(args.out, split, sizes[split] // 3, args.seed, args.jobs)
        print(f"{split}: {n} samples", flush=True)


if __name__ == "__main__":
    main()

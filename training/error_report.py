"""Where a model's test answers go wrong: hearing, seeing or deciding (the model card's error analysis).

    python training/error_report.py --dataset /work/mini-data4/test.jsonl \
        --answers training/runs/mini17/test_server.json [--json OUT]

`--answers` is eval_server.py's output (its `outputs`: token and text per sample). Each answer is put in
one of four classes by whether the command named in "Audio analysis" is the one spoken (heard) and the
meta action is right; the scene line (targets since run mini17) is checked field by field against the
scene (`Scene: <view>; speed <v> m/s`), and L2 (uniad average, waypoints 2/4/6) is broken down by scene
kind and command. "every line right" are the answers whose scene, command, emotion and meta action are all
right: their L2 is what the decoder loses in writing the waypoints of a case it has read right (the
target of training/drills.py), and "exact" counts those whose waypoints are the ground truth's.
"""

import argparse
import collections
import json
import math
import os
import re
import sys

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import metrics  # noqa: E402
import world  # noqa: E402

# the command the model names: world.cot_text's "The user asks to <canonical>, <delivery>."
HEARD = re.compile(r"asks to (.*?), (?:" + "|".join(map(re.escape, world.DELIVERY.values())) + r")\.")


def l2_avg(got, want):
    return sum(math.dist(got[k], want[k]) for k in (1, 3, 5)) / 3


def mean(xs):
    return round(sum(xs) / len(xs), 3) if xs else None


def report(rows, texts):
    classes = collections.Counter()
    l2 = collections.defaultdict(list)
    scene_parts = collections.Counter()
    wrong_meta = []
    exact = 0
    for row, text in zip(rows, texts):
        p = metrics.parse(text)
        m = HEARD.search(text)
        heard = m is not None and m.group(1) == row["command"]
        meta_ok = p["meta_action"] == row["meta_action"]
        cls = ("heard" if heard else "misheard") + (", meta right" if meta_ok else ", meta wrong")
        classes[cls] += 1
        want_scene = metrics.parse(row["target"])["scene"]
        if want_scene and p["scene"]:
            view, _, speed = want_scene.partition(";")
            got_view, _, got_speed = p["scene"].partition(";")
            scene_parts["view right"] += view == got_view
            scene_parts["speed right"] += speed == got_speed
        scene_parts["answers"] += 1
        if p["trajectory"] is None:
            continue
        e = l2_avg(p["trajectory"], row["trajectory"])
        keys = ["all", cls, "scene: " + world.scene_view(row["scene"]), "command: " + row["maneuver"],
                "emotion: " + row["emotion"]]
        if heard and meta_ok and p["scene"] == want_scene and p["emotion"] == row["emotion"]:
            keys.append("every line right")
            exact += all(math.dist(g, w) < 0.005 for g, w in zip(p["trajectory"], row["trajectory"]))
        for key in keys:
            l2[key].append(e)
        if not meta_ok:
            wrong_meta.append({"token": row["token"], "scene": world.scene_view(row["scene"]),
                               "speed": row["planned_speed_mps"], "command": row["maneuver"],
                               "heard": heard, "want": row["meta_action"], "got": p["meta_action"],
                               "seen": p["scene"], "l2": round(e, 2)})
    return {"classes": dict(classes), "scene_line": dict(scene_parts),
            "every_line_right": {"answers": len(l2["every line right"]), "waypoints_exact": exact},
            "l2_avg_m": {k: {"n": len(v), "mean": mean(v), "median": round(sorted(v)[len(v) // 2], 3)}
                         for k, v in sorted(l2.items())},
            "wrong_meta_actions": wrong_meta}


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--dataset", required=True)
    ap.add_argument("--answers", required=True, help="eval_server.py's --out file")
    ap.add_argument("--json", help="write the full report here")
    a = ap.parse_args()
    with open(a.dataset) as f:
        by_token = {r["token"]: r for r in map(json.loads, f)}
    with open(a.answers) as f:
        outputs = json.load(f)["outputs"]
    missing = [o["token"] for o in outputs if o["token"] not in by_token]
    if missing:
        sys.exit(f"{a.answers}: {len(missing)} answers name samples that {a.dataset} does not have, "
                 f"e.g. {missing[0]}")
    rep = report([by_token[o["token"]] for o in outputs], [o["text"] for o in outputs])
    if a.json:
        with open(a.json, "w") as f:
            json.dump(rep, f, indent=1)
    print("classes:", rep["classes"])
    print("scene line:", rep["scene_line"])
    print("every line right:", rep["every_line_right"])
    for k, v in rep["l2_avg_m"].items():
        print(f"L2 {k:52s} n={v['n']:4d} mean {v['mean']:.2f} median {v['median']:.2f}")
    print(f"wrong meta actions ({len(rep['wrong_meta_actions'])}):")
    for w in rep["wrong_meta_actions"]:
        print(f"  {w['token']:22s} {w['command']:10s} {w['scene']:38s} {w['speed']:4.0f} m/s "
              f"heard={w['heard']!s:5s} want {w['want']!r} got {w['got']!r} saw {w['seen']!r}")


if __name__ == "__main__":
    main()

"""Parse the canonical CoT (shared/COT_FORMAT.md) and score plans against a manifest's ground truth.

L2 in the uniad convention (EVAL.md): the error at 1 s / 2 s / 3 s is that of waypoint 2 / 4 / 6; avg is
their mean. Accuracy of meta action, emotion and scene line: exact string match (after lower-casing and trimming).
"""

import math
import re

NUM = r"([+-]?\d+(?:\.\d+)?)"


def parse(text):
    out = {"scene": None, "emotion": None, "arousal": None, "meta_action": None, "trajectory": None}
    m = re.search(r"^Scene:\s*(.+)$", text, re.M | re.I)
    out["scene"] = m.group(1).strip().lower() if m else None
    m = re.search(r"^Emotion:\s*(.+)$", text, re.M | re.I)
    out["emotion"] = m.group(1).strip().lower() if m else None
    m = re.search(r"^Arousal:\s*" + NUM, text, re.M | re.I)
    out["arousal"] = float(m.group(1)) if m else None
    m = re.search(r"^Meta action:\s*(.+)$", text, re.M | re.I)
    out["meta_action"] = m.group(1).strip().lower() if m else None
    m = re.search(r"^Trajectory:\s*\[(.*)\]", text, re.M | re.I)
    if m:
        pts = re.findall(r"\(\s*" + NUM + r"\s*,\s*" + NUM + r"\s*\)", m.group(1))
        if len(pts) == 6:
            out["trajectory"] = [(float(x), float(y)) for x, y in pts]
    return out


def _pearson(a, b):
    if len(a) < 3:
        return None
    ma, mb = sum(a) / len(a), sum(b) / len(b)
    va = sum((x - ma) ** 2 for x in a)
    vb = sum((y - mb) ** 2 for y in b)
    if va == 0 or vb == 0:
        return None
    return sum((x - ma) * (y - mb) for x, y in zip(a, b)) / math.sqrt(va * vb)


def score(rows, texts):
    """rows: manifest rows; texts: the model's outputs in the same order. Overall and per emotion."""
    groups = {"all": list(range(len(rows)))}
    for emo in ("normal", "urgent", "hesitant"):
        groups[emo] = [i for i, r in enumerate(rows) if r["emotion"] == emo]
    parsed = [parse(t) for t in texts]
    truth = [parse(r.get("target", "")) for r in rows]
    report = {}
    for name, idx in groups.items():
        if not idx:
            continue
        ok = [i for i in idx if parsed[i]["trajectory"] is not None]
        l2 = {}
        for h, k in (("1s", 1), ("2s", 3), ("3s", 5)):
            errs = [math.dist(parsed[i]["trajectory"][k], rows[i]["trajectory"][k]) for i in ok]
            l2[h] = round(sum(errs) / len(errs), 4) if errs else None
        l2["avg"] = round(sum(l2[h] for h in ("1s", "2s", "3s")) / 3, 4) if ok else None
        ar = [(parsed[i]["arousal"], rows[i]["arousal"]) for i in idx if parsed[i]["arousal"] is not None]
        report[name] = {
            "samples": len(idx),
            "parseable": round(len(ok) / len(idx), 4),
            "meta_action_accuracy": round(sum(parsed[i]["meta_action"] == rows[i]["meta_action"] for i in idx) / len(idx), 4),
            "emotion_accuracy": round(sum(parsed[i]["emotion"] == rows[i]["emotion"] for i in idx) / len(idx), 4),
            # the scene line (targets made since run mini17 have one): what the model saw and assumed
            **({"scene_accuracy": round(sum(parsed[i]["scene"] == truth[i]["scene"] for i in idx) / len(idx), 4)}
               if all(truth[i]["scene"] for i in idx) else {}),
            "l2_uniad_m": l2,
            "arousal_mae": round(sum(abs(a - b) for a, b in ar) / len(ar), 4) if ar else None,
            "arousal_pearson": (round(p, 4) if (p := _pearson([a for a, _ in ar], [b for _, b in ar])) is not None else None),
        }
    return report

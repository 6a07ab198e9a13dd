"""Score a running echovla server on a split, through POST /v1/plan (the real serving path).

    target/release/echovla serve --model models/echovla-mini --port 8093 &
    python training/eval_server.py --server http://127.0.0.1:8093 --dataset /work/mini-data/test.jsonl \
        --out training/runs/main/test_server.json

Each sample is sent as JSON (base64 image and audio, the manifest's `ego` when present, greedy,
max_new_tokens 200; --constrain-cot / --no-constrain-cot set options.constrain_cot, else the server's
default for the model holds); the answer text is scored by metrics.py (meta action, emotion, L2 uniad
by emotion, arousal vs the acoustic arousal).
`echovla eval --server` gives the same L2 plus collisions.
"""

import argparse
import base64
import json
import os
import sys
import time
import urllib.request
from concurrent.futures import ThreadPoolExecutor

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import metrics  # noqa: E402


def b64(path):
    with open(path, "rb") as f:
        return base64.b64encode(f.read()).decode()


def ask(server, root, row, constrain_cot=None):
    body = {"image": b64(os.path.join(root, row["image"])), "audio": b64(os.path.join(root, row["audio"])),
            "options": {"max_new_tokens": 200, "seed": 0}}
    if constrain_cot is not None:  # else the model's default (on for the bundled models)
        body["options"]["constrain_cot"] = constrain_cot
    if "ego" in row:
        body["ego"] = row["ego"]
    req = urllib.request.Request(server.rstrip("/") + "/v1/plan", data=json.dumps(body).encode(),
                                 headers={"Content-Type": "application/json"})
    with urllib.request.urlopen(req, timeout=300) as r:
        return json.loads(r.read())


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--server", required=True)
    ap.add_argument("--dataset", required=True)
    ap.add_argument("--out", required=True)
    ap.add_argument("--n", type=int, default=0)
    ap.add_argument("--concurrency", type=int, default=2)
    ap.add_argument("--constrain-cot", action=argparse.BooleanOptionalAction, default=None,
                    help="options.constrain_cot: decode within the canonical CoT grammar or not "
                         "(docs/server.md; absent: the server's default for the model)")
    a = ap.parse_args()
    root = os.path.dirname(os.path.abspath(a.dataset))
    with open(a.dataset) as f:
        rows = [json.loads(line) for line in f]
    if a.n:
        rows = rows[: a.n]
    t = time.time()
    with ThreadPoolExecutor(a.concurrency) as ex:
        answers = list(ex.map(lambda r: ask(a.server, root, r, a.constrain_cot), rows))
    texts = [ans["text"] for ans in answers]
    report = metrics.score(rows, texts)
    server_parse_errors = sum(1 for ans in answers if ans["plan"].get("error"))
    out = {"dataset": a.dataset, "constrain_cot": a.constrain_cot, "samples": len(rows),
           "seconds": round(time.time() - t, 1),
           "server_parse_errors": server_parse_errors, "report": report,
           "outputs": [{"token": r["token"], "text": x} for r, x in zip(rows, texts)]}
    with open(a.out, "w") as f:
        json.dump(out, f, indent=1)
    print(json.dumps({k: v for k, v in out.items() if k != "outputs"}, indent=1))


if __name__ == "__main__":
    main()

"""Driving sessions over /v1/stream through the proxy, for run-local.sh.

For each car: connect with ?car=<id>, send a camera frame, stream a spoken command (WAV, 100 ms per
message), wait for the plan; then reconnect as the same car and do it again. Prints one JSON line
per session (car, session_id, tokens, waypoints, latency) and exits non-zero if a session did not
end in a plan with six waypoints. Every wait is bounded (--timeout-s per message).

Needs `websockets` (run-local.sh installs the pinned version into a virtual environment).
"""

import argparse
import asyncio
import json
import sys
import time

import websockets


async def recv_json(ws, timeout_s):
    while True:
        message = await asyncio.wait_for(ws.recv(), timeout_s)
        if isinstance(message, str):
            return json.loads(message)


async def one_session(url, car, jpeg, wav, timeout_s):
    started = time.monotonic()
    async with websockets.connect(f"{url}?car={car}", max_size=None, open_timeout=timeout_s) as ws:
        session = await recv_json(ws, timeout_s)
        if session.get("type") != "session":
            raise RuntimeError(f"first message is not a session: {session}")
        await ws.send(json.dumps({"type": "frame", "timestamp": 0.0}))
        await ws.send(jpeg)
        await ws.send(json.dumps({"type": "command_start", "id": "c1", "audio_format": "wav",
                                  "options": {"max_new_tokens": 512}}))
        for i in range(0, len(wav), 3200):
            await ws.send(wav[i:i + 3200])
        await ws.send(json.dumps({"type": "command_end", "id": "c1"}))
        tokens = 0
        for _ in range(10_000):
            event = await recv_json(ws, timeout_s)
            kind = event.get("type")
            if kind == "token":
                tokens += 1
            elif kind == "plan":
                waypoints = event["plan"].get("waypoints") or []
                if len(waypoints) != 6:
                    raise RuntimeError(f"{car}: a plan with {len(waypoints)} waypoints: {event['plan']}")
                return {"car": car, "session_id": session["session_id"], "tokens": tokens,
                        "waypoints": len(waypoints),
                        "command_end_to_plan_ms": round(event["latency"]["command_end_to_plan_ms"], 1),
                        "wall_ms": round((time.monotonic() - started) * 1e3, 1)}
            elif kind in ("error", "cancelled"):
                raise RuntimeError(f"{car}: {event}")
        raise RuntimeError(f"{car}: no plan after 10000 events")


async def main():
    parser = argparse.ArgumentParser()
    parser.add_argument("--url", required=True, help="ws://HOST:PORT/v1/stream")
    parser.add_argument("--cars", type=int, default=6)
    parser.add_argument("--sessions-per-car", type=int, default=2)
    parser.add_argument("--image", required=True)
    parser.add_argument("--audio", required=True)
    parser.add_argument("--timeout-s", type=float, default=30.0)
    args = parser.parse_args()
    with open(args.image, "rb") as f:
        jpeg = f.read()
    with open(args.audio, "rb") as f:
        wav = f.read()
    failures = 0
    for round_ in range(args.sessions_per_car):
        for k in range(args.cars):
            car = f"car-{k + 1}"
            try:
                print(json.dumps({"round": round_ + 1, **await one_session(
                    args.url, car, jpeg, wav, args.timeout_s)}), flush=True)
            except Exception as e:  # a failed session is reported and counted, the rest go on
                failures += 1
                print(json.dumps({"round": round_ + 1, "car": car, "error": repr(e)}), flush=True)
    sys.exit(1 if failures else 0)


if __name__ == "__main__":
    asyncio.run(main())

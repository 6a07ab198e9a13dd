"""The exact driving prompt echovla builds for POST /v1/plan (checked id for id by check_prompt.py).

System: models/prompts/driving_system.txt without its trailing newline (pipeline/plan.rs).
User turn, in echovla's default part order: image, audio, text; the text is
models/prompts/driving_user.jinja rendered with the default instruction (driving_user.txt, trailing
newline trimmed) and the ego state, if any (pipeline/driving_prompt.rs). Only the fields this world
uses are rendered here (no past trajectory, no navigation).
"""

import os

ROOT = os.path.join(os.path.dirname(os.path.abspath(__file__)), "..")
PROMPTS = os.path.join(ROOT, "models", "prompts")


def _read(name):
    with open(os.path.join(PROMPTS, name), encoding="utf-8") as f:
        return f.read().rstrip()


def _fixed(v, decimals, signed):
    # as src/prompt/text_template.rs::fixed: no "-0.00", an explicit "+" when signed
    text = f"{v:.{decimals}f}"
    if text.startswith("-") and set(text[1:]) <= set("0."):
        text = text[1:]
    if signed and not text.startswith("-"):
        text = "+" + text
    return text


def system_text():
    return _read("driving_system.txt")


def user_text(ego=None):
    instruction = _read("driving_user.txt")
    if ego is None:
        return instruction
    assert not ego.get("past_trajectory") and not ego.get("navigation"), "not rendered here"
    return (f"Ego state: speed {_fixed(ego['speed_mps'], 2, False)} m/s, acceleration "
            f"{_fixed(ego['acceleration_mps2'], 2, True)} m/s², yaw rate {_fixed(ego['yaw_rate_rps'], 3, True)} rad/s.\n"
            f"{instruction}")


def conversation(image, audio, ego=None):
    """The messages for the Omni processor's apply_chat_template (image/audio: paths or arrays)."""
    return [
        {"role": "system", "content": [{"type": "text", "text": system_text()}]},
        {"role": "user", "content": [
            {"type": "image", "image": image},
            {"type": "audio", "audio": audio},
            {"type": "text", "text": user_text(ego)},
        ]},
    ]

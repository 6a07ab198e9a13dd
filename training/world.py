"""The synthetic driving world of EchoVLA-mini: scenes, commands, voices and the rule-based planner.

Everything here is deterministic given a `random.Random`. Units: metres, seconds, m/s; ego frame at
the camera frame, x forward, y left (COT_FORMAT.md).

The world, kept small on purpose (a 2-core CPU trains on it in under an hour):
- a straight three-lane road (lane width 3.5 m, the ego car in the middle lane, a shoulder on the right);
- either an open road, possibly with a lead vehicle in the ego lane at 12, 20 or 30 m (rear bumper),
  driving at LEAD_SPEED; or an intersection whose stop line is 6, 10 or 14 m ahead, with a traffic
  light (none, green or red) hanging over it. Never both (a lead vehicle and an intersection);
- the ego speed is one of EGO_SPEEDS; a request without an ego state is planned at DEFAULT_SPEED.
"""

import math

import numpy as np

LANE_W = 3.5
LEAD_SPEED = 6.0            # every lead vehicle in this world drives at 6 m/s
LEAD_DISTANCES = [12.0, 20.0, 30.0]
LEAD_LEN, LEAD_WID = 4.5, 1.9
INTERSECTION_DISTANCES = [6.0, 10.0, 14.0]
LIGHTS = ["none", "green", "red"]  # an intersection's overhead light (an open road has none)
EGO_SPEEDS = [4.0, 6.0, 8.0, 10.0, 12.0]
DEFAULT_SPEED = 8.0         # the speed a request without an ego state is planned at
TURN_SPEED = 5.0
TURN_RADIUS = {"left": 11.0, "right": 7.0}
HORIZON_S = 3.0
TIMES = [0.5 * i for i in range(1, 7)]

# Emotion → path-length factor before the paper's speed-profile modulation (see plan()).
EMOTION_LENGTH = {"normal": 1.0, "urgent": 1.25, "hesitant": 0.75}

MANEUVERS = ["straight", "left", "right", "lane_left", "lane_right", "stop", "pull_over", "speed_up",
             "slow_down", "follow"]

# The canonical command named in "Audio analysis: The user asks to <canonical>, <delivery>."
CANONICAL = {
    "straight": "go straight", "left": "turn left", "right": "turn right",
    "lane_left": "change lanes to the left", "lane_right": "change lanes to the right", "stop": "stop",
    "pull_over": "pull over", "speed_up": "speed up", "slow_down": "slow down", "follow": "follow the car ahead",
}
DELIVERY = {"normal": "at a calm, normal pace", "urgent": "fast and loud", "hesitant": "slowly and quietly"}

# Phrasings. TEST_PHRASINGS (two per command) occur only in the test split, and never verbatim in train/val.
# TRAIN_PHRASINGS (17 per command: the first four are the original ones) are sentences over the same small
# closed vocabulary (halt / brake / stop, quicker / faster / hurry, junction / crossing / intersection,
# shoulder, tail / follow / stick behind, lane on the left, ...): the test phrasings are *new sentences*,
# not new words — several of their words and fragments ("halt", "shoulder", "quicker", "foot down",
# "brake a little") occur in training phrasings.
TRAIN_PHRASINGS = {
    "straight": ["Go straight.", "Keep going straight ahead.", "Just continue straight.", "Drive straight on.",
                 "Straight ahead, please.", "Continue straight on.", "Keep straight.", "Go straight on through.",
                 "Head straight on.", "Keep driving straight.", "Stay straight on this road.", "Keep going forward.",
                 "Go straight ahead.", "Continue on this road.", "Carry straight on.", "Stay on the road ahead.",
                 "Just keep going straight, please."],
    "left": ["Turn left.", "Turn left at the intersection.", "Make a left turn here.", "Go left at the crossing.",
             "Turn left at the junction.", "Take a left here.", "Left turn at the crossing.", "Please turn left.",
             "Turn left up here.", "Hang a left.", "Go left up here.", "Make a left at the junction.",
             "Turn to the left at the intersection.", "Turn left at the next crossing.",
             "Go left at the junction, please.", "Left at the intersection.", "Make a left turn at the crossing."],
    "right": ["Turn right.", "Turn right at the intersection.", "Make a right turn here.", "Go right at the crossing.",
              "Turn right at the junction.", "Take a right here.", "Right turn at the crossing.", "Please turn right.",
              "Turn right up here.", "Hang a right.", "Go right up here.", "Make a right at the junction.",
              "Turn to the right at the intersection.", "Turn right at the next crossing.",
              "Go right at the junction, please.", "Right at the intersection.", "Make a right turn at the crossing."],
    "lane_left": ["Change lanes to the left.", "Move into the left lane.", "Switch to the left lane.",
                  "Get over to the left lane.", "Change to the left lane.", "Move one lane over to the left.",
                  "Shift into the left lane.", "Merge left.", "Merge into the left lane.", "Take the lane on the left.",
                  "Switch lanes to the left, please.", "Go into the lane on the left.",
                  "Change into the left lane, please.", "Shift over to the left lane.", "Move one lane left.",
                  "Lane change to the left.", "Use the lane on the left."],
    "lane_right": ["Change lanes to the right.", "Move into the right lane.", "Switch to the right lane.",
                   "Get over to the right lane.", "Change to the right lane.", "Move one lane over to the right.",
                   "Shift into the right lane.", "Merge right.", "Merge into the right lane.",
                   "Take the lane on the right.", "Switch lanes to the right, please.", "Go into the lane on the right.",
                   "Change into the right lane, please.", "Shift over to the right lane.", "Move one lane right.",
                   "Lane change to the right.", "Use the lane on the right."],
    "stop": ["Stop the car.", "Stop now.", "Please stop.", "Bring the car to a stop.",
             "Halt.", "Halt the car.", "Halt now, please.", "Stop right now.", "Stop here.", "Brake to a stop.",
             "Come to a stop.", "Stop the car right here.", "Full stop, please.", "Halt here.", "Stop, stop, stop.",
             "Brake hard and stop.", "Stop the car here, please."],
    "pull_over": ["Pull over.", "Pull over to the side.", "Pull over on the right.", "Park at the side of the road.",
                  "Pull over onto the shoulder.", "Pull in on the shoulder.", "Park on the shoulder.",
                  "Pull in at the side.", "Pull over here, please.", "Stop on the shoulder.",
                  "Pull in to the side of the road.", "Move onto the shoulder and park.",
                  "Pull over to the shoulder, please.", "Park the car on the right side.", "Pull off onto the shoulder.",
                  "Get onto the shoulder.", "Find a spot at the side of the road."],
    "speed_up": ["Speed up.", "Go faster.", "Accelerate, please.", "Pick up the pace.",
                 "Go quicker.", "Faster, please.", "Drive faster.", "Hurry up.", "Step on the gas.",
                 "Put your foot down.", "Speed it up.", "Get a move on.", "Drive quicker, please.",
                 "Hurry, go faster.", "Give it some gas.", "Accelerate now.", "Go a little faster."],
    "slow_down": ["Slow down.", "Go slower.", "Reduce your speed.", "Ease off the gas.",
                  "Slow down a little.", "Brake a bit.", "Take it slow.", "Not so quick, please.",
                  "Drive slower, please.", "Ease off a bit.", "Easy, slow down.", "Lower your speed.",
                  "Go a little slower.", "Brake gently.", "Less speed, please.", "Slow it down a bit.",
                  "Too fast, slow down."],
    "follow": ["Follow the car ahead.", "Follow that car.", "Stay behind the car in front.",
               "Keep following the vehicle ahead.", "Follow the vehicle in front.", "Tail that car.",
               "Tail the vehicle ahead.", "Stick behind that car.", "Stay behind the vehicle ahead.",
               "Follow the car in front, please.", "Keep behind the car ahead.", "Stick with the car ahead.",
               "Follow behind that vehicle.", "Keep following that car.", "Trail the car ahead.",
               "Stay with the car in front.", "Follow it."],
}
TEST_PHRASINGS = {
    "straight": ["Carry on straight ahead, please.", "Stay on this road and go straight."],
    "left": ["Hang a left at the junction.", "Please turn to the left up here."],
    "right": ["Hang a right at the junction.", "Please turn to the right up here."],
    "lane_left": ["Shift one lane to the left, please.", "Merge into the lane on the left."],
    "lane_right": ["Shift one lane to the right, please.", "Merge into the lane on the right."],
    "stop": ["Halt right here.", "Come to a full stop."],
    "pull_over": ["Find a spot on the shoulder and pull in.", "Pull onto the shoulder, please."],
    "speed_up": ["Step on it.", "Put your foot down and go quicker."],
    "slow_down": ["Take it easy and brake a little.", "Not so fast, slow it down."],
    "follow": ["Tail the car in front of us.", "Stick behind the vehicle in front."],
}
PHRASINGS = {m: TRAIN_PHRASINGS[m] + TEST_PHRASINGS[m] for m in TRAIN_PHRASINGS}

# Compound and padded phrasings (train/val only, drawn by train_phrasing): people say two phrasings of one
# command in a row ("Slow down, brake gently.") or wrap one in fillers ("Okay, turn left now."). Without
# them the decoder learned 17 fixed sentences per command and misread new combinations of known words.
# The fillers carry no command word ("right" and "quick" would), and a drawn sentence that reads as a test
# phrasing or one of make_fixtures.UNSEEN is drawn again.
FILLER_PREFIXES = ["Okay, ", "Alright, ", "Hey, ", "Now, ", "So, ", "Well, ", "Listen, "]
FILLER_SUFFIXES = [", please", " now", ", now", " right now", " for me", ", okay", ", thanks", " then"]
JOINERS = [", ", " and ", ", then ", ". "]
HELD_OUT_SENTENCES = ["Take the next left, now!", "Right turn here, please.", "Whoa, stop the car!",
                      "Could you move over to the left lane?", "Let's go a bit quicker."]


def _normalized(text):
    return " ".join("".join(c if c.isalpha() or c == "'" else " " for c in text.lower()).split())


_HELD_OUT = {_normalized(t) for ts in TEST_PHRASINGS.values() for t in ts} | {_normalized(t) for t in HELD_OUT_SENTENCES}


def train_phrasing(rng, maneuver):
    """A training sentence for `maneuver`: one of its TRAIN_PHRASINGS (40 %), two of them joined (35 %),
    or one with a filler before and/or after it (25 %)."""
    cores = TRAIN_PHRASINGS[maneuver]
    while True:
        u = rng.random()
        if u < 0.40:
            text = rng.choice(cores)
        elif u < 0.75:
            a, b = rng.sample(cores, 2)
            text = a.rstrip(".!?") + rng.choice(JOINERS) + (b if b.startswith("I ") else b[0].lower() + b[1:])
            text = text.replace(". " + b[0].lower(), ". " + b[0].upper())
        else:
            core = rng.choice(cores)
            pre = rng.choice(FILLER_PREFIXES) if rng.random() < 0.6 else ""
            suf = rng.choice(FILLER_SUFFIXES) if (not pre or rng.random() < 0.4) else ""
            body = core.rstrip(".!?")
            if suf == ", please" and body.endswith("please"):
                suf = " now"
            text = pre + (body[0].lower() + body[1:] if pre else body) + suf + core[len(body):]
        if _normalized(text) not in _HELD_OUT:
            return text

# espeak-ng voices (language + variant). The test voices, and the languages and variants they use
# (en-029, en-us-nyc, en-gb-x-rp; +f4, +m5, +Annie), never appear in train/val; neither do the languages and
# variants of make_fixtures.UNSEEN (en-gb-x-gbclan, en-gb-x-gbcwmd; +m6, +f5).
TRAIN_LANGUAGES = ["en-us", "en-gb", "en-gb-scotland"]
TRAIN_VARIANTS = ["", "f1", "f2", "f3", "m1", "m2", "m3", "m4", "m7", "m8", "Andy", "Alex", "Alicia", "Andrea",
                  "adam", "belinda", "benjamin", "caleb", "david", "ed", "edward", "Gene", "iven", "john", "Lee",
                  "linda", "max", "Michael", "Mike", "paul", "quincy", "rob", "robert", "steph", "zac", "anika",
                  "klatt", "klatt3", "grandma", "grandpa", "aunty", "Jacky", "Mario", "norbert", "travis", "victor"]
TRAIN_VOICES = [lang + (f"+{v}" if v else "") for lang in TRAIN_LANGUAGES for v in TRAIN_VARIANTS]
TEST_VOICES = ["en-029", "en-us+f4", "en-gb-x-rp+m5", "en-us-nyc+Annie"]
RATES = [145, 155, 165, 175]        # words per minute (test split)
PITCHES = [35, 45, 55, 65]          # espeak-ng 0..99 (test split)
TRAIN_RATES = list(range(130, 196, 5))
TRAIN_PITCHES = list(range(25, 80, 5))


def sample_scene(rng, maneuver):
    """Scene facts. Turns get an intersection more often, follow commands a lead vehicle more often."""
    p_inter = {"left": 0.8, "right": 0.8, "follow": 0.2}.get(maneuver, 0.45)
    if rng.random() < p_inter:
        return {"intersection_m": rng.choice(INTERSECTION_DISTANCES),
                "light": rng.choice(LIGHTS), "lead_m": None}
    p_lead = 0.85 if maneuver == "follow" else 0.5
    lead = rng.choice(LEAD_DISTANCES) if rng.random() < p_lead else None
    return {"intersection_m": None, "light": "none", "lead_m": lead}


def all_scenes():
    """Every scene sample_scene draws: an intersection (distance × light) or an open road (a lead car at a
    distance, or none)."""
    inter = [{"intersection_m": d, "light": light, "lead_m": None} for d in INTERSECTION_DISTANCES for light in LIGHTS]
    road = [{"intersection_m": None, "light": "none", "lead_m": lead} for lead in [None] + LEAD_DISTANCES]
    return inter + road


# ---------------------------------------------------------------- planner

def _longitudinal(v0, v_target, obstacle, duration, dt=0.01, a_max=2.0, b_comf=3.0):
    """Speed-tracking controller with IDM's interaction term (Treiber's IDM: s* = s0 + vT + vΔv/2√(ab)).
    `obstacle(t) -> (distance_to_rear_m, speed)` or None. Returns (times, s, v, constrained)."""
    ts, ss, vs = [0.0], [0.0], [v0]
    s, v, t = 0.0, v0, 0.0
    constrained = False
    while t < duration - 1e-9:
        a_free = max(-b_comf, min(a_max, 1.0 * (v_target - v)))
        a_int = 0.0
        ob = obstacle(t, s) if obstacle else None
        if ob is not None:
            gap, v_ob = ob
            gap = max(gap, 0.1)
            s0, headway = 2.0, 1.2
            s_star = s0 + v * headway + v * (v - v_ob) / (2 * math.sqrt(a_max * b_comf))
            a_int = -a_max * (max(s_star, 0.0) / gap) ** 2
            if a_int < -0.3:
                constrained = True
        a = max(-6.0, min(a_max, a_free + a_int))
        v_new = max(0.0, v + a * dt)
        s += 0.5 * (v + v_new) * dt
        v = v_new
        t += dt
        ts.append(t)
        ss.append(s)
        vs.append(v)
    return np.array(ts), np.array(ss), np.array(vs), constrained


def _smoothstep(u):
    u = np.clip(u, 0.0, 1.0)
    return u * u * (3 - 2 * u)


def _turn_path(s, entry, side):
    """Point at arc length s: straight to `entry`, then a circular arc of TURN_RADIUS[side], then straight."""
    r = TURN_RADIUS[side]
    sign = 1.0 if side == "left" else -1.0
    if s <= entry:
        return s, 0.0
    a = s - entry
    quarter = 0.5 * math.pi * r
    if a <= quarter:
        th = a / r
        return entry + r * math.sin(th), sign * r * (1 - math.cos(th))
    return entry + r, sign * (r + (a - quarter))


def plan(scene, maneuver, speed):
    """The base plan over a long enough horizon: (points_fn(f) -> 7 points at t=0..3 s for a path-length
    factor f, meta action, constrained). Decisions (documented in training/README.md):
    - a red light stops every maneuver at the stop line except change-lane and pull-over, which still stop
      before it; a turn is made only at an intersection (green or no light); a turn command on an open road
      keeps the lane and slows to TURN_SPEED (meta action "go straight, decelerate");
    - a lead vehicle closer than the IDM gap overrides the commanded speed (speed up included);
    - "follow the car ahead" with no car ahead keeps the speed.
    """
    inter, light, lead = scene["intersection_m"], scene["light"], scene["lead_m"]
    red = inter is not None and light == "red"
    lateral = "go straight"
    v_target = speed
    stop_hard = False
    if maneuver == "speed_up":
        v_target = speed + 4.0
    elif maneuver == "slow_down":
        v_target = max(speed - 4.0, 2.0)
    elif maneuver in ("stop",):
        v_target, stop_hard = 0.0, True
    elif maneuver == "pull_over":
        v_target, lateral = 0.0, "pull over"
    elif maneuver in ("left", "right"):
        v_target = min(speed, TURN_SPEED)
    elif maneuver == "follow":
        v_target = speed
    elif maneuver == "lane_left":
        lateral = "change lanes to the left"
    elif maneuver == "lane_right":
        lateral = "change lanes to the right"

    turning = maneuver in ("left", "right") and inter is not None and not red

    def obstacle(t, s):
        if red:
            return inter - s, 0.0
        if lead is not None and not turning:
            return lead + LEAD_SPEED * t - s, LEAD_SPEED
        return None

    long_h = 4.5
    if stop_hard:
        # constant braking to a standstill within 2.8 s, at least 3 m/s² (a stop command wins over all)
        ts = np.arange(0, long_h + 1e-9, 0.01)
        vs = np.maximum(speed - max(3.0, speed / 2.8) * ts, 0.0)
        ss = np.concatenate([[0.0], np.cumsum(0.5 * (vs[1:] + vs[:-1]) * 0.01)])
        constrained = True
    else:
        ts, ss, vs, constrained = _longitudinal(speed, v_target, obstacle, long_h)
        if maneuver == "pull_over":
            constrained = True

    def s_at(t):
        return float(np.interp(t, ts, ss))

    def xy(s, t):
        if turning:
            return _turn_path(s, inter, maneuver)
        if lateral == "change lanes to the left":
            return s, LANE_W * float(_smoothstep(t / 3.0))
        if lateral == "change lanes to the right":
            return s, -LANE_W * float(_smoothstep(t / 3.0))
        if lateral == "pull over":
            return s, -(LANE_W + 0.5) * float(_smoothstep(t / 2.5))
        return s, 0.0

    def points(f=1.0):
        # Path-length factor f: the same path, covered f times as far in 3 s (the time that point would be
        # reached at base speed sets lane-change progress).
        out = [(0.0, 0.0)]
        for t in TIMES:
            target = f * s_at(t)
            tt = float(np.interp(target, ss, ts)) if target <= ss[-1] else long_h
            out.append(xy(target, tt))
        return out

    # Meta action: the lateral part from what the car does within 3 s, the longitudinal from the speed.
    end_s = s_at(HORIZON_S)
    if turning and end_s > inter + 0.5:
        lateral = "turn left" if maneuver == "left" else "turn right"
    v_end = float(np.interp(HORIZON_S, ts, vs))
    if v_end < 0.3:
        longitudinal = "stop"
    elif v_end > speed + 0.5:
        longitudinal = "accelerate"
    elif v_end < speed - 0.5:
        longitudinal = "decelerate"
    else:
        longitudinal = "keep speed"
    return points, f"{lateral}, {longitudinal}", constrained


def objects_per_waypoint(scene):
    """The lead vehicle's box at each waypoint time (EVAL.md `objects`), or empty lists."""
    if scene["lead_m"] is None:
        return [[] for _ in TIMES]
    return [[{"x": round(scene["lead_m"] + LEAD_SPEED * t + LEAD_LEN / 2, 3), "y": 0.0, "length": LEAD_LEN,
              "width": LEAD_WID, "yaw": 0.0}] for t in TIMES]


def fmt_signed(v):
    s = f"{v:+.2f}"
    return "+0.00" if s == "-0.00" else s


LIGHT_TEXT = {"none": "no traffic light", "green": "green light", "red": "red light"}


def scene_view(scene):
    """What the camera shows, in words: `intersection 10 m ahead, red light`, `open road, vehicle 20 m
    ahead` or `open road, clear`."""
    if scene["intersection_m"] is not None:
        return f"intersection {scene['intersection_m']:.0f} m ahead, {LIGHT_TEXT[scene['light']]}"
    if scene["lead_m"] is not None:
        return f"open road, vehicle {scene['lead_m']:.0f} m ahead"
    return "open road, clear"


def scene_text(scene, speed, assumed):
    """The CoT's first line: what the camera shows and the speed the plan starts from (`assumed` when the
    request has no ego state). The planner's decisions are functions of these facts, so the model states
    them before it decides (perception first, as driving VLAs' CoTs do); the parser keeps the line as
    reasoning."""
    return f"Scene: {scene_view(scene)}; speed {speed:.0f} m/s{' (assumed)' if assumed else ''}."


def cot_text(scene_line, canonical, emotion, arousal, meta, traj):
    pts = ", ".join(f"({fmt_signed(x)}, {fmt_signed(y)})" for x, y in traj)
    return (f"{scene_line}\n"
            f"Audio analysis: The user asks to {canonical}, {DELIVERY[emotion]}.\n"
            f"Emotion: {emotion}\n"
            f"Arousal: {arousal:.2f}\n"
            f"Meta action: {meta}\n"
            f"Trajectory: [{pts}]")

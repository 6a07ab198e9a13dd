"""Front-camera picture of a synthetic scene (world.py): a pinhole camera 1.5 m above a flat road.

Projection: a ground point (X forward, Y left) lands at row = horizon + F·H/X, column = cx − F·Y/X.
Traffic lights and the lead vehicle are drawn a little larger than life so they survive the model's
small image budget (max_pixels in preprocessor_config.json).
"""

import numpy as np
from PIL import Image, ImageDraw

from world import LANE_W, LEAD_LEN, LEAD_WID

W, H = 448, 252
F = 300.0
CAM_H = 1.5


def _proj(x, y, horizon, cx):
    return cx - F * y / x, horizon + F * CAM_H / x


def render(scene, rng):
    """uint8 H×W×3 image of `scene`; rng varies colours, noise and a small camera jitter."""
    horizon = 100 + rng.uniform(-6, 6)
    cx = W / 2 + rng.uniform(-8, 8)
    sky_top = np.array([rng.uniform(90, 140), rng.uniform(140, 180), rng.uniform(210, 250)])
    grass = np.array([rng.uniform(70, 110), rng.uniform(110, 150), rng.uniform(50, 90)])
    asphalt = rng.uniform(80, 115)

    img = Image.new("RGB", (W, H))
    d = ImageDraw.Draw(img)
    for r in range(H):
        if r < horizon:
            c = sky_top + (r / horizon) * np.array([40, 30, -10])
        else:
            c = grass * (0.8 + 0.2 * (r - horizon) / (H - horizon))
        d.line([(0, r), (W, r)], fill=tuple(int(v) for v in np.clip(c, 0, 255)))

    road_left, road_right = 1.5 * LANE_W + 0.3, -(1.5 * LANE_W + 3.0)  # 3 lanes + a shoulder on the right
    far = 200.0
    near = 2.0

    def quad(x0, x1, y0, y1):
        pts = [_proj(x0, y0, horizon, cx), _proj(x1, y0, horizon, cx), _proj(x1, y1, horizon, cx),
               _proj(x0, y1, horizon, cx)]
        return [(float(a), float(b)) for a, b in pts]

    grey = (int(asphalt), int(asphalt), int(asphalt * 1.04))
    d.polygon(quad(near, far, road_left, road_right), fill=grey)
    inter = scene["intersection_m"]
    if inter is not None:
        # the cross road: 10 m wide, from the stop line on, out to the sides
        d.polygon(quad(inter, inter + 10.0, 60.0, -60.0), fill=grey)
        # stop line across the ego direction's lanes
        d.polygon(quad(inter, inter + 0.5, 0.5 * LANE_W * 3, -1.5 * LANE_W), fill=(240, 240, 235))
    # edge lines and dashed lane lines
    segs = [(near, far)] if inter is None else [(near, inter), (inter + 10.0, far)]
    for a, b in segs:
        for y in (road_left - 0.3, -1.5 * LANE_W):
            d.polygon(quad(a, b, y + 0.12, y - 0.12), fill=(235, 235, 225))
        for y in (0.5 * LANE_W, -0.5 * LANE_W):
            x = a + 1.0
            while x < b:
                d.polygon(quad(x, min(x + 3.0, b), y + 0.08, y - 0.08), fill=(235, 235, 225))
                x += 9.0
    if inter is not None and scene["light"] != "none":
        # an overhead signal above the far side of the intersection, drawn 2.5× life size
        x = inter + 11.0
        u, v = _proj(x, 0.0, horizon, cx)
        top = horizon - F * (5.5 - CAM_H) / x
        s = 2.5 * F / x
        w_, h_ = 0.5 * s, 1.3 * s
        d.line([(u - 4 * w_, top), (u + 4 * w_, top)], fill=(40, 40, 40), width=max(1, int(0.1 * s)))
        box = [u - w_ / 2, top, u + w_ / 2, top + h_]
        d.rectangle(box, fill=(25, 25, 25))
        for k, col in enumerate(["red", "amber", "green"]):
            cy = top + h_ * (k + 0.5) / 3
            on = (col == scene["light"])
            fill = {"red": (255, 40, 30), "amber": (70, 55, 20), "green": (40, 255, 90)}[col] if on else (55, 55, 55)
            if col == "amber":
                fill = (70, 55, 20)
            rr = 0.36 * w_
            d.ellipse([u - rr, cy - rr, u + rr, cy + rr], fill=fill)
    lead = scene["lead_m"]
    if lead is not None:
        x = lead
        l, b = _proj(x, LEAD_WID / 2, horizon, cx)
        r_, _ = _proj(x, -LEAD_WID / 2, horizon, cx)
        hgt = F * 1.5 / x
        body = tuple(int(v) for v in rng.uniform(30, 220, 3))
        d.rectangle([l, b - hgt, r_, b], fill=body)
        d.rectangle([l + 0.1 * (r_ - l), b - hgt * 0.95, r_ - 0.1 * (r_ - l), b - hgt * 0.55], fill=(30, 35, 45))
        lamp = max(1.0, 0.12 * (r_ - l))
        for px in (l + lamp, r_ - lamp):
            d.ellipse([px - lamp, b - 0.35 * hgt - lamp, px + lamp, b - 0.35 * hgt + lamp], fill=(200, 20, 20))
    arr = np.asarray(img).astype(np.float64)
    arr += rng.normal(0, 4, arr.shape) if hasattr(rng, "normal") else 0.0
    return np.clip(np.round(arr), 0, 255).astype(np.uint8)


def save_jpeg(path, arr):
    Image.fromarray(arr).save(path, format="JPEG", quality=90)

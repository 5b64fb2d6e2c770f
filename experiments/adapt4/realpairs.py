"""Five real Middlebury pairs (2001 Tsukuba, 2003 Cones and Teddy, 2005 Art, 2006 Aloe) for tuning the
adaptation defaults on real scenes. Motorcycle (Middlebury 2014) is not among them and stays the test pair.

The images are not in this repository: they come from public GitHub repositories that carry copies of the
Middlebury data (docs/ADAPT.md names them); set GHOSTSTEREO_REALTUNE to the folder they were copied to
(default /work/realtune). Ground truth is read only by the scorer.
"""

import os

import numpy as np
from PIL import Image

ROOT = os.environ.get("GHOSTSTEREO_REALTUNE", "/work/realtune")

# folder: (left, right, ground truth, the divisor that turns its grey values into px). 0 means unknown.
PAIRS = {
    "tsukuba": ("left.png", "right.png", "disp.png", 16.0),
    "cones": ("im2.png", "im6.png", "disp2.pgm", 4.0),
    "teddy": ("im2.png", "im6.png", "disp2.pgm", 4.0),
    "art": ("view1.png", "view5.png", "disp1.png", 1.0),
    "aloe": ("left.png", "right.png", "disp.png", None),  # half-size GT for the third-size views
}
ALOE_GT_DIVISOR = 2.0 * 1.5  # half-size values (2 x disparity at half size) brought to third size


def _rgb(path):
    return np.asarray(Image.open(path).convert("RGB"))


def load(name):
    lf, rf, gf, div = PAIRS[name]
    d = os.path.join(ROOT, name)
    left, right = _rgb(os.path.join(d, lf)), _rgb(os.path.join(d, rf))
    g = Image.open(os.path.join(d, gf))
    g = np.asarray(g.convert("L") if g.mode == "P" else g).astype(np.float32)
    if div is None:  # Aloe: resample the half-size map to the views' size (nearest keeps the zeros unknown)
        h, w = left.shape[:2]
        g = np.asarray(Image.fromarray(g).resize((w, h), Image.NEAREST), np.float32)
        div = ALOE_GT_DIVISOR
    gt = np.where(g > 0, g / div, np.nan).astype(np.float32)
    return left, right, gt


def all_pairs():
    return {n: load(n) for n in PAIRS}

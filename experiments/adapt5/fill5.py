"""The fused output of predict --adapt, compared offline on collect5.py's arrays (the five tuning pairs; never
Motorcycle): which labels to fuse, and how to fill the pixels they leave. Every row keeps the labels where they
are finite.

python experiments/adapt5/fill5.py DIR [adapted|unadapted]

Labels: "as_run" (what the run trained on, as the code of its day computed them), "trained" (what it would train
on today: the left-right check, then the filters its settings turn on), "checked" (the
left-right check alone, as adapt.proxy_label_sets gives it now: both SGBM runs search their left border) and
"checked_unpadded" (the same with OpenCV's empty left border, as in round 4). Fills of the rest: "net" (the
network), "occ_min" (in the pixels the fused map marks occluded, the smaller of the network and the labels'
background fill), "occ_bg" (the background fill there), "min" (the smaller of the two
everywhere), "bgfill" (the background fill everywhere), "resid4" (the network plus the labels' mean offset from
it, Gaussian-weighted, sigma 4 px), "avg" (the mean of the network and the background fill), "occ_min_avg" (occ_min in
the occluded pixels, avg in the rest: adapt.fuse_proxy's "blend" since plan5.md).
"""

import glob
import json
import math
import os
import sys

import cv2
import numpy as np

from ghoststereo import classical, geometry
from ghoststereo.adapt import AdaptConfig, filter_proxy, proxy_label_sets
from ghoststereo.models import load_pretrained

MODEL = load_pretrained()  # its max_disp only: the disparities were computed by collect5.py


# the defaults the c0-c5 runs were made under (plan4.md); their files store only what differed from them
ROUND4 = dict(proxy_block=5, proxy_ambiguity=0.5, anchor_weight=0.3, anchor_source="network")


def run_config(z, **over):
    settings = json.loads(str(z["settings"])) if "settings" in z else {}
    if "config" in z:  # collect5.py after plan5.md: the whole configuration
        settings = json.loads(str(z["config"]))
        settings["crop"] = tuple(settings["crop"])
    else:
        settings = {**ROUND4, **settings}
    return AdaptConfig(**{**settings, **over})


def unpadded_labels(left, right, cfg, max_disp):
    """Round 4's proxy_labels: the left view's SGBM run leaves its first numDisparities columns empty."""
    num = min(int(math.ceil(max_disp / 16.0)) * 16, (left.shape[1] - 1) // 16 * 16)
    kw = dict(max_disp=num, block_size=cfg.proxy_block, mode=cfg.proxy_mode, uniqueness=cfg.proxy_uniqueness)

    def match(a, b):
        return classical.sgbm(a, b, **kw)

    dr = geometry.right_view_disparity(match, left, right, border=num)
    return filter_proxy(match(left, right), dr, cfg.proxy_lr_tau, max_disp=num)


def residual(net, labels, sigma):
    m = np.isfinite(labels).astype(np.float32)
    r = np.where(m > 0, labels - net, 0).astype(np.float32)
    k = int(3 * sigma) * 2 + 1
    num, den = cv2.GaussianBlur(r, (k, k), sigma), cv2.GaussianBlur(m, (k, k), sigma)
    return np.where(den > 1e-3, num / np.maximum(den, 1e-6), 0).astype(np.float32)


def fills(net, labels):
    kept = np.isfinite(labels)
    fused = np.where(kept, labels, net)
    bg = classical.fill_holes(labels) if kept.any() else net
    occ = geometry.occluded(fused) & ~kept
    return {
        "net": fused,
        "occ_min": np.where(occ, np.minimum(net, bg), fused),
        "occ_bg": np.where(occ, bg, fused),
        "min": np.where(kept, labels, np.minimum(net, bg)),
        "bgfill": bg,
        "resid4": np.where(kept, labels, net + residual(net, labels, 4)),
        "avg": np.where(kept, labels, 0.5 * (net + bg)),
        "occ_min_avg": np.where(occ, np.minimum(net, bg), np.where(kept, labels, 0.5 * (net + bg))),
    }


def score(d, gt, m):
    e = np.abs(d[m] - gt[m])
    return 100 * float((e > 2).mean()), float(e.mean())


def main():
    which = sys.argv[2] if len(sys.argv) > 2 else "adapted"
    tot, names = {}, []
    for f in sorted(glob.glob(os.path.join(sys.argv[1], "*.npz"))):
        z = np.load(f)
        names.append(os.path.basename(f)[:-4])
        gt, net, un = z["gt"], z[which], z["unadapted"]
        valid = np.isfinite(gt)
        cfg = run_config(z)
        checked, trained, _, rng = proxy_label_sets(MODEL, z["left"], z["right"], cfg, reference=un)
        sets = {
            "as_run": z["labels"],
            "trained": trained,
            "checked": checked,
            "checked_unpadded": unpadded_labels(z["left"], z["right"], cfg, rng),
        }
        tot.setdefault(("network alone", ""), []).append(score(net, gt, valid) + (0.0,))
        # the baseline as a user runs it: tune4.py's range on the real pairs, shifted4.py's on the synthetic ones
        sg = classical.sgbm(z["left"], z["right"], max_disp=64 if names[-1].startswith("shifted") else 96, mode="3way")
        tot.setdefault(("SGBM_3WAY raw", ""), []).append(score(sg, gt, valid) + (0.0,))
        tot.setdefault(("SGBM_3WAY filled", ""), []).append(score(classical.fill_holes(sg), gt, valid) + (0.0,))
        for lname, lab in sets.items():
            cover = 100 * float(np.isfinite(lab).mean())
            for fname, d in fills(net, lab).items():
                tot.setdefault((lname, fname), []).append(score(d, gt, valid) + (cover,))
    print(f"{sys.argv[1]} ({which}); per-pair bad-2.0 in the order", names)
    for (lname, fname), v in tot.items():
        a = np.array(v)
        print(
            f"{lname:17s} {fname:8s} bad2 {a[:, 0].mean():6.2f}  epe {a[:, 1].mean():.3f}  labels cover {a[:, 2].mean():4.1f} %",
            np.round(a[:, 0], 1).tolist(),
        )


if __name__ == "__main__":
    main()

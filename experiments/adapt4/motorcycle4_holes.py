"""Where predict --adapt's fused output loses to SGBM-filled on Motorcycle (evaluator-side diagnostic, after
motorcycle4.py scored the defaults): bad-2.0 and EPE on the kept-label pixels and on the rest, for the kept labels,
SGBM-filled and the unadapted network. python experiments/adapt4/motorcycle4_holes.py OUT.json
"""

import json
import sys

import numpy as np
import torch

torch.set_num_threads(2)
from ghoststereo import classical, predict  # noqa: E402
from ghoststereo.adapt import AdaptConfig, kept_proxy_labels  # noqa: E402
from ghoststereo.demo import SGBM_FULL_RES_MAX_DISP, load_motorcycle  # noqa: E402
from ghoststereo.models import load_pretrained  # noqa: E402

left, right, gt, _, _ = load_motorcycle()
model = load_pretrained()
labels, _ = kept_proxy_labels(model, left, right, AdaptConfig())
kept = np.isfinite(labels) & np.isfinite(gt)
rest = ~np.isfinite(labels) & np.isfinite(gt)
sg = classical.fill_holes(classical.sgbm(left, right, max_disp=SGBM_FULL_RES_MAX_DISP, block_size=5, mode="3way"))
net = predict.ghoststereo_method(model).fn(left, right)


def s(d, m):
    e = np.abs(d[m] - gt[m])
    return {"bad2": float(100 * (e > 2).mean()), "epe": float(e.mean())}


out = {
    "share_kept": float(kept.sum() / np.isfinite(gt).sum()),
    "kept": {"labels": s(labels, kept), "sgbm_filled": s(sg, kept), "unadapted": s(net, kept)},
    "rest": {"sgbm_filled": s(sg, rest), "unadapted": s(net, rest)},
}
print(json.dumps(out, indent=1))
json.dump(out, open(sys.argv[1], "w"), indent=1)

"""Proxy-label quality on the shifted synthetic TUNING scenes (seed 2000) under each filter: share of pixels
kept and the kept labels' bad-2.0 / EPE against ground truth (the evaluator's view; adapt never reads GT).

python experiments/adapt3/proxy_filters.py OUT.json N_SCENES
"""

import json
import sys

sys.path.insert(0, "experiments/adapt")
import numpy as np
import torch

torch.set_num_threads(1)
from common import shifted_scenes

from ghoststereo import adapt as A
from ghoststereo import predict
from ghoststereo.models import load_pretrained

out, n = sys.argv[1], int(sys.argv[2])
model = load_pretrained()
rows = []
for i, (l, r, gt) in enumerate(shifted_scenes(n, seed=2000)):
    ref = predict.ghoststereo_method(model).fn(l, r)
    cfg = A.AdaptConfig()
    rng_px = A._auto_proxy_range(ref)
    p = A.proxy_labels(l, r, cfg, rng_px)
    t = lambda a: torch.from_numpy(a).permute(2, 0, 1).float().div(255)[None]
    valid = np.isfinite(gt) & (gt > 0)

    def q(lab, valid=valid, gt=gt):
        k = np.isfinite(lab) & valid
        e = np.abs(lab[k] - gt[k])
        return {
            "kept": float(k.mean() * 100),
            "bad2": float((e > 2).mean() * 100) if k.any() else 0,
            "epe": float(e.mean()) if k.any() else 0,
        }

    row = {"scene": i, "net_epe": float(np.abs(ref - gt)[valid].mean()), "lrcheck": q(p)}
    for d in (3.0,):
        row[f"disagree{d}"] = q(A.filter_disagreement(p, ref, d))
    for ratio in (0.5, 0.7, 0.85, 1.0):
        row[f"ambig{ratio}"] = q(A.filter_ambiguous(p, ref, t(l), t(r), ratio))
    rows.append(row)
    print(json.dumps(row), flush=True)
json.dump(rows, open(out, "w"), indent=1)

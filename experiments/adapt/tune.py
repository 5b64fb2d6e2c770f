"""Tuning on shifted synthetic scenes only: unadapted vs a few AdaptConfig candidates at N steps.

python experiments/adapt/tune.py OUT.json [n_scenes] [steps]
"""

import json
import sys
import time

sys.path.insert(0, "experiments/adapt")
import numpy as np
import torch
from common import scores, shifted_scenes

from ghoststereo.adapt import AdaptConfig, adapt_with_report
from ghoststereo.models import load_pretrained

out = sys.argv[1]
n = int(sys.argv[2]) if len(sys.argv) > 2 else 8
steps = int(sys.argv[3]) if len(sys.argv) > 3 else 20
CANDIDATES = {
    "proxy0.1": dict(proxy_weight=0.1),
    "proxy1.0": dict(proxy_weight=1.0),
    "photo_only": dict(proxy_weight=0.0),
}
torch.set_num_threads(1)  # 2 OpenMP threads on 2 cores shared with others spin 10x slower
only = sys.argv[4] if len(sys.argv) > 4 else None
if only:
    CANDIDATES = {only: CANDIDATES[only]}
model = load_pretrained()
scenes = shifted_scenes(n, seed=2000)  # tuning seed; the 32-scene table uses seed 1000
rows = []
for i, (l, r, gt) in enumerate(scenes):
    row = {"scene": i, "unadapted": scores(model.infer(l, r), gt)}
    for name, kw in CANDIDATES.items():
        cfg = AdaptConfig(steps=steps, crop=(128, 256), **kw)
        t0 = time.perf_counter()
        net, rep = adapt_with_report(model, [(l, r)], cfg)
        row[name] = dict(
            scores(net.infer(l, r), gt),
            seconds=time.perf_counter() - t0,
            step_s=rep["seconds_per_step"],
            selected=rep["selected_step"],
        )
    rows.append(row)
    print(json.dumps(row), flush=True)
    json.dump(
        {
            "steps": steps,
            "size": [128, 256],
            "candidates": CANDIDATES,
            "rows": rows,
            "threads": torch.get_num_threads(),
        },
        open(out, "w"),
        indent=1,
    )
keys = ["unadapted"] + list(CANDIDATES)
for k in keys:
    print(k, {m: round(float(np.mean([r[k][m] for r in rows])), 3) for m in ("bad1", "bad2", "epe")})

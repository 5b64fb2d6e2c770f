"""Collapse study: one run of 200 steps on a tuning scene (seed 2000) with the plan.md defaults; at 5, 20,
50 and 200 steps the error of the raw weights at that step and of the weights the held-out selection returns.

python experiments/adapt/collapse.py OUT.json SCENE [proxy_weight]
"""

import json
import sys

sys.path.insert(0, "experiments/adapt")
import torch

torch.set_num_threads(1)  # 2 OpenMP threads on 2 cores shared with others spin 10x slower

import trajectory
from common import scores, shifted_scenes

from ghoststereo.adapt import AdaptConfig
from ghoststereo.models import load_pretrained

out, scene = sys.argv[1], int(sys.argv[2])
kw = {"proxy_weight": float(sys.argv[3])} if len(sys.argv) > 3 else {}
model = load_pretrained()
l, r, gt = shifted_scenes(scene + 1, seed=2000)[scene]
report, snaps = trajectory.run(model, l, r, AdaptConfig(**kw), [5, 20, 50, 200], lambda net: net.infer(l, r), raw=True)
res = {
    "scene": scene,
    "seed": 2000,
    "config": AdaptConfig(**kw).to_dict(),
    "unadapted": scores(model.infer(l, r), gt),
    "points": {
        n: {
            "selected": scores(e["pred"], gt),
            "raw": scores(e["raw_pred"], gt),
            "selected_step": e["selected_step"],
            "stopped_at": e["stopped_at"],
            "seconds_adapt": e["seconds_adapt"],
        }
        for n, e in snaps.items()
    },
    "validation": report["validation"],
    "losses": report["losses"],
    "seconds_per_step": report["seconds_per_step"],
}
json.dump(res, open(out, "w"), indent=1)
print(json.dumps({k: v for k, v in res.items() if k not in ("losses", "validation")}))

"""The shifted synthetic table: unadapted vs ``adapt`` (the defaults of plan.md, N steps) vs SGBM_3WAY raw
and filled, on scenes of ``common.shifted_scenes`` (seed 1000; the tuning used seed 2000).

python experiments/adapt/shifted.py OUT.json FIRST COUNT [N]
"""

import json
import sys
import time

sys.path.insert(0, "experiments/adapt")
import torch

torch.set_num_threads(1)  # 2 OpenMP threads on 2 cores shared with others spin 10x slower

from common import scores, shifted_scenes

from ghoststereo import classical, predict
from ghoststereo.adapt import AdaptConfig, adapt_with_report

out, first, count = sys.argv[1], int(sys.argv[2]), int(sys.argv[3])
steps = int(sys.argv[4]) if len(sys.argv) > 4 else 20
from ghoststereo.models import load_pretrained

model = load_pretrained()
scenes = shifted_scenes(first + count, seed=1000)[first:]
rows = []
for i, (l, r, gt) in enumerate(scenes, first):
    row = {"scene": i, "unadapted": scores(predict.ghoststereo_method(model).fn(l, r), gt)}
    sg = classical.sgbm(l, r, max_disp=64, block_size=5, mode="3way")
    row["sgbm_raw"] = scores(sg, gt)
    row["sgbm_filled"] = scores(classical.fill_holes(sg), gt)
    t0 = time.perf_counter()
    net, rep = adapt_with_report(model, [(l, r)], AdaptConfig(steps=steps))
    row["adapted"] = dict(
        scores(predict.ghoststereo_method(net).fn(l, r), gt),
        seconds=time.perf_counter() - t0,
        step_s=rep["seconds_per_step"],
        selected=rep["selected_step"],
        proxy_coverage=rep["proxy"][0]["coverage"],
    )
    rows.append(row)
    print(json.dumps(row), flush=True)
    json.dump({"steps": steps, "size": [128, 256], "seed": 1000, "threads": 1, "rows": rows}, open(out, "w"), indent=1)

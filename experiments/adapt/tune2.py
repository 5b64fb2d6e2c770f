"""Second tuning round on the shifted synthetic TUNING scenes (seed 2000, as tune.py; never Motorcycle nor
the seed-1000 evaluation scenes): each candidate is one run with snapshots at 20, 40 and 60 steps
(trajectory.run applies each N's held-out selection, so every N is what ``adapt`` with steps=N returns).

[CHECKPOINTS=20,60,100] python experiments/adapt/tune2.py OUT.json FIRST|I,J,.. COUNT CANDIDATE [CANDIDATE ...]
(the third round, experiments/adapt3/tune3_*.json, ran it with CHECKPOINTS=20,60,100)
CANDIDATE: name=json, e.g. 'p0.3_lr2e-4={"proxy_weight":0.3,"lr":2e-4}'
"""

import json
import os
import sys
import time

sys.path.insert(0, "experiments/adapt")
import torch

torch.set_num_threads(1)  # 2 cores shared with others: one thread per run, at most two runs at once

import trajectory
from common import scores, shifted_scenes

from ghoststereo import predict
from ghoststereo.adapt import AdaptConfig
from ghoststereo.models import load_pretrained

out, first, count = sys.argv[1], sys.argv[2], int(sys.argv[3])
order = [int(i) for i in first.split(",")]  # FIRST may be a comma list of scene indices
cands = dict(c.split("=", 1) for c in sys.argv[4:])
cands = {k: json.loads(v) for k, v in cands.items()}
CHECK = [int(n) for n in os.environ.get("CHECKPOINTS", "20,40,60").split(",")]
model = load_pretrained()
if len(order) == 1:
    order = list(range(order[0], order[0] + count))
all_scenes = shifted_scenes(max(order) + 1, seed=2000)
rows = []
for i in order:
    l, r, gt = all_scenes[i]
    row = {"scene": i, "unadapted": scores(predict.ghoststereo_method(model).fn(l, r), gt)}
    for name, kw in cands.items():
        cfg = AdaptConfig(crop=(128, 256), **kw)
        t0 = time.perf_counter()
        rep, snaps = trajectory.run(
            model, l, r, cfg, CHECK, lambda net, l=l, r=r: predict.ghoststereo_method(net).fn(l, r)
        )
        row[name] = {
            str(n): dict(
                scores(e["pred"], gt),
                selected=e["selected_step"],
                stopped=e["stopped_at"],
                seconds_adapt=e["seconds_adapt"],
            )
            for n, e in snaps.items()
        }
        row[name]["step_s"] = rep["seconds_per_step"]
        row[name]["proxy_coverage"] = rep["proxy"][0]["coverage"]
        print(
            json.dumps(
                {
                    "scene": i,
                    "cand": name,
                    "unadapted_epe": row["unadapted"]["epe"],
                    **{
                        n: (round(v["epe"], 3), round(v["bad2"], 2), v["selected"])
                        for n, v in row[name].items()
                        if n in {str(c) for c in CHECK}
                    },
                    "t": round(time.perf_counter() - t0, 1),
                }
            ),
            flush=True,
        )
    rows.append(row)
    json.dump(
        {
            "checkpoints": CHECK,
            "size": [128, 256],
            "seed": 2000,
            "candidates": cands,
            "rows": rows,
            "threads": torch.get_num_threads(),
        },
        open(out, "w"),
        indent=1,
    )

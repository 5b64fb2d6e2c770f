"""Motorcycle, scored once: shipped weights unadapted, ``predict --adapt N`` for N = 5, 20, 50 with the
defaults fixed in plan.md, OpenCV SGBM_3WAY raw and filled (the demo's settings), and the adaptation
step time with fused vs reference ops, all in one run.

python experiments/adapt/motorcycle.py OUT.json
"""

import copy
import json
import sys
import time

sys.path.insert(0, "experiments/adapt")
import torch

torch.set_num_threads(1)  # 2 OpenMP threads on 2 cores shared with others spin 10x slower

import trajectory
from common import finite_gt_scores as score  # noqa: E402

from ghoststereo import classical, ops, predict
from ghoststereo.adapt import AdaptConfig, adapt_with_report, hardware_record
from ghoststereo.demo import SGBM_FULL_RES_MAX_DISP, load_motorcycle
from ghoststereo.models import load_pretrained

out_path = sys.argv[1]
left, right, gt, _, _ = load_motorcycle()
model = load_pretrained()
res = {
    "image": "Motorcycle (scikit-image copy), 741 x 500, all pixels with finite GT",
    "hardware": hardware_record(),
    "config": AdaptConfig().to_dict(),
    "rows": {},
}


def save():
    json.dump(res, open(out_path, "w"), indent=1)


t = time.perf_counter()
d = predict.ghoststereo_method(model).fn(left, right)
res["rows"]["unadapted"] = dict(score(d, gt), seconds=time.perf_counter() - t)
t = time.perf_counter()
sg = classical.sgbm(left, right, max_disp=SGBM_FULL_RES_MAX_DISP, block_size=5, mode="3way")
t_sg = time.perf_counter() - t
res["rows"]["sgbm_3way_raw"] = dict(score(sg, gt), seconds=t_sg)
t = time.perf_counter()
res["rows"]["sgbm_3way_filled"] = dict(score(classical.fill_holes(sg), gt), seconds=t_sg + time.perf_counter() - t)
print(json.dumps(res["rows"]), flush=True)
save()

report, snaps = trajectory.run(
    model, left, right, AdaptConfig(), [5, 20, 50], lambda net: predict.ghoststereo_method(net).fn(left, right)
)
for n, e in snaps.items():
    res["rows"][f"adapt_{n}"] = dict(
        score(e["pred"], gt),
        selected_step=e["selected_step"],
        stopped_at=e["stopped_at"],
        seconds_adapt=e["seconds_adapt"],
        seconds_predict=e["seconds_predict"],
        seconds_pair=e["seconds_adapt"] + e["seconds_predict"],
    )
res["adapt_report"] = {
    k: report[k] for k in ("seconds_per_step", "seconds_prepare", "seconds_total", "losses", "validation", "proxy")
}
print(json.dumps({k: v for k, v in res["rows"].items() if k.startswith("adapt")}), flush=True)
save()

# step time, fused vs reference ops, same crops
timing = {}
for name in ("fused", "reference"):
    m = copy.deepcopy(model)
    saved = ops._FUSED
    if name == "reference":
        m.config.use_fused_ops = False
        ops._FUSED = False  # batch norm and the depthwise weight gradient take the reference too
    try:
        _, rep = adapt_with_report(m, [(left, right)], AdaptConfig(steps=3, eval_every=0, proxy="none"))
    finally:
        ops._FUSED = saved
    timing[name] = {"seconds_per_step": rep["seconds_per_step"], "step_seconds": [None]}
    print(name, rep["seconds_per_step"], flush=True)
res["step_time_fused_vs_reference"] = timing
save()

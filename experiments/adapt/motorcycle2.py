"""Motorcycle, scored once with the defaults fixed in plan2.md: shipped weights unadapted, ``adapt`` with
AdaptConfig() (its default steps, held-out selection and early stop as ``predict --adapt`` runs them) then
predict, and OpenCV SGBM_3WAY raw and filled (the demo's settings), all in one run.

python experiments/adapt/motorcycle2.py OUT.json [threads]
"""

import json
import os
import sys
import time

sys.path.insert(0, "experiments/adapt")  # common.py
import torch

torch.set_num_threads(int(sys.argv[2]) if len(sys.argv) > 2 else 1)


from common import finite_gt_scores as score  # noqa: E402

from ghoststereo import classical, predict
from ghoststereo.adapt import AdaptConfig, _hardware, adapt_with_report
from ghoststereo.demo import SGBM_FULL_RES_MAX_DISP, load_motorcycle
from ghoststereo.models import load_pretrained

out_path = sys.argv[1]
left, right, gt, _, _ = load_motorcycle()
model = load_pretrained()
cfg = AdaptConfig()
res = {
    "image": "Motorcycle (scikit-image copy), 741 x 500, all pixels with finite GT",
    "hardware": _hardware(),
    "threads": torch.get_num_threads(),
    "loadavg_start": os.getloadavg(),
    "config": cfg.to_dict(),
    "rows": {},
}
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
t = time.perf_counter()
net, rep = adapt_with_report(model, [(left, right)], cfg)
t_ad = time.perf_counter() - t
t = time.perf_counter()
d = predict.ghoststereo_method(net).fn(left, right)
t_pr = time.perf_counter() - t
res["rows"][f"adapt_{cfg.steps}"] = dict(
    score(d, gt), selected_step=rep["selected_step"], seconds_adapt=t_ad, seconds_predict=t_pr, seconds_pair=t_ad + t_pr
)
res["adapt_report"] = {
    k: rep[k]
    for k in (
        "seconds_per_step",
        "seconds_prepare",
        "seconds_total",
        "losses",
        "validation",
        "proxy",
        "selected_step",
        "steps_run",
    )
}
res["loadavg_end"] = os.getloadavg()
print(json.dumps(res["rows"][f"adapt_{cfg.steps}"]), flush=True)
json.dump(res, open(out_path, "w"), indent=1)

"""Motorcycle, scored once with the defaults fixed in plan3.md, all in one run: the shipped weights
unadapted; ``adapt`` with AdaptConfig() at N = 5, 20, 50 and the default N (snapshots of one run, each N with
its own held-out selection: trajectory.py); the default run again as ``predict --adapt`` makes it, timed per
pair; OpenCV SGBM_3WAY raw and filled (the demo's settings); and the adaptation step time with fused vs
reference ops. Ground truth is read here only, by the evaluator.

python experiments/adapt3/motorcycle3.py OUT.json [threads]
"""

import json
import os
import sys
import time

sys.path.insert(0, "experiments/adapt")  # trajectory.py
import torch

torch.set_num_threads(int(sys.argv[2]) if len(sys.argv) > 2 else 2)

import trajectory
from common import finite_gt_scores as score  # noqa: E402
from common import fused_vs_reference_step_seconds  # noqa: E402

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


def save():
    res["loadavg_end"] = os.getloadavg()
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

# the default, as predict --adapt runs it: one adaptation then one prediction, timed
t = time.perf_counter()
net, rep = adapt_with_report(model, [(left, right)], cfg)
t_ad = time.perf_counter() - t
t = time.perf_counter()
d = predict.ghoststereo_method(net).fn(left, right)
t_pr = time.perf_counter() - t
res["rows"][f"adapt_default_{cfg.steps}"] = dict(
    score(d, gt),
    selected_step=rep["selected_step"],
    steps_run=rep["steps_run"],
    seconds_adapt=t_ad,
    seconds_predict=t_pr,
    seconds_pair=t_ad + t_pr,
)
res["adapt_report"] = {
    k: rep[k]
    for k in ("seconds_per_step", "seconds_prepare", "seconds_total", "losses", "validation", "proxy", "selected_step")
}
print(json.dumps(res["rows"][f"adapt_default_{cfg.steps}"]), flush=True)
save()

# N = 5, 20, 50 (and the default) as snapshots of one run
rep, snaps = trajectory.run(
    model, left, right, cfg, [5, 20, 50, cfg.steps], lambda n: predict.ghoststereo_method(n).fn(left, right)
)
for n, e in sorted(snaps.items()):
    res["rows"][f"adapt_{n}"] = dict(score(e["pred"], gt), selected_step=e["selected_step"], stopped_at=e["stopped_at"])
    print(n, json.dumps(res["rows"][f"adapt_{n}"]), flush=True)
save()

# not defaults: the third round's proxy-heavy candidates, scored here after plan3.md fixed the defaults
EXTRA = {
    "proxy1_lr2e-4_ambiguity0.5": dict(proxy_weight=1.0, lr=2e-4, proxy_ambiguity=0.5),
    "proxy1_lr2e-4_ambiguity0.5_all": dict(proxy_weight=1.0, lr=2e-4, proxy_ambiguity=0.5, trainable="all"),
}
for name, kw in EXTRA.items():
    t = time.perf_counter()
    net, r = adapt_with_report(model, [(left, right)], AdaptConfig(**kw))
    t_ad = time.perf_counter() - t
    d = predict.ghoststereo_method(net).fn(left, right)
    res["rows"][f"extra_{name}"] = dict(
        score(d, gt),
        selected_step=r["selected_step"],
        steps_run=r["steps_run"],
        seconds_adapt=t_ad,
        proxy=r["proxy"],
        settings=kw,
    )
    print(name, json.dumps(res["rows"][f"extra_{name}"]), flush=True)
    save()

# step time, fused vs reference ops, same run (the default crop and parts, batch 1, no evaluations)
for name, times in fused_vs_reference_step_seconds(model, left, right).items():
    res[f"step_{name}"] = times
    print(name, times, flush=True)
save()

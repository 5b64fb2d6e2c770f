"""Motorcycle, scored once with the defaults fixed in plan3.md, all in one run: the shipped weights
unadapted; ``adapt`` with AdaptConfig() at N = 5, 20, 50 and the default N (snapshots of one run, each N with
its own held-out selection: trajectory.py); the default run again as ``predict --adapt`` makes it, timed per
pair; OpenCV SGBM_3WAY raw and filled (the demo's settings); and the adaptation step time with fused vs
reference ops. Ground truth is read here only, by the evaluator.

python experiments/adapt3/motorcycle3.py OUT.json [threads]
"""

import json
import sys
import time

sys.path.insert(0, "experiments/adapt")  # trajectory.py
import torch

torch.set_num_threads(int(sys.argv[2]) if len(sys.argv) > 2 else 2)

import trajectory
from common import finite_gt_scores as score  # noqa: E402
from common import (  # noqa: E402
    fused_vs_reference_step_seconds,
    motorcycle_baselines,
    motorcycle_record,
    save_record,
)

from ghoststereo import predict
from ghoststereo.adapt import AdaptConfig, adapt_with_report
from ghoststereo.demo import load_motorcycle
from ghoststereo.models import load_pretrained

out_path = sys.argv[1]
left, right, gt, _, _ = load_motorcycle()
model = load_pretrained()
cfg = AdaptConfig()
res = motorcycle_record(cfg)


def save():
    save_record(res, out_path)


baseline_rows, d = motorcycle_baselines(model, left, right, gt)
res["rows"].update(baseline_rows)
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

"""Adaptation step time on Motorcycle (crop 256 x 512, batch 1), fused vs reference ops, same run;
and the accuracy of the SGBM proxy labels the defaults use (evaluator-side diagnostic, GT read here only).

python experiments/adapt/steptime.py OUT.json THREADS
"""

import copy
import json
import sys
import time

import numpy as np
import torch

torch.set_num_threads(int(sys.argv[2]))

from ghoststereo import metrics, ops
from ghoststereo.adapt import AdaptConfig, adapt_with_report, hardware_record, proxy_labels
from ghoststereo.demo import load_motorcycle
from ghoststereo.models import load_pretrained

left, right, gt, _, _ = load_motorcycle()
model = load_pretrained()
res = {"hardware": hardware_record(), "uptime_load": open("/proc/loadavg").read().split()[:3]}
for name in ("fused", "reference", "fused_again"):
    m = copy.deepcopy(model)
    saved = ops._FUSED
    if name == "reference":
        m.config.use_fused_ops = False
        ops._FUSED = False  # batch norm and the depthwise weight gradient take the reference too
    try:
        t0 = time.perf_counter()
        _, rep = adapt_with_report(m, [(left, right)], AdaptConfig(steps=6, eval_every=0))
    finally:
        ops._FUSED = saved
    res[name] = {
        "seconds_per_step": rep["seconds_per_step"],
        "step_seconds": [round(t, 3) for t in rep["step_seconds"]],
        "seconds_prepare": rep["seconds_prepare"],
        "seconds_total": time.perf_counter() - t0,
    }
    print(name, res[name], flush=True)
t0 = time.perf_counter()
p = proxy_labels(left, right, AdaptConfig(), 80)
valid = np.isfinite(gt)
kept = valid & np.isfinite(p)
res["proxy"] = {
    "seconds": time.perf_counter() - t0,
    "coverage_of_gt_pixels": float(100 * kept.sum() / valid.sum()),
    "bad2_on_kept": float(metrics.bad(p, gt, kept, 2.0)),
    "epe_on_kept": float(metrics.epe(p, gt, kept)),
}
print(res["proxy"])
json.dump(res, open(sys.argv[1], "w"), indent=1)

"""Motorcycle, scored once with the defaults fixed in plan4.md, all in one run: the shipped weights
unadapted (alone and fused with the proxy labels); ``predict --adapt`` as the command runs it (its default
fused output, and the adapted network alone), timed per pair; snapshots of one default run at N = 5, 20, 50,
the default N and 200 (trajectory.py); plan3's defaults; OpenCV SGBM_3WAY raw and filled (the demo's
settings); and the adaptation step time with fused vs reference ops. Ground truth is read by the scorer only.

python experiments/adapt4/motorcycle4.py OUT.json [threads]
"""

import json
import sys
import time

sys.path.insert(0, "experiments/adapt")
import torch

torch.set_num_threads(int(sys.argv[2]) if len(sys.argv) > 2 else 2)

import trajectory  # noqa: E402
from common import finite_gt_scores as score  # noqa: E402
from common import (  # noqa: E402
    fused_vs_reference_step_seconds,
    motorcycle_baselines,
    motorcycle_record,
    predict_adapt_row,
    save_record,
)

from ghoststereo import predict  # noqa: E402
from ghoststereo.adapt import (  # noqa: E402
    DEFAULT_FUSE,
    AdaptConfig,
    adapt_with_report,
    fuse_proxy,
)
from ghoststereo.demo import load_motorcycle  # noqa: E402
from ghoststereo.models import load_pretrained  # noqa: E402

PLAN3 = dict(steps=60, lr=1e-4, proxy_weight=0.1, trainable=("decoder", "descriptor", "cve", "cva", "head"), patience=2)

out_path = sys.argv[1]
left, right, gt, _, _ = load_motorcycle()
model = load_pretrained()
cfg = AdaptConfig()
res = motorcycle_record(cfg, fuse_default=DEFAULT_FUSE)
rows = res["rows"]


def save():
    save_record(res, out_path)


def net_fn(n):
    return predict.ghoststereo_method(n).fn(left, right)


baseline_rows, unadapted = motorcycle_baselines(model, left, right, gt)
res["rows"].update(baseline_rows)
print(json.dumps(res["rows"]), flush=True)

rows.update(predict_adapt_row(model, cfg, left, right, gt))
print(json.dumps(rows[f"predict_adapt_default_{cfg.steps}"]), flush=True)
save()

# one default run with snapshots: the adapted network alone and fused, at each N
rep, snaps = trajectory.run(model, left, right, cfg, [5, 20, 50, cfg.steps, 200], net_fn)
labels = rep["proxy_labels"][0]
# round 4's fusion: the kept labels, the network in every hole (fuse_proxy's default blends since round 5)
rows["unadapted_fused"] = score(fuse_proxy(unadapted, labels, holes="network"), gt)
for n, e in sorted(snaps.items()):
    rows[f"adapt_{n}"] = dict(score(e["pred"], gt), selected_step=e["selected_step"], stopped_at=e["stopped_at"])
    rows[f"adapt_{n}_fused"] = score(fuse_proxy(e["pred"], labels, holes="network"), gt)
    print(n, json.dumps(rows[f"adapt_{n}"]), json.dumps(rows[f"adapt_{n}_fused"]), flush=True)
res["proxy"] = rep["proxy"]
res["seconds_per_step_default_run"] = rep["seconds_per_step"]
save()

# plan3's defaults, for comparison (not a default any more)
t = time.perf_counter()
net, r = adapt_with_report(model, [(left, right)], AdaptConfig(**PLAN3))
d = net_fn(net)
rows["plan3_defaults"] = dict(score(d, gt), seconds_pair=time.perf_counter() - t, selected_step=r["selected_step"])
print("plan3", json.dumps(rows["plan3_defaults"]), flush=True)
save()

# step time, fused vs reference ops, same run (the default crop and parts, batch 1, no evaluations)
for name, times in fused_vs_reference_step_seconds(model, left, right).items():
    res[f"step_{name}"] = times
    print(name, times, flush=True)
save()

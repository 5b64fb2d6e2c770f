"""Motorcycle, scored once with the defaults fixed in plan5.md, all in one run: the shipped weights unadapted
(alone and fused); ``predict --adapt`` as the command runs it (its default fused output), timed per pair; one
default run with snapshots at N = 5, 20, 50, the default N and 200 (trajectory.py), each alone and fused;
round 4's fused output (the trained-on labels, the network in the rest) and the network-free labels + background fill
as evaluator-side rows; OpenCV SGBM_3WAY raw and filled (the demo's settings); and the adaptation step time with
fused vs reference ops. Ground truth is read by the scorer only.

python experiments/adapt5/motorcycle5.py OUT.json [threads]
"""

import json
import sys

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

from ghoststereo import classical, predict  # noqa: E402
from ghoststereo.adapt import DEFAULT_FUSE, AdaptConfig, fuse_proxy  # noqa: E402
from ghoststereo.demo import load_motorcycle  # noqa: E402
from ghoststereo.models import load_pretrained  # noqa: E402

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
# predict --adapt fuses the output labels (output_ambiguity); the other two sets for the evaluator-side rows
output, checked, trained = (rep[k][0] for k in ("output_labels", "checked_labels", "proxy_labels"))
rows["unadapted_fused"] = score(fuse_proxy(unadapted, output), gt)
for n, e in sorted(snaps.items()):
    rows[f"adapt_{n}"] = dict(score(e["pred"], gt), selected_step=e["selected_step"], stopped_at=e["stopped_at"])
    rows[f"adapt_{n}_fused"] = score(fuse_proxy(e["pred"], output), gt)
    print(n, json.dumps(rows[f"adapt_{n}"]), json.dumps(rows[f"adapt_{n}_fused"]), flush=True)
default = snaps[cfg.steps]["pred"]
rows["default_run_fused_with_the_unfiltered_checked_labels"] = score(fuse_proxy(default, checked), gt)
rows["round4_fusion_of_the_default_run"] = score(fuse_proxy(default, trained, holes="network"), gt)
rows["checked_labels_background_fill_no_network"] = score(classical.fill_holes(checked), gt)
rows["trained_labels_background_fill_no_network"] = score(classical.fill_holes(trained), gt)
res["proxy"] = rep["proxy"]
res["checked_coverage"] = float((checked < float("inf")).mean())
res["seconds_per_step_default_run"] = rep["seconds_per_step"]
save()

# step time, fused vs reference ops, same run (the default crop and parts, batch 1, no evaluations)
for name, times in fused_vs_reference_step_seconds(model, left, right).items():
    res[f"step_{name}"] = times
    print(name, times, flush=True)
save()

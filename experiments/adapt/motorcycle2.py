"""Motorcycle, scored once with the defaults fixed in plan2.md: shipped weights unadapted, ``adapt`` with
AdaptConfig() (its default steps, held-out selection and early stop as ``predict --adapt`` runs them) then
predict, and OpenCV SGBM_3WAY raw and filled (the demo's settings), all in one run.

python experiments/adapt/motorcycle2.py OUT.json [threads]
"""

import json
import sys
import time

sys.path.insert(0, "experiments/adapt")  # common.py
import torch

torch.set_num_threads(int(sys.argv[2]) if len(sys.argv) > 2 else 1)


from common import finite_gt_scores as score  # noqa: E402
from common import motorcycle_baselines, motorcycle_record, save_record  # noqa: E402

from ghoststereo import predict
from ghoststereo.adapt import AdaptConfig, adapt_with_report
from ghoststereo.demo import load_motorcycle
from ghoststereo.models import load_pretrained

out_path = sys.argv[1]
left, right, gt, _, _ = load_motorcycle()
model = load_pretrained()
cfg = AdaptConfig()
res = motorcycle_record(cfg)
baseline_rows, d = motorcycle_baselines(model, left, right, gt)
res["rows"].update(baseline_rows)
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
print(json.dumps(res["rows"][f"adapt_{cfg.steps}"]), flush=True)
save_record(res, out_path)

"""The shifted synthetic table for plan4.md's defaults: unadapted, ``adapt`` (AdaptConfig()), each alone and fused
with the kept proxy labels (``predict --adapt``'s default output), and SGBM_3WAY raw and filled, on scenes of
``common.shifted_scenes`` (seed 1000: not the tuning scenes of rounds 1-3, and never tuned on in round 4).

python experiments/adapt4/shifted4.py OUT.json FIRST COUNT
"""

import json
import sys
import time

sys.path.insert(0, "experiments/adapt")
import torch

torch.set_num_threads(1)

from common import scores, shifted_scenes  # noqa: E402

from ghoststereo import classical, predict  # noqa: E402
from ghoststereo.adapt import AdaptConfig, adapt_with_report, fuse_proxy  # noqa: E402
from ghoststereo.models import load_pretrained  # noqa: E402


def main():
    out, first, count = sys.argv[1], int(sys.argv[2]), int(sys.argv[3])
    model = load_pretrained()
    cfg = AdaptConfig()
    rows = []
    for i, (l, r, gt) in enumerate(shifted_scenes(first + count, seed=1000)[first:], first):
        ref = predict.ghoststereo_method(model).fn(l, r)
        row = {"scene": i, "unadapted": scores(ref, gt)}
        sg = classical.sgbm(l, r, max_disp=64, block_size=5, mode="3way")
        row["sgbm_raw"] = scores(sg, gt)
        row["sgbm_filled"] = scores(classical.fill_holes(sg), gt)
        t0 = time.perf_counter()
        net, rep = adapt_with_report(model, [(l, r)], cfg)
        d = predict.ghoststereo_method(net).fn(l, r)
        labels = rep["proxy_labels"][0]
        row["adapted"] = dict(
            scores(d, gt),
            seconds=time.perf_counter() - t0,
            step_s=rep["seconds_per_step"],
            selected=rep["selected_step"],
            proxy_coverage=rep["proxy"][0]["coverage"],
        )
        # round 4's fusion: the network in every hole (fuse_proxy's default blends since round 5)
        row["adapted_fused"] = scores(fuse_proxy(d, labels, holes="network"), gt)
        row["unadapted_fused"] = scores(fuse_proxy(ref, labels, holes="network"), gt)
        rows.append(row)
        print(json.dumps(row), flush=True)
        json.dump(
            {"config": cfg.to_dict(), "size": [128, 256], "seed": 1000, "threads": 1, "rows": rows},
            open(out, "w"),
            indent=1,
        )


if __name__ == "__main__":
    main()

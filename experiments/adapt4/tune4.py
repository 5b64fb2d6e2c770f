"""Fourth tuning round, on real scenes: the five Middlebury pairs of realpairs.py (never Motorcycle).

python experiments/adapt4/tune4.py OUT.json CANDIDATE [threads]

CANDIDATE "baseline" scores the shipped weights unadapted and OpenCV SGBM_3WAY raw and filled; any other
name is a set of AdaptConfig fields from CANDIDATES, run once per pair with snapshots at CHECKPOINTS
(trajectory.py: what a run of N steps returns, selection included). Ground truth is read by the scorer only.
"""

import json
import os
import sys
import time

sys.path.insert(0, "experiments/adapt")
sys.path.insert(0, "experiments/adapt4")
import torch

torch.set_num_threads(int(sys.argv[3]) if len(sys.argv) > 3 else 2)

import realpairs  # noqa: E402
import trajectory  # noqa: E402
from common import finite_gt_scores as score  # noqa: E402

from ghoststereo import classical, predict  # noqa: E402
from ghoststereo.adapt import AdaptConfig, fuse_proxy, hardware_record  # noqa: E402
from ghoststereo.models import load_pretrained  # noqa: E402

SGBM_MAX_DISP = 96  # above every tuning pair's largest disparity (75 px), as a user would pick it
CHECKPOINTS = [int(s) for s in os.environ.get("CHECKPOINTS", "20,60,100,150").split(",")]
STRONG = dict(proxy_weight=1.0, proxy_ambiguity=0.5)
CANDIDATES = {
    "default": {},
    "r3best_all": dict(STRONG, lr=2e-4, trainable="all"),
    "strong_lr5e-4_all": dict(STRONG, lr=5e-4, trainable="all", patience=0),
    "strong_lr1e-3_all": dict(STRONG, lr=1e-3, trainable="all", patience=0),
    "strong_lr5e-4_parts": dict(STRONG, lr=5e-4, patience=0),
    "proxy3_lr5e-4_all": dict(proxy_weight=3.0, proxy_ambiguity=0.5, lr=5e-4, trainable="all", patience=0),
    "strong_lr5e-4_all_noamb": dict(proxy_weight=1.0, lr=5e-4, trainable="all", patience=0),
    # wave 2 (after wave 1's first results): the photometric term's share, and the evaluation interval
    "strong_lr5e-4_all_photo0.3": dict(STRONG, lr=5e-4, trainable="all", patience=0, photometric_weight=0.3),
    "strong_lr5e-4_all_proxyonly": dict(STRONG, lr=5e-4, trainable="all", patience=0, photometric_weight=0.0),
    # wave 3: matched to the time budget (all parts at 256 x 512 fit about 85 steps in 120 s on Motorcycle's size)
    "strong_lr1e-3_all_crop192": dict(STRONG, lr=1e-3, trainable="all", patience=0, crop=(192, 384)),
    "strong_lr1e-3_parts": dict(STRONG, lr=1e-3, patience=0),
    # wave 4: the adapted network drifts where no label supervises it (fused EPE above the unadapted fused one)
    "strong_lr1e-3_parts_anchor0.3": dict(STRONG, lr=1e-3, patience=0, anchor_weight=0.3),
    "strong_lr1e-3_parts_anchor1": dict(STRONG, lr=1e-3, patience=0, anchor_weight=1.0),
}


def main():
    out_path, cand = sys.argv[1], sys.argv[2]
    model = load_pretrained()
    res = {"candidate": cand, "hardware": hardware_record(), "threads": torch.get_num_threads(), "pairs": {}}
    if cand != "baseline":
        res["settings"] = CANDIDATES[cand]
        res["checkpoints"] = CHECKPOINTS
    for name, (left, right, gt) in realpairs.all_pairs().items():
        t = time.perf_counter()
        if cand == "baseline":
            rows = {"unadapted": score(predict.ghoststereo_method(model).fn(left, right), gt)}
            sg = classical.sgbm(left, right, max_disp=SGBM_MAX_DISP, block_size=5, mode="3way")
            rows["sgbm_3way_raw"] = score(sg, gt)
            rows["sgbm_3way_filled"] = score(classical.fill_holes(sg), gt)
        else:
            cfg = AdaptConfig(**CANDIDATES[cand])
            rep, snaps = trajectory.run(
                model, left, right, cfg, CHECKPOINTS, lambda n, l=left, r=right: predict.ghoststereo_method(n).fn(l, r)
            )
            rows = {
                str(n): dict(score(e["pred"], gt), selected_step=e["selected_step"], stopped_at=e["stopped_at"])
                for n, e in sorted(snaps.items())
            }
            # round 4's predict --adapt output: the kept labels, the network in every hole (not round 5's blend)
            labels = rep["proxy_labels"][0]
            rows.update(
                {
                    f"{n}_fused": score(fuse_proxy(e["pred"], labels, holes="network"), gt)
                    for n, e in sorted(snaps.items())
                }
            )
            rows["proxy"] = rep.get("proxy")
            rows["seconds_per_step"] = rep.get("seconds_per_step")
        rows["seconds"] = time.perf_counter() - t
        res["pairs"][name] = rows
        print(name, json.dumps({k: v for k, v in rows.items() if k != "proxy"}), flush=True)
        json.dump(res, open(out_path, "w"), indent=1)
    keys = [k for k in next(iter(res["pairs"].values())) if isinstance(next(iter(res["pairs"].values()))[k], dict)]
    res["mean"] = {
        k: {m: sum(p[k][m] for p in res["pairs"].values()) / len(res["pairs"]) for m in ("bad1", "bad2", "epe")}
        for k in keys
        if k != "proxy"
    }
    print("mean", json.dumps(res["mean"]), flush=True)
    json.dump(res, open(out_path, "w"), indent=1)


if __name__ == "__main__":
    main()

"""Fifth round: save what the hole-fill rules need on the five tuning pairs (never Motorcycle), so that the rules
are compared offline on one adaptation run per pair.

[ADAPT='{"proxy_block": 3}'] python experiments/adapt5/collect5.py OUT_DIR [threads] [shifted FIRST COUNT]

ADAPT: AdaptConfig fields that differ from the defaults (JSON); saved in each file as "settings".

With "shifted", the scenes FIRST .. FIRST + COUNT - 1 of common.shifted_scenes (seed SEED, default 1000: the
round-4 check scenes) instead of the real pairs.

Per pair, OUT_DIR/NAME.npz holds: left, right, gt (scorer only), unadapted (the shipped weights' disparity), adapted
(predict --adapt's network after the default 60 steps), labels (the kept proxy labels), sgbm (SGBM_3WAY on the left
view, the labels' search range, before any check).
"""

import json
import os
import sys
import time

sys.path.insert(0, "experiments/adapt")
sys.path.insert(0, "experiments/adapt4")
import numpy as np
import torch

torch.set_num_threads(int(sys.argv[2]) if len(sys.argv) > 2 else 2)

import realpairs  # noqa: E402

from ghoststereo import classical, predict  # noqa: E402
from ghoststereo.adapt import AdaptConfig, adapt_with_report  # noqa: E402
from ghoststereo.models import load_pretrained  # noqa: E402


def main():
    out = sys.argv[1]
    os.makedirs(out, exist_ok=True)
    model = load_pretrained()
    settings = json.loads(os.environ.get("ADAPT", "{}"))
    cfg = AdaptConfig(**settings)
    if len(sys.argv) > 3 and sys.argv[3] == "shifted":
        from common import shifted_scenes

        first, count = int(sys.argv[4]), int(sys.argv[5])
        scenes = shifted_scenes(first + count, seed=int(os.environ.get("SEED", "1000")))[first:]
        pairs = {f"shifted{i:02d}": s for i, s in enumerate(scenes, first)}
    else:
        pairs = realpairs.all_pairs()
    for name, (left, right, gt) in pairs.items():
        t = time.perf_counter()
        unadapted = predict.ghoststereo_method(model).fn(left, right)
        net, rep = adapt_with_report(model, [(left, right)], cfg)
        adapted = predict.ghoststereo_method(net).fn(left, right)
        rng = rep["proxy"][0]["max_disp"]
        num = min(-(-rng // 16) * 16, (left.shape[1] - 1) // 16 * 16)
        sg = classical.sgbm(
            left, right, max_disp=num, block_size=cfg.proxy_block, mode=cfg.proxy_mode, uniqueness=cfg.proxy_uniqueness
        )
        np.savez_compressed(
            os.path.join(out, name + ".npz"),
            left=left,
            right=right,
            gt=gt,
            unadapted=unadapted,
            adapted=adapted,
            labels=rep["proxy_labels"][0],
            sgbm=sg,
            settings=json.dumps(settings),
            config=json.dumps(cfg.to_dict()),
        )
        print(name, f"{time.perf_counter() - t:.1f} s", flush=True)


if __name__ == "__main__":
    main()

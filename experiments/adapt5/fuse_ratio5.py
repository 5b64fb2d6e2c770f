"""The ambiguity ratio of the fused labels, on collect5.py's arrays: the adapted network alone, the unadapted one,
and predict --adapt's output (adapt.fuse_proxy) with the left-right-checked labels filtered at each ratio
(None: unfiltered), its holes filled by the network alone ("net") or blended ("blend16", the default).

python experiments/adapt5/fuse_ratio5.py DIR
"""

import glob
import os
import sys

import numpy as np
import torch

torch.set_num_threads(1)
sys.path.insert(0, os.path.dirname(__file__))
from fill5 import MODEL, run_config, score  # noqa: E402

from ghoststereo.adapt import fuse_proxy, proxy_label_sets  # noqa: E402


def main():
    tot = {}
    for f in sorted(glob.glob(os.path.join(sys.argv[1], "*.npz"))):
        z = np.load(f)
        gt, net, un = z["gt"], z["adapted"], z["unadapted"]
        valid = np.isfinite(gt)
        tot.setdefault("adapted network alone", []).append(score(net, gt, valid))
        tot.setdefault("unadapted network", []).append(score(un, gt, valid))
        for r in (None, 1.0, 0.8, 0.5):
            cfg = run_config(z, proxy_ambiguity=r, output_ambiguity=r)
            lab = proxy_label_sets(MODEL, z["left"], z["right"], cfg, reference=un).kept
            tot.setdefault(f"ratio {r}, net", []).append(score(fuse_proxy(net, lab, holes="network"), gt, valid))
            tot.setdefault(f"ratio {r}, blend16", []).append(score(fuse_proxy(net, lab), gt, valid))
    print(sys.argv[1])
    for k, v in tot.items():
        a = np.array(v)
        print(
            f"{k:24s} bad2 {a[:, 0].mean():6.2f}  epe {a[:, 1].mean():.3f}  per-scene EPE",
            np.round(a[:, 1], 2).tolist(),
        )
    base = np.array(tot["unadapted network"])[:, 1]
    for k in ("adapted network alone", "ratio 0.8, blend16"):  # the second is predict --adapt's default output
        d = np.array(tot[k])[:, 1] - base
        print(
            f"{k}: EPE below the unadapted on {(d < 0).sum()} of {d.size}, mean change {d.mean():+.3f} px "
            f"(SE {d.std(ddof=1) / np.sqrt(d.size):.3f}), worst {d.max():+.2f} px"
        )


if __name__ == "__main__":
    main()

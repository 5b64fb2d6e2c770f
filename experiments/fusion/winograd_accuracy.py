"""Disparity of the inference copy with ops.winograd_conv2d against the copy without it.

    python experiments/fusion/winograd_accuracy.py OUT.json

int8's protocol (experiments/int8/accuracy.py): the shipped synthetic weights, 64 SyntheticStereo
scenes (seed 2402, 256 x 512, max_disp 192; EPE and bad-2.0 per scene over all pixels, averaged)
and Motorcycle 741 x 500 from scikit-image (every pixel with finite ground truth, ``demo.score``);
for each copy its scores, and |with - without| disparity over all pixels.
"""

import json
import sys

import numpy as np
import torch

from ghoststereo import demo, metrics
from ghoststereo.data.synthetic import SyntheticStereo
from ghoststereo.models import load_pretrained, optimize_for_inference

EVAL_SEED, N_SCENES, SIZE = 2402, 64, (256, 512)


def main(out_path):
    torch.set_num_threads(2)
    model = load_pretrained().eval()
    copies = {"oneDNN direct": optimize_for_inference(model, winograd=False), "winograd": optimize_for_inference(model)}
    scenes = SyntheticStereo(N_SCENES, size=SIZE, max_disp=192, seed=EVAL_SEED)
    moto_l, moto_r, moto_gt, _, _ = demo.load_motorcycle()
    preds = {name: ([], None) for name in copies}
    for name, copy in copies.items():
        syn = [copy.infer(scenes[i]["left"], scenes[i]["right"]) for i in range(N_SCENES)]
        preds[name] = (syn, copy.infer(moto_l, moto_r))
    result = {"protocol": __doc__.split("\n\n")[2].replace("\n", " "), "copies": {}}
    for name, (syn, moto) in preds.items():
        m = demo.score(moto, moto_gt)
        result["copies"][name] = {
            "synthetic_epe_px": float(
                np.mean([metrics.epe(p, scenes[i]["disp"], scenes[i]["valid"]) for i, p in enumerate(syn)])
            ),
            "synthetic_bad2.0_percent": float(
                np.mean([metrics.bad(p, scenes[i]["disp"], scenes[i]["valid"], 2.0) for i, p in enumerate(syn)])
            ),
            "motorcycle_epe_px": m["epe_px"],
            "motorcycle_bad2.0_percent": m["bad2.0_percent"],
        }
    (a_syn, a_moto), (b_syn, b_moto) = preds["oneDNN direct"], preds["winograd"]
    d = np.concatenate([np.abs(a - b).ravel() for a, b in zip(a_syn, b_syn)])
    dm = np.abs(a_moto - b_moto)
    result["difference"] = {
        "synthetic_max_abs_diff_px": float(d.max()),
        "synthetic_mean_abs_diff_px": float(d.mean()),
        "synthetic_diff_over_1px_percent": float(100 * (d > 1).mean()),
        "motorcycle_max_abs_diff_px": float(dm.max()),
        "motorcycle_mean_abs_diff_px": float(dm.mean()),
        "motorcycle_diff_over_1px_percent": float(100 * (dm > 1).mean()),
    }
    print(json.dumps(result, indent=1))
    with open(out_path, "w") as fh:
        json.dump(result, fh, indent=1)


if __name__ == "__main__":
    main(sys.argv[1])

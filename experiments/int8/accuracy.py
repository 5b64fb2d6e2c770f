"""int8 accuracy against float32: 64 synthetic scenes (not the calibration ones) and Motorcycle.

Usage: python experiments/int8/accuracy.py OUT.json VARIANT [VARIANT ...]
VARIANT is kinds[:keep_float][@ranges], e.g. ``dense3d,dense2d`` or ``dense3d:cva.cgf8.agg@minmax``.
Per variant: EPE and bad-2.0 of float32 and int8 against the ground truth, and max / mean
|int8 - float32| disparity over all pixels. Calibration: calibration_pairs(8) (seed 2401, 256 x 512).
"""

import json
import sys
import time
import warnings

import numpy as np
import torch

from ghoststereo import demo, metrics
from ghoststereo.data.synthetic import SyntheticStereo
from ghoststereo.models import load_pretrained, optimize_for_inference
from ghoststereo.models.quantize import calibration_pairs, count_int8, quantize_int8

warnings.filterwarnings("ignore")
torch.set_num_threads(2)
out_path, specs = sys.argv[1], sys.argv[2:]
EVAL_SEED, N_SCENES, SIZE = 2402, 64, (256, 512)

fp = optimize_for_inference(load_pretrained().eval())
t0 = time.perf_counter()
cal = calibration_pairs(8)
scenes = SyntheticStereo(N_SCENES, size=SIZE, max_disp=192, seed=EVAL_SEED)
moto_l, moto_r, moto_gt, _, _ = demo.load_motorcycle()


def run_all(model):
    syn = []
    for i in range(N_SCENES):
        s = scenes[i]
        syn.append(model.infer(s["left"], s["right"]))
        if i % 16 == 15:
            print(f"  {i + 1} scenes, {time.perf_counter() - t0:.0f} s", flush=True)
    return syn, model.infer(moto_l, moto_r)


def scores(syn, moto):
    epe = [metrics.epe(p, scenes[i]["disp"], scenes[i]["valid"]) for i, p in enumerate(syn)]
    bad = [metrics.bad(p, scenes[i]["disp"], scenes[i]["valid"], 2.0) for i, p in enumerate(syn)]
    m = demo.score(moto, moto_gt)
    return {
        "synthetic_epe_px": float(np.mean(epe)),
        "synthetic_bad2.0_percent": float(np.mean(bad)),
        "motorcycle_epe_px": m["epe_px"],
        "motorcycle_bad2.0_percent": m["bad2.0_percent"],
    }


def diffs(a_syn, a_moto, b_syn, b_moto):
    d = np.concatenate([np.abs(a - b).ravel() for a, b in zip(a_syn, b_syn)])
    dm = np.abs(a_moto - b_moto)
    return {
        "synthetic_max_abs_diff_px": float(d.max()),
        "synthetic_mean_abs_diff_px": float(d.mean()),
        "synthetic_diff_over_1px_percent": float(100 * (d > 1).mean()),
        "motorcycle_max_abs_diff_px": float(dm.max()),
        "motorcycle_mean_abs_diff_px": float(dm.mean()),
        "motorcycle_diff_over_1px_percent": float(100 * (dm > 1).mean()),
    }


f_syn, f_moto = run_all(fp)
result = {
    "protocol": (
        f"{N_SCENES} SyntheticStereo scenes seed {EVAL_SEED} at {SIZE[0]}x{SIZE[1]} (EPE / bad-2.0 per scene, "
        "averaged; all pixels valid), Motorcycle 500x741 from scikit-image (finite GT pixels, infer() pads to 32); "
        "calibration: calibration_pairs(8), seed 2401, 256x512; shipped synthetic weights"
    ),
    "float32": scores(f_syn, f_moto),
    "variants": {},
}
print("float32", result["float32"], flush=True)
for spec in specs:
    body, _, ranges = spec.partition("@")
    kinds, _, keep = body.partition(":")
    t = time.perf_counter()
    q = quantize_int8(
        fp, cal, kinds=kinds.split(","), keep_float=[k for k in keep.split(",") if k], ranges=ranges or "search"
    )
    calib_s = time.perf_counter() - t
    q_syn, q_moto = run_all(q)
    r = {"int8_convs": count_int8(q), "calibration_s": round(calib_s, 1), **scores(q_syn, q_moto)}
    r.update(diffs(q_syn, q_moto, f_syn, f_moto))
    r["motorcycle_bad2.0_cost_points"] = r["motorcycle_bad2.0_percent"] - result["float32"]["motorcycle_bad2.0_percent"]
    r["motorcycle_epe_cost_px"] = r["motorcycle_epe_px"] - result["float32"]["motorcycle_epe_px"]
    result["variants"][spec] = r
    print(spec, r, flush=True)
    with open(out_path, "w") as fh:
        json.dump(result, fh, indent=1)
with open(out_path, "w") as fh:
    json.dump(result, fh, indent=1)

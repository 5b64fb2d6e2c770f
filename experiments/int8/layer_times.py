"""Per-layer times: each quantisable conv of the float32 copy against its Int8Conv, on inputs captured at one size.

Usage: python experiments/int8/layer_times.py OUT.json REPS H W KIND[,KIND...]
Interleaved (float, int8) per layer, medians, 2 threads then 1 thread.
"""

import json
import statistics
import sys
import time
import warnings

import torch

from ghoststereo.cpu import cpu_name
from ghoststereo.models import load_pretrained, optimize_for_inference
from ghoststereo.models.quantize import _targets, calibration_pairs, quantize_int8

warnings.filterwarnings("ignore")
out_path, reps, h, w, kinds = sys.argv[1], int(sys.argv[2]), int(sys.argv[3]), int(sys.argv[4]), sys.argv[5].split(",")
fp = optimize_for_inference(load_pretrained().eval())
q = quantize_int8(fp, calibration_pairs(2), kinds=kinds)
qmods = dict(q.named_modules())
inputs, hooks, pairs = {}, [], []
for _parent, _name, qual, _spec in _targets(fp, kinds, ()):
    mod = dict(fp.named_modules())[qual]
    # a forward hook's non-None return replaces the output: store, return None
    hooks.append(mod.register_forward_hook(lambda m, i, o, n=qual: (inputs.setdefault(n, i[0].clone()), None)[1]))
    pairs.append((qual, mod, qmods[qual]))
with torch.no_grad():
    fp(torch.randn(1, 3, h, w), torch.randn(1, 3, h, w))
for hk in hooks:
    hk.remove()
result = {"cpu": cpu_name(), "size": [h, w], "reps": reps, "contended": True, "layers": {}}
with torch.no_grad():
    for threads in (2, 1):
        torch.set_num_threads(threads)
        for qual, fmod, qmod in pairs:
            x = inputs[qual]
            tf, tq = [], []
            for r in range(reps + 1):
                for m, acc in ((fmod, tf), (qmod, tq)):
                    a = time.perf_counter()
                    m(x)
                    if r:
                        acc.append(time.perf_counter() - a)
            f, qq = statistics.median(tf) * 1e3, statistics.median(tq) * 1e3
            row = {
                "shape": list(x.shape),
                "float32_ms": round(f, 2),
                "int8_ms": round(qq, 2),
                "speedup": round(f / qq, 2),
            }
            result["layers"].setdefault(qual, {})[f"threads{threads}"] = row
            print(threads, qual, row, flush=True)
with open(out_path, "w") as fh:
    json.dump(result, fh, indent=1)

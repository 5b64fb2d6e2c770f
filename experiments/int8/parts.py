"""Per-part times (encoder, decoder, stem, descriptor, cve, cva, head) of the float32 copy and int8 copies, interleaved."""

import collections
import json
import statistics
import sys
import time
import warnings

import torch

from ghoststereo.models import load_pretrained, optimize_for_inference
from ghoststereo.models.quantize import calibration_pairs, quantize_int8

warnings.filterwarnings("ignore")
threads, h, w, reps = int(sys.argv[1]), int(sys.argv[2]), int(sys.argv[3]), int(sys.argv[4])
variants = [v.split(",") for v in sys.argv[5:]] or [["dense3d"]]
torch.set_num_threads(threads)
fp = optimize_for_inference(load_pretrained().eval())
cal = calibration_pairs(2)
models = {"float32": fp}
for v in variants:
    models["int8:" + "+".join(v)] = quantize_int8(fp, cal, kinds=v)
PARTS = ["encoder", "decoder", "stem", "descriptor", "cve", "cva", "head"]
acc = {k: collections.defaultdict(list) for k in models}
start = {}
for key, m in models.items():
    for name in PARTS:
        mod = getattr(m, name)
        mod.register_forward_pre_hook(lambda mod, i, n=name: start.__setitem__(n, time.perf_counter()))
        mod.register_forward_hook(lambda mod, i, o, n=name, k=key: acc[k][n].append(time.perf_counter() - start[n]))
left, right = torch.randn(1, 3, h, w), torch.randn(1, 3, h, w)
with torch.no_grad():
    for r in range(reps + 1):
        for key, m in models.items():
            a = time.perf_counter()
            m(left, right)
            if r:
                acc[key]["total"].append(time.perf_counter() - a)
out = {}
for key in models:
    out[key] = {n: round(statistics.median(v[1:] if n != "total" else v) * 1e3, 1) for n, v in acc[key].items()}
    print(key, out[key])
print(json.dumps({"threads": threads, "size": [h, w], "reps": reps, "median_ms": out}))

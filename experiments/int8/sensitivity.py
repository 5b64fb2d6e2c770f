"""Per-layer sensitivity: quantise one conv at a time (all others float32); mean |int8 - float32| on held-out scenes."""

import json
import sys
import warnings

import torch

from ghoststereo.models import load_pretrained, optimize_for_inference
from ghoststereo.models.quantize import _targets, calibration_pairs, quantize_int8

warnings.filterwarnings("ignore")
torch.set_num_threads(2)
kinds = sys.argv[1].split(",")
ranges = sys.argv[4] if len(sys.argv) > 4 else "search"
size = (int(sys.argv[2]), int(sys.argv[3]))
fp = optimize_for_inference(load_pretrained().eval())
cal = calibration_pairs(4, size=size)
test = calibration_pairs(3, seed=9, size=size)
names = [t[2] for t in _targets(fp, kinds, ())]
with torch.no_grad():
    ref = [fp(a, b) for a, b in test]
out = {}
for name in names:
    q = quantize_int8(fp, cal, kinds=kinds, keep_float=[n for n in names if n != name], ranges=ranges)
    with torch.no_grad():
        d = torch.cat([(q(a, b) - r).abs().flatten() for (a, b), r in zip(test, ref)])
    out[name] = {"mean": round(d.mean().item(), 4), "over1px_percent": round(100 * (d > 1).float().mean().item(), 3)}
    print(name, out[name], flush=True)
print(json.dumps({"kinds": kinds, "ranges": ranges, "size": size, "per_layer": out}))

"""The 3D part alone (Ghost-CVE + Ghost-CVA on inputs captured from one float32 forward), float32 vs int8 copies.

Usage: python experiments/int8/part3d.py OUT.json REPS H W VARIANT [VARIANT ...]
Interleaved round-robin, medians, 2 threads then 1 thread.
"""

import json
import statistics
import sys
import time
import warnings

import torch

from ghoststereo.cpu import cpu_name
from ghoststereo.models import load_pretrained, optimize_for_inference
from ghoststereo.models.quantize import calibration_pairs, quantize_int8

warnings.filterwarnings("ignore")
out_path, reps, h, w, specs = sys.argv[1], int(sys.argv[2]), int(sys.argv[3]), int(sys.argv[4]), sys.argv[5:]
fp = optimize_for_inference(load_pretrained().eval())
cal = calibration_pairs(2)
models = {"float32": fp}
for spec in specs:
    models["int8:" + spec] = quantize_int8(fp, cal, kinds=spec.split(","))
captured = {}
hooks = [
    fp.cve.register_forward_hook(lambda m, i, o: captured.__setitem__("cve", i)),
    fp.cva.register_forward_hook(lambda m, i, o: captured.__setitem__("cva", i)),
]
left, right = torch.randn(1, 3, h, w), torch.randn(1, 3, h, w)
with torch.no_grad():
    fp(left, right)
for hk in hooks:
    hk.remove()
volume, fused_left = captured["cve"]
_, feats = captured["cva"]
result = {"cpu": cpu_name(), "torch": torch.__version__, "size": [h, w], "reps": reps, "contended": True, "runs": []}
with torch.no_grad():
    for threads in (2, 1):
        torch.set_num_threads(threads)
        t = {k: [] for k in models}
        for r in range(reps + 1):
            for key, m in models.items():
                a = time.perf_counter()
                m.cva(m.cve(volume.clone(), fused_left), feats)
                if r:
                    t[key].append(time.perf_counter() - a)
        med = {k: round(statistics.median(v) * 1e3, 1) for k, v in t.items()}
        run = {
            "threads": threads,
            "median_ms": med,
            "speedup_vs_float32": {k: round(med["float32"] / v, 3) for k, v in med.items()},
        }
        print(json.dumps(run), flush=True)
        result["runs"].append(run)
        with open(out_path, "w") as fh:
            json.dump(result, fh, indent=1)

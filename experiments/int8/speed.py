"""Speed of int8 copies against the float32 optimize_for_inference copy: same process, interleaved, medians.

Usage: python experiments/int8/speed.py OUT.json REPS VARIANT [VARIANT ...]   (VARIANT: kinds as in accuracy.py)
Times the whole forward and, through hooks, the 3D part (Ghost-CVE + Ghost-CVA) and the 2D parts, at
384 x 1248 and 544 x 960, with 2 threads and 1 thread (INT8_THREADS=2,1), random inputs, batch 1, no grad.
"""

import json
import os
import platform
import statistics
import sys
import time
import warnings

import torch

from ghoststereo.cpu import cpu_name
from ghoststereo.models import load_pretrained, optimize_for_inference
from ghoststereo.models.quantize import calibration_pairs, quantize_int8

warnings.filterwarnings("ignore")
out_path, reps, specs = sys.argv[1], int(sys.argv[2]), sys.argv[3:]
fp = optimize_for_inference(load_pretrained().eval())
cal = calibration_pairs(2)
models = {"float32": fp}
for spec in specs:
    body, _, ranges = spec.partition("@")
    kinds, _, keep = body.partition(":")
    models["int8:" + spec] = quantize_int8(
        fp, cal, kinds=kinds.split(","), keep_float=[k for k in keep.split(",") if k], ranges=ranges or "search"
    )
PARTS3D = ("cve", "cva")
times, start = {}, {}
for key, m in models.items():
    for name in PARTS3D:
        mod = getattr(m, name)
        mod.register_forward_pre_hook(lambda mod, i, n=name: start.__setitem__(n, time.perf_counter()))
        mod.register_forward_hook(
            lambda mod, i, o, n=name, k=key: (
                times.setdefault(k, {}).setdefault(n, []).append(time.perf_counter() - start[n])
            )
        )
result = {
    "cpu": cpu_name(),
    "machine": platform.machine(),
    "torch": torch.__version__,
    "note": "2-core VM shared with other jobs (contended); ratios are within one run",
    "runs": [],
}
with torch.no_grad():
    for threads in (int(t) for t in os.environ.get("INT8_THREADS", "2,1").split(",")):
        torch.set_num_threads(threads)
        for h, w in ((384, 1248), (544, 960)):
            left, right = torch.randn(1, 3, h, w), torch.randn(1, 3, h, w)
            total = {k: [] for k in models}
            times.clear()
            for r in range(reps + 1):  # round 0 warms up
                for key, m in models.items():
                    a = time.perf_counter()
                    m(left, right)
                    if r:
                        total[key].append(time.perf_counter() - a)
            run = {"threads": threads, "size": [h, w], "reps": reps, "median_ms": {}, "part3d_median_ms": {}}
            for key in models:
                run["median_ms"][key] = round(statistics.median(total[key]) * 1e3, 1)
                part = [a + b for a, b in zip(times[key]["cve"][1:], times[key]["cva"][1:])]
                run["part3d_median_ms"][key] = round(statistics.median(part) * 1e3, 1)
            base, base3 = run["median_ms"]["float32"], run["part3d_median_ms"]["float32"]
            run["speedup_vs_float32"] = {k: round(base / v, 3) for k, v in run["median_ms"].items()}
            run["part3d_speedup_vs_float32"] = {k: round(base3 / v, 3) for k, v in run["part3d_median_ms"].items()}
            print(json.dumps(run), flush=True)
            result["runs"].append(run)
            with open(out_path, "w") as fh:
                json.dump(result, fh, indent=1)

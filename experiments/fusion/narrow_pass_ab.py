"""The optimize_for_inference copy with and without ops.narrow_conv3d, interleaved in one process.

    python experiments/fusion/narrow_pass_ab.py THREADS ROUNDS OUT.json

Random weights, batch 1, 384 x 1248 and 544 x 960; the two copies alternate which runs first in
each round; "paired" is the median over rounds of oneDNN-copy time / narrow-copy time.
"""

import json
import os
import statistics
import sys
import time

import torch

from ghoststereo import allocator, cpu
from ghoststereo.models import GhostStereo, GhostStereoConfig
from ghoststereo.models.inference import optimize_for_inference

allocator.reuse_freed_memory()
T = int(sys.argv[1])
torch.set_num_threads(T)
R = int(sys.argv[2])
torch.manual_seed(0)
m = GhostStereo(GhostStereoConfig()).eval()
a = optimize_for_inference(m, narrow_conv3d=False)
b = optimize_for_inference(m)
out = {
    "loadavg": os.getloadavg(),
    "cpu": cpu.cpu_name(),
    "torch": torch.__version__,
    "threads": T,
    "rounds": R,
    "sizes": {},
}
for s in ("384x1248", "544x960"):
    h, w = [int(v) for v in s.split("x")]
    g = torch.Generator().manual_seed(0)
    l, r = torch.randn(1, 3, h, w, generator=g), torch.randn(1, 3, h, w, generator=g)
    with torch.inference_mode():
        a(l, r)
        b(l, r)
        ts = {"onednn": [], "narrow": []}
        for i in range(R):
            order = (("onednn", a), ("narrow", b)) if i % 2 == 0 else (("narrow", b), ("onednn", a))
            for k, f in order:
                t = time.perf_counter()
                f(l, r)
                ts[k].append(time.perf_counter() - t)
    paired = statistics.median(x / y for x, y in zip(ts["onednn"], ts["narrow"]))
    out["sizes"][s] = {k: {"min": min(v), "median": statistics.median(v)} for k, v in ts.items()} | {
        "paired_onednn_over_narrow": paired
    }
    print(
        f"{s} T={T}",
        "  ".join(f"{k} min {min(v):.3f} med {statistics.median(v):.3f}" for k, v in ts.items()),
        f"paired {paired:.3f}",
        flush=True,
    )
with open(sys.argv[3], "w") as f:
    json.dump(out, f, indent=1)

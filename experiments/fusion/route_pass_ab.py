"""The optimize_for_inference copy with and without one of its C++ routes, interleaved in one process.

    python experiments/fusion/route_pass_ab.py OPTION THREADS ROUNDS OUT.json

OPTION is the optimize_for_inference switch (narrow_conv3d, depthwise_conv, conv_transpose_x2) or
several, comma separated (label "cpp"); the other copy has them False (oneDNN; for conv_transpose_x2
the phase conv on ops.narrow_conv3d). Random weights, batch 1, 384 x 1248 and 544 x 960; the two copies alternate which
runs first in each round; "paired" is the median over rounds of oneDNN-copy time / routed-copy time.
narrow_pass_ab_t{1,2}.json were recorded by this script with OPTION narrow_conv3d (label "narrow"),
conv_transpose_x2_pass_ab_t{1,2}.json with conv_transpose_x2.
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
OPTION = sys.argv[1]
LABEL = {"narrow_conv3d": "narrow", "depthwise_conv": "depthwise", "conv_transpose_x2": "ctx2"}.get(OPTION, "cpp")
T = int(sys.argv[2])
torch.set_num_threads(T)
R = int(sys.argv[3])
torch.manual_seed(0)
m = GhostStereo(GhostStereoConfig()).eval()
a = optimize_for_inference(m, **{o: False for o in OPTION.split(",")})
b = optimize_for_inference(m)
out = {
    "option": OPTION,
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
        ts = {"onednn": [], LABEL: []}
        for i in range(R):
            order = (("onednn", a), (LABEL, b)) if i % 2 == 0 else ((LABEL, b), ("onednn", a))
            for k, f in order:
                t = time.perf_counter()
                f(l, r)
                ts[k].append(time.perf_counter() - t)
    paired = statistics.median(x / y for x, y in zip(ts["onednn"], ts[LABEL]))
    out["sizes"][s] = {k: {"min": min(v), "median": statistics.median(v)} for k, v in ts.items()} | {
        f"paired_onednn_over_{LABEL}": paired
    }
    print(
        f"{s} T={T}",
        "  ".join(f"{k} min {min(v):.3f} med {statistics.median(v):.3f}" for k, v in ts.items()),
        f"paired {paired:.3f}",
        flush=True,
    )
with open(sys.argv[4], "w") as f:
    json.dump(out, f, indent=1)

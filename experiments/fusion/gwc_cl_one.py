"""One process: the channels-last gwc forward at two 1/4-resolution sizes, min of 11 calls (ms, one JSON line).

    python experiments/fusion/gwc_cl_one.py THREADS

1 x 48 x H x W NHWC features, D = 48, G = 8, normalize: the network's call. Run it with two builds'
trees on PYTHONPATH in alternating processes to compare kernels (docs/SPEED.md, fourth round).
"""

import json
import sys
import time

import torch

from ghoststereo import allocator, ops

allocator.reuse_freed_memory()
torch.set_num_threads(int(sys.argv[1]))
g = torch.Generator().manual_seed(0)
out = {}
for h, w in [(96, 312), (136, 240)]:
    left, right = [torch.randn(1, 48, h, w, generator=g).contiguous(memory_format=torch.channels_last) for _ in "lr"]
    times = []
    for _ in range(11):
        t = time.perf_counter()
        ops.gwc_volume(left, right, 48, 8, True)
        times.append(time.perf_counter() - t)
    out[f"{h}x{w}"] = round(min(times) * 1e3, 2)
print(json.dumps(out))

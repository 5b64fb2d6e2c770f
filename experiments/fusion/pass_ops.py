"""A pass's wall time and the self CPU time of chosen ops inside it, for comparing two builds.

    python experiments/fusion/pass_ops.py THREADS ROUNDS [SIZE]

The default optimize_for_inference copy, random weights, batch 1, SIZE (384x1248). ROUNDS timed
passes (min), then ROUNDS profiled ones: the min over rounds of each op's self CPU time, summed
over its calls in the pass ("depthwise" is ops.depthwise_conv and ops.ghost_cheap_cat where the
build has it, with the oneDNN depthwise convs and the Ghost modules' cats next to it). To compare
two builds, run this with each build's tree on PYTHONPATH in alternating processes
(docs/SPEED.md, fifth round). Prints one JSON line.
"""

import json
import sys
import time

import torch
from torch.profiler import ProfilerActivity, profile

from ghoststereo import allocator, cpu
from ghoststereo.models import GhostStereo, GhostStereoConfig
from ghoststereo.models.inference import optimize_for_inference

OPS = (
    "ghoststereo::depthwise_conv",
    "ghoststereo::ghost_cheap_cat",
    "ghoststereo::narrow_conv3d",
    "aten::cat",
    "mkldnn::_convolution_pointwise",
    "aten::mkldnn_convolution",
)


def main(argv):
    threads, rounds = int(argv[1]), int(argv[2])
    h, w = (int(v) for v in (argv[3] if len(argv) > 3 else "384x1248").split("x"))
    allocator.reuse_freed_memory()
    torch.set_num_threads(threads)
    torch.manual_seed(0)
    fast = optimize_for_inference(GhostStereo(GhostStereoConfig()).eval())
    g = torch.Generator().manual_seed(0)
    left, right = torch.randn(1, 3, h, w, generator=g), torch.randn(1, 3, h, w, generator=g)
    walls, per_op = [], {k: [] for k in OPS}
    with torch.inference_mode():
        fast(left, right)
        for _ in range(rounds):
            t = time.perf_counter()
            fast(left, right)
            walls.append(time.perf_counter() - t)
        for _ in range(rounds):
            with profile(activities=[ProfilerActivity.CPU]) as prof:
                fast(left, right)
            totals = {k: 0.0 for k in OPS}
            for e in prof.key_averages():
                if e.key in totals:
                    totals[e.key] += e.self_cpu_time_total / 1e3
            for k, v in totals.items():
                per_op[k].append(v)
    out = {
        "cpu": cpu.cpu_name(),
        "threads": threads,
        "size": f"{h}x{w}",
        "pass_ms": round(min(walls) * 1e3, 1),
        "ops_ms": {k: round(min(v), 2) for k, v in per_op.items()},
    }
    print(json.dumps(out))


if __name__ == "__main__":
    main(sys.argv)

"""ops.narrow_conv3d against oneDNN's conv + activation at the shapes the inference copy gives it.

    python experiments/fusion/narrow_layers.py THREADS ROUNDS OUT.json

The shapes are benchmarks/bench_ops.py's NARROW_SHAPES (one 384 x 1248 pass). Rounds alternate
which side runs first; "paired" is the median over rounds of oneDNN time / fused time.
"""

import json
import os
import statistics
import sys
import time

import torch

from ghoststereo import allocator, cpu, ops

SHAPES = {
    "cve.corr_stem": ((1, 8, 48, 96, 312), 8, (3, 3, 3), "leaky_relu"),
    "cve.agg": ((1, 8, 48, 96, 312), 8, (1, 5, 5), "leaky_relu"),
    "down1.primary1": ((1, 8, 48, 96, 312), 8, (1, 1, 1), "relu"),
    "agg1.primary2": ((1, 32, 24, 48, 156), 8, (1, 1, 1), "none"),
    "up1.phase": ((1, 16, 24, 48, 156), 8, (3, 3, 3), "none"),
    # not routed (C_out 16): where the kernel stops paying
    "cgf8.agg (not routed)": ((1, 16, 24, 48, 156), 16, (1, 5, 5), "leaky_relu"),
    "agg1.primary1 (not routed)": ((1, 32, 24, 48, 156), 16, (1, 1, 1), "relu"),
}


def onednn(x, w, b, padding, act):
    if act == "none":
        return torch.mkldnn_convolution(x, w, b, padding, (1, 1, 1), (1, 1, 1), 1)
    scalars = [0.01] if act == "leaky_relu" else []
    return torch.ops.mkldnn._convolution_pointwise(x, w, b, padding, (1, 1, 1), (1, 1, 1), 1, act, scalars, "")


def main():
    threads, rounds, out_path = int(sys.argv[1]), int(sys.argv[2]), sys.argv[3]
    allocator.reuse_freed_memory()
    torch.set_num_threads(threads)
    res = dict(cpu=cpu.cpu_name(), torch=torch.__version__, threads=threads, rounds=rounds, loadavg=os.getloadavg())
    res["layers"] = {}
    g = torch.Generator().manual_seed(5)
    cl = torch.channels_last_3d
    with torch.inference_mode():
        for name, (shape, cout, kernel, act) in SHAPES.items():
            x = torch.randn(*shape, generator=g).contiguous(memory_format=cl)
            w = torch.randn(cout, shape[1], *kernel, generator=g).contiguous(memory_format=cl)
            b = torch.randn(cout, generator=g)
            pad = [k // 2 for k in kernel]
            args = (x, w, b, pad, act)
            fns = {"fused": lambda a=args: ops.narrow_conv3d(*a), "onednn": lambda a=args: onednn(*a)}
            diff = (fns["fused"]() - fns["onednn"]()).abs().max().item()
            ts = {k: [] for k in fns}
            for i in range(rounds):
                for k in ("fused", "onednn") if i % 2 == 0 else ("onednn", "fused"):
                    t = time.perf_counter()
                    fns[k]()
                    ts[k].append(time.perf_counter() - t)
            paired = statistics.median(a / b for a, b in zip(ts["onednn"], ts["fused"]))
            res["layers"][name] = dict(
                shape=shape,
                cout=cout,
                kernel=kernel,
                activation=act,
                max_abs_diff=diff,
                paired=paired,
                **{f"{k}_min_ms": min(v) * 1e3 for k, v in ts.items()},
                **{f"{k}_median_ms": statistics.median(v) * 1e3 for k, v in ts.items()},
            )
            print(
                f"{name:28s} fused {min(ts['fused']) * 1e3:7.2f} / {statistics.median(ts['fused']) * 1e3:7.2f} ms  "
                f"oneDNN {min(ts['onednn']) * 1e3:7.2f} / {statistics.median(ts['onednn']) * 1e3:7.2f} ms  "
                f"paired oneDNN/fused {paired:.2f}  max|d| {diff:.1e}",
                flush=True,
            )
    with open(out_path, "w") as f:
        json.dump(res, f, indent=1)


if __name__ == "__main__":
    main()

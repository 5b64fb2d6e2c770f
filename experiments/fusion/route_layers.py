"""The convs one of optimize_for_inference's C++ routes takes, timed inside whole passes.

    python experiments/fusion/route_layers.py OPTION THREADS ROUNDS OUT.json

OPTION: narrow_conv3d, depthwise_conv or conv_transpose_x2. Two copies of one random-weight network
at 384 x 1248, one with OPTION=False (oneDNN; for conv_transpose_x2 the phase conv on
ops.narrow_conv3d that it replaces, still labelled "onednn"); forward hooks time each routed conv in both, the copies
alternating which runs first in each round. Per conv: minimum and median over rounds; the
totals add the minimums. (The SE-gated 1x1x1 convs run inside their bottleneck, not as module
calls, and are not timed here.) depthwise_layers_t{1,2}.json were recorded with depthwise_conv,
conv_transpose_x2_layers_t{1,2}.json with conv_transpose_x2.
"""

import json
import os
import statistics
import sys
import time
from collections import defaultdict

import torch

from ghoststereo import allocator, cpu
from ghoststereo.models import GhostStereo, GhostStereoConfig
from ghoststereo.models.inference import (
    ConvAct,
    ConvTransposeX2,
    DepthwiseConv2d,
    DepthwiseConv3d,
    NarrowConv3d,
    PhaseConvTranspose,
    optimize_for_inference,
)


def _routed(option, m):
    if option == "conv_transpose_x2":
        return isinstance(m, ConvTransposeX2)
    if option == "depthwise_conv":
        return isinstance(m, (DepthwiseConv2d, DepthwiseConv3d)) or (isinstance(m, ConvAct) and m.depthwise)
    return isinstance(m, NarrowConv3d) or (isinstance(m, (ConvAct, PhaseConvTranspose)) and m.narrow)


def main():
    option, threads, rounds, out_path = sys.argv[1], int(sys.argv[2]), int(sys.argv[3]), sys.argv[4]
    label = {"narrow_conv3d": "narrow", "depthwise_conv": "depthwise", "conv_transpose_x2": "ctx2"}[option]
    allocator.reuse_freed_memory()
    torch.set_num_threads(threads)
    torch.manual_seed(0)
    model = GhostStereo(GhostStereoConfig()).eval()
    copies = {label: optimize_for_inference(model), "onednn": optimize_for_inference(model, **{option: False})}
    routed = [n for n, m in copies[label].named_modules() if _routed(option, m)]
    times = {k: defaultdict(list) for k in copies}
    start = {}
    for key, net in copies.items():
        mods = dict(net.named_modules())
        for n in routed:
            mods[n].register_forward_pre_hook(lambda m, a, k=(key, n): start.__setitem__(k, time.perf_counter()))
            mods[n].register_forward_hook(
                lambda m, a, o, k=(key, n): times[k[0]][k[1]].append(time.perf_counter() - start[k])
            )
    g = torch.Generator().manual_seed(0)
    left, right = torch.randn(1, 3, 384, 1248, generator=g), torch.randn(1, 3, 384, 1248, generator=g)
    order = list(copies)
    with torch.inference_mode():
        for net in copies.values():
            net(left, right)
        for t in times.values():
            t.clear()
        for i in range(rounds):
            for key in order if i % 2 == 0 else order[::-1]:
                copies[key](left, right)
    res = dict(cpu=cpu.cpu_name(), torch=torch.__version__, option=option, threads=threads, rounds=rounds)
    res["loadavg"] = os.getloadavg()
    res["layers"] = {}
    total = {k: 0.0 for k in copies}
    for n in routed:
        if not times[label][n]:
            res["layers"][n] = "not called (added in place by oneDNN's post-op)"
            continue
        row = {k: {"min": min(times[k][n]), "median": statistics.median(times[k][n])} for k in copies}
        row[f"onednn_over_{label}_min"] = row["onednn"]["min"] / row[label]["min"]
        res["layers"][n] = row
        for k in copies:
            total[k] += row[k]["min"]
        print(
            f"{n:32s} {label} {row[label]['min'] * 1e3:6.2f} ms  onednn {row['onednn']['min'] * 1e3:6.2f} ms"
            f"  {row[f'onednn_over_{label}_min']:.2f}x",
            flush=True,
        )
    res["total_min_s"] = total
    print(f"total {label} {total[label] * 1e3:.1f} ms  onednn {total['onednn'] * 1e3:.1f} ms")
    with open(out_path, "w") as f:
        json.dump(res, f, indent=1)


if __name__ == "__main__":
    main()

"""The conv floor of one pass: its conv MACs over the best dense oneDNN conv rate measured in the same run.

    python experiments/fusion/conv_floor.py --threads 2 --out experiments/fusion/conv_floor_t2.json

MACs are counted by forward hooks on every conv / transposed conv of the eager model (output
elements x (C_in / groups) x kernel volume), and cross-checked against
``models.counting.mac_counts``. Rates: large dense conv2d / conv3d in channels-last float32
through ``torch.mkldnn_convolution``; the pass: the optimize_for_inference copy. Round-robin,
best and median of ``--repeat``.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import statistics
import time

import torch
import torch.nn as nn

from ghoststereo import allocator, cpu
from ghoststereo.models import GhostStereo, GhostStereoConfig
from ghoststereo.models.counting import mac_counts
from ghoststereo.models.inference import optimize_for_inference

CONVS = (nn.Conv2d, nn.Conv3d, nn.ConvTranspose2d, nn.ConvTranspose3d)


def hook_macs(model, left, right):
    total = {"conv": 0, "deconv": 0}

    def hook(mod, inp, out):
        k = math.prod(mod.kernel_size)
        if isinstance(mod, (nn.ConvTranspose2d, nn.ConvTranspose3d)):
            # every input element meets C_out / groups x kernel weights
            total["deconv"] += inp[0].numel() * (mod.out_channels // mod.groups) * k
        else:
            total["conv"] += out.numel() * (mod.in_channels // mod.groups) * k

    hs = [m.register_forward_hook(hook) for m in model.modules() if isinstance(m, CONVS)]
    with torch.inference_mode():
        model(left, right)
    for h in hs:
        h.remove()
    return total


def dense(shape, cout, k):
    x = torch.randn(*shape)
    d = x.dim() - 2
    fmt = torch.channels_last if d == 2 else torch.channels_last_3d
    x = x.contiguous(memory_format=fmt)
    w = torch.randn(cout, shape[1], *(k,) * d).contiguous(memory_format=fmt)
    b = torch.randn(cout)
    pad, one = (k // 2,) * d, (1,) * d
    out_numel = shape[0] * cout * math.prod(shape[2:])
    macs = out_numel * shape[1] * k**d
    return (lambda: torch.mkldnn_convolution(x, w, b, pad, one, one, 1)), macs


def main(argv=None):
    ap = argparse.ArgumentParser()
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--repeat", type=int, default=5)
    ap.add_argument("--sizes", default="384x1248,544x960")
    ap.add_argument("--out", default=None)
    a = ap.parse_args(argv)
    load = os.getloadavg()
    allocator.reuse_freed_memory()  # as the CLI and the benchmark suites run
    torch.set_num_threads(a.threads)
    torch.manual_seed(0)
    model = GhostStereo(GhostStereoConfig()).eval()
    fast = optimize_for_inference(model)
    fns, macs = {}, {}
    for s in a.sizes.split(","):
        h, w = (int(v) for v in s.split("x"))
        g = torch.Generator().manual_seed(0)
        left, right = torch.randn(1, 3, h, w, generator=g), torch.randn(1, 3, h, w, generator=g)
        hm = hook_macs(model, left, right)
        macs[s] = dict(hook=hm, hook_total=hm["conv"] + hm["deconv"], counting=mac_counts(model.config, h, w)["total"])
        fns[f"pass_{s}"] = lambda l=left, r=right: fast(l, r)
    for name, (shape, cout, k) in {
        "conv2d_256x256_3x3_68x120": ((1, 256, 68, 120), 256, 3),
        "conv2d_128x128_3x3_136x240": ((1, 128, 136, 240), 128, 3),
        "conv2d_64x64_3x3_192x624": ((1, 64, 192, 624), 64, 3),
        "conv3d_32x32_3x3x3_24x68x120": ((1, 32, 24, 68, 120), 32, 3),
        "conv3d_64x64_3x3x3_12x34x60": ((1, 64, 12, 34, 60), 64, 3),
    }.items():
        fns[name], macs[name] = dense(shape, cout, k)
    times = {k: [] for k in fns}
    with torch.inference_mode():
        for f in fns.values():
            f()
        for _ in range(a.repeat):
            for k, f in fns.items():
                t = time.perf_counter()
                f()
                times[k].append(time.perf_counter() - t)
    rates = {k: macs[k] / min(times[k]) / 1e9 for k in fns if not k.startswith("pass_")}
    best = max(rates.values())
    # the load average says how shared the machine was (the first runs, on a busy one, said contended=True)
    res = dict(cpu=cpu.cpu_name(), torch=torch.__version__, threads=a.threads, repeat=a.repeat, loadavg=load)
    res["dense_gmac_per_s_best_of_runs"] = rates
    res["best_gmac_per_s"] = best
    res["passes"] = {}
    for s in a.sizes.split(","):
        t_min, t_med = min(times[f"pass_{s}"]), statistics.median(times[f"pass_{s}"])
        gm = macs[s]["hook_total"] / 1e9
        floor = gm / best
        res["passes"][s] = dict(
            gmacs=gm,
            gmacs_counting=macs[s]["counting"] / 1e9,
            floor_s=floor,
            pass_min_s=t_min,
            pass_median_s=t_med,
            ratio_min=t_min / floor,
            ratio_median=t_med / floor,
        )
        print(
            f"{s}: {gm:.2f} GMACs (counting.py {macs[s]['counting'] / 1e9:.2f}), floor {floor:.3f} s, "
            f"pass min {t_min:.3f} / median {t_med:.3f} s -> {t_min / floor:.2f}x / {t_med / floor:.2f}x the floor"
        )
    for k, r in rates.items():
        print(f"  {k:34s} {r:6.1f} GMAC/s (best of {a.repeat})")
    if a.out:
        with open(a.out, "w") as f:
            json.dump(res, f, indent=1)


if __name__ == "__main__":
    main()

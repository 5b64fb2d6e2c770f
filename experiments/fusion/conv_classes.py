"""Where a pass's time goes by kind of layer: wall time and MACs per conv class, the rest elsewhere.

    python experiments/fusion/conv_classes.py --size 384x1248 --threads 1 --out experiments/fusion/conv_classes_384x1248_t1.json

Forward hooks time every conv call of the optimize_for_inference copy (with the bottleneck
rewrites that bypass module calls switched off, so every conv is a module call) and sum wall
time and MACs per class: dense / depthwise / pointwise (1x1), 2D / 3D, transposed. Medians over
``--repeat`` passes; "other" is the pass minus the convs (cat, add, mul, the fused ops ...).
"""

from __future__ import annotations

import argparse
import json
import math
import statistics
import time
from collections import defaultdict

import torch
import torch.nn as nn

from ghoststereo import allocator, cpu
from ghoststereo.models import GhostStereo, GhostStereoConfig
from ghoststereo.models.inference import ConvAct, PhaseConvTranspose, optimize_for_inference

_CONV = (nn.Conv2d, nn.Conv3d)
_DECONV = (nn.ConvTranspose2d, nn.ConvTranspose3d)


def _kind(m):
    conv = m.conv if isinstance(m, ConvAct) else m
    if isinstance(conv, PhaseConvTranspose):
        return f"deconv{conv.dims}d"
    d = conv.weight.dim() - 2
    if isinstance(conv, _DECONV):
        return f"deconv{d}d"
    if conv.groups == conv.in_channels == conv.out_channels and conv.groups > 1:
        return f"depthwise{d}d"
    if all(k == 1 for k in conv.kernel_size):
        return f"pointwise{d}d"
    return f"dense{d}d"


def _macs(m, inp, out):
    conv = m.conv if isinstance(m, ConvAct) else m
    if isinstance(conv, PhaseConvTranspose):
        return out.numel() * conv.weight.shape[1] * math.prod(conv.weight.shape[2:]) // conv.stride**conv.dims
    k = math.prod(conv.kernel_size)
    if isinstance(conv, _DECONV):
        return inp.numel() * (conv.out_channels // conv.groups) * k
    return out.numel() * (conv.in_channels // conv.groups) * k


def main(argv=None):
    ap = argparse.ArgumentParser()
    ap.add_argument("--size", default="384x1248")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--out", default=None)
    a = ap.parse_args(argv)
    h, w = (int(v) for v in a.size.split("x"))
    allocator.reuse_freed_memory()
    torch.set_num_threads(a.threads)
    torch.manual_seed(0)
    fast = optimize_for_inference(GhostStereo(GhostStereoConfig()).eval(), shortcut_in_place=False, fold_se=False)
    acc = defaultdict(lambda: [0.0, 0])
    start = {}

    def pre(m, inp):
        start[id(m)] = time.perf_counter()

    def post(m, inp, out):
        k = _kind(m)
        acc[k][0] += time.perf_counter() - start.pop(id(m))
        acc[k][1] += _macs(m, inp[0], out)

    for m in fast.modules():
        if isinstance(m, (ConvAct, PhaseConvTranspose) + _CONV + _DECONV):
            m.register_forward_pre_hook(pre)
            m.register_forward_hook(post)
    g = torch.Generator().manual_seed(0)
    left, right = torch.randn(1, 3, h, w, generator=g), torch.randn(1, 3, h, w, generator=g)
    per_pass, totals = [], []
    with torch.inference_mode():
        fast(left, right)
        for _ in range(a.repeat):
            acc.clear()
            t = time.perf_counter()
            fast(left, right)
            totals.append(time.perf_counter() - t)
            per_pass.append({k: tuple(v) for k, v in acc.items()})
    kinds = sorted(per_pass[0])
    total = statistics.median(totals)
    rows = {}
    for k in kinds:
        s = statistics.median(p[k][0] for p in per_pass)
        macs = per_pass[0][k][1]
        rows[k] = dict(seconds=s, gmacs=macs / 1e9, gmac_per_s=macs / 1e9 / s, share=s / total)
    conv_s = sum(r["seconds"] for r in rows.values())
    rows["other"] = dict(seconds=total - conv_s, gmacs=0.0, gmac_per_s=0.0, share=(total - conv_s) / total)
    res = dict(cpu=cpu.cpu_name(), torch=torch.__version__, size=[h, w], threads=a.threads, contended=True)
    res.update(pass_s=total, classes=rows)
    print(f"{res['cpu']} {h}x{w} threads={a.threads}: pass {total:.2f} s (median of {a.repeat})")
    for k, r in sorted(rows.items(), key=lambda kv: -kv[1]["seconds"]):
        print(
            f"  {k:12s} {r['seconds']:7.3f} s {100 * r['share']:5.1f} %  {r['gmacs']:6.2f} GMAC  {r['gmac_per_s']:6.1f} GMAC/s"
        )
    if a.out:
        with open(a.out, "w") as f:
            json.dump(res, f, indent=1)


if __name__ == "__main__":
    main()

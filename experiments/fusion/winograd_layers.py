"""Each dense 3x3 conv2d, 1x5x5 conv3d and 2x transposed conv2d of a pass: oneDNN against ops.winograd_conv2d.

    python experiments/fusion/winograd_layers.py THREADS [SIZE]

The optimize_for_inference copy without winograd, random weights, batch 1, SIZE (384x1248): forward
hooks keep each layer's input, then every layer runs both ways, interleaved call by call (min of 7):
oneDNN's conv (or deconvolution) with its activation post-op, and winograd_conv2d (for a transposed
conv: its phase conv, PhaseConvTranspose's weights, then pixel_shuffle; for a 1x5x5 conv3d: a 5x5
conv2d of each depth slice). Prints a line per layer
and the totals.
"""

import sys
import time

import torch
import torch.nn as nn
import torch.nn.functional as F

from ghoststereo import allocator, cpu, ops
from ghoststereo.models import GhostStereo, GhostStereoConfig
from ghoststereo.models.inference import (
    ConvAct,
    OneDNNConv2d,
    PhaseConvTranspose,
    _winograd_depth_slices,
    optimize_for_inference,
)

PW = torch.ops.mkldnn._convolution_pointwise
PWT = torch.ops.mkldnn._convolution_transpose_pointwise


def _slices(c):
    return isinstance(c, nn.Conv3d) and c.kernel_size == (1, 5, 5) and c.groups == 1 and c.in_channels >= 16


def _dense(c):
    return (
        isinstance(c, nn.Conv2d)
        and c.kernel_size == (3, 3)
        and c.stride == (1, 1)
        and c.padding == (1, 1)
        and c.dilation == (1, 1)
        and c.groups == 1
    )


def _deconv(c):
    return isinstance(c, nn.ConvTranspose2d) and c.kernel_size == (4, 4) and c.stride == (2, 2) and c.padding == (1, 1)


def _both_ways(c, attr, sc, x):
    """(oneDNN, winograd) calls of layer ``c`` on its input ``x``."""
    if isinstance(c, nn.ConvTranspose2d):
        ph = PhaseConvTranspose(c)
        return (
            lambda: PWT(x, c.weight, c.bias, [1, 1], [0, 0], [2, 2], [1, 1], 1, attr, sc, ""),
            lambda: F.pixel_shuffle(ops.winograd_conv2d(x, ph.weight, ph.bias, attr, *sc), 2),
        )
    if isinstance(c, nn.Conv3d):
        return (
            lambda: PW(x, c.weight, c.bias, [0, 2, 2], [1, 1, 1], [1, 1, 1], 1, attr, sc, ""),
            lambda: _winograd_depth_slices(x, c.weight, c.bias, attr, sc),
        )
    return (
        lambda: PW(x, c.weight, c.bias, [1, 1], [1, 1], [1, 1], 1, attr, sc, ""),
        lambda: ops.winograd_conv2d(x, c.weight, c.bias, attr, *sc),
    )


def main(argv):
    threads = int(argv[1])
    h, w = (int(v) for v in (argv[2] if len(argv) > 2 else "384x1248").split("x"))
    allocator.reuse_freed_memory()
    torch.set_num_threads(threads)
    torch.manual_seed(0)
    model = optimize_for_inference(GhostStereo(GhostStereoConfig()).eval(), winograd=False)
    caps = []

    def keep(name, conv, attr, scalars):
        return lambda mod, inp, out: caps.append((name, conv, attr, scalars, inp[0].clone()))

    for name, mod in model.named_modules():
        if isinstance(mod, ConvAct) and (_dense(mod.conv) or _deconv(mod.conv) or _slices(mod.conv)):
            mod.register_forward_hook(keep(name, mod.conv, mod.attr, list(mod.scalars)))
        elif (type(mod) is OneDNNConv2d and _dense(mod)) or type(mod) is nn.ConvTranspose2d and _deconv(mod):
            mod.register_forward_hook(keep(name, mod, "none", []))
    g = torch.Generator().manual_seed(1)
    left = torch.rand(1, 3, h, w, generator=g)
    with torch.inference_mode():
        model(left, torch.roll(left, -20, 3))
    print(f"{cpu.cpu_name()} {h}x{w} threads={threads}")
    total = [0.0, 0.0]
    with torch.inference_mode():
        for name, c, attr, sc, x in caps:
            fa, fb = _both_ways(c, attr, sc, x)
            fa(), fb()
            ta, tb = [], []
            for _ in range(7):
                t0 = time.perf_counter()
                fa()
                ta.append(time.perf_counter() - t0)
                t0 = time.perf_counter()
                fb()
                tb.append(time.perf_counter() - t0)
            a, b = min(ta) * 1e3, min(tb) * 1e3
            total[0] += a
            total[1] += b
            kind = "deconv" if isinstance(c, nn.ConvTranspose2d) else ("1x5x5" if isinstance(c, nn.Conv3d) else "conv")
            print(
                f"{name:32s} {kind:6s} {tuple(x.shape)} -> {c.out_channels}: oneDNN {a:6.2f} ms, winograd {b:6.2f} ms, {a / b:.2f}x"
            )
    print(f"total: oneDNN {total[0]:.1f} ms, winograd {total[1]:.1f} ms over {len(caps)} layers")


if __name__ == "__main__":
    main(sys.argv)

"""Micro-benchmarks behind docs/SPEED.md's table of cat rewrites (one step at the network's shapes).

    python experiments/fusion/cat_micro.py --threads 1 --out experiments/fusion/cat_micro_t1.json

Per shape (N, C_in, m, H, W, C_next), all channels-last float32 through oneDNN, minimum of
``--repeat`` calls in ms:
- ghost: 1x1 conv + ReLU, depthwise 3x3 + ReLU, cat ("base") against one grouped conv with an
  identity tap and the depthwise kernel per group ("grouped", interleaved channels);
- cat: torch.cat against copies into the slices of a preallocated map;
- shortcut: cat(y1, y2) + s against in-place adds into the slices of s;
- split: 1x1 conv of cat(x1, x2) against two half-width 1x1 convs (the second with oneDNN's
  in-place add post-op);
- depth_as_batch: a 1x5x5 conv3d against the 5x5 conv2d of the (N*D, C, H, W) view.
"""

from __future__ import annotations

import argparse
import json
import time

import torch

from ghoststereo import allocator, cpu

CL, CL3 = torch.channels_last, torch.channels_last_3d
Z, O = [0, 0], [1, 1]


def _min_ms(f, n):
    f()
    best = float("inf")
    for _ in range(n):
        t = time.perf_counter()
        f()
        best = min(best, time.perf_counter() - t)
    return best * 1e3


def _ghost_case(n, cin, m, h, w, c2, repeat):
    op = torch.ops.mkldnn._convolution_pointwise
    add_into = torch.ops.mkldnn._convolution_pointwise_.binary
    x = torch.randn(n, cin, h, w).contiguous(memory_format=CL)
    wp, bp = torch.randn(m, cin, 1, 1).contiguous(memory_format=CL), torch.randn(m)
    wd, bd = torch.randn(m, 1, 3, 3).contiguous(memory_format=CL), torch.randn(m)
    wg = torch.zeros(2 * m, 1, 3, 3)
    wg[0::2, 0, 1, 1] = 1
    wg[1::2] = wd
    wg = wg.contiguous(memory_format=CL)
    bg = torch.zeros(2 * m)
    bg[1::2] = bd
    x1 = torch.randn(n, m, h, w).contiguous(memory_format=CL)
    x2 = torch.randn(n, m, h, w).contiguous(memory_format=CL)
    s = torch.randn(n, 2 * m, h, w).contiguous(memory_format=CL)
    w2 = torch.randn(c2, 2 * m, 1, 1).contiguous(memory_format=CL)
    b2 = torch.randn(c2)
    w2a, w2b = (w2[:, :m].contiguous(memory_format=CL), w2[:, m:].contiguous(memory_format=CL))

    def base():
        y1 = op(x, wp, bp, Z, O, O, 1, "relu", [], "")
        return torch.cat([y1, op(y1, wd, bd, O, O, O, m, "relu", [], "")], 1)

    def grouped():
        return op(op(x, wp, bp, Z, O, O, 1, "relu", [], ""), wg, bg, O, O, O, m, "relu", [], "")

    def slices():
        out = torch.empty(n, 2 * m, h, w, memory_format=CL)
        out[:, :m].copy_(x1)
        out[:, m:].copy_(x2)
        return out

    def shortcut_in_place():
        s[:, :m].add_(x1)
        s[:, m:].add_(x2)
        return s

    def split():
        y = op(x1, w2a, b2, Z, O, O, 1, "none", [], "")
        return add_into(y, x2, w2b, None, Z, O, O, 1, "add", 1.0, None, [], None)

    with torch.inference_mode():
        g = grouped()
        assert torch.allclose(g.reshape(n, m, 2, h, w).transpose(1, 2).reshape(n, 2 * m, h, w), base(), atol=1e-3)
        assert torch.allclose(split(), op(torch.cat([x1, x2], 1), w2, b2, Z, O, O, 1, "none", [], ""), atol=1e-2)
        fns = dict(
            ghost_base=base,
            ghost_grouped=grouped,
            cat=lambda: torch.cat([x1, x2], 1),
            cat_slices=slices,
            shortcut_cat_add=lambda: torch.cat([x1, x2], 1).add_(s),
            shortcut_in_place=shortcut_in_place,
            split_cat_conv=lambda: op(torch.cat([x1, x2], 1), w2, b2, Z, O, O, 1, "none", [], ""),
            split_two_convs=split,
        )
        return {k: _min_ms(f, repeat) for k, f in fns.items()}


def _depth_case(c, d, h, w, repeat):
    op = torch.ops.mkldnn._convolution_pointwise
    x = torch.randn(1, c, d, h, w).contiguous(memory_format=CL3)
    w3, b = torch.randn(c, c, 1, 5, 5).contiguous(memory_format=CL3), torch.randn(c)
    w2 = w3[:, :, 0].contiguous(memory_format=CL)

    def as_2d():
        y = op(x.permute(0, 2, 1, 3, 4).reshape(d, c, h, w), w2, b, [2, 2], O, O, 1, "leaky_relu", [0.01], "")
        return y.reshape(1, d, c, h, w).permute(0, 2, 1, 3, 4)

    def as_3d():
        return op(x, w3, b, [0, 2, 2], [1, 1, 1], [1, 1, 1], 1, "leaky_relu", [0.01], "")

    with torch.inference_mode():
        assert torch.allclose(as_2d(), as_3d(), atol=1e-2)
        return dict(conv3d_1x5x5=_min_ms(as_3d, repeat), conv2d_5x5_view=_min_ms(as_2d, repeat))


def main(argv=None):
    ap = argparse.ArgumentParser()
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--repeat", type=int, default=11)
    ap.add_argument("--out", default=None)
    a = ap.parse_args(argv)
    allocator.reuse_freed_memory()
    torch.set_num_threads(a.threads)
    torch.manual_seed(0)
    res = dict(cpu=cpu.cpu_name(), torch=torch.__version__, threads=a.threads, contended=True, ghost={}, depth={})
    for shape in [
        (2, 24, 36, 96, 312, 12),
        (2, 40, 60, 48, 156, 20),
        (2, 80, 240, 24, 78, 40),
        (2, 160, 480, 12, 39, 56),
    ]:
        row = _ghost_case(*shape, a.repeat)
        res["ghost"][str(shape)] = row
        print(shape, "  ".join(f"{k} {v:.2f}" for k, v in row.items()))
    for shape in [(8, 48, 96, 312), (16, 24, 48, 156), (32, 12, 24, 78)]:
        row = _depth_case(*shape, a.repeat)
        res["depth"][str(shape)] = row
        print(shape, "  ".join(f"{k} {v:.2f}" for k, v in row.items()))
    if a.out:
        with open(a.out, "w") as f:
            json.dump(res, f, indent=1)


if __name__ == "__main__":
    main()

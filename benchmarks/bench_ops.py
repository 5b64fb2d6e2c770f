"""Fused ops vs their reference, forward and forward+backward, float32, same run.

Sizes are the network's at 1/4 resolution of ``ghoststereo.bench``'s resolutions (the one definition
``ghoststereo bench`` uses too): SceneFlow 544x960 -> 136x240, KITTI 384x1248 -> 96x312; B=1, C=48,
G=8, D=48; top-k k=2 on (1, 48, h, w); upsampling (1,1,h,w) -> (1,9,4h,4w).
The depthwise conv3d weight gradient (a training-only op: the backward of the Ghost3D cheap
operations and bottleneck shortcuts, 3x3x3) and training-mode batch norm run at the shapes a
256x512, batch-2 training crop gives them (see DW_SHAPES and BN_SHAPES). The narrow conv3d (an
inference op) runs at the shapes of the 384x1248 inference pass that the inference copy gives it
(NARROW_SHAPES), ops.depthwise_conv at the depthwise convs it takes (DEPTHWISE_SHAPES), against
the reference and against oneDNN's conv + activation, which they replace; ops.ghost_cheap_cat at
Ghost modules of the pass (GHOST_CHEAP_CAT_SHAPES) against oneDNN's depthwise conv + torch.cat;
ops.winograd_conv2d at four of the pass's dense 3x3 convs (WINOGRAD_SHAPES) against oneDNN's
direct conv; ops.conv_transpose_x2 at Ghost-CVA's last deconv and the head's
(CONV_TRANSPOSE_X2_SHAPES) against the reference, oneDNN's deconvolution and (16 -> 1) the phase
conv on ops.narrow_conv3d that the inference copy ran before.
``floor`` is the time to allocate and write the gwc output once (torch.empty(n).fill_(0)).

Both sides of every comparison get the same rounds (ROUNDS, after one warm-up round; the floor
too), and ``impl`` is the top parametrize decorator of each test, the one pytest varies fastest, so
that fused and reference of one configuration run back to back rather than all fused cases before
all reference ones (a change in machine load then hits both alike).

    pytest benchmarks/bench_ops.py --benchmark-enable --benchmark-json=b.json && python -m benchmarks.report --stat min b.json
"""

from __future__ import annotations

import ctypes
import os
import sys

import pytest
import torch

from ghoststereo import bench, ops, reference

QUICK = os.environ.get("GHOSTSTEREO_BENCH_QUICK", "") not in ("", "0")  # see conftest.py
C, G, K, S = bench.FEATURE_CHANNELS, bench.GROUPS, bench.TOPK_K, bench.UPSAMPLE
D = bench.MAX_DISP // S
SIZES = bench.op_sizes(quick=QUICK)
IMPLS = {"fused": ops, "reference": reference}
# One count for both sides: report.py compares a statistic of each, and the minimum of more rounds
# is lower by chance alone.
ROUNDS = 1 if QUICK else 5
# (N, C, D, H, W), layout: inputs of the depthwise 3x3x3 weight gradient in one training step at
# 256x512, batch 2 (1/4 is 64x128 with D=48). The hourglass's way down runs channels_last_3d, its way
# up (after torch.cat) contiguous.
DW_SHAPES = (
    {"quick-1x8x6x4x8-cl": ((1, 8, 6, 4, 8), "channels_last_3d")}
    if QUICK
    else {
        "down1.ghost1-2x8x48x64x128-cl": ((2, 8, 48, 64, 128), "channels_last_3d"),
        "down2.ghost1-2x16x24x32x64-cl": ((2, 16, 24, 32, 64), "channels_last_3d"),
        "agg1.shortcut-2x32x24x32x64": ((2, 32, 24, 32, 64), "contiguous"),
        "agg0.shortcut-2x64x12x16x32": ((2, 64, 12, 16, 32), "contiguous"),
    }
)
DW_KERNEL, DW_PADDING = (3, 3, 3), (1, 1, 1)  # GhostStereoConfig.ghost3d_dw_size = 3
# (N, C, ...), layout: training-mode batch norm inputs of that training step (the 2D maps hold
# the left and right views: batch 4).
BN_SHAPES = (
    {"quick-2x8x6x4x8-cl": ((2, 8, 6, 4, 8), "channels_last_3d")}
    if QUICK
    else {
        "cve.corr_stem-2x8x48x64x128-cl": ((2, 8, 48, 64, 128), "channels_last_3d"),
        "cva.cgf8-2x16x24x32x64-cl": ((2, 16, 24, 32, 64), "channels_last_3d"),
        "decoder-4x48x64x128": ((4, 48, 64, 128), "contiguous"),
        "stem2-4x32x128x256": ((4, 32, 128, 256), "contiguous"),
    }
)

# name -> (input shape, C_out, kernel, activation): the convs optimize_for_inference routes to
# ops.narrow_conv3d in one 384x1248 pass (1/4 resolution, D = 48)
NARROW_SHAPES = (
    {"quick-1x8x4x6x20-3x3x3": ((1, 8, 4, 6, 20), 8, (3, 3, 3), "leaky_relu")}
    if QUICK
    else {
        "cve.corr_stem-1x8x48x96x312-3x3x3": ((1, 8, 48, 96, 312), 8, (3, 3, 3), "leaky_relu"),
        "cve.agg-1x8x48x96x312-1x5x5": ((1, 8, 48, 96, 312), 8, (1, 5, 5), "leaky_relu"),
        "down1.primary1-1x8x48x96x312-1x1x1": ((1, 8, 48, 96, 312), 8, (1, 1, 1), "relu"),
        "agg1.primary2-1x32x24x48x156-1x1x1": ((1, 32, 24, 48, 156), 8, (1, 1, 1), "none"),
        "up1.phase-1x16x24x48x156-3x3x3": ((1, 16, 24, 48, 156), 8, (3, 3, 3), "none"),
    }
)

# (N, C, spatial), kernel, stride, activation: the depthwise convs the inference copy sends to
# ops.depthwise_conv in one 384 x 1248 pass (padding kernel // 2)
DEPTHWISE_SHAPES = (
    {"quick-1x8x4x6x20-3x3x3": ((1, 8, 4, 6, 20), (3, 3, 3), 1, "relu")}
    if QUICK
    else {
        "down1.cheap1-1x8x48x96x312-3x3x3": ((1, 8, 48, 96, 312), (3, 3, 3), 1, "relu"),
        "down1.dw_a-1x8x48x96x312-3x3x3-s2": ((1, 8, 48, 96, 312), (3, 3, 3), 2, "none"),
        "blocks1.dw_a-2x24x192x624-3x3-s2": ((2, 24, 192, 624), (3, 3), 2, "none"),
        "blocks3.dw_a-2x36x96x312-5x5-s2": ((2, 36, 96, 312), (5, 5), 2, "none"),
    }
)

# (N, C, spatial), ghost channels C2, kernel, activation: Ghost modules whose cheap operation +
# cat the inference copy sends to ops.ghost_cheap_cat in one 384 x 1248 pass, and (not routed) a
# 3D one of the hourglass
GHOST_CHEAP_CAT_SHAPES = (
    {"quick-1x8x6x20-3x3": ((1, 8, 6, 20), 8, (3, 3), "relu")}
    if QUICK
    else {
        "blocks0.ghost1-2x8x192x624": ((2, 8, 192, 624), 8, (3, 3), "relu"),
        "blocks2.ghost1-2x36x96x312": ((2, 36, 96, 312), 36, (3, 3), "relu"),
        "blocks6.4.ghost1-2x336x24x78": ((2, 336, 24, 78), 336, (3, 3), "relu"),
        # not routed: faster in isolation, no difference resolved inside the pass (docs/SPEED.md)
        "agg1.ghost1-1x16x24x48x156-3d": ((1, 16, 24, 48, 156), 16, (3, 3, 3), "relu"),
    }
)

# the int8 copy's conv inputs: Ghost-CVE's volume at 1/4 of 384 x 1248 and the head's 1/2 map
QUANTIZE_SHAPES = (
    {"quick-1x8x4x6x20-cl": (1, 8, 4, 6, 20)}
    if QUICK
    else {
        "cve-1x8x48x96x312-cl": (1, 8, 48, 96, 312),
        "head.spx2-1x64x192x624-cl": (1, 64, 192, 624),
    }
)

WINOGRAD_SHAPES = (
    {"quick-1x16x9x21-to24": ((1, 16, 9, 21), 24, "relu")}
    if QUICK
    else {
        "head.spx2-1x64x192x624-to64": ((1, 64, 192, 624), 64, "relu"),
        "descriptor-2x96x96x312-to48": ((2, 96, 96, 312), 48, "leaky_relu"),
        "decoder.up16_8-2x80x48x156-to80": ((2, 80, 48, 156), 80, "leaky_relu"),
        "decoder.up32_16-2x224x24x78-to224": ((2, 224, 24, 78), 224, "leaky_relu"),
    }
)

CONV_TRANSPOSE_X2_SHAPES = (
    {"quick-1x16x3x6x20-to1": ((1, 16, 3, 6, 20), 1)}
    if QUICK
    else {
        "cva.up1-1x16x24x48x156-to1": ((1, 16, 24, 48, 156), 1),
        # not routed: oneDNN wins or ties at 9 output channels
        "head.spx-1x64x192x624-to9": ((1, 64, 192, 624), 9),
    }
)

_CHANNELS_LAST = {4: torch.channels_last, 5: torch.channels_last_3d}  # by rank


def _onednn_conv_act(x, w, b, padding, activation="none", negative_slope=0.01, stride=None, groups=1):
    """What the inference copy ran before ops.narrow_conv3d / ops.depthwise_conv: oneDNN's conv with
    its activation post-op."""
    ones = [1] * (x.dim() - 2)
    stride = ones if stride is None else stride
    if activation == "none":
        return torch.mkldnn_convolution(x, w, b, padding, stride, ones, groups)
    scalars = [negative_slope] if activation == "leaky_relu" else []
    return torch.ops.mkldnn._convolution_pointwise(x, w, b, padding, stride, ones, groups, activation, scalars, "")


def _run(benchmark, fn, impl, mode, **info):
    benchmark.extra_info.update(impl=impl, mode=mode, rounds=ROUNDS, **info)
    benchmark.pedantic(fn, rounds=ROUNDS, iterations=1, warmup_rounds=1)


def _grad_step(out: torch.Tensor, grad: torch.Tensor, inputs) -> None:
    out.backward(grad)
    for t in inputs:
        t.grad = None


@pytest.mark.parametrize("impl", list(IMPLS))
@pytest.mark.parametrize("size", list(SIZES))
@pytest.mark.parametrize("normalize", [True, False], ids=["norm", "plain"])
@pytest.mark.parametrize("mode", ["fwd", "fwdbwd"])
def test_gwc_volume(benchmark, impl, mode, normalize, size):
    h, w = SIZES[size]
    g = torch.Generator().manual_seed(0)
    left = torch.randn(1, C, h, w, generator=g)
    right = torch.randn(1, C, h, w, generator=g)
    fn_op = IMPLS[impl].gwc_volume
    benchmark.group = f"gwc_volume {'norm' if normalize else 'plain'} {mode} {size}"
    if mode == "fwd":
        with torch.no_grad():
            _run(
                benchmark,
                lambda: fn_op(left, right, D, G, normalize),
                impl,
                mode,
                op=f"gwc_volume ({'normalize' if normalize else 'plain'})",
                size=size,
            )
        return
    left.requires_grad_()
    right.requires_grad_()
    grad = torch.randn(1, G, D, h, w, generator=g)
    _run(
        benchmark,
        lambda: _grad_step(fn_op(left, right, D, G, normalize), grad, (left, right)),
        impl,
        mode,
        op=f"gwc_volume ({'normalize' if normalize else 'plain'})",
        size=size,
    )


@pytest.mark.parametrize("impl", list(IMPLS))
@pytest.mark.parametrize("size", list(SIZES))
def test_gwc_volume_channels_last(benchmark, impl, size):
    """What the inference model asks for: NHWC features in, a channels_last_3d volume out (the
    fused op writes that layout itself; the reference volume is converted, as the model did)."""
    h, w = SIZES[size]
    g = torch.Generator().manual_seed(0)
    left = torch.randn(1, C, h, w, generator=g).contiguous(memory_format=torch.channels_last)
    right = torch.randn(1, C, h, w, generator=g).contiguous(memory_format=torch.channels_last)
    fn_op = IMPLS[impl].gwc_volume
    benchmark.group = f"gwc_volume NHWC -> channels_last_3d fwd {size}"

    def run():
        return fn_op(left, right, D, G, True).contiguous(memory_format=torch.channels_last_3d)

    with torch.no_grad():
        _run(benchmark, run, impl, "fwd", op="gwc_volume (normalize, NHWC -> channels_last_3d)", size=size)


@pytest.mark.parametrize("impl", list(IMPLS))
@pytest.mark.parametrize("size", list(SIZES))
@pytest.mark.parametrize("mode", ["fwd", "fwdbwd"])
def test_topk_regression(benchmark, impl, mode, size):
    h, w = SIZES[size]
    g = torch.Generator().manual_seed(1)
    cost = torch.randn(1, D, h, w, generator=g)
    fn_op = IMPLS[impl].topk_regression
    benchmark.group = f"topk_regression {mode} {size}"
    if mode == "fwd":
        with torch.no_grad():
            _run(benchmark, lambda: fn_op(cost, K), impl, mode, op="topk_regression (k=2)", size=size)
        return
    cost.requires_grad_()
    grad = torch.randn(1, 1, h, w, generator=g)
    _run(
        benchmark, lambda: _grad_step(fn_op(cost, K), grad, (cost,)), impl, mode, op="topk_regression (k=2)", size=size
    )


@pytest.mark.parametrize("impl", list(IMPLS))
@pytest.mark.parametrize("size", list(SIZES))
@pytest.mark.parametrize("mode", ["fwd", "fwdbwd"])
def test_context_upsample(benchmark, impl, mode, size):
    h, w = SIZES[size]
    g = torch.Generator().manual_seed(2)
    disp = torch.rand(1, 1, h, w, generator=g) * D
    weights = torch.randn(1, 9, S * h, S * w, generator=g).softmax(dim=1)
    fn_op = IMPLS[impl].context_upsample
    benchmark.group = f"context_upsample {mode} {size}"
    if mode == "fwd":
        with torch.no_grad():
            _run(benchmark, lambda: fn_op(disp, weights), impl, mode, op="context_upsample (x4)", size=size)
        return
    disp.requires_grad_()
    weights.requires_grad_()
    grad = torch.randn(1, 1, S * h, S * w, generator=g)
    _run(
        benchmark,
        lambda: _grad_step(fn_op(disp, weights), grad, (disp, weights)),
        impl,
        mode,
        op="context_upsample (x4)",
        size=size,
    )


@pytest.mark.parametrize("impl", list(IMPLS) + ["composed"])
@pytest.mark.parametrize("size", list(SIZES))
@pytest.mark.parametrize("mode", ["fwd", "fwdbwd"])
def test_softmax_context_upsample(benchmark, impl, mode, size):
    """The head's upsampling from its NHWC logits (what the network's deconv writes); ``composed`` is
    torch.softmax then the fused context_upsample, what the model runs without the fused op."""
    h, w = SIZES[size]
    g = torch.Generator().manual_seed(2)
    disp = torch.rand(1, 1, h, w, generator=g) * D
    logits = (3 * torch.randn(1, 9, S * h, S * w, generator=g)).contiguous(memory_format=torch.channels_last)
    if impl == "composed":
        fn_op = lambda d, lg: ops.context_upsample(d, torch.softmax(lg, dim=1))  # noqa: E731
    else:
        fn_op = IMPLS[impl].softmax_context_upsample
    benchmark.group = f"softmax_context_upsample {mode} {size}"
    op = "softmax_context_upsample (x4, NHWC logits)"
    if mode == "fwd":
        with torch.no_grad():
            _run(benchmark, lambda: fn_op(disp, logits), impl, mode, op=op, size=size)
        return
    disp.requires_grad_()
    logits.requires_grad_()
    grad = torch.randn(1, 1, S * h, S * w, generator=g)
    _run(benchmark, lambda: _grad_step(fn_op(disp, logits), grad, (disp, logits)), impl, mode, op=op, size=size)


@pytest.mark.parametrize("impl", list(IMPLS))
@pytest.mark.parametrize("size", list(DW_SHAPES))
def test_depthwise_conv3d_weight_grad(benchmark, impl, size):
    """The weight gradient of a Ghost3D depthwise conv, in the layout its backward hands over."""
    shape, layout = DW_SHAPES[size]
    fmt = torch.channels_last_3d if layout == "channels_last_3d" else torch.contiguous_format
    g = torch.Generator().manual_seed(3)
    x = torch.randn(*shape, generator=g).contiguous(memory_format=fmt)
    grad = torch.randn(*shape, generator=g).contiguous(memory_format=fmt)
    fn_op = IMPLS[impl].depthwise_conv3d_weight_grad
    benchmark.group = f"depthwise_conv3d_weight_grad {size}"
    with torch.no_grad():
        _run(
            benchmark,
            lambda: fn_op(grad, x, DW_KERNEL, DW_PADDING),
            impl,
            "wgrad",
            op="depthwise_conv3d_weight_grad (3x3x3)",
            size=size,
            shape=list(shape),
            layout=layout,
        )


@pytest.mark.parametrize("impl", list(IMPLS))
@pytest.mark.parametrize("size", list(BN_SHAPES))
@pytest.mark.parametrize("mode", ["fwd", "fwdbwd"])
def test_batch_norm_train(benchmark, impl, mode, size):
    """Training-mode batch norm (batch statistics, affine) with its gradients in input, weight and bias."""
    shape, layout = BN_SHAPES[size]
    fmt = torch.channels_last_3d if layout == "channels_last_3d" else torch.contiguous_format
    g = torch.Generator().manual_seed(4)
    x = torch.randn(*shape, generator=g).contiguous(memory_format=fmt)
    grad = torch.randn(*shape, generator=g).contiguous(memory_format=fmt)
    w = torch.rand(shape[1], generator=g) + 0.5
    b = torch.randn(shape[1], generator=g)
    fn_op = IMPLS[impl].batch_norm_train
    benchmark.group = f"batch_norm_train {size} {mode}"
    info = dict(op="batch_norm_train", size=size, shape=list(shape), layout=layout)
    if mode == "fwd":
        with torch.no_grad():
            _run(benchmark, lambda: fn_op(x, w, b, 1e-5), impl, mode, **info)
    else:
        leaves = [t.clone().requires_grad_(True) for t in (x, w, b)]
        _run(benchmark, lambda: _grad_step(fn_op(*leaves, 1e-5)[0], grad, leaves), impl, mode, **info)


def _huge_page_empty(n: int) -> torch.Tensor:
    """torch.empty(n) with the same transparent-huge-page hint the fused kernels give their outputs."""
    t = torch.empty(n)
    if sys.platform.startswith("linux"):
        huge, madv_hugepage = 2 << 20, 14
        begin = t.data_ptr()
        lo = (begin + huge - 1) // huge * huge
        hi = (begin + 4 * n) // huge * huge
        if hi > lo:
            ctypes.CDLL(None).madvise(ctypes.c_void_p(lo), ctypes.c_size_t(hi - lo), ctypes.c_int(madv_hugepage))
    return t


@pytest.mark.parametrize("size", list(SIZES))
@pytest.mark.parametrize("pages", ["default", "huge"])
def test_gwc_output_floor(benchmark, size, pages):
    """Allocate and write once a tensor of the gwc output's size: what no gwc forward can beat.

    ``huge`` gives the fresh tensor the kernels' own MADV_HUGEPAGE hint first, so that the floor
    and the fused forward pay for the same kind of page faults.
    """
    h, w = SIZES[size]
    n = G * D * h * w
    alloc = torch.empty if pages == "default" else _huge_page_empty
    benchmark.group = f"gwc_volume floor {size}"
    benchmark.extra_info.update(impl="floor", pages=pages, mode="fwd", op="gwc output write", size=size, bytes=4 * n)
    benchmark.extra_info["rounds"] = ROUNDS
    # the rounds of the fused forward it is compared with
    benchmark.pedantic(lambda: alloc(n).fill_(0), rounds=ROUNDS, iterations=1, warmup_rounds=1)


@pytest.mark.parametrize("impl", ["fused", "reference", "onednn"])
@pytest.mark.parametrize("size", list(NARROW_SHAPES))
def test_narrow_conv3d(benchmark, impl, size):
    """A stride-1 3D conv to 8 channels with its activation, channels_last_3d, no grad (inference)."""
    if impl == "onednn" and not torch.backends.mkldnn.is_available():
        pytest.skip("this torch build has no oneDNN")
    shape, cout, kernel, act = NARROW_SHAPES[size]
    g = torch.Generator().manual_seed(5)
    x = torch.randn(*shape, generator=g).contiguous(memory_format=torch.channels_last_3d)
    w = torch.randn(cout, shape[1], *kernel, generator=g).contiguous(memory_format=torch.channels_last_3d)
    b = torch.randn(cout, generator=g)
    padding = [k // 2 for k in kernel]
    fn_op = _onednn_conv_act if impl == "onednn" else IMPLS[impl].narrow_conv3d
    benchmark.group = f"narrow_conv3d {size}"
    with torch.no_grad():
        _run(benchmark, lambda: fn_op(x, w, b, padding, act), impl, "fwd", op="narrow_conv3d", size=size)


@pytest.mark.parametrize("impl", ["fused", "reference", "onednn"])
@pytest.mark.parametrize("size", list(DEPTHWISE_SHAPES))
def test_depthwise_conv(benchmark, impl, size):
    """A depthwise conv with its activation, channels-last, no grad (inference)."""
    if impl == "onednn" and not torch.backends.mkldnn.is_available():
        pytest.skip("this torch build has no oneDNN")
    shape, kernel, s, act = DEPTHWISE_SHAPES[size]
    fmt = _CHANNELS_LAST[len(shape)]
    g = torch.Generator().manual_seed(5)
    x = torch.randn(*shape, generator=g).contiguous(memory_format=fmt)
    w = torch.randn(shape[1], 1, *kernel, generator=g).contiguous(memory_format=fmt)
    b = torch.randn(shape[1], generator=g)
    padding, stride = [k // 2 for k in kernel], [s] * len(kernel)
    if impl == "onednn":
        fn = lambda: _onednn_conv_act(x, w, b, padding, act, stride=stride, groups=shape[1])  # noqa: E731
    else:
        fn = lambda: IMPLS[impl].depthwise_conv(x, w, b, stride, padding, act)  # noqa: E731
    benchmark.group = f"depthwise_conv {size}"
    with torch.no_grad():
        _run(benchmark, fn, impl, "fwd", op="depthwise_conv", size=size)


@pytest.mark.parametrize("impl", ["fused", "reference", "onednn"])
@pytest.mark.parametrize("size", list(GHOST_CHEAP_CAT_SHAPES))
def test_ghost_cheap_cat(benchmark, impl, size):
    """A Ghost module's cat(primary, act(depthwise(primary))), channels-last, no grad (inference);
    ``onednn`` is what the inference copy ran before: oneDNN's depthwise conv + torch.cat."""
    if impl == "onednn" and not torch.backends.mkldnn.is_available():
        pytest.skip("this torch build has no oneDNN")
    shape, c2, kernel, act = GHOST_CHEAP_CAT_SHAPES[size]
    fmt = _CHANNELS_LAST[len(shape)]
    g = torch.Generator().manual_seed(6)
    x = torch.randn(*shape, generator=g).contiguous(memory_format=fmt)
    w = torch.randn(c2, 1, *kernel, generator=g).contiguous(memory_format=fmt)
    b = torch.randn(c2, generator=g)
    padding = [k // 2 for k in kernel]
    if impl == "onednn":
        fn = lambda: torch.cat([x, _onednn_conv_act(x[:, :c2], w, b, padding, act, groups=c2)], 1)  # noqa: E731
    else:
        fn = lambda: IMPLS[impl].ghost_cheap_cat(x, w, b, act)  # noqa: E731
    benchmark.group = f"ghost_cheap_cat {size}"
    with torch.no_grad():
        _run(benchmark, fn, impl, "fwd", op="ghost_cheap_cat", size=size)


@pytest.mark.parametrize("impl", ["fused", "reference", "onednn"])
@pytest.mark.parametrize("size", list(WINOGRAD_SHAPES))
def test_winograd_conv2d(benchmark, impl, size):
    """A dense 3x3 conv2d with its activation, channels-last, no grad (inference); ``onednn`` is what
    the inference copy ran before: oneDNN's direct conv with its activation post-op."""
    if impl == "onednn" and not torch.backends.mkldnn.is_available():
        pytest.skip("this torch build has no oneDNN")
    shape, cout, act = WINOGRAD_SHAPES[size]
    g = torch.Generator().manual_seed(7)
    x = torch.randn(*shape, generator=g).contiguous(memory_format=torch.channels_last)
    w = (torch.randn(cout, shape[1], 3, 3, generator=g) / (9 * shape[1]) ** 0.5).contiguous(
        memory_format=torch.channels_last
    )
    b = torch.randn(cout, generator=g)
    if impl == "onednn":
        fn = lambda: _onednn_conv_act(x, w, b, [1, 1], act, 0.1)  # noqa: E731
    else:
        fn = lambda: IMPLS[impl].winograd_conv2d(x, w, b, act, 0.1)  # noqa: E731
    benchmark.group = f"winograd_conv2d {size}"
    with torch.no_grad():
        _run(benchmark, fn, impl, "fwd", op="winograd_conv2d", size=size)


@pytest.mark.parametrize("impl", ["fused", "reference"])
@pytest.mark.parametrize("size", list(QUANTIZE_SHAPES))
def test_quantize_u8(benchmark, impl, size):
    """float32 -> uint8 of a channels-last activation (an int8 conv's input); ``reference`` is what
    the int8 copy ran before: quantize_per_tensor(...).int_repr()."""
    shape = QUANTIZE_SHAPES[size]
    fmt = _CHANNELS_LAST[len(shape)]
    x = torch.randn(*shape, generator=torch.Generator().manual_seed(8)).contiguous(memory_format=fmt)
    fn = lambda: IMPLS[impl].quantize_u8(x, 0.013, 60)  # noqa: E731
    benchmark.group = f"quantize_u8 {size}"
    _run(benchmark, fn, impl, "fwd", op="quantize_u8", size=size)


@pytest.mark.parametrize("impl", ["fused", "reference", "onednn", "phase"])
@pytest.mark.parametrize("size", list(CONV_TRANSPOSE_X2_SHAPES))
def test_conv_transpose_x2(benchmark, impl, size):
    """The 2x transposed conv (kernel 4, stride 2, padding 1), channels-last input, no grad (inference)."""
    from ghoststereo.models.inference import PhaseConvTranspose

    shape, cout = CONV_TRANSPOSE_X2_SHAPES[size]
    if impl == "onednn" and not torch.backends.mkldnn.is_available():
        pytest.skip("this torch build has no oneDNN")
    if impl == "phase" and (cout != 1 or len(shape) != 5):
        pytest.skip("the phase conv on ops.narrow_conv3d replaced only the 16 -> 1 deconv")
    fmt = _CHANNELS_LAST[len(shape)]
    g = torch.Generator().manual_seed(5)
    x = torch.randn(*shape, generator=g).contiguous(memory_format=fmt)
    deconv = (torch.nn.ConvTranspose3d if len(shape) == 5 else torch.nn.ConvTranspose2d)(shape[1], cout, 4, 2, 1)
    deconv.weight.data = deconv.weight.data.contiguous(memory_format=fmt)
    w, b = deconv.weight.detach(), deconv.bias.detach()
    if impl == "onednn":
        fn = lambda: deconv(x)  # noqa: E731
    elif impl == "phase":
        phase = PhaseConvTranspose(deconv)
        phase.narrow = True  # what optimize_for_inference(conv_transpose_x2=False) sets on it
        fn = lambda: phase(x)  # noqa: E731
    else:
        fn = lambda: IMPLS[impl].conv_transpose_x2(x, w, b, "none", 0.01, cout == 1)  # noqa: E731
    benchmark.group = f"conv_transpose_x2 {size}"
    with torch.no_grad():
        _run(benchmark, fn, impl, "fwd", op="conv_transpose_x2", size=size)

"""The contract of every fused op as data: what tests/test_op_contract.py checks for each.

An ``OpSpec`` names an op registered as ``torch.ops.ghoststereo.NAME``, with its Python faces
``ghoststereo.ops.NAME`` (fused on CPU) and ``ghoststereo.reference.NAME`` (the definition); sample
inputs of awkward shapes and layouts; the positions of its differentiable arguments; how to build
its backward op's inputs; and bad inputs with the argument their error must name.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Callable, Optional, Tuple

import torch

from helpers import layout, tied_free_cost


@dataclass(frozen=True)
class Sample:
    id: str
    make: Callable[[torch.dtype, torch.Generator], tuple]  # positional arguments of ops.NAME / reference.NAME


@dataclass(frozen=True)
class BadInput:
    id: str
    make: Callable[[], tuple]
    match: str  # a regex the ValueError's message matches; it starts with the argument's name
    raw: bool = True  # torch.ops.ghoststereo.NAME refuses it too (False: only the Python faces check it)


@dataclass(frozen=True)
class OpSpec:
    name: str
    samples: Tuple[Sample, ...]
    bad: Tuple[BadInput, ...]
    differentiable: Tuple[int, ...] = ()  # argument positions that take a gradient
    outputs: Callable = lambda r: (r,)  # ops.NAME / reference.NAME result -> its tensors
    raw_outputs: Callable = lambda r: (r,)  # torch.ops result -> the same tensors
    backward_args: Optional[Callable] = None  # (args, raw result, generator) -> NAME_backward's arguments
    large: Tuple[Sample, ...] = ()  # big enough to split over threads (determinism)
    gradcheck: bool = True
    # the input dtypes it takes; a float32-only op is checked against its reference in float32, bit for bit
    dtypes: Tuple[torch.dtype, ...] = (torch.float64, torch.float32)
    out_dtype: Optional[torch.dtype] = None  # None: the input's


def _randn(gen, dtype, *shape):
    return torch.randn(*shape, generator=gen, dtype=torch.float64).to(dtype)


def _cotangent(t: torch.Tensor, gen) -> torch.Tensor:
    """A random gradient in the layout of ``t`` (a channels-last output gets a channels-last gradient)."""
    return torch.empty_like(t).copy_(torch.randn(t.shape, generator=gen, dtype=torch.float64))


# ------------------------------------------------------------------------------ gwc_volume


def _gwc(shape, max_disp, groups, normalize, lay="contiguous"):
    def make(dtype, gen):
        left, right = _randn(gen, dtype, *shape), _randn(gen, dtype, *shape)
        return layout(left, lay), layout(right, lay), max_disp, groups, normalize

    return make


def _gwc_backward(args, raw, gen):
    left, right, max_disp, groups, normalize = args
    return _cotangent(raw, gen), left.detach(), right.detach(), max_disp, groups, normalize


_x = lambda *s: torch.randn(*s)  # noqa: E731  (bad inputs need no seed: they never get that far)

GWC = OpSpec(
    name="gwc_volume",
    samples=(
        Sample("max_disp_over_width", _gwc((2, 4, 2, 5), 7, 2, False)),
        Sample("max_disp_over_width_normalized", _gwc((2, 6, 3, 5), 7, 2, True)),
        Sample("one_channel_per_group", _gwc((2, 6, 3, 5), 3, 6, True)),
        Sample("one_group_one_row", _gwc((1, 5, 1, 9), 4, 1, False)),
        Sample("channels_last", _gwc((1, 6, 2, 5), 7, 2, True, "channels_last")),
        Sample("channels_last_group_vectors", _gwc((2, 16, 2, 37), 9, 8, True, "channels_last")),
        Sample("strided", _gwc((1, 4, 2, 6), 3, 2, True, "strided")),
    ),
    large=(
        Sample("large", _gwc((2, 16, 19, 37), 24, 4, False)),
        Sample("large_channels_last_normalized", _gwc((2, 16, 19, 37), 24, 4, True, "channels_last")),
    ),
    differentiable=(0, 1),
    backward_args=_gwc_backward,
    bad=(
        BadInput("left_rank", lambda: (_x(8, 4, 6), _x(8, 4, 6), 4, 2), "left: expected a 4-D tensor"),
        BadInput("right_rank", lambda: (_x(1, 8, 4, 6), _x(8, 4, 6), 4, 2), "right: expected a 4-D tensor"),
        BadInput(
            "shape_mismatch",
            lambda: (_x(1, 8, 4, 6), _x(1, 8, 4, 5), 4, 2),
            r"right: expected the shape of left \[1, 8, 4, 6\], got \[1, 8, 4, 5\]",
        ),
        BadInput(
            "dtype_mismatch",
            lambda: (_x(1, 8, 4, 6), _x(1, 8, 4, 6).double(), 4, 2),
            r"right: expected the dtype of left \(Float\), got Double",
        ),
        BadInput(
            "device_mismatch",
            lambda: (_x(1, 4, 3, 5), _x(1, 4, 3, 5).to("meta"), 2, 2),
            r"right: expected the device of left \(cpu\), got meta",
        ),
        BadInput(
            "groups_not_a_divisor", lambda: (_x(1, 8, 4, 6), _x(1, 8, 4, 6), 4, 3), "num_groups: expected a divisor"
        ),
        BadInput("zero_groups", lambda: (_x(1, 8, 4, 6), _x(1, 8, 4, 6), 4, 0), "num_groups: expected an integer >= 1"),
        BadInput("zero_max_disp", lambda: (_x(1, 8, 4, 6), _x(1, 8, 4, 6), 0, 2), "max_disp: expected an integer >= 1"),
        BadInput("negative_max_disp", lambda: (_x(1, 8, 4, 6), _x(1, 8, 4, 6), -3, 2), "max_disp: expected an integer"),
        BadInput(
            "integer_dtype",
            lambda: (_x(1, 8, 4, 6).long(), _x(1, 8, 4, 6).long(), 4, 2),
            "left: expected a floating-point tensor",
        ),
        BadInput(
            "float8",
            lambda: (torch.zeros(1, 4, 3, 5).to(torch.float8_e4m3fn),) * 2 + (2, 2),
            r"left: expected a floating-point tensor \(float32",
        ),
        BadInput(
            "zero_channels", lambda: (_x(1, 0, 3, 5), _x(1, 0, 3, 5), 2, 1), "left: expected at least one channel"
        ),
        BadInput(
            "bool_max_disp",
            lambda: (_x(1, 4, 3, 5), _x(1, 4, 3, 5), True, 2),
            "max_disp: expected an integer",
            raw=False,
        ),
    ),
)


# ------------------------------------------------------------------------- topk_regression


def _topk(shape, k, lay="contiguous"):
    def make(dtype, gen):
        return layout(tied_free_cost(*shape, dtype, gen), lay), k

    return make


def _topk_backward(args, raw, gen):
    cost, _ = args
    out, indices = raw
    return _cotangent(out, gen), cost.detach(), out, indices


TOPK = OpSpec(
    name="topk_regression",
    samples=(
        Sample("k1", _topk((2, 6, 3, 4), 1)),
        Sample("k2", _topk((2, 6, 3, 4), 2)),
        Sample("k_equals_depth", _topk((2, 6, 3, 4), 6)),
        Sample("one_pixel", _topk((1, 5, 1, 1), 3)),
        Sample("channels_last", _topk((1, 7, 3, 5), 2, "channels_last")),
        Sample("strided", _topk((1, 6, 2, 5), 2, "strided")),
    ),
    large=(Sample("large_k2", _topk((2, 24, 19, 37), 2)), Sample("large_k3", _topk((2, 24, 19, 37), 3))),
    differentiable=(0,),
    raw_outputs=lambda r: (r[0],),
    backward_args=_topk_backward,
    bad=(
        BadInput("zero_k", lambda: (_x(1, 6, 4, 5), 0), r"k: expected an integer in \[1, D=6\]"),
        BadInput("k_over_depth", lambda: (_x(1, 6, 4, 5), 7), r"k: expected an integer in \[1, D=6\]"),
        BadInput("rank", lambda: (_x(6, 4, 5), 2), "cost: expected a 4-D tensor"),
        BadInput("integer_dtype", lambda: (_x(1, 6, 4, 5).int(), 2), "cost: expected a floating-point tensor"),
        BadInput("bool_k", lambda: (_x(1, 6, 4, 5), True), "k: expected an integer", raw=False),
    ),
)


# ------------------------------------------------------------------------ context_upsample


def _upsample(b, h, w, s, lay="contiguous"):
    def make(dtype, gen):
        return _randn(gen, dtype, b, 1, h, w), layout(_randn(gen, dtype, b, 9, s * h, s * w), lay)

    return make


def _upsample_backward(args, raw, gen):
    disp, weights = args
    return _cotangent(raw, gen), disp.detach(), weights.detach()


UPSAMPLE = OpSpec(
    name="context_upsample",
    samples=(
        Sample("factor_1", _upsample(2, 3, 2, 1)),
        Sample("factor_2", _upsample(2, 3, 2, 2)),
        Sample("factor_4", _upsample(1, 3, 2, 4)),
        Sample("one_pixel", _upsample(1, 1, 1, 3)),
        Sample("channels_last_weights", _upsample(1, 2, 3, 2, "channels_last")),
        Sample("strided_weights", _upsample(1, 2, 3, 2, "strided")),
    ),
    large=(Sample("large", _upsample(2, 19, 37, 4)),),
    differentiable=(0, 1),
    backward_args=_upsample_backward,
    bad=(
        BadInput("weights_not_9_channels", lambda: (_x(1, 1, 3, 4), _x(1, 8, 6, 8)), "weights: expected 9 channels"),
        BadInput("not_an_integer_factor", lambda: (_x(1, 1, 3, 4), _x(1, 9, 7, 8)), "weights: expected spatial size"),
        BadInput("two_factors", lambda: (_x(1, 1, 3, 4), _x(1, 9, 6, 12)), "weights: expected spatial size"),
        BadInput("disp_channels", lambda: (_x(1, 2, 3, 4), _x(1, 9, 6, 8)), "disp: expected 1 channel"),
        BadInput("disp_rank", lambda: (_x(1, 3, 4), _x(1, 9, 6, 8)), "disp: expected a 4-D tensor"),
        BadInput(
            "dtype_mismatch",
            lambda: (_x(1, 1, 3, 4), _x(1, 9, 6, 8).double()),
            r"weights: expected the dtype of disp \(Float\), got Double",
        ),
        BadInput(
            "integer_dtype",
            lambda: (_x(1, 1, 3, 4).long(), _x(1, 9, 6, 8).long()),
            "disp: expected a floating-point tensor",
        ),
        BadInput("batch_mismatch", lambda: (_x(2, 1, 3, 4), _x(1, 9, 6, 8)), "weights: expected batch size 2"),
        BadInput(
            "device_mismatch",
            lambda: (_x(1, 1, 2, 2), _x(1, 9, 4, 4).to("meta")),
            r"weights: expected the device of disp \(cpu\), got meta",
        ),
    ),
)


def _softmax_upsample(b, h, w, s, lay="contiguous", scale=3.0, masked=False):
    def make(dtype, gen):
        logits = _randn(gen, dtype, b, 9, s * h, s * w) * scale
        if masked:  # some taps ruled out entirely, and logits far below the max (exp underflows)
            logits[:, ::4] = float("-inf")
            logits[:, 1] -= 200.0
        return _randn(gen, dtype, b, 1, h, w), layout(logits, lay)

    return make


SOFTMAX_UPSAMPLE = OpSpec(
    name="softmax_context_upsample",
    samples=(
        Sample("factor_1", _softmax_upsample(2, 3, 2, 1)),
        Sample("factor_4", _softmax_upsample(1, 3, 2, 4)),
        Sample("one_pixel", _softmax_upsample(1, 1, 1, 3)),
        # the network's case: the head's NHWC conv output; and a row long enough for full vectors
        Sample("channels_last_logits", _softmax_upsample(2, 2, 9, 4, "channels_last")),
        Sample("strided_logits", _softmax_upsample(1, 2, 3, 2, "strided")),
        Sample("unaligned_logits", _softmax_upsample(1, 2, 5, 2, "channels_last_offset")),
        Sample("peaked_and_masked", _softmax_upsample(1, 3, 7, 2, scale=30.0, masked=True)),
    ),
    large=(Sample("large", _softmax_upsample(2, 19, 37, 4, "channels_last")),),
    differentiable=(0, 1),
    backward_args=_upsample_backward,  # (grad, disp, logits)
    bad=(
        BadInput("logits_not_9_channels", lambda: (_x(1, 1, 3, 4), _x(1, 8, 6, 8)), "logits: expected 9 channels"),
        BadInput("not_an_integer_factor", lambda: (_x(1, 1, 3, 4), _x(1, 9, 7, 8)), "logits: expected spatial size"),
        BadInput("disp_channels", lambda: (_x(1, 2, 3, 4), _x(1, 9, 6, 8)), "disp: expected 1 channel"),
        BadInput("logits_rank", lambda: (_x(1, 1, 3, 4), _x(9, 6, 8)), "logits: expected a 4-D tensor"),
        BadInput(
            "dtype_mismatch",
            lambda: (_x(1, 1, 3, 4), _x(1, 9, 6, 8).double()),
            r"logits: expected the dtype of disp \(Float\), got Double",
        ),
        BadInput(
            "integer_dtype",
            lambda: (_x(1, 1, 3, 4), _x(1, 9, 6, 8).long()),
            "logits: expected a floating-point tensor",
        ),
        BadInput("batch_mismatch", lambda: (_x(2, 1, 3, 4), _x(1, 9, 6, 8)), "logits: expected batch size 2"),
        BadInput(
            "device_mismatch",
            lambda: (_x(1, 1, 2, 2), _x(1, 9, 4, 4).to("meta")),
            r"logits: expected the device of disp \(cpu\), got meta",
        ),
    ),
)


# ----------------------------------------------------------- depthwise_conv3d_weight_grad


def _dw(shape, kernel, lay="contiguous"):
    def make(dtype, gen):
        grad, x = _randn(gen, dtype, *shape), _randn(gen, dtype, *shape)
        return layout(grad, lay), layout(x, lay), list(kernel), [k // 2 for k in kernel]

    return make


_v = lambda: torch.randn(1, 4, 3, 4, 5)  # noqa: E731

DEPTHWISE = OpSpec(
    name="depthwise_conv3d_weight_grad",
    samples=(
        Sample("odd_channels", _dw((1, 7, 4, 3, 5), (3, 3, 3))),
        Sample("kernel_wider_than_map", _dw((3, 5, 2, 6, 4), (1, 5, 5))),
        Sample("pointwise", _dw((2, 5, 3, 4, 6), (1, 1, 1))),
        Sample("channels_last_3d", _dw((2, 8, 3, 4, 5), (3, 1, 5), "channels_last")),
        Sample("strided", _dw((1, 6, 2, 3, 4), (3, 3, 3), "strided")),
    ),
    large=(Sample("large", _dw((2, 16, 6, 9, 11), (3, 3, 3))),),
    gradcheck=False,  # a backward building block: not differentiable itself
    bad=(
        BadInput("rank", lambda: (_v()[0], _v()[0], [3, 3, 3], [1, 1, 1]), "input: expected a 5-D tensor"),
        BadInput("grad_shape", lambda: (_v()[:, :2], _v(), [3, 3, 3], [1, 1, 1]), "grad: expected the shape of input"),
        BadInput(
            "grad_dtype", lambda: (_v().double(), _v(), [3, 3, 3], [1, 1, 1]), "grad: expected the dtype of input"
        ),
        BadInput(
            "half", lambda: (_v().half(), _v().half(), [3, 3, 3], [1, 1, 1]), "input: expected float32 or float64"
        ),
        BadInput("even_kernel", lambda: (_v(), _v(), [2, 3, 3], [1, 1, 1]), "kernel_size, padding: expected odd"),
        BadInput("not_same_padding", lambda: (_v(), _v(), [3, 3, 3], [0, 1, 1]), "kernel_size, padding: expected odd"),
        BadInput(
            "integer_dtype", lambda: (_v(), _v().int(), [3, 3, 3], [1, 1, 1]), "input: expected a floating-point tensor"
        ),
        BadInput(
            "device_mismatch",
            lambda: (_v().to("meta"), _v(), [3, 3, 3], [1, 1, 1]),
            "grad: expected the device of input",
        ),
        BadInput(
            "bare_int_kernel",
            lambda: (_v(), _v(), 3, [1, 1, 1]),
            "kernel_size, padding: expected 3 integers",
            raw=False,
        ),
        BadInput(
            "no_padding", lambda: (_v(), _v(), [3, 3, 3], None), "kernel_size, padding: expected 3 integers", raw=False
        ),
        BadInput(
            "float_kernel",
            lambda: (_v(), _v(), [3.7, 3, 3], [1, 1, 1]),
            "kernel_size, padding: expected 3 integers",
            raw=False,
        ),
    ),
)


# ------------------------------------------------------------------------ batch_norm_train


def _bn(shape, affine=True, lay="contiguous", eps=1e-3):
    def make(dtype, gen):
        c = shape[1]
        x = layout((_randn(gen, torch.float64, *shape) * 3 + 5).to(dtype), lay)  # a mean far from 0
        w = (torch.rand(c, generator=gen, dtype=torch.float64) + 0.5).to(dtype) if affine else None
        b = _randn(gen, dtype, c) if affine else None
        return x, w, b, eps

    return make


def _bn_backward(args, raw, gen):
    x, w, _, _ = args
    out, mean, invstd = raw
    return _cotangent(out, gen), x.detach(), None if w is None else w.detach(), mean, invstd


_b = lambda: torch.randn(2, 4, 3, 3)  # noqa: E731

BATCH_NORM = OpSpec(
    name="batch_norm_train",
    samples=(
        Sample("odd_everything", _bn((3, 5, 2, 3))),
        Sample("no_affine_zero_eps", _bn((2, 3, 4, 5), affine=False, eps=0.0)),
        Sample("volume_channels_last", _bn((1, 4, 3, 3, 5), lay="channels_last")),
        Sample("two_dims", _bn((6, 4))),
        Sample("three_dims", _bn((2, 3, 7))),
        Sample("strided", _bn((2, 3, 3, 4), lay="strided")),
    ),
    large=(
        Sample("large_channels_last", _bn((2, 8, 12, 16, 32), lay="channels_last")),
        Sample("large_no_affine", _bn((3, 24, 40, 50), affine=False)),
    ),
    differentiable=(0, 1, 2),
    outputs=lambda r: tuple(r),
    raw_outputs=lambda r: tuple(r),
    backward_args=_bn_backward,
    bad=(
        BadInput(
            "one_value_per_channel",
            lambda: (_b()[:1, :, :1, :1], None, None, 1e-5),
            "input: expected more than one value per channel",
        ),
        BadInput(
            "one_dim",
            lambda: (_b().reshape(-1), None, None, 1e-5),
            r"input: expected a tensor \(N, C, ...\) of at least 2 dimensions",
        ),
        BadInput(
            "weight_shape",
            lambda: (_b(), torch.ones(3), None, 1e-5),
            r"weight: expected shape \(C,\) = \[4\], got \[3\]",
        ),
        BadInput(
            "bias_dtype",
            lambda: (_b(), torch.ones(4), torch.ones(4).double(), 1e-5),
            "bias: expected the dtype of input",
        ),
        BadInput("negative_eps", lambda: (_b(), None, None, -1.0), "eps: expected a finite number >= 0, got -1$"),
        BadInput("integer_dtype", lambda: (_b().long(), None, None, 1e-5), "input: expected a floating-point tensor"),
        BadInput(
            "weight_device",
            lambda: (_b(), torch.ones(4, device="meta"), None, 1e-5),
            "weight: expected the device of input",
        ),
        BadInput("nan_eps", lambda: (_b(), None, None, float("nan")), "eps: expected a finite number", raw=False),
    ),
)


# --------------------------------------------------------------------------- narrow_conv3d


def _narrow(shape, cout, kernel, bias=True, act="leaky_relu", slope=0.1, lay="contiguous"):
    def make(dtype, gen):
        x = layout(_randn(gen, dtype, *shape), lay)
        w = _randn(gen, dtype, cout, shape[1], *kernel)
        b = _randn(gen, dtype, cout) if bias else None
        return x, w, b, [k // 2 for k in kernel], act, slope

    return make


_n = lambda: torch.randn(1, 8, 3, 4, 5)  # noqa: E731
_nw = lambda cout=8, cin=8, k=(3, 3, 3): torch.randn(cout, cin, *k)  # noqa: E731

NARROW = OpSpec(
    name="narrow_conv3d",
    samples=(
        # width 2 < the 5-wide kernel: every voxel is an edge voxel
        Sample("width_under_kernel", _narrow((2, 3, 4, 3, 2), 8, (1, 5, 5))),
        Sample("odd_sizes_relu", _narrow((1, 5, 3, 5, 13), 16, (3, 3, 3), act="relu")),
        Sample("no_bias_no_act", _narrow((2, 8, 2, 3, 11), 24, (3, 1, 5), bias=False, act="none")),
        Sample("pointwise_32", _narrow((1, 16, 2, 3, 9), 32, (1, 1, 1))),
        Sample("channels_last_3d", _narrow((1, 8, 3, 4, 19), 8, (3, 3, 3), lay="channels_last")),
        Sample("strided", _narrow((2, 8, 2, 3, 10), 8, (3, 3, 3), lay="strided")),
        # an interior of 14 voxels: one block of 8, then the float path's blocks of 4 and 2
        Sample("interior_tails", _narrow((1, 8, 2, 3, 16), 8, (3, 3, 3))),
        Sample("unaligned_input", _narrow((1, 8, 2, 3, 13), 8, (3, 3, 3), lay="channels_last_offset")),
    ),
    large=(Sample("large", _narrow((2, 8, 6, 9, 40), 8, (3, 3, 3))),),
    gradcheck=False,  # an inference kernel: ops.narrow_conv3d runs the reference when a gradient is needed
    bad=(
        BadInput("rank", lambda: (_n()[0], _nw(), None, [1, 1, 1]), "input: expected a 5-D tensor"),
        BadInput("weight_rank", lambda: (_n(), _nw()[0], None, [1, 1, 1]), "weight: expected a 5-D tensor"),
        BadInput("c_in", lambda: (_n(), _nw(cin=4), None, [1, 1, 1]), "weight: expected C_in = input.size"),
        BadInput("c_out", lambda: (_n(), _nw(cout=12), None, [1, 1, 1]), "weight: expected C_out = 8, 16, 24 or 32"),
        BadInput(
            "weight_dtype", lambda: (_n(), _nw().double(), None, [1, 1, 1]), "weight: expected the dtype of input"
        ),
        BadInput("half", lambda: (_n().half(), _nw().half(), None, [1, 1, 1]), "input: expected float32 or float64"),
        BadInput("bias_shape", lambda: (_n(), _nw(), torch.ones(4), [1, 1, 1]), r"bias: expected shape \(C_out,\)"),
        BadInput(
            "bias_integer", lambda: (_n(), _nw(), torch.ones(8).int(), [1, 1, 1]), "bias: expected a floating-point"
        ),
        BadInput(
            "even_kernel", lambda: (_n(), _nw(k=(2, 3, 3)), None, [1, 1, 1]), "padding: expected kernel_size // 2"
        ),
        BadInput("not_same_padding", lambda: (_n(), _nw(), None, [0, 1, 1]), "padding: expected kernel_size // 2"),
        BadInput("two_paddings", lambda: (_n(), _nw(), None, [1, 1]), "padding: expected 3 values, got 2"),
        BadInput("activation", lambda: (_n(), _nw(), None, [1, 1, 1], "gelu"), "activation: expected 'none', 'relu'"),
        BadInput(
            "weight_device",
            lambda: (_n(), _nw().to("meta"), None, [1, 1, 1]),
            "weight: expected the device of input",
        ),
        BadInput(
            "nan_slope",
            lambda: (_n(), _nw(), None, [1, 1, 1], "leaky_relu", float("nan")),
            "negative_slope: expected a finite number",
            raw=False,
        ),
    ),
)


def _dwf(shape, kernel, stride, padding, bias=True, act="relu", slope=0.1, lay="contiguous"):
    def make(dtype, gen):
        x = layout(_randn(gen, dtype, *shape), lay)
        w = _randn(gen, dtype, shape[1], 1, *kernel)
        b = _randn(gen, dtype, shape[1]) if bias else None
        return x, w, b, list(stride), list(padding), act, slope

    return make


_d = lambda: torch.randn(1, 8, 3, 4, 5)  # noqa: E731
_dww = lambda c=8, k=(3, 3, 3): torch.randn(c, 1, *k)  # noqa: E731

DEPTHWISE_FORWARD = OpSpec(
    name="depthwise_conv",
    samples=(
        # every channel path: 16- and 8-wide blocks, a 4-wide one and single channels (C = 31)
        Sample("channel_tails_3d", _dwf((2, 31, 3, 4, 13), (3, 3, 3), (1, 1, 1), (1, 1, 1))),
        # width 3 under the 5-wide kernel: every voxel is an edge voxel
        Sample("width_under_kernel_2d", _dwf((1, 12, 5, 3), (5, 5), (2, 2), (2, 2), act="leaky_relu")),
        Sample("strided_2d_no_bias", _dwf((2, 24, 9, 21), (3, 3), (2, 2), (1, 1), bias=False, act="none")),
        Sample("mixed_strides_3d", _dwf((1, 8, 5, 6, 19), (3, 1, 3), (2, 1, 2), (1, 0, 0))),
        Sample("kernel_7_valid", _dwf((1, 4, 8, 17), (1, 7), (1, 3), (0, 3), act="leaky_relu")),
        Sample("channels_last_3d", _dwf((1, 16, 3, 4, 19), (3, 3, 3), (1, 1, 1), (1, 1, 1), lay="channels_last")),
        Sample("strided_view", _dwf((2, 8, 7, 10), (3, 3), (1, 1), (1, 1), lay="strided")),
        # an interior of 12 voxels: one block of 8, then the float path's block of 4
        Sample("interior_tails", _dwf((1, 16, 3, 5, 14), (3, 3, 3), (1, 1, 1), (1, 1, 1))),
        # read in place one element off: vector loads at every alignment (aligned moves would fault)
        Sample("unaligned_input", _dwf((1, 12, 5, 13), (3, 3), (1, 1), (1, 1), lay="channels_last_offset")),
        # the stride-1 interior block with a 5-wide kernel, and with no padding
        Sample("stride1_interior_5x5", _dwf((1, 20, 6, 21), (5, 5), (1, 1), (2, 2))),
        Sample("stride1_valid", _dwf((1, 12, 6, 21), (3, 3), (1, 1), (0, 0), act="none")),
    ),
    large=(Sample("large", _dwf((2, 24, 6, 9, 40), (3, 3, 3), (1, 1, 1), (1, 1, 1))),),
    gradcheck=False,  # an inference kernel: ops.depthwise_conv runs the reference when a gradient is needed
    bad=(
        BadInput("rank", lambda: (_d()[0, 0], _dww(), None, [1, 1, 1], [1, 1, 1]), "input: expected a 4-D tensor"),
        BadInput("weight_rank", lambda: (_d(), _dww()[0], None, [1, 1, 1], [1, 1, 1]), "weight: expected a 5-D tensor"),
        BadInput(
            "groups",
            lambda: (_d(), torch.randn(8, 2, 3, 3, 3), None, [1, 1, 1], [1, 1, 1]),
            "weight: expected shape \\(C, 1",
        ),
        BadInput("channels", lambda: (_d(), _dww(c=4), None, [1, 1, 1], [1, 1, 1]), "weight: expected shape \\(C, 1"),
        BadInput(
            "weight_dtype",
            lambda: (_d(), _dww().double(), None, [1, 1, 1], [1, 1, 1]),
            "weight: expected the dtype of input",
        ),
        BadInput(
            "half",
            lambda: (_d().half(), _dww().half(), None, [1, 1, 1], [1, 1, 1]),
            "input: expected float32 or float64",
        ),
        BadInput(
            "bias_shape", lambda: (_d(), _dww(), torch.ones(4), [1, 1, 1], [1, 1, 1]), r"bias: expected shape \(C,\)"
        ),
        BadInput("stride_count", lambda: (_d(), _dww(), None, [1, 1], [1, 1, 1]), "stride: expected 3 values, got 2"),
        BadInput("zero_stride", lambda: (_d(), _dww(), None, [1, 0, 1], [1, 1, 1]), "stride: expected values >= 1"),
        BadInput("padding_count", lambda: (_d(), _dww(), None, [1, 1, 1], [1, 1]), "padding: expected 3 values, got 2"),
        BadInput("wide_padding", lambda: (_d(), _dww(), None, [1, 1, 1], [2, 1, 1]), "padding: expected 0 <= padding"),
        BadInput(
            "negative_padding", lambda: (_d(), _dww(), None, [1, 1, 1], [-1, 1, 1]), "padding: expected 0 <= padding"
        ),
        BadInput(
            "input_under_kernel",
            lambda: (_d(), _dww(k=(5, 3, 3)), None, [1, 1, 1], [0, 1, 1]),
            "input: expected a size of at least kernel_size",
        ),
        BadInput(
            "activation",
            lambda: (_d(), _dww(), None, [1, 1, 1], [1, 1, 1], "gelu"),
            "activation: expected 'none', 'relu'",
        ),
        BadInput(
            "weight_device",
            lambda: (_d(), _dww().to("meta"), None, [1, 1, 1], [1, 1, 1]),
            "weight: expected the device of input",
        ),
        BadInput(
            "nan_slope",
            lambda: (_d(), _dww(), None, [1, 1, 1], [1, 1, 1], "leaky_relu", float("nan")),
            "negative_slope: expected a finite number",
            raw=False,
        ),
    ),
)


def _gcc(shape, c2, kernel, bias=True, act="relu", slope=0.1, lay="contiguous"):
    def make(dtype, gen):
        x = layout(_randn(gen, dtype, *shape), lay)
        w = _randn(gen, dtype, c2, 1, *kernel)
        b = _randn(gen, dtype, c2) if bias else None
        return x, w, b, act, slope

    return make


_g = lambda: torch.randn(1, 8, 3, 4, 5)  # noqa: E731
_gw = lambda c2=8, k=(3, 3, 3): torch.randn(c2, 1, *k)  # noqa: E731

GHOST_CHEAP_CAT = OpSpec(
    name="ghost_cheap_cat",
    samples=(
        # every channel path of the cheap half (16-, 8-, 4-wide blocks and single channels: C2 = 31)
        # and a copy of 33 channels (8-wide vectors and a tail)
        Sample("channel_tails_3d", _gcc((2, 33, 3, 4, 13), 31, (3, 3, 3))),
        # an odd Ghost module: C2 = C - 1, as GhostNet's ceil(out / 2) primary maps give
        Sample("odd_module_2d", _gcc((2, 13, 9, 21), 12, (3, 3), act="none")),
        Sample("one_ghost_channel", _gcc((1, 5, 4, 11), 1, (3, 3), bias=False)),
        # width 3 under the 5-wide kernel: every pixel is an edge pixel
        Sample("width_under_kernel", _gcc((1, 12, 5, 3), 12, (5, 5), act="leaky_relu")),
        Sample("kernel_1x7", _gcc((1, 4, 6, 17), 4, (1, 7), act="leaky_relu")),
        Sample("channels_last_3d", _gcc((1, 16, 3, 4, 19), 16, (3, 3, 3), lay="channels_last")),
        Sample("strided_view", _gcc((2, 8, 7, 10), 6, (3, 3), lay="strided")),
        # an interior of 12 pixels: one block of 8, then the float path's block of 4
        Sample("interior_tails", _gcc((1, 24, 5, 14), 24, (3, 3))),
        Sample("interior_5x5", _gcc((1, 20, 6, 21), 20, (5, 5), act="leaky_relu")),
        Sample("empty_map", _gcc((1, 6, 0, 9), 5, (3, 3))),
        # read in place one element off: vector loads at every alignment (aligned moves would fault)
        Sample("unaligned_input", _gcc((1, 12, 5, 13), 12, (3, 3), lay="channels_last_offset")),
    ),
    large=(
        Sample("large", _gcc((2, 40, 9, 47), 40, (3, 3))),
        Sample("large_3d", _gcc((2, 16, 6, 9, 40), 15, (3, 3, 3))),
    ),
    gradcheck=False,  # an inference kernel: ops.ghost_cheap_cat runs the reference when a gradient is needed
    bad=(
        BadInput("rank", lambda: (_g()[0, 0], _gw(), None), "input: expected a 4-D tensor"),
        BadInput("weight_rank", lambda: (_g(), _gw()[0], None), "weight: expected a 5-D tensor"),
        BadInput("groups", lambda: (_g(), torch.randn(8, 2, 3, 3, 3), None), r"weight: expected shape \(C2, 1"),
        BadInput("too_many_ghosts", lambda: (_g(), _gw(c2=9), None), r"weight: expected shape \(C2, 1"),
        BadInput("no_ghosts", lambda: (_g(), _gw(c2=0), None), r"weight: expected shape \(C2, 1"),
        BadInput("weight_dtype", lambda: (_g(), _gw().double(), None), "weight: expected the dtype of input"),
        BadInput("half", lambda: (_g().half(), _gw().half(), None), "input: expected float32 or float64"),
        BadInput("bias_shape", lambda: (_g(), _gw(), torch.ones(4)), r"bias: expected shape \(C2,\)"),
        BadInput("even_kernel", lambda: (_g(), _gw(k=(3, 2, 3)), None), "weight: expected an odd kernel size"),
        BadInput("kernel_rows", lambda: (_g(), _gw(k=(9, 9, 3)), None), "weight: expected at most 64 kernel rows"),
        BadInput("activation", lambda: (_g(), _gw(), None, "gelu"), "activation: expected 'none', 'relu'"),
        BadInput("weight_device", lambda: (_g(), _gw().to("meta"), None), "weight: expected the device of input"),
        BadInput(
            "nan_slope",
            lambda: (_g(), _gw(), None, "leaky_relu", float("nan")),
            "negative_slope: expected a finite number",
            raw=False,
        ),
    ),
)


def _ctx2(shape, cout, bias=True, act="none", slope=0.1, lay="contiguous", channels_last=True):
    def make(dtype, gen):
        x = layout(_randn(gen, dtype, *shape), lay)
        w = _randn(gen, dtype, shape[1], cout, *(4,) * (len(shape) - 2))
        b = _randn(gen, dtype, cout) if bias else None
        return x, w, b, act, slope, channels_last

    return make


_u = lambda: torch.randn(1, 16, 3, 4, 5)  # noqa: E731
_uw = lambda cin=16, cout=1, k=(4, 4, 4): torch.randn(cin, cout, *k)  # noqa: E731

CONV_TRANSPOSE_X2 = OpSpec(
    name="conv_transpose_x2",
    samples=(
        # Ghost-CVA's last deconv (16 -> 1) with its 16 input channels' compile-time path, odd sizes
        Sample("one_channel_3d", _ctx2((2, 16, 3, 5, 11), 1, bias=False)),
        # C_in 13: one vector and a tail of 5; C_out 9: two blocks of 4 and a single channel
        Sample("channel_tails_2d", _ctx2((1, 13, 5, 19), 9, act="leaky_relu", channels_last=False)),
        # width 1: every voxel is an edge voxel (both column taps of one phase fall outside)
        Sample("width_one_3d", _ctx2((1, 16, 2, 3, 1), 5, act="relu")),
        Sample("single_pixel_2d", _ctx2((2, 3, 1, 1), 4)),
        Sample("contiguous_out_3d", _ctx2((1, 8, 2, 3, 10), 6, channels_last=False)),
        Sample("channels_last_in", _ctx2((1, 16, 2, 4, 13), 1, lay="channels_last")),
        Sample("strided_in", _ctx2((2, 24, 5, 9), 8, act="relu", lay="strided")),
        Sample("unaligned_input", _ctx2((1, 16, 2, 3, 13), 1, lay="channels_last_offset")),
    ),
    large=(Sample("large", _ctx2((2, 16, 6, 9, 40), 1)),),
    gradcheck=False,  # an inference kernel: ops.conv_transpose_x2 runs the reference when a gradient is needed
    bad=(
        BadInput("rank", lambda: (_u()[0, 0], _uw(), None), "input: expected a 4-D tensor"),
        BadInput("weight_rank", lambda: (_u(), _uw()[0], None), "weight: expected a 5-D tensor"),
        BadInput("c_in", lambda: (_u(), _uw(cin=8), None), r"weight: expected shape \(C_in, C_out, 4"),
        BadInput("kernel_3", lambda: (_u(), _uw(k=(4, 3, 4)), None), r"weight: expected shape \(C_in, C_out, 4"),
        BadInput("no_outputs", lambda: (_u(), _uw(cout=0), None), r"weight: expected shape \(C_in, C_out, 4"),
        BadInput("weight_dtype", lambda: (_u(), _uw().double(), None), "weight: expected the dtype of input"),
        BadInput("half", lambda: (_u().half(), _uw().half(), None), "input: expected float32 or float64"),
        BadInput("bias_shape", lambda: (_u(), _uw(), torch.ones(4)), r"bias: expected shape \(C_out,\)"),
        BadInput("bias_integer", lambda: (_u(), _uw(), torch.ones(1).int()), "bias: expected a floating-point"),
        BadInput("activation", lambda: (_u(), _uw(), None, "gelu"), "activation: expected 'none', 'relu'"),
        BadInput("weight_device", lambda: (_u(), _uw().to("meta"), None), "weight: expected the device of input"),
        BadInput(
            "nan_slope",
            lambda: (_u(), _uw(), None, "leaky_relu", float("nan")),
            "negative_slope: expected a finite number",
            raw=False,
        ),
        BadInput(
            "channels_last_not_bool",
            lambda: (_u(), _uw(), None, "none", 0.01, 1),
            "channels_last: expected True or False",
            raw=False,
        ),
    ),
)

# ------------------------------------------------------------------------- winograd_conv2d


def _wino(shape, cout, bias=True, act="relu", slope=0.1, lay="contiguous", k=3):
    def make(dtype, gen):
        x = layout(_randn(gen, dtype, *shape), lay)
        # weights scaled as a trained conv's (unit-variance outputs), so the tolerance is relative to 1
        w = _randn(gen, dtype, cout, shape[1], k, k) / (k * k * max(shape[1], 1)) ** 0.5
        b = _randn(gen, dtype, cout) if bias else None
        return x, w, b, act, slope

    return make


_wx = lambda c=8: torch.randn(1, c, 5, 6)  # noqa: E731
_ww = lambda cout=8, cin=8, k=(3, 3): torch.randn(cout, cin, *k)  # noqa: E731

WINOGRAD = OpSpec(
    name="winograd_conv2d",
    samples=(
        # a 3 x 2 map: one tile, most of it outside the map (the zero padding and the cropped stores)
        Sample("map_under_tile", _wino((2, 5, 3, 2), 7)),
        # 19 input and 33 output channels: vector blocks and single-channel tails on both sides
        Sample("channel_tails", _wino((1, 19, 9, 10), 33, act="leaky_relu")),
        Sample("one_row", _wino((1, 8, 1, 13), 16, bias=False, act="none")),
        Sample("one_input_channel", _wino((2, 1, 7, 5), 3)),
        Sample("channels_last", _wino((1, 16, 6, 11), 64, lay="channels_last")),
        Sample("strided_view", _wino((2, 8, 7, 10), 24, lay="strided")),
        # 80 output channels: product blocks of 4 vectors and a remainder
        Sample("many_outputs", _wino((1, 12, 5, 9), 80, act="leaky_relu")),
        Sample("empty_map", _wino((1, 6, 0, 9), 5)),
        Sample("unaligned_input", _wino((1, 12, 5, 13), 12, lay="channels_last_offset")),
        # 5 x 5 by F(2x2, 5x5): a map under one tile, odd sizes and channel tails, a strided view
        Sample("5x5_map_under_kernel", _wino((2, 3, 1, 3), 5, k=5)),
        Sample("5x5_channel_tails", _wino((1, 19, 9, 11), 33, act="leaky_relu", k=5)),
        Sample("5x5_strided_view", _wino((2, 16, 6, 7), 16, bias=False, act="none", lay="strided", k=5)),
    ),
    # more tiles than one block holds: several blocks, and a last one of a few tiles
    large=(Sample("large", _wino((2, 16, 37, 50), 32)), Sample("large_5x5", _wino((2, 16, 19, 25), 16, k=5))),
    gradcheck=False,  # an inference kernel: ops.winograd_conv2d runs the reference when a gradient is needed
    bad=(
        BadInput("rank", lambda: (_wx()[0], _ww(), None), "input: expected a 4-D tensor"),
        BadInput("weight_rank", lambda: (_wx(), _ww()[0], None), "weight: expected a 4-D tensor"),
        BadInput("c_in", lambda: (_wx(), _ww(cin=4), None), "weight: expected C_in = input.size"),
        BadInput("kernel_7x7", lambda: (_wx(), _ww(k=(7, 7)), None), "weight: expected a 3 x 3 or 5 x 5 kernel"),
        BadInput("kernel_1x3", lambda: (_wx(), _ww(k=(1, 3)), None), "weight: expected a 3 x 3 or 5 x 5 kernel"),
        BadInput("kernel_3x5", lambda: (_wx(), _ww(k=(3, 5)), None), "weight: expected a 3 x 3 or 5 x 5 kernel"),
        BadInput("weight_dtype", lambda: (_wx(), _ww().double(), None), "weight: expected the dtype of input"),
        BadInput("half", lambda: (_wx().half(), _ww().half(), None), "input: expected float32 or float64"),
        BadInput("integer", lambda: (_wx().int(), _ww().int(), None), "input: expected a floating-point tensor"),
        BadInput("bias_shape", lambda: (_wx(), _ww(), torch.ones(4)), r"bias: expected shape \(C_out,\)"),
        BadInput("bias_dtype", lambda: (_wx(), _ww(), torch.ones(8).double()), "bias: expected the dtype of input"),
        BadInput("activation", lambda: (_wx(), _ww(), None, "gelu"), "activation: expected 'none', 'relu'"),
        BadInput("weight_device", lambda: (_wx(), _ww().to("meta"), None), "weight: expected the device of input"),
        BadInput(
            "nan_slope",
            lambda: (_wx(), _ww(), None, "leaky_relu", float("nan")),
            "negative_slope: expected a finite number",
            raw=False,
        ),
    ),
)

# ----------------------------------------------------------------------------- quantize_u8


def _quant(shape, scale, zp, lay="contiguous", special=False):
    def make(dtype, gen):
        x = _randn(gen, dtype, *shape) * (scale * 90)  # about a third of the values clamp at 0 or 255
        flat = x.view(-1)
        n = flat.numel()
        # exact ties between two integers (round half to even), and the clamped extremes
        flat[: n // 4] = (torch.randint(-300, 300, (n // 4,), generator=gen).to(dtype) + 0.5) * scale
        if special:
            flat[:6] = torch.tensor([float("nan"), float("inf"), -float("inf"), 0.0, -0.0, 3e38], dtype=dtype)
        return layout(x, lay), scale, zp

    return make


QUANTIZE = OpSpec(
    name="quantize_u8",
    samples=(
        Sample("odd_sizes", _quant((3, 5, 7), 0.0123456789, 17)),
        Sample("channels_last", _quant((2, 16, 5, 9), 0.02, 128, lay="channels_last")),
        Sample("channels_last_3d", _quant((1, 8, 3, 4, 13), 7.7e-4, 3, lay="channels_last")),
        Sample("unaligned_input", _quant((1, 12, 5, 13), 0.1, 0, lay="channels_last_offset")),
        Sample("strided_view", _quant((2, 3, 4, 10), 1 / 3, 255, lay="strided")),
        Sample("nan_inf_zero", _quant((1, 37), 0.05, 100, special=True)),
        Sample("empty", _quant((2, 0, 3), 0.1, 5)),
        # a million values: rounding x / scale + zero_point twice instead of once (no fma) differs
        # from PyTorch's at tens to hundreds of them
        Sample("million_values", _quant((4, 8, 50, 625), 0.0123456789, 17, lay="channels_last")),
    ),
    large=(Sample("large", _quant((1, 8, 9, 40, 100), 0.013, 60, lay="channels_last")),),
    gradcheck=False,  # an integer output
    dtypes=(torch.float32,),
    out_dtype=torch.uint8,
    bad=(
        BadInput("double", lambda: (torch.randn(4).double(), 0.1, 0), "input: expected float32, got Double"),
        BadInput("integer", lambda: (torch.ones(4).int(), 0.1, 0), "input: expected a floating-point tensor"),
        BadInput("zero_scale", lambda: (torch.randn(4), 0.0, 0), "scale: expected a positive finite float32"),
        BadInput("negative_scale", lambda: (torch.randn(4), -0.5, 0), "scale: expected a positive finite float32"),
        BadInput("nan_scale", lambda: (torch.randn(4), float("nan"), 0), "scale: expected a positive finite float32"),
        # NaN from inf - inf has its sign bit set on x86: C++ prints it "-nan"
        BadInput(
            "negative_nan_scale",
            lambda: (torch.randn(4), math.inf - math.inf, 0),
            "scale: expected a positive finite float32 whose inverse is finite, got -nan",
        ),
        # 1e39 is finite in double, infinite in float32
        BadInput("scale_over_float32", lambda: (torch.randn(4), 1e39, 0), "scale: expected a positive finite float32"),
        # 1e-39 is a float32 denormal: its inverse overflows
        BadInput("tiny_scale", lambda: (torch.randn(4), 1e-39, 0), "scale: expected a positive finite float32"),
        BadInput(
            "zero_point_high", lambda: (torch.randn(4), 0.1, 256), r"zero_point: expected an integer in \[0, 255\]"
        ),
        BadInput("zero_point_low", lambda: (torch.randn(4), 0.1, -1), r"zero_point: expected an integer in \[0, 255\]"),
    ),
)

SPECS = (
    GWC,
    TOPK,
    UPSAMPLE,
    SOFTMAX_UPSAMPLE,
    DEPTHWISE,
    BATCH_NORM,
    NARROW,
    DEPTHWISE_FORWARD,
    GHOST_CHEAP_CAT,
    CONV_TRANSPOSE_X2,
    WINOGRAD,
    QUANTIZE,
)

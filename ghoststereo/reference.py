"""Pure-PyTorch definitions of the fused ops (the three of the network's hot paths, two
building blocks of its training: a depthwise weight gradient and training-mode batch norm, and
one of its inference: a conv3d to 8-32 output channels with its activation).

Each function here is the readable specification of what the matching op in
``ghoststereo.ops`` computes, with the same signature. They run on any device
(CPU, CUDA, meta) and are differentiable through ordinary autograd. The
argument checks live here too so that both paths reject bad input with the
same message.
"""

from __future__ import annotations

import math
import operator
import warnings

import torch
import torch.nn.functional as F

from ghoststereo._checks import (
    check_dims,
    check_float,
    check_float32_or_64,
    check_same_device,
    check_same_dtype,
    check_same_shape,
    check_shape,
    dtype_str,
    fail,
    number_str,
    shape_str,
)

__all__ = [
    "gwc_volume",
    "topk_regression",
    "context_upsample",
    "softmax_context_upsample",
    "check_gwc_volume_args",
    "check_topk_regression_args",
    "check_context_upsample_args",
    "check_softmax_context_upsample_args",
    "depthwise_conv3d_weight_grad",
    "check_depthwise_conv3d_weight_grad_args",
    "ghost_cheap_cat",
    "check_ghost_cheap_cat_args",
    "batch_norm_train",
    "check_batch_norm_train_args",
    "narrow_conv3d",
    "check_narrow_conv3d_args",
    "NARROW_ACTIVATIONS",
    "depthwise_conv",
    "check_depthwise_conv_args",
    "conv_transpose_x2",
    "check_conv_transpose_x2_args",
    "winograd_conv2d",
    "check_winograd_conv2d_args",
    "quantize_u8",
    "check_quantize_u8_args",
    "NORM_EPS",
]

# CGI-Stereo's convention: divide by (norm + eps), the eps outside the root, so
# an all-zero vector maps to zero instead of NaN.
NORM_EPS = 1e-5


def check_gwc_volume_args(left, right, max_disp, num_groups) -> None:
    check_float("left", left)
    check_float("right", right)
    check_dims("left", left, 4, "(B, C, H, W)")
    check_dims("right", right, 4, "(B, C, H, W)")
    check_same_shape("right", right, "left", left)
    check_same_dtype("right", right, "left", left)
    check_same_device("right", right, "left", left)
    if isinstance(max_disp, bool) or not isinstance(max_disp, int) or max_disp < 1:
        raise ValueError(f"max_disp: expected an integer >= 1, got {max_disp!r}")
    if isinstance(num_groups, bool) or not isinstance(num_groups, int) or num_groups < 1:
        raise ValueError(f"num_groups: expected an integer >= 1, got {num_groups!r}")
    channels = left.shape[1]
    if channels < 1:  # an empty group has no mean: the volume would be NaN
        fail(f"left: expected at least one channel, got shape {shape_str(left.shape)}")
    if channels % num_groups != 0:
        raise ValueError(f"num_groups: expected a divisor of the channel count C={channels}, got {num_groups}")


def check_topk_regression_args(cost, k) -> None:
    check_float("cost", cost)
    check_dims("cost", cost, 4, "(B, D, H, W)")
    depth = cost.shape[1]
    if isinstance(k, bool) or not isinstance(k, int) or not 1 <= k <= depth:
        raise ValueError(f"k: expected an integer in [1, D={depth}], got {k!r}")


def check_context_upsample_args(disp, weights, name: str = "weights") -> int:
    """Validate and return the integer upsampling factor s; ``name`` is the second argument's in messages."""
    check_float("disp", disp)
    check_float(name, weights)
    check_dims("disp", disp, 4, "(B, 1, h, w)")
    check_dims(name, weights, 4, "(B, 9, s*h, s*w)")
    if disp.shape[1] != 1:
        fail(f"disp: expected 1 channel (B, 1, h, w), got shape {shape_str(disp.shape)}")
    if weights.shape[1] != 9:
        fail(f"{name}: expected 9 channels (B, 9, s*h, s*w), got shape {shape_str(weights.shape)}")
    if weights.shape[0] != disp.shape[0]:
        raise ValueError(f"{name}: expected batch size {disp.shape[0]} like disp, got {weights.shape[0]}")
    check_same_dtype(name, weights, "disp", disp)
    check_same_device(name, weights, "disp", disp)
    h, w = disp.shape[2], disp.shape[3]
    big_h, big_w = weights.shape[2], weights.shape[3]
    if h < 1 or w < 1 or big_h % h != 0 or big_w % w != 0 or big_h // h != big_w // w or big_h // h < 1:
        raise ValueError(
            f"{name}: expected spatial size (s*h, s*w) for one integer s >= 1 with disp of size "
            f"(h, w) = ({h}, {w}), got ({big_h}, {big_w})"
        )
    return big_h // h


def check_softmax_context_upsample_args(disp, logits) -> int:
    return check_context_upsample_args(disp, logits, "logits")


def _normalize_groups(x: torch.Tensor, num_groups: int) -> torch.Tensor:
    b, c, h, w = x.shape
    g = x.reshape(b, num_groups, c // num_groups, h, w)
    norm = torch.linalg.vector_norm(g, dim=2, keepdim=True)
    return (g / (norm + NORM_EPS)).reshape(b, c, h, w)


def gwc_volume(
    left: torch.Tensor, right: torch.Tensor, max_disp: int, num_groups: int, normalize: bool = False
) -> torch.Tensor:
    """Group-wise correlation cost volume (GwcNet), (B, C, H, W) x2 -> (B, G, D, H, W).

    out[b, g, d, y, x] = mean over the C/G channels c of group g of
    L[b, c, y, x] * R[b, c, y, x - d] for x >= d, and 0 for x < d.
    With ``normalize`` each group's C/G-vector is first divided by (its L2 norm + 1e-5).
    """
    check_gwc_volume_args(left, right, max_disp, num_groups)
    # one NCHW copy up front: the per-disparity products below then reshape without copying
    left, right = left.contiguous(), right.contiguous()
    if normalize:
        left = _normalize_groups(left, num_groups)
        right = _normalize_groups(right, num_groups)
    b, c, h, w = left.shape
    cpg = c // num_groups
    if torch.onnx.is_in_onnx_export():
        # One graph for every image size: products with a zero-padded right map give the band's 0
        # (for finite features), where slicing at the traced width would bake that width in, and
        # stacking needs no volume-sized constant of zeros.
        padded = F.pad(right, (max_disp, 0))
        planes = [
            (left * padded[:, :, :, max_disp - d : max_disp - d + w]).reshape(b, num_groups, cpg, h, w).mean(dim=2)
            for d in range(max_disp)
        ]
        return torch.stack(planes, dim=2)
    out = left.new_zeros((b, num_groups, max_disp, h, w))
    for d in range(min(max_disp, w)):
        prod = left[:, :, :, d:] * right[:, :, :, : w - d]
        out[:, :, d, :, d:] = prod.reshape(b, num_groups, cpg, h, w - d).mean(dim=2)
    return out


def topk_regression(cost: torch.Tensor, k: int = 2) -> torch.Tensor:
    """Top-k softmax disparity regression (CoEx), (B, D, H, W) -> (B, 1, H, W).

    At each pixel: softmax over the k largest costs, weighted sum of their bin
    indices 0..D-1. k = D is the full soft-argmax.

    Which k bins are selected is fixed exactly (the fused op follows the same rule, forward and
    backward): a larger cost ranks first, NaN ranks above every number, and among equal costs
    (-0.0 equals 0.0) the lower bin index ranks first. The gradient flows into the selected bins only.
    """
    check_topk_regression_args(cost, k)
    if torch.onnx.is_in_onnx_export():
        # ONNX's TopK breaks ties by the lower index by its spec, and the exporter has no stable Sort
        values, index = torch.topk(cost, k, dim=1)
    else:
        # a stable descending sort, not torch.topk, whose order among equal values is unspecified
        values, index = torch.sort(cost, dim=1, descending=True, stable=True)
        values, index = values[:, :k], index[:, :k]
    prob = torch.softmax(values, dim=1)
    return (prob * index.to(cost.dtype)).sum(dim=1, keepdim=True)


def context_upsample(disp: torch.Tensor, weights: torch.Tensor) -> torch.Tensor:
    """Learned 3x3 context upsampling (CGI-Stereo), (B,1,h,w), (B,9,sh,sw) -> (B,1,sh,sw).

    out[b, 0, Y, X] = sum_k weights[b, k, Y, X] * disp[b, 0, Y//s + k//3 - 1, X//s + k%3 - 1],
    zero outside the map (F.unfold tap order, nearest mapping).
    """
    s = check_context_upsample_args(disp, weights)
    b, _, h, w = disp.shape
    taps = F.unfold(disp, kernel_size=3, padding=1).reshape(b, 9, h, w)
    # repeat_interleave is the exact Y -> Y // s mapping; interpolate's float scale is not.
    taps = taps.repeat_interleave(s, dim=2).repeat_interleave(s, dim=3)
    return (taps * weights).sum(dim=1, keepdim=True)


def softmax_context_upsample(disp: torch.Tensor, logits: torch.Tensor) -> torch.Tensor:
    """context_upsample(disp, softmax(logits, dim=1)): the upsampling weights from their logits."""
    check_softmax_context_upsample_args(disp, logits)
    return context_upsample(disp, torch.softmax(logits, dim=1))


def check_depthwise_conv3d_weight_grad_args(grad, input, kernel_size, padding) -> None:
    check_float("grad", grad)
    check_float("input", input)
    check_dims("input", input, 5, "(N, C, D, H, W)")
    check_same_shape("grad", grad, "input", input)  # stride 1, same padding
    check_same_dtype("grad", grad, "input", input)
    check_same_device("grad", grad, "input", input)
    check_float32_or_64("input", input)
    try:  # operator.index: 3.7 is not a kernel size, and a bare int is not three of them
        ks, pad = tuple(operator.index(k) for k in kernel_size), tuple(operator.index(p) for p in padding)
    except TypeError:
        raise ValueError(
            f"kernel_size, padding: expected 3 integers each, got kernel_size {kernel_size!r}, padding {padding!r}"
        ) from None
    if len(ks) != 3 or len(pad) != 3 or any(k < 1 or k % 2 == 0 or p != k // 2 for k, p in zip(ks, pad)):
        raise ValueError(
            "kernel_size, padding: expected odd kernel sizes with padding = kernel_size // 2 "
            f"(stride 1, same size), got kernel_size {kernel_size}, padding {padding}"
        )


def depthwise_conv3d_weight_grad(grad: torch.Tensor, input: torch.Tensor, kernel_size, padding) -> torch.Tensor:
    """Weight gradient of a stride-1, "same"-padded depthwise conv3d, (N,C,D,H,W) x2 -> (C, 1, kd, kh, kw).

    out[c, 0, i, j, k] = sum over n, z, y, x of grad[n, c, z, y, x] * input[n, c, z+i-pd, y+j-ph, x+k-pw],
    zero outside the input.
    """
    check_depthwise_conv3d_weight_grad_args(grad, input, kernel_size, padding)
    c = input.shape[1]
    return torch.nn.grad.conv3d_weight(input, (c, 1, *kernel_size), grad, stride=1, padding=tuple(padding), groups=c)


def check_batch_norm_train_args(input, weight, bias, eps) -> None:
    check_float("input", input)
    if input.dim() < 2:
        fail(f"input: expected a tensor (N, C, ...) of at least 2 dimensions, got shape {shape_str(input.shape)}")
    if input.shape[1] < 1:
        fail(f"input: expected at least one channel, got shape {shape_str(input.shape)}")
    if input.numel() // input.shape[1] <= 1:
        fail(f"input: expected more than one value per channel in training, got shape {shape_str(input.shape)}")
    for name, t in (("weight", weight), ("bias", bias)):
        if t is None:
            continue
        check_float(name, t)
        check_shape(name, t, (input.shape[1],), "(C,)")
        check_same_dtype(name, t, "input", input)
        check_same_device(name, t, "input", input)
    if isinstance(eps, bool) or not isinstance(eps, (int, float)) or not math.isfinite(eps) or eps < 0:
        fail(f"eps: expected a finite number >= 0, got {number_str(eps)}")


def batch_norm_train(input: torch.Tensor, weight, bias, eps: float = 1e-5):
    """Training-mode batch norm with batch statistics over every dim but 1: (out, mean, invstd).

    mean[c] and var[c] (biased) over the N * spatial values of channel c, invstd = 1 / sqrt(var + eps),
    out = (input - mean) * invstd * weight + bias (weight 1 and bias 0 when None), in input's layout.
    Running statistics are the caller's business (``models.norm`` updates them as nn.BatchNorm does).
    """
    check_batch_norm_train_args(input, weight, bias, eps)
    dims = [0] + list(range(2, input.dim()))
    shape = (1, -1) + (1,) * (input.dim() - 2)
    var, mean = torch.var_mean(input, dims, correction=0)
    invstd = torch.rsqrt(var + eps)
    out = (input - mean.reshape(shape)) * invstd.reshape(shape)
    if weight is not None:
        out = out * weight.reshape(shape)
    if bias is not None:
        out = out + bias.reshape(shape)
    return out, mean, invstd


NARROW_ACTIVATIONS = ("none", "relu", "leaky_relu")


def _check_dense_conv_tensors(input, weight, dims: int, layout: str, weight_layout: str) -> None:
    """An inference conv's input and dense (groups 1) weight: float, ``dims``-D, one dtype and device,
    float32 or float64, C_in = input's channels; in the C++ kernels' order."""
    check_float("input", input)
    check_float("weight", weight)
    check_dims("input", input, dims, layout)
    check_dims("weight", weight, dims, weight_layout)
    check_same_dtype("weight", weight, "input", input)
    check_same_device("weight", weight, "input", input)
    check_float32_or_64("input", input)
    if weight.shape[1] != input.shape[1]:
        fail(
            f"weight: expected C_in = input.size(1) = {input.shape[1]} input channels, got shape "
            f"{shape_str(weight.shape)} (groups are not supported)"
        )


def check_narrow_conv3d_args(input, weight, bias, padding, activation, negative_slope) -> None:
    _check_dense_conv_tensors(input, weight, 5, "(N, C_in, D, H, W)", "(C_out, C_in, kd, kh, kw)")
    if weight.shape[0] not in (8, 16, 24, 32):
        fail(f"weight: expected C_out = 8, 16, 24 or 32, got {weight.shape[0]}")
    _check_bias(bias, input, weight.shape[0], "(C_out,)")
    pad = _int_list("padding", padding, 3)
    ks = tuple(weight.shape[2:])
    if any(k % 2 == 0 or p != k // 2 for k, p in zip(ks, pad)):
        fail(
            f"padding: expected kernel_size // 2 per axis (odd kernel, stride 1, same size), got kernel "
            f"{shape_str(ks)} and padding {shape_str(pad)}"
        )
    _check_activation(activation, negative_slope)


def narrow_conv3d(
    input: torch.Tensor,
    weight: torch.Tensor,
    bias,
    padding,
    activation: str = "none",
    negative_slope: float = 0.01,
) -> torch.Tensor:
    """A dense stride-1 "same" conv3d followed by its activation, (N,C_in,D,H,W) -> (N,C_out,D,H,W).

    ``act(conv3d(input, weight, bias, stride=1, padding))`` with act ``none``, ``relu`` or
    ``leaky_relu(negative_slope)``; C_out is 8, 16, 24 or 32 (the fused kernel's vector widths).
    """
    check_narrow_conv3d_args(input, weight, bias, padding, activation, negative_slope)
    return _activate(F.conv3d(input, weight, bias, 1, tuple(padding)), activation, negative_slope)


def check_winograd_conv2d_args(input, weight, bias, activation, negative_slope) -> None:
    _check_dense_conv_tensors(input, weight, 4, "(N, C_in, H, W)", "(C_out, C_in, k, k)")
    if tuple(weight.shape[2:]) not in ((3, 3), (5, 5)):
        fail(f"weight: expected a 3 x 3 or 5 x 5 kernel, got shape {shape_str(weight.shape)}")
    _check_bias(bias, input, weight.shape[0], "(C_out,)")
    _check_activation(activation, negative_slope)


def winograd_conv2d(
    input: torch.Tensor,
    weight: torch.Tensor,
    bias,
    activation: str = "none",
    negative_slope: float = 0.01,
) -> torch.Tensor:
    """A dense 3x3 or 5x5 conv2d, stride 1, "same" padding, then its activation, (N,C_in,H,W) -> (N,C_out,H,W).

    ``act(conv2d(input, weight, bias, stride=1, padding=k // 2))`` with act ``none``, ``relu`` or
    ``leaky_relu(negative_slope)``. The fused kernel computes it by Winograd's F(4x4, 3x3) or
    F(2x2, 5x5), so its float32 results differ from this direct conv by a few 1e-6 of the output's
    magnitude.
    """
    check_winograd_conv2d_args(input, weight, bias, activation, negative_slope)
    if input.shape[2] == 0 or input.shape[3] == 0:  # F.conv2d refuses a map the padded kernel overhangs
        return input.new_empty((input.shape[0], weight.shape[0], *input.shape[2:]))
    return _activate(F.conv2d(input, weight, bias, 1, weight.shape[2] // 2), activation, negative_slope)


def check_quantize_u8_args(input, scale, zero_point) -> None:
    check_float("input", input)
    if input.dtype != torch.float32:
        fail(f"input: expected float32, got {dtype_str(input.dtype)}")
    ok = isinstance(scale, (int, float)) and not isinstance(scale, bool) and math.isfinite(scale)
    if ok:
        scale_f = torch.tensor(float(scale), dtype=torch.float32)
        ok = bool(torch.isfinite(scale_f)) and bool(scale_f > 0) and bool(torch.isfinite(scale_f.reciprocal()))
    if not ok:
        fail(f"scale: expected a positive finite float32 whose inverse is finite, got {number_str(scale)}")
    if isinstance(zero_point, bool) or not isinstance(zero_point, int) or not 0 <= zero_point <= 255:
        fail(f"zero_point: expected an integer in [0, 255], got {zero_point!r}")


def quantize_u8(input: torch.Tensor, scale: float, zero_point: int) -> torch.Tensor:
    """float32 -> uint8 affine quantisation, any shape: ``clamp(input / scale + zero_point, 0, 255)`` rounded.

    Defined as PyTorch's ``quantize_per_tensor(input, scale, zero_point, quint8).int_repr()``: on x86
    (fbgemm, AVX2 + FMA) that is ``round_half_even(fma(input, 1 / float32(scale), zero_point))`` in
    float32, clamped, NaN giving 255 (rounding ``input / scale`` before adding zero_point differs
    from it). The fused kernel computes exactly that, bit for bit, in one pass that keeps input's
    layout. Where PyTorch rounds otherwise (no FMA, other CPUs) the two can differ in the last step.
    """
    check_quantize_u8_args(input, scale, zero_point)
    if input.device.type == "meta":  # quantize_per_tensor has no meta kernel
        return torch.empty_like(input, dtype=torch.uint8)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)  # the quantised tensor lives for one line
        return torch.quantize_per_tensor(input, float(scale), zero_point, torch.quint8).int_repr()


def _activate(y: torch.Tensor, activation: str, negative_slope: float) -> torch.Tensor:
    """The inference convs' fused activation: ``none``, ``relu`` or ``leaky_relu(negative_slope)``."""
    if activation == "relu":
        return F.relu(y)
    if activation == "leaky_relu":
        return F.leaky_relu(y, negative_slope)
    return y


def _check_bias(bias, input, channels: int, layout: str) -> None:
    """An inference conv's optional bias: a float tensor of ``channels`` values, input's dtype and device."""
    if bias is not None:
        check_float("bias", bias)
        check_same_dtype("bias", bias, "input", input)
        check_same_device("bias", bias, "input", input)
        check_shape("bias", bias, (channels,), layout)


def _check_activation(activation, negative_slope) -> None:
    if activation not in NARROW_ACTIVATIONS:
        fail(f"activation: expected 'none', 'relu' or 'leaky_relu', got {activation!r}")
    if (
        isinstance(negative_slope, bool)
        or not isinstance(negative_slope, (int, float))
        or not math.isfinite(negative_slope)
    ):
        fail(f"negative_slope: expected a finite number, got {negative_slope!r}")


def _check_2d_or_3d(input, channels: str) -> None:
    """A conv2d / conv3d input: 4-D or 5-D, its channel axis named ``channels`` in the message."""
    if input.dim() not in (4, 5):
        fail(
            f"input: expected a 4-D tensor (N, {channels}, H, W) or a 5-D tensor (N, {channels}, D, H, W), got "
            f"shape {shape_str(input.shape)}"
        )


def _int_list(name: str, values, count: int) -> tuple:
    try:
        out = tuple(operator.index(v) for v in values)
    except TypeError:
        raise ValueError(f"{name}: expected {count} integers, got {values!r}") from None
    if len(out) != count:
        fail(f"{name}: expected {count} values, got {len(out)}")
    return out


def _check_depthwise_tensors(input, weight, filters: str) -> None:
    """A depthwise conv's input and weight: float, 4-D / 5-D, weight ``(filters, 1, k...)`` of input's
    rank, dtype and device, float32 or float64 (the order of the C++ kernels' checks)."""
    check_float("input", input)
    check_float("weight", weight)
    _check_2d_or_3d(input, "C")
    layout = f"({filters}, 1, kd, kh, kw)" if input.dim() == 5 else f"({filters}, 1, kh, kw)"
    check_dims("weight", weight, input.dim(), layout)
    check_same_dtype("weight", weight, "input", input)
    check_same_device("weight", weight, "input", input)
    check_float32_or_64("input", input)


def check_depthwise_conv_args(input, weight, bias, stride, padding, activation, negative_slope) -> None:
    _check_depthwise_tensors(input, weight, "C")
    c = input.shape[1]
    if weight.shape[0] != c or weight.shape[1] != 1:
        fail(
            f"weight: expected shape (C, 1, ...) with C = input.size(1) = {c} (one filter per channel), got "
            f"{shape_str(weight.shape)}"
        )
    _check_bias(bias, input, c, "(C,)")
    sp = input.dim() - 2
    st = _int_list("stride", stride, sp)
    pad = _int_list("padding", padding, sp)
    ks = tuple(weight.shape[2:])
    for a in range(sp):
        if st[a] < 1:
            fail(f"stride: expected values >= 1, got {shape_str(st)}")
        if not 0 <= pad[a] <= ks[a] // 2:
            fail(
                f"padding: expected 0 <= padding <= kernel_size // 2 per axis, got kernel {shape_str(ks)} and "
                f"padding {shape_str(pad)}"
            )
        if input.shape[2 + a] + 2 * pad[a] < ks[a]:
            fail(
                "input: expected a size of at least kernel_size - 2 * padding per axis, got shape "
                f"{shape_str(input.shape)} for kernel {shape_str(ks)} and padding {shape_str(pad)}"
            )
    if math.prod(ks[:-1]) > 64:
        fail(f"weight: expected at most 64 kernel rows (kd * kh), got {shape_str(weight.shape)}")
    _check_activation(activation, negative_slope)


def depthwise_conv(
    input: torch.Tensor,
    weight: torch.Tensor,
    bias,
    stride,
    padding,
    activation: str = "none",
    negative_slope: float = 0.01,
) -> torch.Tensor:
    """A depthwise conv2d (4-D input) or conv3d (5-D input) followed by its activation.

    ``act(convNd(input, weight, bias, stride, padding, groups=C))`` with weight (C, 1, k...),
    0 <= padding <= kernel_size // 2 per axis, act ``none``, ``relu`` or
    ``leaky_relu(negative_slope)``.
    """
    check_depthwise_conv_args(input, weight, bias, stride, padding, activation, negative_slope)
    conv = F.conv3d if input.dim() == 5 else F.conv2d
    return _activate(
        conv(input, weight, bias, tuple(stride), tuple(padding), 1, input.shape[1]), activation, negative_slope
    )


def check_ghost_cheap_cat_args(input, weight, bias, activation, negative_slope) -> None:
    _check_depthwise_tensors(input, weight, "C2")
    c, c2 = input.shape[1], weight.shape[0]
    if not 1 <= c2 <= c or weight.shape[1] != 1:
        fail(
            f"weight: expected shape (C2, 1, ...) with 1 <= C2 <= input.size(1) = {c} (one filter per ghost "
            f"channel), got {shape_str(weight.shape)}"
        )
    _check_bias(bias, input, c2, "(C2,)")
    if any(k % 2 == 0 for k in weight.shape[2:]):
        fail(f'weight: expected an odd kernel size per axis ("same" padding), got {shape_str(weight.shape)}')
    if math.prod(weight.shape[2:-1]) > 64:
        fail(f"weight: expected at most 64 kernel rows (kd * kh), got {shape_str(weight.shape)}")
    _check_activation(activation, negative_slope)


def ghost_cheap_cat(
    input: torch.Tensor, weight: torch.Tensor, bias, activation: str = "none", negative_slope: float = 0.01
) -> torch.Tensor:
    """A Ghost module's output from its primary maps: ``cat([input, act(dwconv(input[:, :C2]))], 1)``.

    The cheap operation is a depthwise conv2d / conv3d, stride 1, "same" padding (odd kernels),
    of the first ``C2 = weight.size(0)`` channels (1 <= C2 <= C), weight (C2, 1, k...), act
    ``none``, ``relu`` or ``leaky_relu(negative_slope)``. Output (N, C + C2, ...), channels-last.
    """
    check_ghost_cheap_cat_args(input, weight, bias, activation, negative_slope)
    c2 = weight.shape[0]
    sp = input.dim() - 2
    if input.numel() == 0:  # an empty map: nothing to convolve (the conv itself would refuse a zero size)
        cheap = input.new_zeros((input.shape[0], c2, *input.shape[2:]))
    else:
        pads = tuple(k // 2 for k in weight.shape[2:])
        cheap = depthwise_conv(input[:, :c2], weight, bias, (1,) * sp, pads, activation, negative_slope)
    fmt = torch.channels_last_3d if input.dim() == 5 else torch.channels_last
    return torch.cat([input, cheap], 1).contiguous(memory_format=fmt)


def check_conv_transpose_x2_args(input, weight, bias, activation, negative_slope, channels_last) -> None:
    check_float("input", input)
    check_float("weight", weight)
    _check_2d_or_3d(input, "C_in")
    check_dims("weight", weight, input.dim(), "(C_in, C_out, 4, 4, 4)" if input.dim() == 5 else "(C_in, C_out, 4, 4)")
    check_same_dtype("weight", weight, "input", input)
    check_same_device("weight", weight, "input", input)
    check_float32_or_64("input", input)  # the order of these checks is the C++ kernel's
    ci = input.shape[1]
    if weight.shape[0] != ci or ci < 1 or weight.shape[1] < 1 or any(k != 4 for k in weight.shape[2:]):
        fail(
            f"weight: expected shape (C_in, C_out, 4, ...) with C_in = input.size(1) = {ci}, C_out >= 1 and a "
            f"kernel of 4 per axis, got {shape_str(weight.shape)}"
        )
    _check_bias(bias, input, weight.shape[1], "(C_out,)")
    _check_activation(activation, negative_slope)
    if not isinstance(channels_last, bool):
        fail(f"channels_last: expected True or False, got {channels_last!r}")


def conv_transpose_x2(
    input: torch.Tensor,
    weight: torch.Tensor,
    bias,
    activation: str = "none",
    negative_slope: float = 0.01,
    channels_last: bool = True,
) -> torch.Tensor:
    """The 2x upsampling transposed conv2d (4-D input) or conv3d (5-D input) followed by its activation.

    ``act(conv_transposeNd(input, weight, bias, stride=2, padding=1))`` with weight (C_in, C_out, 4, ...),
    (N, C_in, *S) -> (N, C_out, *2S), act ``none``, ``relu`` or ``leaky_relu(negative_slope)``; the
    result is channels-last (``channels_last=True``) or contiguous.
    """
    check_conv_transpose_x2_args(input, weight, bias, activation, negative_slope, channels_last)
    deconv = F.conv_transpose3d if input.dim() == 5 else F.conv_transpose2d
    y = _activate(deconv(input, weight, bias, 2, 1), activation, negative_slope)
    fmt = torch.channels_last_3d if input.dim() == 5 else torch.channels_last
    return y.contiguous(memory_format=fmt if channels_last else torch.contiguous_format)

"""Fused CPU ops: the Python face over ``torch.ops.ghoststereo``.

``gwc_volume``, ``topk_regression`` and ``context_upsample`` have the signatures and the
semantics of their definitions in :mod:`ghoststereo.reference`. On CPU tensors they run the
C++ kernels of ``ghoststereo._C`` (forward and backward registered as ops of their own, with
fake kernels for ``torch.compile`` and autograd formulas registered here). On any other
device (CUDA, meta), or when the compiled extension cannot be loaded, they run the
reference; :func:`has_fused` tells which path is active. Two building blocks of the network's
training follow the same pattern: ``depthwise_conv3d_weight_grad`` and ``batch_norm_train``, as does
``softmax_context_upsample`` (``context_upsample`` of the weights' logits; the inference copy's head
calls it), and six of its inference: ``narrow_conv3d`` (a conv3d to 8-32 channels with its activation),
``depthwise_conv`` (a depthwise conv2d / conv3d with its activation), ``ghost_cheap_cat`` (a Ghost
module's concatenation of its primary maps and their depthwise "cheap" conv), ``conv_transpose_x2``
(the 2x upsampling transposed conv2d / conv3d, kernel 4, stride 2, padding 1), ``winograd_conv2d``
(a dense 3x3 or 5x5 conv2d with its activation, by Winograd's minimal filtering) and ``quantize_u8``
(float32 -> uint8, an int8 conv's input, in one pass).
"""

from __future__ import annotations

import warnings

import torch

from ghoststereo import reference
from ghoststereo._checks import check_same_device

__all__ = [
    "gwc_volume",
    "topk_regression",
    "context_upsample",
    "softmax_context_upsample",
    "depthwise_conv3d_weight_grad",
    "batch_norm_train",
    "narrow_conv3d",
    "depthwise_conv",
    "ghost_cheap_cat",
    "conv_transpose_x2",
    "winograd_conv2d",
    "quantize_u8",
    "has_fused",
    "volume_channels_last",
]

try:
    from ghoststereo import _C  # noqa: F401  (importing it registers torch.ops.ghoststereo.*)
except (ImportError, OSError) as exc:  # missing build, ABI mismatch, unresolved symbol
    _FUSED = False
    warnings.warn(
        f"ghoststereo: the compiled extension ghoststereo._C could not be loaded ({exc}); "
        "ghoststereo.ops falls back to the pure-PyTorch reference ops (slow). "
        "Rebuild with `pip install --no-build-isolation -e .`.",
        RuntimeWarning,
        stacklevel=2,
    )
else:
    _FUSED = True


def has_fused() -> bool:
    """True when the C++ kernels are loaded and used for CPU tensors."""
    return _FUSED


def _on_fused_path(t: torch.Tensor) -> bool:
    return _FUSED and t.device.type == "cpu"


def _reference_path(input: torch.Tensor, *tensors) -> bool:
    """Whether an inference kernel's face runs the reference: a gradient is needed, or the fused
    path is off for input (see ``_on_fused_path``)."""
    needs_grad = torch.is_grad_enabled() and any(t is not None and t.requires_grad for t in (input, *tensors))
    return needs_grad or not _on_fused_path(input)


def volume_channels_last(left: torch.Tensor) -> bool:
    """Whether the fused gwc_volume returns its volume channels_last_3d: when ``left`` is
    channels_last (and not also contiguous), as a convolution's output follows its input."""
    return left.dim() == 4 and not left.is_contiguous() and left.is_contiguous(memory_format=torch.channels_last)


def gwc_volume(
    left: torch.Tensor, right: torch.Tensor, max_disp: int, num_groups: int, normalize: bool = False
) -> torch.Tensor:
    """Group-wise correlation volume, (B, C, H, W) x2 -> (B, G, D, H, W); see reference.gwc_volume.

    The same values whatever the layouts; channels_last features give a channels_last_3d volume
    (:func:`volume_channels_last`), ready for oneDNN's 3D convs without a copy.
    """
    reference.check_gwc_volume_args(left, right, max_disp, num_groups)
    if not _on_fused_path(left):
        out = reference.gwc_volume(left, right, max_disp, num_groups, normalize)
        # the same layout on every path
        return out.contiguous(memory_format=torch.channels_last_3d) if volume_channels_last(left) else out
    return torch.ops.ghoststereo.gwc_volume(left, right, max_disp, num_groups, bool(normalize))


def topk_regression(cost: torch.Tensor, k: int = 2) -> torch.Tensor:
    """Top-k softmax regression, (B, D, H, W) -> (B, 1, H, W); see reference.topk_regression."""
    reference.check_topk_regression_args(cost, k)
    if not _on_fused_path(cost):
        return reference.topk_regression(cost, k)
    out, _ = torch.ops.ghoststereo.topk_regression(cost, k)
    return out


def context_upsample(disp: torch.Tensor, weights: torch.Tensor) -> torch.Tensor:
    """3x3 context upsampling, (B,1,h,w), (B,9,sh,sw) -> (B,1,sh,sw); see reference.context_upsample."""
    reference.check_context_upsample_args(disp, weights)
    if not _on_fused_path(disp):
        return reference.context_upsample(disp, weights)
    return torch.ops.ghoststereo.context_upsample(disp, weights)


def softmax_context_upsample(disp: torch.Tensor, logits: torch.Tensor) -> torch.Tensor:
    """``context_upsample(disp, softmax(logits, dim=1))``, (B,1,h,w), (B,9,sh,sw) -> (B,1,sh,sw); see
    reference.softmax_context_upsample. The softmax is taken per pixel in cache, so the forward never
    writes the weights (logits of any layout); the backward (C++ as well) is context_upsample's
    through the softmax's Jacobian. The same bits with or without a gradient."""
    reference.check_softmax_context_upsample_args(disp, logits)
    if not _on_fused_path(disp):
        return reference.softmax_context_upsample(disp, logits)
    return torch.ops.ghoststereo.softmax_context_upsample(disp, logits)


def depthwise_conv3d_weight_grad(grad: torch.Tensor, input: torch.Tensor, kernel_size, padding) -> torch.Tensor:
    """Weight gradient of a stride-1 "same" depthwise conv3d (a backward building block, not
    differentiable), (N,C,D,H,W) x2 -> (C,1,kd,kh,kw); see reference.depthwise_conv3d_weight_grad."""
    reference.check_depthwise_conv3d_weight_grad_args(grad, input, kernel_size, padding)
    if not _on_fused_path(input):
        return reference.depthwise_conv3d_weight_grad(grad, input, kernel_size, padding)
    return torch.ops.ghoststereo.depthwise_conv3d_weight_grad(grad, input, list(kernel_size), list(padding))


def batch_norm_train(input: torch.Tensor, weight, bias, eps: float = 1e-5):
    """Training-mode batch norm with batch statistics, (N, C, ...) -> (out, mean, invstd); see
    reference.batch_norm_train. Differentiable in input, weight and bias (mean and invstd are
    returned for the caller's running statistics and carry no gradient). out keeps input's
    layout (contiguous or channels-last). The C++ kernel sums in double in a fixed order: the
    same bits for any thread count; float32 and float64 only (other dtypes take the reference).
    """
    reference.check_batch_norm_train_args(input, weight, bias, eps)
    if not _on_fused_path(input) or input.dtype not in (torch.float32, torch.float64):
        out, mean, invstd = reference.batch_norm_train(input, weight, bias, eps)
        return out, mean.detach(), invstd.detach()
    return torch.ops.ghoststereo.batch_norm_train(input, weight, bias, float(eps))


def narrow_conv3d(
    input: torch.Tensor,
    weight: torch.Tensor,
    bias,
    padding,
    activation: str = "none",
    negative_slope: float = 0.01,
) -> torch.Tensor:
    """``act(conv3d(input, weight, bias, padding))``, stride 1, "same" padding, C_out 8/16/24/32; see
    reference.narrow_conv3d. An inference kernel (float32, float64; writes channels_last_3d; beats
    oneDNN here only at C_out = 8, which is where the inference copy uses it): a call that needs
    a gradient runs the reference, so the result is differentiable as usual."""
    reference.check_narrow_conv3d_args(input, weight, bias, padding, activation, negative_slope)
    if _reference_path(input, weight, bias):
        return reference.narrow_conv3d(input, weight, bias, padding, activation, negative_slope)
    return torch.ops.ghoststereo.narrow_conv3d(input, weight, bias, list(padding), activation, float(negative_slope))


def winograd_conv2d(
    input: torch.Tensor,
    weight: torch.Tensor,
    bias,
    activation: str = "none",
    negative_slope: float = 0.01,
) -> torch.Tensor:
    """``act(conv2d(input, weight, bias, stride=1, padding=k // 2))`` for a dense 3x3 or 5x5 kernel; see
    reference.winograd_conv2d. An inference kernel (float32, float64; writes channels_last) that
    computes the conv by Winograd's F(4x4, 3x3) or F(2x2, 5x5): a quarter or 36 % of the direct
    conv's multiply-adds, float32 results within a few 1e-6 of the output's magnitude of the direct
    conv's. A call that needs a gradient runs the reference, so the result is differentiable as usual."""
    reference.check_winograd_conv2d_args(input, weight, bias, activation, negative_slope)
    if _reference_path(input, weight, bias):
        return reference.winograd_conv2d(input, weight, bias, activation, negative_slope)
    return torch.ops.ghoststereo.winograd_conv2d(input, weight, bias, activation, float(negative_slope))


def quantize_u8(input: torch.Tensor, scale: float, zero_point: int) -> torch.Tensor:
    """float32 -> uint8, ``quantize_per_tensor(input, scale, zero_point, quint8).int_repr()`` bit for bit;
    see reference.quantize_u8. One pass that keeps a dense input's layout (an int8 conv's input),
    where PyTorch's route writes a quantised tensor and then copies it. Not differentiable."""
    reference.check_quantize_u8_args(input, scale, zero_point)
    if not _on_fused_path(input):
        return reference.quantize_u8(input, scale, zero_point)
    return torch.ops.ghoststereo.quantize_u8(input, float(scale), zero_point)


def depthwise_conv(
    input: torch.Tensor,
    weight: torch.Tensor,
    bias,
    stride,
    padding,
    activation: str = "none",
    negative_slope: float = 0.01,
) -> torch.Tensor:
    """``act(convNd(input, weight, bias, stride, padding, groups=C))`` for a 4-D or 5-D input; see
    reference.depthwise_conv. An inference kernel (float32, float64; writes channels_last /
    channels_last_3d; beats oneDNN here at 8 channels and on strided 2D convs to 36 channels,
    which is where the inference copy uses it): a call that needs a gradient runs the reference."""
    reference.check_depthwise_conv_args(input, weight, bias, stride, padding, activation, negative_slope)
    if _reference_path(input, weight, bias):
        return reference.depthwise_conv(input, weight, bias, stride, padding, activation, negative_slope)
    return torch.ops.ghoststereo.depthwise_conv(
        input, weight, bias, list(stride), list(padding), activation, float(negative_slope)
    )


def ghost_cheap_cat(
    input: torch.Tensor, weight: torch.Tensor, bias, activation: str = "none", negative_slope: float = 0.01
) -> torch.Tensor:
    """A Ghost module's output ``cat([input, act(dwconv(input[:, :C2]))], 1)`` (the cheap operation a
    stride-1 "same" depthwise conv of the first ``C2 = weight.size(0)`` channels) in one pass; see
    reference.ghost_cheap_cat. An inference kernel (float32, float64; writes channels_last /
    channels_last_3d): a call that needs a gradient runs the reference."""
    reference.check_ghost_cheap_cat_args(input, weight, bias, activation, negative_slope)
    if _reference_path(input, weight, bias):
        return reference.ghost_cheap_cat(input, weight, bias, activation, negative_slope)
    return torch.ops.ghoststereo.ghost_cheap_cat(input, weight, bias, activation, float(negative_slope))


def conv_transpose_x2(
    input: torch.Tensor,
    weight: torch.Tensor,
    bias,
    activation: str = "none",
    negative_slope: float = 0.01,
    channels_last: bool = True,
) -> torch.Tensor:
    """``act(conv_transposeNd(input, weight, bias, stride=2, padding=1))`` for a 4-D or 5-D input and a
    kernel of 4; see reference.conv_transpose_x2. An inference kernel (float32, float64; beats oneDNN
    here on deconvs to one output channel, which is where the inference copy uses it): a call that
    needs a gradient runs the reference."""
    reference.check_conv_transpose_x2_args(input, weight, bias, activation, negative_slope, channels_last)
    if _reference_path(input, weight, bias):
        return reference.conv_transpose_x2(input, weight, bias, activation, negative_slope, channels_last)
    return torch.ops.ghoststereo.conv_transpose_x2(
        input, weight, bias, activation, float(negative_slope), channels_last
    )


# the channels-last memory format of a 4-D / 5-D tensor
_CHANNELS_LAST = {4: torch.channels_last, 5: torch.channels_last_3d}


def _bn_channels_last(t: torch.Tensor):
    """The C++ batch norm's layout rule: the channels-last format when the input is in it (and is
    not also contiguous), else None."""
    fmt = _CHANNELS_LAST.get(t.dim())
    return fmt if fmt is not None and not t.is_contiguous() and t.is_contiguous(memory_format=fmt) else None


def _same_device(first: str, tensor: torch.Tensor, **others: torch.Tensor) -> None:
    # Meta is the dispatcher's first choice: a raw torch.ops call that mixes meta and CPU tensors
    # reaches the fake below, which would hand back an uninitialised tensor instead of an error.
    for name, t in others.items():
        check_same_device(name, t, first, tensor)


if _FUSED:

    @torch.library.register_fake("ghoststereo::depthwise_conv3d_weight_grad")
    def _depthwise_conv3d_weight_grad_fake(grad, input, kernel_size, padding):
        _same_device("input", input, grad=grad)
        return input.new_empty((input.shape[1], 1, *kernel_size))

    def _bn_like(t: torch.Tensor) -> torch.Tensor:
        fmt = _bn_channels_last(t)
        out = t.new_empty(t.shape)
        return out if fmt is None else out.contiguous(memory_format=fmt)

    @torch.library.register_fake("ghoststereo::batch_norm_train")
    def _batch_norm_train_fake(input, weight, bias, eps):
        _same_device("input", input, **{k: v for k, v in (("weight", weight), ("bias", bias)) if v is not None})
        c = input.shape[1]
        return _bn_like(input), input.new_empty((c,)), input.new_empty((c,))

    @torch.library.register_fake("ghoststereo::batch_norm_train_backward")
    def _batch_norm_train_backward_fake(grad, input, weight, mean, invstd):
        _same_device(
            "input", input, grad=grad, mean=mean, invstd=invstd, **({} if weight is None else {"weight": weight})
        )
        c = input.shape[1]
        return _bn_like(input), input.new_empty((c,)), input.new_empty((c,))

    # Fake kernels: shapes, dtypes and the layouts the C++ kernels choose. Those return contiguous
    # tensors (the gwc volume: see volume_channels_last), so the fakes use new_empty(shape), never
    # empty_like, which would copy an input's strides.

    @torch.library.register_fake("ghoststereo::gwc_volume")
    def _gwc_volume_fake(left, right, max_disp, num_groups, normalize=False):
        _same_device("left", left, right=right)
        b, _, h, w = left.shape
        out = left.new_empty((b, num_groups, max_disp, h, w))
        if volume_channels_last(left):
            out = out.contiguous(memory_format=torch.channels_last_3d)
        return out

    @torch.library.register_fake("ghoststereo::gwc_volume_backward")
    def _gwc_volume_backward_fake(grad, left, right, max_disp, num_groups, normalize):
        _same_device("left", left, right=right, grad=grad)
        return left.new_empty(left.shape), right.new_empty(right.shape)

    @torch.library.register_fake("ghoststereo::topk_regression")
    def _topk_regression_fake(cost, k=2):
        b, _, h, w = cost.shape
        return cost.new_empty((b, 1, h, w)), cost.new_empty((b, k, h, w), dtype=torch.long)

    @torch.library.register_fake("ghoststereo::topk_regression_backward")
    def _topk_regression_backward_fake(grad, cost, out, indices):
        _same_device("cost", cost, grad=grad, out=out, indices=indices)
        return cost.new_empty(cost.shape)

    @torch.library.register_fake("ghoststereo::context_upsample")
    def _context_upsample_fake(disp, weights):
        _same_device("disp", disp, weights=weights)
        b, _, big_h, big_w = weights.shape
        return disp.new_empty((b, 1, big_h, big_w))

    @torch.library.register_fake("ghoststereo::softmax_context_upsample")
    def _softmax_context_upsample_fake(disp, logits):
        _same_device("disp", disp, logits=logits)
        b, _, big_h, big_w = logits.shape
        return disp.new_empty((b, 1, big_h, big_w))

    @torch.library.register_fake("ghoststereo::softmax_context_upsample_backward")
    def _softmax_context_upsample_backward_fake(grad, disp, logits):
        _same_device("disp", disp, logits=logits, grad=grad)
        return disp.new_empty(disp.shape), logits.new_empty(logits.shape)

    @torch.library.register_fake("ghoststereo::context_upsample_backward")
    def _context_upsample_backward_fake(grad, disp, weights):
        _same_device("disp", disp, weights=weights, grad=grad)
        return disp.new_empty(disp.shape), weights.new_empty(weights.shape)

    @torch.library.register_fake("ghoststereo::narrow_conv3d")
    def _narrow_conv3d_fake(input, weight, bias, padding, activation="none", negative_slope=0.01):
        _same_device("input", input, weight=weight, **({} if bias is None else {"bias": bias}))
        n, _, d, h, w = input.shape
        out = input.new_empty((n, weight.shape[0], d, h, w))
        return out.contiguous(memory_format=torch.channels_last_3d)

    @torch.library.register_fake("ghoststereo::winograd_conv2d")
    def _winograd_conv2d_fake(input, weight, bias, activation="none", negative_slope=0.01):
        _same_device("input", input, weight=weight, **({} if bias is None else {"bias": bias}))
        n, _, h, w = input.shape
        return input.new_empty((n, weight.shape[0], h, w)).contiguous(memory_format=torch.channels_last)

    @torch.library.register_fake("ghoststereo::quantize_u8")
    def _quantize_u8_fake(input, scale, zero_point):
        return torch.empty_like(input, dtype=torch.uint8)  # a dense input's strides, as the kernel keeps

    @torch.library.register_fake("ghoststereo::depthwise_conv")
    def _depthwise_conv_fake(input, weight, bias, stride, padding, activation="none", negative_slope=0.01):
        _same_device("input", input, weight=weight, **({} if bias is None else {"bias": bias}))
        sizes = [(n + 2 * p - k) // s + 1 for n, k, s, p in zip(input.shape[2:], weight.shape[2:], stride, padding)]
        out = input.new_empty((input.shape[0], input.shape[1], *sizes))
        return out.contiguous(memory_format=_CHANNELS_LAST[input.dim()])

    @torch.library.register_fake("ghoststereo::ghost_cheap_cat")
    def _ghost_cheap_cat_fake(input, weight, bias, activation="none", negative_slope=0.01):
        _same_device("input", input, weight=weight, **({} if bias is None else {"bias": bias}))
        out = input.new_empty((input.shape[0], input.shape[1] + weight.shape[0], *input.shape[2:]))
        return out.contiguous(memory_format=_CHANNELS_LAST[input.dim()])

    @torch.library.register_fake("ghoststereo::conv_transpose_x2")
    def _conv_transpose_x2_fake(input, weight, bias, activation="none", negative_slope=0.01, channels_last=True):
        _same_device("input", input, weight=weight, **({} if bias is None else {"bias": bias}))
        out = input.new_empty((input.shape[0], weight.shape[1], *(2 * n for n in input.shape[2:])))
        return out.contiguous(memory_format=_CHANNELS_LAST[input.dim()]) if channels_last else out

    # Autograd: every backward is one registered op, and setup_context saves only inputs and
    # outputs (top-k returns its indices as an extra output for exactly this reason).

    def _reference_vjp(fn, inputs, needs, grad):
        # create_graph=True (grad mode is on inside backward): the C++ backward ops have no derivative
        # of their own, so this VJP goes through the reference, whose graph autograd can differentiate
        # again. A plain backward never comes here.
        wrt = [t for t, n in zip(inputs, needs) if n]
        got = iter(torch.autograd.grad(fn(*inputs), wrt, grad, create_graph=True))
        return [next(got) if n else None for n in needs]

    def _gwc_volume_setup(ctx, inputs, output):
        left, right, max_disp, num_groups, normalize = inputs
        ctx.save_for_backward(left, right)
        ctx.args = (max_disp, num_groups, normalize)

    def _gwc_volume_backward(ctx, grad):
        left, right = ctx.saved_tensors
        if torch.is_grad_enabled() and (ctx.needs_input_grad[0] or ctx.needs_input_grad[1]):
            gl, gr = _reference_vjp(
                lambda l, r: reference.gwc_volume(l, r, *ctx.args), (left, right), ctx.needs_input_grad[:2], grad
            )
            return gl, gr, None, None, None
        grad_left = grad_right = None
        if ctx.needs_input_grad[0] or ctx.needs_input_grad[1]:
            grad_left, grad_right = torch.ops.ghoststereo.gwc_volume_backward(grad, left, right, *ctx.args)
        if not ctx.needs_input_grad[0]:
            grad_left = None
        if not ctx.needs_input_grad[1]:
            grad_right = None
        return grad_left, grad_right, None, None, None

    torch.library.register_autograd("ghoststereo::gwc_volume", _gwc_volume_backward, setup_context=_gwc_volume_setup)

    def _topk_regression_setup(ctx, inputs, output):
        cost, _ = inputs
        out, indices = output
        ctx.mark_non_differentiable(indices)
        ctx.set_materialize_grads(False)  # no zero-filled gradient for the indices
        ctx.save_for_backward(cost, out, indices)

    def _topk_regression_backward(ctx, grad_out, _grad_indices):
        if grad_out is None:
            return None, None
        cost, out, indices = ctx.saved_tensors
        if torch.is_grad_enabled():
            k = indices.shape[1]
            return _reference_vjp(lambda c: reference.topk_regression(c, k), (cost,), (True,), grad_out)[0], None
        return torch.ops.ghoststereo.topk_regression_backward(grad_out, cost, out, indices), None

    torch.library.register_autograd(
        "ghoststereo::topk_regression", _topk_regression_backward, setup_context=_topk_regression_setup
    )

    def _context_upsample_setup(ctx, inputs, output):
        disp, weights = inputs
        ctx.save_for_backward(disp, weights)

    def _upsample_backward(name: str):
        """The autograd formula of ``name`` (context_upsample or softmax_context_upsample): its C++
        backward op, or the reference's VJP when the backward itself must be differentiable."""
        ref, backward_op = getattr(reference, name), getattr(torch.ops.ghoststereo, name + "_backward")

        def backward(ctx, grad):
            disp, second = ctx.saved_tensors
            needs = ctx.needs_input_grad[:2]
            if torch.is_grad_enabled():
                return tuple(_reference_vjp(ref, (disp, second), needs, grad))
            grad_disp, grad_second = backward_op(grad, disp, second)
            return (grad_disp if needs[0] else None, grad_second if needs[1] else None)

        return backward

    for _name in ("context_upsample", "softmax_context_upsample"):
        torch.library.register_autograd(
            f"ghoststereo::{_name}", _upsample_backward(_name), setup_context=_context_upsample_setup
        )

    def _batch_norm_train_setup(ctx, inputs, output):
        input, weight, bias, eps = inputs
        _, mean, invstd = output
        ctx.mark_non_differentiable(mean, invstd)
        ctx.set_materialize_grads(False)
        ctx.save_for_backward(input, weight, mean, invstd)
        ctx.eps, ctx.has_bias = eps, bias is not None

    def _batch_norm_train_backward(ctx, grad_out, _grad_mean, _grad_invstd):
        if grad_out is None:
            return None, None, None, None
        input, weight, mean, invstd = ctx.saved_tensors
        needs = ctx.needs_input_grad[:3]
        if torch.is_grad_enabled():
            # the bias's value does not enter any gradient: a stand-in leaf to differentiate against
            bias = input.new_zeros(input.shape[1]).requires_grad_(needs[2]) if ctx.has_bias else None
            fn = lambda x, w, b: reference.batch_norm_train(x, w, b, ctx.eps)[0]
            return (*_reference_vjp(fn, (input, weight, bias), needs, grad_out), None)
        gx, gw, gb = torch.ops.ghoststereo.batch_norm_train_backward(grad_out, input, weight, mean, invstd)
        return (gx if needs[0] else None, gw if needs[1] else None, gb if needs[2] else None, None)

    torch.library.register_autograd(
        "ghoststereo::batch_norm_train", _batch_norm_train_backward, setup_context=_batch_norm_train_setup
    )

    def _no_context(ctx, inputs, output):
        pass

    def _inference_only(name: str):
        def backward(ctx, grad):
            # ops.NAME sends every call that needs a gradient to the reference; only a raw
            # torch.ops call gets here
            raise RuntimeError(
                f"ghoststereo::{name} is an inference kernel without a backward: call "
                f"ghoststereo.ops.{name}, which computes calls that need a gradient with the reference"
            )

        torch.library.register_autograd(f"ghoststereo::{name}", backward, setup_context=_no_context)

    _inference_only("narrow_conv3d")
    _inference_only("depthwise_conv")
    _inference_only("ghost_cheap_cat")
    _inference_only("conv_transpose_x2")
    _inference_only("winograd_conv2d")

"""3D building blocks of Ghost-CVE and Ghost-CVA: Ghost3D module, SE3D, Ghost3D-Bottleneck, CGF.

``Conv3d`` is ``nn.Conv3d`` with one switch, ``force_onednn``: PyTorch's CPU dispatch sends
small dense 3D convolutions (batch 1, N*C*D*H <= 20480, kernel <= 3) to
``aten::slow_conv3d_forward``, far slower than oneDNN on the coarse hourglass levels.
With the switch on, float32 CPU inputs go through ``torch.mkldnn_convolution`` (same math,
differentiable); everything else takes the ordinary path, and so does code being traced by
``torch.compile`` (the op has no fake-tensor kernel; inductor chooses its own conv kernels).

On that path two kinds of conv also get their own backward (:class:`_OneDNNConv3d`), because
oneDNN's backward for them is much slower than a forward conv: the input gradient of a stride-1 conv with
"same" padding is the forward conv of the output gradient with the flipped, transposed kernel,
for the depthwise kxkxk convs of the Ghost3D modules and for 1x1x1 convs; the weight gradient
of a 1x1x1 conv is one matrix product over the channels-last maps, and that of a depthwise
conv is ``ops.depthwise_conv3d_weight_grad`` (C++). A strided
depthwise conv (the Ghost3D-Bottlenecks' stride-2 convs) is the stride-1 conv sampled every
``stride`` voxels, so its gradients are the stride-1 ones of the output gradient spread back to
those voxels with zeros between (the timings of these choices: docs/BENCHMARKS.md).
"""

from __future__ import annotations

import math
from typing import Tuple

import torch
import torch.nn as nn
import torch.nn.functional as F

from ghoststereo import ops
from ghoststereo.models.blocks2d import LEAKY_SLOPE, BasicConv
from ghoststereo.models.ghostnet import make_divisible
from ghoststereo.models.norm import BatchNorm3d

__all__ = [
    "Conv3d",
    "BasicConv3d",
    "DeconvBnAct3d",
    "Ghost3D",
    "SE3D",
    "Ghost3DBottleneck",
    "CGF",
    "set_force_onednn",
]

Size3 = int | Tuple[int, int, int]


_ONES3 = (1, 1, 1)


def _conv3d_same(x: torch.Tensor, w: torch.Tensor, bias, padding, groups: int, stride=_ONES3) -> torch.Tensor:
    """ "Same"-padded conv3d: oneDNN for float32 on CPU, else F.conv3d (float64 gradchecks)."""
    if x.dtype == torch.float32 and x.device.type == "cpu":
        return torch.mkldnn_convolution(x, w, bias, padding, stride, _ONES3, groups)
    return F.conv3d(x, w, bias, stride, padding, 1, groups)


class _OneDNNConv3d(torch.autograd.Function):
    """ "Same"-padded conv3d (depthwise kxkxk of any stride, or dense 1x1x1) with a forward-conv backward.

    y[p] = sum_k w[k] x[p + k - pad] with pad = (K - 1) / 2, so dL/dx = conv(dL/dy, w flipped in
    space and transposed in channels) with the same padding: the same sums, in a fast kernel.
    With stride s, y[o] is that stride-1 output at s * o (s * o <= size - 1 for every output
    o, since pad = (K - 1) / 2), so the stride-1 formulas apply to dL/dy placed at s * o, zeros
    elsewhere.
    """

    @staticmethod
    def forward(ctx, x, weight, bias, padding, groups, stride=_ONES3):
        ctx.save_for_backward(x, weight)
        ctx.padding, ctx.groups, ctx.has_bias, ctx.stride = padding, groups, bias is not None, tuple(stride)
        return _conv3d_same(x, weight, bias, padding, groups, stride)

    @staticmethod
    def backward(ctx, grad):
        x, w = ctx.saved_tensors
        layout = (
            torch.channels_last_3d if x.is_contiguous(memory_format=torch.channels_last_3d) else torch.contiguous_format
        )
        if ctx.has_bias and ctx.needs_input_grad[2]:
            gb = grad.sum((0, 2, 3, 4))  # before the spreading below, which adds only zeros
        else:
            gb = None
        if ctx.stride != _ONES3:
            spread = torch.empty(x.shape, dtype=grad.dtype, device=grad.device, memory_format=layout).zero_()
            sd, sh, sw = ctx.stride
            spread[:, :, ::sd, ::sh, ::sw] = grad
            grad = spread
        grad = grad.contiguous(memory_format=layout)
        # a 1-channel kxkxk conv is groups == 1 too: it takes the depthwise formulas
        pointwise = ctx.groups == 1 and tuple(w.shape[2:]) == _ONES3
        gx = gw = None
        if ctx.needs_input_grad[0]:
            wt = w.transpose(0, 1) if pointwise else w.flip((2, 3, 4))
            gx = _conv3d_same(grad, wt.contiguous(memory_format=layout), None, ctx.padding, ctx.groups)
        if ctx.needs_input_grad[1]:
            if pointwise:  # (C_out, C_in) = sum over positions of grad (x) x
                g2 = grad.movedim(1, -1).reshape(-1, grad.shape[1])
                x2 = x.movedim(1, -1).reshape(-1, x.shape[1])
                gw = (g2.t() @ x2).reshape(w.shape)
            else:
                gw = ops.depthwise_conv3d_weight_grad(grad, x, w.shape[2:], ctx.padding)
        return gx, gw, gb, None, None, None


class Conv3d(nn.Conv3d):
    """``nn.Conv3d`` that can bypass PyTorch's slow_conv3d choice on CPU (see module doc)."""

    force_onednn: bool = False

    def _own_backward(self) -> bool:
        same = all(k % 2 == 1 and p == k // 2 for k, p in zip(self.kernel_size, self.padding))
        depthwise = self.groups == self.in_channels == self.out_channels
        pointwise = self.groups == 1 and self.kernel_size == _ONES3
        # strided: depthwise only (the spreading in the backward; no strided 1x1x1 conv here)
        return (
            same
            and self.dilation == _ONES3
            and isinstance(self.padding, tuple)
            and (depthwise or (pointwise and self.stride == _ONES3))
        )

    def _bf16_small_map_training(self, x: torch.Tensor) -> bool:
        # PyTorch 2.13's CPU bfloat16 weight gradient of a conv3d reads memory it never wrote on
        # some maps smaller than the kernel (depth 2 under a 3-deep kernel, height 1 under a 5-high
        # one: the coarse hourglass levels of a small training crop), so the gradient is garbage,
        # NaN or inf by heap state (tests/test_bf16.py). Those convs run in float32 instead; at
        # a realistic crop (256 x 512, max_disp 192) no conv of the network sees such a map.
        return (
            x.device.type == "cpu"
            and torch.is_autocast_enabled("cpu")
            and torch.get_autocast_dtype("cpu") == torch.bfloat16
            and torch.is_grad_enabled()
            and self.weight.dtype == torch.float32
            and x.dim() == 5
            and any(n < k for n, k in zip(x.shape[2:], self.kernel_size))
            and not torch.compiler.is_compiling()
        )

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if self._bf16_small_map_training(x):
            with torch.autocast("cpu", enabled=False):
                y = super().forward(x.float())
            return y.to(torch.bfloat16)
        if (
            self.force_onednn
            and x.device.type == "cpu"
            and x.dtype == torch.float32
            and self.weight.dtype == torch.float32
            and self.padding_mode == "zeros"
            and not torch.is_autocast_enabled("cpu")
            and not torch.compiler.is_compiling()
        ):
            if torch.is_grad_enabled() and self._own_backward():
                return _OneDNNConv3d.apply(x, self.weight, self.bias, self.padding, self.groups, self.stride)
            return torch.mkldnn_convolution(
                x, self.weight, self.bias, self.padding, self.stride, self.dilation, self.groups
            )
        return super().forward(x)


def set_force_onednn(module: nn.Module, enabled: bool) -> None:
    """Switch every :class:`Conv3d` below ``module`` (an instance attribute, no global state)."""
    for m in module.modules():
        if isinstance(m, Conv3d):
            m.force_onednn = bool(enabled)


class BasicConv3d(nn.Module):
    """Conv3d (no bias) + BN3d + LeakyReLU(0.01)."""

    def __init__(
        self, in_chs: int, out_chs: int, kernel_size: Size3 = 3, stride: Size3 = 1, padding: Size3 | None = None
    ):
        super().__init__()
        if padding is None:
            ks = (kernel_size,) * 3 if isinstance(kernel_size, int) else tuple(kernel_size)
            padding = tuple(k // 2 for k in ks)
        self.conv = Conv3d(in_chs, out_chs, kernel_size, stride, padding, bias=False)
        self.bn = BatchNorm3d(out_chs)
        self.act = nn.LeakyReLU(LEAKY_SLOPE, inplace=True)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.act(self.bn(self.conv(x)))


class DeconvBnAct3d(nn.Module):
    """4x4x4 stride-2 transposed conv3d: exact 2x upsampling in D, H and W (+ BN + LeakyReLU unless ``last``)."""

    def __init__(self, in_chs: int, out_chs: int, last: bool = False):
        super().__init__()
        self.conv = nn.ConvTranspose3d(in_chs, out_chs, 4, 2, 1, bias=False)
        self.bn = nn.Identity() if last else BatchNorm3d(out_chs)
        self.act = nn.Identity() if last else nn.LeakyReLU(LEAKY_SLOPE, inplace=True)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.act(self.bn(self.conv(x)))


class Ghost3D(nn.Module):
    """Ghost3D module: ceil(out/2) maps by a 1x1x1 conv, as many more by a depthwise kxkxk conv on them."""

    def __init__(self, in_chs: int, out_chs: int, relu: bool = True, dw_size: int = 3):
        super().__init__()
        self.out_chs = out_chs
        init_chs = math.ceil(out_chs / 2)
        self.primary_conv = nn.Sequential(
            Conv3d(in_chs, init_chs, 1, bias=False),
            BatchNorm3d(init_chs),
            nn.ReLU(inplace=True) if relu else nn.Identity(),
        )
        self.cheap_operation = nn.Sequential(
            Conv3d(init_chs, init_chs, dw_size, 1, dw_size // 2, groups=init_chs, bias=False),
            BatchNorm3d(init_chs),
            nn.ReLU(inplace=True) if relu else nn.Identity(),
        )

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x1 = self.primary_conv(x)
        x2 = self.cheap_operation(x1)
        out = torch.cat([x1, x2], dim=1)
        return out if out.shape[1] == self.out_chs else out[:, : self.out_chs]


class SE3D(nn.Module):
    """Squeeze-excitation over (D, H, W): mean, 1x1x1 to max(4, C/4 rounded to 4), ReLU, 1x1x1, hard-sigmoid."""

    def __init__(self, channels: int):
        super().__init__()
        rd = max(4, make_divisible(channels / 4, 4))
        self.conv_reduce = nn.Conv3d(channels, rd, 1, bias=True)
        self.act1 = nn.ReLU(inplace=True)
        self.conv_expand = nn.Conv3d(rd, channels, 1, bias=True)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        s = x.mean((2, 3, 4), keepdim=True)
        s = self.conv_expand(self.act1(self.conv_reduce(s)))
        return x * F.hardsigmoid(s)


class Ghost3DBottleneck(nn.Module):
    """Ghost3D(in->mid, ReLU) -> [depthwise stride-2] -> [SE3D] -> Ghost3D(mid->out, linear) + shortcut.

    The shortcut is the identity when shapes allow, else depthwise conv(stride) + BN3d + 1x1x1 + BN3d.
    No activation after the sum, as in GhostNet.
    """

    def __init__(self, in_chs: int, mid_chs: int, out_chs: int, stride: int = 1, se: bool = True, dw_size: int = 3):
        super().__init__()
        pad = dw_size // 2
        self.ghost1 = Ghost3D(in_chs, mid_chs, relu=True, dw_size=dw_size)
        if stride > 1:
            self.conv_dw = Conv3d(mid_chs, mid_chs, dw_size, stride, pad, groups=mid_chs, bias=False)
            self.bn_dw = BatchNorm3d(mid_chs)
        else:
            self.conv_dw = None
            self.bn_dw = None
        self.se = SE3D(mid_chs) if se else None
        self.ghost2 = Ghost3D(mid_chs, out_chs, relu=False, dw_size=dw_size)
        if in_chs == out_chs and stride == 1:
            self.shortcut = nn.Sequential()
        else:
            self.shortcut = nn.Sequential(
                Conv3d(in_chs, in_chs, dw_size, stride, pad, groups=in_chs, bias=False),
                BatchNorm3d(in_chs),
                Conv3d(in_chs, out_chs, 1, bias=False),
                BatchNorm3d(out_chs),
            )

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        shortcut = self.shortcut(x)
        x = self.ghost1(x)
        if self.conv_dw is not None:
            x = self.bn_dw(self.conv_dw(x))
        if self.se is not None:
            x = self.se(x)
        return self.ghost2(x) + shortcut


class CGF(nn.Module):
    """Context-geometry fusion (CGI-Stereo): gate the cost volume with image features of the same scale.

    s = image features projected to the cost channels and broadcast along D;
    out = agg(sigmoid(att(s + cost)) * s + cost).
    """

    def __init__(self, cost_chs: int, image_chs: int):
        super().__init__()
        self.semantic = nn.Sequential(
            BasicConv(image_chs, image_chs // 2, 1),
            nn.Conv2d(image_chs // 2, cost_chs, 1, bias=True),
        )
        self.att = nn.Sequential(
            BasicConv3d(cost_chs, cost_chs, (1, 5, 5), 1, (0, 2, 2)),
            Conv3d(cost_chs, cost_chs, 1, bias=False),
        )
        self.agg = BasicConv3d(cost_chs, cost_chs, (1, 5, 5), 1, (0, 2, 2))

    def forward(self, cost: torch.Tensor, image: torch.Tensor) -> torch.Tensor:
        s = self.semantic(image).unsqueeze(2)
        att = self.att(s + cost)
        if torch.is_grad_enabled():
            return self.agg(torch.sigmoid(att) * s + cost)
        # inference: the same three elementwise steps in the conv's own fresh output
        return self.agg(att.sigmoid_().mul_(s).add_(cost))

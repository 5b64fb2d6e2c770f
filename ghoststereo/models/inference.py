"""Inference-only rewrites of a trained network: same outputs, less work per forward.

:func:`fold_batchnorm` returns a *copy* of the model in which every BatchNorm that directly
follows a convolution is folded into that convolution's weight and bias (and replaced by
``nn.Identity``). In eval mode a BN is a per-channel affine map, so

    bn(conv(x)) = conv'(x),  w' = w * s,  b' = (b - mean) * s + beta,  s = gamma / sqrt(var + eps)

holds exactly up to float rounding. The original model, its parameters and its ``state_dict``
are left untouched: checkpoints keep the trained layout (conv without bias + BN), and a
training run can resume from them. The folded copy has a different ``state_dict`` (no BN keys,
conv biases) and is meant for inference only: do not train it or save it as a checkpoint.

Which pairs fold is decided from the module structure, never guessed from names alone:
consecutive ``(conv, bn)`` children of an ``nn.Sequential`` (the output of one is the input of
the next) and the ``(conv, bn)`` attribute pairs of the block classes listed in
``_PAIRS_BY_CLASS``, whose ``forward`` applies ``bn`` straight to ``conv``'s output. A BN
without running statistics (``track_running_stats=False`` normalises with batch statistics
even in eval mode) is left alone.
"""

from __future__ import annotations

import copy
import itertools
import math
from typing import Dict, List, Tuple, Type

import torch
import torch.nn as nn
import torch.nn.functional as F

from ghoststereo import ops
from ghoststereo.models.blocks2d import BasicConv, ConvBnReLU, DeconvBnAct
from ghoststereo.models.blocks3d import SE3D, BasicConv3d, Conv3d, DeconvBnAct3d, Ghost3DBottleneck
from ghoststereo.models.ghost_stereo import UpsampleHead, _at_least_float32
from ghoststereo.models.ghostnet import GhostBottleneck, GhostNetEncoder, SqueezeExcite

__all__ = [
    "fold_batchnorm",
    "count_batchnorm",
    "optimize_for_inference",
    "compile_for_inference",
    "COMPILE_MODES",
    "InferenceGhostBottleneck",
    "OneDNNConv2d",
    "PhaseConvTranspose",
    "ConvTransposeX2",
    "WinogradConv2d",
    "WinogradConv3d",
    "WinogradDeconv2d",
    "SoftmaxUpsampleHead",
    "ConvAct",
    "NarrowConv3d",
    "NARROW_CHANNELS",
    "FOLDED_ATTR",
]

# Set to True on a copy made by fold_batchnorm, so callers can tell it from a trainable model.
FOLDED_ATTR = "bn_folded"

_CONVS = (nn.Conv1d, nn.Conv2d, nn.Conv3d)
_DECONVS = (nn.ConvTranspose1d, nn.ConvTranspose2d, nn.ConvTranspose3d)
_BNS = (nn.BatchNorm1d, nn.BatchNorm2d, nn.BatchNorm3d)

# Exact classes (not subclasses, which may override forward) whose forward computes bn(conv(x)).
_PAIRS_BY_CLASS: Dict[Type[nn.Module], Tuple[Tuple[str, str], ...]] = {
    BasicConv: (("conv", "bn"),),
    ConvBnReLU: (("conv", "bn"),),
    DeconvBnAct: (("conv", "bn"),),
    BasicConv3d: (("conv", "bn"),),
    DeconvBnAct3d: (("conv", "bn"),),
    GhostBottleneck: (("conv_dw", "bn_dw"),),
    Ghost3DBottleneck: (("conv_dw", "bn_dw"),),
    GhostNetEncoder: (("conv_stem", "bn1"),),
}


def _foldable(conv: nn.Module, bn: nn.Module) -> bool:
    if not isinstance(conv, _CONVS + _DECONVS) or not isinstance(bn, _BNS):
        return False
    if bn.running_mean is None or bn.running_var is None:
        return False
    return bn.num_features == conv.out_channels


@torch.no_grad()
def _fold_into(conv: nn.Module, bn: nn.Module) -> None:
    """Fold eval-mode ``bn`` into ``conv`` in place (float64 arithmetic, stored in conv's dtype)."""
    w = conv.weight
    dtype = w.dtype
    w64 = w.detach().to(torch.float64)
    mean = bn.running_mean.to(torch.float64)
    var = bn.running_var.to(torch.float64)
    gamma = bn.weight.detach().to(torch.float64) if bn.weight is not None else torch.ones_like(mean)
    beta = bn.bias.detach().to(torch.float64) if bn.bias is not None else torch.zeros_like(mean)
    scale = gamma / torch.sqrt(var + bn.eps)
    bias = conv.bias.detach().to(torch.float64) if conv.bias is not None else torch.zeros_like(mean)
    spatial = (1,) * (w.dim() - 2)
    if isinstance(conv, _DECONVS):
        # ConvTranspose weight is (in, out / groups, *k): output channel g * (out / groups) + j of
        # group g comes from weight[g * (in / groups) : (g + 1) * (in / groups), j].
        g = conv.groups
        cin, cout_g = w.shape[0], w.shape[1]
        w64 = (w64.reshape(g, cin // g, cout_g, *w.shape[2:]) * scale.reshape(g, 1, cout_g, *spatial)).reshape(w.shape)
    else:
        w64 = w64 * scale.reshape(-1, 1, *spatial)
    new_bias = (bias - mean) * scale + beta
    conv.weight = nn.Parameter(w64.to(dtype), requires_grad=False)
    conv.bias = nn.Parameter(new_bias.to(dtype), requires_grad=False)


def _fold_module(module: nn.Module) -> int:
    """Fold every foldable pair directly inside ``module``; returns how many were folded."""
    n = 0
    if isinstance(module, nn.Sequential):
        names: List[str] = list(module._modules)
        for a, b in zip(names, names[1:]):
            conv, bn = module._modules[a], module._modules[b]
            if _foldable(conv, bn):
                _fold_into(conv, bn)
                module._modules[b] = nn.Identity()
                n += 1
    for conv_name, bn_name in _PAIRS_BY_CLASS.get(type(module), ()):
        conv, bn = getattr(module, conv_name, None), getattr(module, bn_name, None)
        if conv is not None and bn is not None and _foldable(conv, bn):
            _fold_into(conv, bn)
            setattr(module, bn_name, nn.Identity())
            n += 1
    return n


def count_batchnorm(model: nn.Module) -> int:
    """Number of BatchNorm layers left in ``model``."""
    return sum(isinstance(m, _BNS) for m in model.modules())


def fold_batchnorm(model: nn.Module) -> nn.Module:
    """A folded copy of ``model`` in eval mode: every conv + BN pair becomes one conv (see module doc).

    ``model`` must be in eval mode (``ValueError`` otherwise): a training-mode forward normalises
    with batch statistics, which no fixed weight can reproduce, so folding it would silently change
    what the caller asked for. ``model`` is not modified. The copy is for inference only.
    """
    if not isinstance(model, nn.Module):
        raise ValueError(f"model: expected an nn.Module, got {type(model).__name__}")
    if model.training:
        raise ValueError(
            "model: expected a model in eval mode (call model.eval() first); BatchNorm folding "
            "uses the running statistics, which a training-mode forward does not"
        )
    folded = copy.deepcopy(model)
    for m in list(folded.modules()):
        _fold_module(m)
    for p in folded.parameters():
        p.requires_grad_(False)
    setattr(folded, FOLDED_ATTR, True)
    return folded.eval()


# ---- exact rewrites of the Ghost bottlenecks -------------------------------------------------


def _ghost_parts(ghost: nn.Module) -> Tuple[nn.Module, nn.Module, int, int]:
    """(primary, cheap, init_chs, out_chs) of a GhostModule / Ghost3D."""
    primary, cheap = ghost.primary_conv, ghost.cheap_operation
    return primary, cheap, primary[0].out_channels, ghost.out_chs


def _depthwise_slice(conv: nn.Module, start: int, stop: int) -> nn.Module:
    """Channels ``start:stop`` of a depthwise conv as a conv of its own (same class and switches)."""
    new = copy.deepcopy(conv)
    n = stop - start
    new.in_channels = new.out_channels = new.groups = n
    new.weight = nn.Parameter(conv.weight.detach()[start:stop].clone(), requires_grad=False)
    if conv.bias is not None:
        new.bias = nn.Parameter(conv.bias.detach()[start:stop].clone(), requires_grad=False)
    return new


_ADD_INTO = None  # oneDNN's conv with an in-place "add" post-op, resolved on first use


def _conv_add_into(other: torch.Tensor, x: torch.Tensor, conv: nn.Module) -> torch.Tensor:
    """``other += conv(x)`` in one oneDNN call (``other`` may be a channel slice of a channels-last map)."""
    global _ADD_INTO
    if _ADD_INTO is None:
        _ADD_INTO = torch.ops.mkldnn._convolution_pointwise_.binary
    return _ADD_INTO(
        other,
        x,
        conv.weight,
        conv.bias,
        conv.padding,
        conv.stride,
        conv.dilation,
        conv.groups,
        "add",
        1.0,
        None,
        [],
        None,
    )


def _plain_conv(conv: nn.Module):
    """The conv of a ``Sequential(conv, Identity, Identity)`` (a folded, linear Ghost half), else None."""
    if not isinstance(conv, nn.Sequential) or len(conv) == 0:
        return None
    first = conv[0]
    if not isinstance(first, _CONVS) or first.padding_mode != "zeros" or isinstance(first.padding, str):
        return None
    if not all(isinstance(m, nn.Identity) for m in list(conv)[1:]):
        return None
    return first


class InferenceGhostBottleneck(nn.Module):
    """A folded GhostBottleneck / Ghost3DBottleneck, computed with fewer full-size copies.

    Same arithmetic as the original, in a different order of memory traffic:
    - with a stride-2 depthwise conv after ghost1, that conv is per channel, so
      ``dw(cat(x1, x2)) == cat(dw_a(x1), dw_b(x2))``: the concatenation happens at the strided
      (4x / 8x smaller) resolution instead of the full one;
    - ``shortcut_in_place``: when the shortcut is a conv (a fresh map of this call), ghost2's two
      halves are added into its channel slices in place, the cheap half as the depthwise conv's
      oneDNN "add" post-op, so ``cat(y1, y2)`` and ``y2`` are never written (exact up to the order
      of one float add per element); an identity shortcut keeps ``cat(y1, y2) + x`` (x is the
      caller's tensor);
    - ``fold_se``: squeeze-excitation's gate ``g`` scales ghost2's 1x1 primary conv weights per
      input channel instead of the map (``W (g * x) == (W g) x``), so the gated map is never
      written (float rounding differs: within 1e-5 of the original order in the tests).
    The rewrites other than the split depthwise conv run only in no-grad float32 oneDNN inference
    and fall back to the original order elsewhere. Built only from a BN-folded block
    (:func:`fold_batchnorm`); inference only.
    """

    def __init__(self, block: nn.Module, shortcut_in_place: bool = False, fold_se: bool = False):
        super().__init__()
        self.shortcut = block.shortcut
        self.se = block.se
        p1, c1, init1, out1 = _ghost_parts(block.ghost1)
        self.primary1, self.cheap1 = p1, c1
        self.mid_chs = out1
        self.split = init1
        if block.conv_dw is not None:
            if block.conv_dw.groups != out1 or not isinstance(block.bn_dw, nn.Identity):
                raise ValueError("block: expected a BN-folded bottleneck with a depthwise conv_dw")
            self.dw_a = _depthwise_slice(block.conv_dw, 0, init1)
            self.dw_b = _depthwise_slice(block.conv_dw, init1, out1)
        else:
            self.dw_a = self.dw_b = None
        p2, c2, init2, out2 = _ghost_parts(block.ghost2)
        self.primary2, self.cheap2 = p2, c2
        self.init2, self.out_chs = init2, out2
        # the in-place add needs a shortcut this call allocates (a conv, never the identity)
        onednn = torch.backends.mkldnn.is_available()
        self.shortcut_in_place = (
            bool(shortcut_in_place) and onednn and len(self.shortcut) > 0 and _plain_conv(c2) is not None
        )
        pw = _plain_conv(p2)
        pointwise = (
            pw is not None
            and pw.groups == 1
            and all(k == 1 for k in pw.kernel_size)
            and all(v == 1 for v in (*pw.stride, *pw.dilation))
            and all(v == 0 for v in pw.padding)
        )
        self.fold_se = bool(fold_se) and onednn and self.se is not None and pointwise
        # each Ghost module's (conv, activation, scalars) for ops.ghost_cheap_cat, set by
        # optimize_for_inference(ghost_cheap_cat=True) once the activations are fused
        self.cheap_cat1 = self.cheap_cat2 = None

    def _fast(self, x: torch.Tensor, weight: torch.Tensor) -> bool:
        return not torch.is_grad_enabled() and _onednn_ok(x, weight)

    def _gated_primary2(self, x: torch.Tensor) -> torch.Tensor:
        """primary2(se(x)) with the SE gate folded into the 1x1 conv's weights, one conv per sample."""
        se, conv = self.se, _plain_conv(self.primary2)
        dims = tuple(range(2, x.dim()))
        s = x.mean(dims, keepdim=True)
        gate = F.hardsigmoid(se.conv_expand(se.act1(se.conv_reduce(s))))  # (N, C, 1, ...)
        ones = (1,) * len(dims)
        fmt = torch.channels_last if len(dims) == 2 else torch.channels_last_3d
        outs = []
        narrow = isinstance(conv, NarrowConv3d) and _cpp_ready(x, conv.weight)
        for n in range(x.shape[0]):
            w = (conv.weight * gate[n].reshape(1, -1, *ones)).contiguous(memory_format=fmt)
            if narrow:
                outs.append(ops.narrow_conv3d(x[n : n + 1], w, conv.bias, (0, 0, 0)))
            else:
                outs.append(torch.mkldnn_convolution(x[n : n + 1], w, conv.bias, (0,) * len(dims), ones, ones, 1))
        return outs[0] if len(outs) == 1 else torch.cat(outs, 0)

    @staticmethod
    def _ghost_cat(spec, x1: torch.Tensor, cheap: nn.Module, out_chs: int) -> torch.Tensor:
        """``cat([x1, cheap(x1)], 1)[:, :out_chs]``: one ops.ghost_cheap_cat pass where ``spec`` routes it."""
        if spec is not None and _cpp_ready(x1, spec[0].weight):
            conv, attr, scalars = spec
            n2 = out_chs - x1.shape[1]
            if 1 <= n2 <= x1.shape[1]:
                bias = None if conv.bias is None else conv.bias[:n2]
                return ops.ghost_cheap_cat(x1, conv.weight[:n2], bias, attr, *scalars)
        x = torch.cat([x1, cheap(x1)], dim=1)
        return x if x.shape[1] == out_chs else x[:, :out_chs]

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        shortcut = self.shortcut(x)
        x1 = self.primary1(x)
        if self.dw_a is not None:
            x2 = self.cheap1(x1)
            x = torch.cat([self.dw_a(x1), self.dw_b(x2[:, : self.mid_chs - self.split])], dim=1)
        else:
            x = self._ghost_cat(self.cheap_cat1, x1, self.cheap1, self.mid_chs)
        if self.fold_se and self._fast(x, _plain_conv(self.primary2).weight):
            y1 = self._gated_primary2(x)
        else:
            if self.se is not None:
                x = self.se(x)
            y1 = self.primary2(x)
        n2 = self.out_chs - self.init2
        if (
            self.shortcut_in_place
            and self._fast(y1, _plain_conv(self.cheap2).weight)
            and shortcut.dtype == y1.dtype
            and shortcut.shape[1] == self.out_chs
            and shortcut.shape[0] == y1.shape[0]
            and shortcut.shape[2:] == y1.shape[2:]
            and _same_layout(shortcut, y1)
        ):
            cheap = _plain_conv(self.cheap2)
            if n2 == self.init2:
                _conv_add_into(shortcut[:, self.init2 :], y1, cheap)
            else:
                shortcut[:, self.init2 :].add_(self.cheap2(y1)[:, :n2])
            shortcut[:, : self.init2].add_(y1)
            return shortcut
        y = self._ghost_cat(self.cheap_cat2, y1, self.cheap2, self.out_chs)
        # y is this call's own fresh buffer: add in place (no third full-size map) unless autograd
        # needs it, or the sum must broadcast or promote
        if torch.is_grad_enabled() or y.shape != shortcut.shape or y.dtype != shortcut.dtype:
            return y + shortcut
        return y.add_(shortcut)


def _same_layout(a: torch.Tensor, b: torch.Tensor) -> bool:
    # the sum takes the shortcut's layout: keep it only where that is the layout the rest runs in
    fmt = torch.channels_last_3d if a.dim() == 5 else torch.channels_last
    return a.is_contiguous(memory_format=fmt) == b.is_contiguous(memory_format=fmt)


def _replace_by_type(model: nn.Module, types: tuple, build) -> int:
    """Replace every submodule whose exact type is in ``types`` by ``build(child)``; returns how many."""
    n = 0
    for parent in list(model.modules()):
        for name, child in list(parent._modules.items()):
            if type(child) in types:
                parent._modules[name] = build(child)
                n += 1
    return n


def _replace_bottlenecks(model: nn.Module, shortcut_in_place: bool = False, fold_se: bool = False) -> int:
    return _replace_by_type(
        model, (GhostBottleneck, Ghost3DBottleneck), lambda b: InferenceGhostBottleneck(b, shortcut_in_place, fold_se)
    )


class SoftmaxUpsampleHead(UpsampleHead):
    """An :class:`UpsampleHead` whose :meth:`upsample` is ``softmax_context_upsample``: the softmax over
    the 9 logits is taken per pixel inside each upsampling (the disparity's, and the confidence's when
    asked), so the full-resolution weights are never written, nor the copy that ``torch.softmax``
    makes of the NHWC deconv output. The softmax runs in float32 and its exponential is the C++
    kernel's: float rounding differs from ``torch.softmax``."""

    def __init__(self, head: UpsampleHead):
        nn.Module.__init__(self)  # the same children (and state-dict keys) as the head it replaces
        self.spx4, self.spx2, self.spx = head.spx4, head.spx2, head.spx

    def upsample(self, logits: torch.Tensor, maps, f=ops) -> List[torch.Tensor]:
        logits = _at_least_float32(logits)
        return [f.softmax_context_upsample(m, logits) for m in maps]


def _replace_heads(model: nn.Module) -> int:
    return _replace_by_type(model, (UpsampleHead,), SoftmaxUpsampleHead)


# ---- convolution routing ---------------------------------------------------------------------


def _onednn_ok(x: torch.Tensor, weight: torch.Tensor) -> bool:
    """Whether ``torch.mkldnn_convolution`` may run: the guards of ``blocks3d.Conv3d``."""
    return (
        x.device.type == "cpu"
        and x.dtype == torch.float32
        and weight.dtype == torch.float32
        and not torch.is_autocast_enabled("cpu")
        and not torch.compiler.is_compiling()
    )


class OneDNNConv2d(nn.Conv2d):
    """``nn.Conv2d`` that always takes oneDNN on CPU float32.

    With one thread, PyTorch's dispatch sends 1x1 convs of batch < 16 to ``aten::_slow_conv2d_forward``
    (gemm in NCHW plus a bias copy), 1.2-4x slower here than oneDNN on the encoder's, the
    descriptor's and CGF's 1x1 convs in channels_last; with more threads it already picks oneDNN.
    Small batch-1 inputs (N*C*H*W <= 20480) take the slow path too, whatever the kernel. The other
    convs of this network already run oneDNN at 544 x 960, so for them this is the same call.
    Same math; everything outside the guards takes the ordinary path.
    """

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if _onednn_ok(x, self.weight):
            return torch.mkldnn_convolution(
                x, self.weight, self.bias, self.padding, self.stride, self.dilation, self.groups
            )
        return super().forward(x)


def _as_class(conv: nn.Module, cls: type) -> nn.Module:
    """``conv`` as an instance of ``cls`` (a subclass of its conv class): the same geometry, the
    same parameter tensors (not copies), the same instance switches (``force_onednn``)."""
    new = cls(
        conv.in_channels,
        conv.out_channels,
        conv.kernel_size,
        conv.stride,
        conv.padding,
        conv.dilation,
        conv.groups,
        bias=conv.bias is not None,
        device="meta",
    )
    new.weight, new.bias = conv.weight, conv.bias
    if hasattr(conv, "force_onednn"):
        new.force_onednn = conv.force_onednn
    return new.train(conv.training)


def _deconv_taps(stride: int, kernel: int, padding: int) -> Tuple[int, int] | None:
    """(lo, hi) input offsets that one output phase of a 1D transposed conv reads, or None.

    Output ``o = s*m + a`` receives ``x[m + t] * w[a + p - s*t]`` for every tap ``t`` with
    ``0 <= a + p - s*t < k``. The rewrite needs exactly ``s`` outputs per input (k - 2p == s) and a
    symmetric window, so that a padded stride-1 conv of width ``hi - lo + 1`` covers every phase.
    """
    if kernel - 2 * padding != stride:
        return None
    lo = min(-((kernel - 1 - a - padding) // stride) for a in range(stride))
    hi = max((a + padding) // stride for a in range(stride))
    return (lo, hi) if lo == -hi else None


class PhaseConvTranspose(nn.Module):
    """A stride-s transposed conv as a stride-1 conv to ``out * s^d`` phase channels + pixel shuffle.

    Each output position ``s*m + a`` of a transposed conv with ``k - 2p == s`` is a fixed linear map
    of the inputs ``m - r .. m + r`` (see :func:`_deconv_taps`), so one ordinary conv of width
    ``2r + 1`` computes all ``s^d`` phases at once (taps a phase does not read get weight 0) and a
    pixel shuffle interleaves them. Exact up to float summation order. Worth it only where oneDNN's
    deconvolution is poor: with a single output channel (Ghost-CVA's last ``up1``, 16 -> 1 at 1/4:
    about 2x faster here); with 9 or more output channels the extra zero taps cost more than they save.
    :class:`ConvTransposeX2` takes ``up1`` instead where the extension is built (1.4-1.9x faster again).
    """

    def __init__(self, deconv: nn.Module):
        super().__init__()
        d = deconv.weight.dim() - 2
        s, k, p = deconv.stride[0], deconv.kernel_size[0], deconv.padding[0]
        taps = _deconv_taps(s, k, p)
        if (
            deconv.groups != 1
            or taps is None
            or any(v != 1 for v in deconv.dilation)
            or any(v != 0 for v in deconv.output_padding)
            or deconv.padding_mode != "zeros"
            or len({*deconv.stride}) != 1
            or len({*deconv.kernel_size}) != 1
            or len({*deconv.padding}) != 1
        ):
            raise ValueError(
                "deconv: expected a groups=1 transposed conv with equal stride, kernel and padding "
                "per axis, kernel - 2 * padding == stride, no dilation and no output_padding"
            )
        r = taps[1]
        w = deconv.weight.detach()  # (in, out, k, ..., k)
        cin, cout = w.shape[:2]
        width = 2 * r + 1
        phase_w = w.new_zeros((cout,) + (s,) * d + (cin,) + (width,) * d)
        for a in itertools.product(range(s), repeat=d):
            for t in itertools.product(range(width), repeat=d):
                ks = tuple(ai + p - s * (ti - r) for ai, ti in zip(a, t))
                if all(0 <= kk < k for kk in ks):
                    phase_w[(slice(None),) + a + (slice(None),) + t] = w[(slice(None), slice(None)) + ks].t()
        phase_w = phase_w.reshape(cout * s**d, cin, *(width,) * d)
        fmt = torch.channels_last if d == 2 else torch.channels_last_3d
        if deconv.weight.is_contiguous(memory_format=fmt):
            phase_w = phase_w.contiguous(memory_format=fmt)
        self.weight = nn.Parameter(phase_w, requires_grad=False)
        bias = deconv.bias.detach().repeat_interleave(s**d) if deconv.bias is not None else None
        self.bias = None if bias is None else nn.Parameter(bias, requires_grad=False)
        self.dims, self.stride, self.radius, self.out_channels = d, s, r, cout
        self.narrow = False  # set by optimize_for_inference(narrow_conv3d=True) where it pays

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        d, s, r = self.dims, self.stride, self.radius
        if self.narrow and _cpp_ready(x, self.weight):
            y = ops.narrow_conv3d(x, self.weight, self.bias, (r,) * d)
        elif _onednn_ok(x, self.weight):
            y = torch.mkldnn_convolution(x, self.weight, self.bias, (r,) * d, (1,) * d, (1,) * d, 1)
        else:
            y = (F.conv2d if d == 2 else F.conv3d)(x, self.weight, self.bias, 1, r)
        b, sizes = y.shape[0], y.shape[2:]
        # (b, out, s, .., s, *sizes) -> (b, out, sizes[0], s, sizes[1], s, ...)
        y = y.reshape(b, self.out_channels, *(s,) * d, *sizes)
        order = [0, 1] + [i for j in range(d) for i in (2 + d + j, 2 + j)]
        return y.permute(order).reshape(b, self.out_channels, *(n * s for n in sizes))


# ops.conv_transpose_x2 beats both oneDNN's deconvolution (3-6x) and the phase conv on
# ops.narrow_conv3d (1.4-1.9x in the pass) on the network's 16 -> 1 deconv at 1/4 resolution, and
# loses to oneDNN (0.5-0.9x) on deconvs to 9-112 channels (docs/SPEED.md), so only single-channel ones.
CONV_TRANSPOSE_X2_CHANNELS = 1


class ConvTransposeX2(nn.Module):
    """A 2x upsampling transposed conv (kernel 4, stride 2, padding 1) run by
    :func:`ops.conv_transpose_x2` in no-grad float32 inference; ``conv_transpose{2,3}d`` elsewhere.

    Holds the deconv's weight and bias itself (no child module for the other rewrites to replace).
    Worth it where oneDNN's deconvolution is poor: with a single output channel (Ghost-CVA's last
    ``up1``, 16 -> 1 at 1/4). With 9 or more output channels oneDNN wins or ties (docs/SPEED.md).
    """

    def __init__(self, deconv: nn.Module):
        super().__init__()
        if not _conv_transpose_x2_geometry(deconv):
            raise ValueError(
                "deconv: expected a groups=1 transposed conv with kernel 4, stride 2 and padding 1 per axis, "
                "no dilation and no output_padding"
            )
        self.weight = nn.Parameter(deconv.weight.detach(), requires_grad=False)
        self.bias = None if deconv.bias is None else nn.Parameter(deconv.bias.detach(), requires_grad=False)
        self.dims = deconv.weight.dim() - 2
        self.out_channels = deconv.out_channels

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if _cpp_ready(x, self.weight):
            return ops.conv_transpose_x2(x, self.weight, self.bias)
        return (F.conv_transpose2d if self.dims == 2 else F.conv_transpose3d)(x, self.weight, self.bias, 2, 1)


def _conv_transpose_x2_geometry(deconv: nn.Module) -> bool:
    """Whether ``deconv`` is a transposed conv that ops.conv_transpose_x2 computes."""
    if type(deconv) not in (nn.ConvTranspose2d, nn.ConvTranspose3d):
        return False
    d = deconv.weight.dim() - 2
    return (
        deconv.groups == 1
        and deconv.padding_mode == "zeros"
        and deconv.kernel_size == (4,) * d
        and deconv.stride == (2,) * d
        and deconv.padding == (1,) * d
        and deconv.output_padding == (0,) * d
        and deconv.dilation == (1,) * d
    )


def _replace_convs(model: nn.Module, onednn_2d: bool, phase_deconv: bool, conv_transpose_x2: bool) -> None:
    for parent in list(model.modules()):
        for name, child in list(parent._modules.items()):
            # Not the SE convs: on their 1x1 pooled maps the slow path's lower call overhead wins
            # (0.05 vs 0.2 ms each).
            if (
                onednn_2d
                and type(child) is nn.Conv2d
                and child.padding_mode == "zeros"
                and not isinstance(child.padding, str)
                and not isinstance(parent, SqueezeExcite)
            ):
                parent._modules[name] = _as_class(child, OneDNNConv2d)
            elif (
                conv_transpose_x2
                and ops.has_fused()  # without the extension the phase conv below is the faster fallback
                and _conv_transpose_x2_geometry(child)
                and child.out_channels == CONV_TRANSPOSE_X2_CHANNELS
            ):
                parent._modules[name] = ConvTransposeX2(child)
            elif phase_deconv and type(child) in (nn.ConvTranspose2d, nn.ConvTranspose3d) and child.out_channels == 1:
                try:
                    parent._modules[name] = PhaseConvTranspose(child)
                except ValueError:
                    pass  # a geometry the phase split does not cover: keep the deconvolution


# ---- narrow 3D convolutions in C++ ------------------------------------------------------------

# ops.narrow_conv3d beats oneDNN on this network's stride-1 3D convs to 8 output channels (1.06-2.0x
# at 1 and 2 threads on a Zen 4, docs/SPEED.md) and loses or ties at 16 and more, so only those.
NARROW_CHANNELS = 8


def _same_odd_padding(conv: nn.Module) -> bool:
    """Whether every axis of ``conv`` has an odd kernel and padding kernel // 2 (a stride-1 "same" size)."""
    return not isinstance(conv.padding, str) and all(
        k % 2 == 1 and p == k // 2 for k, p in zip(conv.kernel_size, conv.padding)
    )


def _narrow_geometry(conv: nn.Module) -> bool:
    """Whether ``conv`` is a conv3d that ops.narrow_conv3d computes and that wins there."""
    return (
        isinstance(conv, nn.Conv3d)
        and conv.groups == 1
        and conv.out_channels == NARROW_CHANNELS
        and conv.stride == (1, 1, 1)
        and conv.dilation == (1, 1, 1)
        and conv.padding_mode == "zeros"
        and _same_odd_padding(conv)
    )


def _cpp_ready(x: torch.Tensor, weight: torch.Tensor) -> bool:
    """Whether this call may take a C++ inference kernel (ops.narrow_conv3d, depthwise_conv, conv_transpose_x2):
    compiled extension, no-grad float32 CPU inference, an input of the weight's rank."""
    return ops.has_fused() and not torch.is_grad_enabled() and x.dim() == weight.dim() and _onednn_ok(x, weight)


class NarrowConv3d(Conv3d):
    """A stride-1 "same" conv3d to 8 channels run by :func:`ops.narrow_conv3d` in no-grad float32
    inference (the bias inside the kernel); the ordinary :class:`blocks3d.Conv3d` path elsewhere."""

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if _cpp_ready(x, self.weight):
            return ops.narrow_conv3d(x, self.weight, self.bias, self.padding)
        return super().forward(x)


def _route_narrow(model: nn.Module) -> int:
    """Send every eligible 3D conv (bare, inside a :class:`ConvAct`, or a 3D
    :class:`PhaseConvTranspose`'s phase conv) to ops.narrow_conv3d; returns how many."""
    n = 0
    for parent in list(model.modules()):
        if isinstance(parent, ConvAct):
            parent.narrow = _narrow_geometry(parent.conv)
            n += parent.narrow
            continue
        if isinstance(parent, PhaseConvTranspose):
            parent.narrow = parent.dims == 3 and parent.weight.shape[0] == NARROW_CHANNELS
            n += parent.narrow
            continue
        if isinstance(parent, SE3D):
            continue  # its convs run on 1x1x1 pooled maps, where no kernel choice matters
        for name, child in list(parent._modules.items()):
            if type(child) in (nn.Conv3d, Conv3d) and _narrow_geometry(child):
                parent._modules[name] = _as_class(child, NarrowConv3d)
                n += 1
    return n


# ---- depthwise convolutions in C++ -----------------------------------------------------------

# ops.depthwise_conv beats oneDNN on this network's 3D depthwise convs to 8 channels (stride 1 and 2:
# 1.2-1.7x in the pass) and on its strided 2D ones to 16-36 channels (0.9-1.4x, 1.2x overall), at 1
# and 2 threads on a Zen 4 (docs/SPEED.md); at stride 1 on 12-480 channels it takes 0.88-1.23x
# oneDNN's time (fifth round), so those stay there unless their Ghost module's cat comes with them
# (ghost_cheap_cat).
DEPTHWISE_CHANNELS_3D = 8
DEPTHWISE_STRIDED_2D_CHANNELS = 36


def _depthwise_kernel_ok(conv: nn.Module) -> bool:
    """Whether ``conv`` is a depthwise conv2d / conv3d that the C++ depthwise kernel computes (zero
    padding of at most kernel // 2, dilation 1, at most 64 kernel rows)."""
    if not isinstance(conv, (nn.Conv2d, nn.Conv3d)):
        return False
    if not (conv.groups == conv.in_channels == conv.out_channels):
        return False
    if conv.padding_mode != "zeros" or isinstance(conv.padding, str) or any(d != 1 for d in conv.dilation):
        return False
    return all(p <= k // 2 for k, p in zip(conv.kernel_size, conv.padding)) and math.prod(conv.kernel_size[:-1]) <= 64


def _depthwise_geometry(conv: nn.Module) -> bool:
    """Whether ``conv`` is a depthwise conv that ops.depthwise_conv computes and that wins there."""
    if not _depthwise_kernel_ok(conv) or conv.in_channels < 2:
        return False
    c = conv.in_channels
    if isinstance(conv, nn.Conv3d):
        return c == DEPTHWISE_CHANNELS_3D
    return conv.stride == (2, 2) and c <= DEPTHWISE_STRIDED_2D_CHANNELS


class DepthwiseConv3d(Conv3d):
    """A depthwise conv3d run by :func:`ops.depthwise_conv` in no-grad float32 inference (the bias
    inside the kernel); the ordinary :class:`blocks3d.Conv3d` path elsewhere."""

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if _cpp_ready(x, self.weight):
            return ops.depthwise_conv(x, self.weight, self.bias, self.stride, self.padding)
        return super().forward(x)


class DepthwiseConv2d(OneDNNConv2d):
    """A depthwise conv2d run by :func:`ops.depthwise_conv` in no-grad float32 inference; the
    :class:`OneDNNConv2d` path elsewhere."""

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if _cpp_ready(x, self.weight):
            return ops.depthwise_conv(x, self.weight, self.bias, self.stride, self.padding)
        return super().forward(x)


def _route_depthwise(model: nn.Module) -> int:
    """Send every eligible depthwise conv (bare, or inside a :class:`ConvAct`) to ops.depthwise_conv;
    returns how many. Bare 2D convs are routed where they are :class:`OneDNNConv2d` (``onednn_2d``)."""
    n = 0
    for parent in list(model.modules()):
        if isinstance(parent, ConvAct):
            parent.depthwise = not parent.transposed and _depthwise_geometry(parent.conv)
            n += parent.depthwise
            continue
        if isinstance(parent, (SE3D, SqueezeExcite)):
            continue  # their convs run on pooled maps, where no kernel choice matters
        for name, child in list(parent._modules.items()):
            if type(child) in (nn.Conv3d, Conv3d) and _depthwise_geometry(child):
                parent._modules[name] = _as_class(child, DepthwiseConv3d)
                n += 1
            elif type(child) is OneDNNConv2d and _depthwise_geometry(child):
                parent._modules[name] = _as_class(child, DepthwiseConv2d)
                n += 1
    return n


# ---- a Ghost module's cheap operation and concatenation in one pass ---------------------------

# ops.ghost_cheap_cat beats oneDNN's depthwise conv + torch.cat on the encoder's 2D Ghost modules
# (8-336 channels: 1.2-1.9x per module in isolation, the encoder's bottlenecks 1.05x, at 1 and 2
# threads on a Zen 4, with the same bits); on the hourglass's two 3D ones (16-32 channels) it is
# 1.1-1.2x in isolation, but no difference was resolved inside the pass, so only 2D (docs/SPEED.md,
# fifth round).
GHOST_CHEAP_CAT_DIMS = (2,)


def _cheap_cat_spec(cheap: nn.Module):
    """(conv, activation, scalars) of a Ghost module's cheap operation that ops.ghost_cheap_cat computes, or None."""
    if not isinstance(cheap, nn.Sequential) or len(cheap) == 0:
        return None
    if not all(isinstance(m, nn.Identity) for m in list(cheap)[1:]):
        return None
    first = cheap[0]
    conv, attr, scalars = (first.conv, first.attr, first.scalars) if isinstance(first, ConvAct) else (first, "none", [])
    if not _depthwise_kernel_ok(conv) or conv.weight.dim() - 2 not in GHOST_CHEAP_CAT_DIMS:
        return None
    if not _same_odd_padding(conv) or any(s != 1 for s in conv.stride):
        return None
    return conv, attr, list(scalars)


def _route_ghost_cheap_cat(model: nn.Module) -> int:
    """Send each eligible Ghost module's cheap operation + cat to ops.ghost_cheap_cat; returns how many."""
    n = 0
    for m in model.modules():
        if isinstance(m, InferenceGhostBottleneck):
            m.cheap_cat1 = None if m.dw_a is not None else _cheap_cat_spec(m.cheap1)
            m.cheap_cat2 = _cheap_cat_spec(m.cheap2)
            n += (m.cheap_cat1 is not None) + (m.cheap_cat2 is not None)
    return n


# ---- dense 3x3 convolutions by Winograd's F(4x4, 3x3) ------------------------------------------

# ops.winograd_conv2d beats oneDNN's direct conv on every dense 3x3 stride-1 conv2d of this network
# (32-224 channels, 1/2 to 1/16 resolution: 1.20-2.34x per conv at 1 and 2 threads on a Zen 4) and on
# the hourglass's 1x5x5 conv3ds of 16-48 channels as a 5x5 conv2d of each depth slice (1.06-1.44x;
# docs/SPEED.md, sixth round); its float32 results differ from the direct conv by a few 1e-6 of
# the output's magnitude. With fewer than 16 input channels (one AVX-512 vector) its input transform
# runs channel by channel and oneDNN wins (0.5-0.8x at 3-12 channels, 1.6x at 16).
WINOGRAD_MIN_CHANNELS = 16
# A 2x transposed conv (kernel 4, stride 2, padding 1) is a 3x3 conv to 4 x out phase channels +
# pixel shuffle (PhaseConvTranspose); on ops.winograd_conv2d that beats oneDNN's deconvolution
# with 9 and 24 output channels (1.21-1.37x at 1 thread, 1.12-1.21x at 2) and loses with 32 or
# more (0.19-0.85x), whose zero taps cost more than Winograd saves.
WINOGRAD_DECONV_MAX_CHANNELS = 24


def _winograd_deconv_geometry(deconv: nn.Module) -> bool:
    """Whether ``deconv`` is a 2x conv_transpose2d that the phase conv on ops.winograd_conv2d computes and wins on."""
    return (
        ops.has_fused()
        and isinstance(deconv, nn.ConvTranspose2d)
        and _conv_transpose_x2_geometry(deconv)
        and deconv.in_channels >= WINOGRAD_MIN_CHANNELS
        and deconv.out_channels <= WINOGRAD_DECONV_MAX_CHANNELS
    )


def _winograd_geometry(conv: nn.Module) -> bool:
    """Whether ``conv`` is a dense stride-1 conv that ops.winograd_conv2d computes and wins on: a 3x3
    conv2d with padding 1, or a 1x5x5 conv3d with padding (0, 2, 2) (a 5x5 conv2d of each depth slice)."""
    if isinstance(conv, nn.Conv3d):
        shape = conv.kernel_size == (1, 5, 5) and conv.padding == (0, 2, 2)
    else:
        shape = isinstance(conv, nn.Conv2d) and conv.kernel_size == (3, 3) and conv.padding == (1, 1)
    return (
        ops.has_fused()
        and shape
        and conv.groups == 1
        and all(v == 1 for v in conv.stride + conv.dilation)
        and conv.padding_mode == "zeros"
        and conv.in_channels >= WINOGRAD_MIN_CHANNELS
    )


def _winograd_depth_slices(x: torch.Tensor, weight: torch.Tensor, bias, attr: str, scalars) -> torch.Tensor:
    """A 1 x k x k conv3d as ops.winograd_conv2d over the N * D depth slices of ``x``: for a
    channels_last_3d volume the slices are a channels-last batch without a copy, and so is the result."""
    n, c, d, h, w = x.shape
    y = ops.winograd_conv2d(x.transpose(1, 2).reshape(n * d, c, h, w), weight[:, :, 0], bias, attr, *scalars)
    return y.reshape(n, d, y.shape[1], h, w).transpose(1, 2)


class WinogradConv2d(OneDNNConv2d):
    """A dense 3x3 conv2d run by :func:`ops.winograd_conv2d` in no-grad float32 inference (the bias
    inside the kernel); the :class:`OneDNNConv2d` path elsewhere."""

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if _cpp_ready(x, self.weight):
            return ops.winograd_conv2d(x, self.weight, self.bias)
        return super().forward(x)


def _phase_buffers(module: nn.Module, deconv: nn.Module) -> None:
    """PhaseConvTranspose's weights of ``deconv`` as non-persistent buffers of ``module`` (no state-dict
    keys; a snapshot of the inference copy's fixed weights)."""
    phase = PhaseConvTranspose(deconv)
    module.register_buffer("phase_weight", phase.weight.detach(), persistent=False)
    module.register_buffer("phase_bias", None if phase.bias is None else phase.bias.detach(), persistent=False)


def _winograd_phase_deconv(x: torch.Tensor, module: nn.Module, attr: str, scalars) -> torch.Tensor:
    # the phase channels are ordered (out, 2, 2), pixel_shuffle's order; act commutes with the shuffle
    return F.pixel_shuffle(ops.winograd_conv2d(x, module.phase_weight, module.phase_bias, attr, *scalars), 2)


class WinogradDeconv2d(nn.Module):
    """A 2x transposed conv2d (kernel 4, stride 2, padding 1) run as its 3x3 phase conv on
    :func:`ops.winograd_conv2d` + ``pixel_shuffle`` in no-grad float32 inference, and as the
    deconvolution itself elsewhere (``torch.compile``, float64, gradients). Keeps the deconv's
    weight and bias under their names; the phase weights are non-persistent buffers."""

    def __init__(self, deconv: nn.Module):
        super().__init__()
        if not _conv_transpose_x2_geometry(deconv) or deconv.weight.dim() != 4:
            raise ValueError("deconv: expected a 2D transposed conv with kernel 4, stride 2 and padding 1")
        self.weight, self.bias = deconv.weight, deconv.bias
        _phase_buffers(self, deconv)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if _cpp_ready(x, self.phase_weight):
            return _winograd_phase_deconv(x, self, "none", [])
        return F.conv_transpose2d(x, self.weight, self.bias, 2, 1)


class WinogradConv3d(Conv3d):
    """A 1x5x5 conv3d run by :func:`ops.winograd_conv2d` over its depth slices in no-grad float32
    inference (the bias inside the kernel); the ordinary :class:`blocks3d.Conv3d` path elsewhere."""

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if _cpp_ready(x, self.weight):
            return _winograd_depth_slices(x, self.weight, self.bias, "none", [])
        return super().forward(x)


def _route_winograd(model: nn.Module) -> int:
    """Send every eligible dense 3x3 conv2d and 1x5x5 conv3d (bare, or inside a :class:`ConvAct`) to
    ops.winograd_conv2d, and every eligible 2x conv_transpose2d as its phase conv; returns how many."""
    n = 0
    for parent in list(model.modules()):
        if isinstance(parent, ConvAct):
            if parent.transposed:
                parent.winograd = _winograd_deconv_geometry(parent.conv)
                if parent.winograd:
                    _phase_buffers(parent, parent.conv)
            else:
                parent.winograd = _winograd_geometry(parent.conv)
            n += parent.winograd
            continue
        if isinstance(parent, (SE3D, SqueezeExcite)):
            continue
        for name, child in list(parent._modules.items()):
            if type(child) is OneDNNConv2d and _winograd_geometry(child):
                parent._modules[name] = _as_class(child, WinogradConv2d)
                n += 1
            elif type(child) in (nn.Conv3d, Conv3d) and _winograd_geometry(child):
                parent._modules[name] = _as_class(child, WinogradConv3d)
                n += 1
            elif type(child) is nn.ConvTranspose2d and _winograd_deconv_geometry(child):
                parent._modules[name] = WinogradDeconv2d(child)
                n += 1
    return n


# ---- activations fused into the convolution ---------------------------------------------------


def _pointwise_op(transposed: bool):
    """oneDNN's conv + eltwise post-op of this torch build (what inductor's CPU fusion calls), or None."""
    if not torch.backends.mkldnn.is_available():
        return None
    name = "_convolution_transpose_pointwise" if transposed else "_convolution_pointwise"
    return getattr(getattr(torch.ops, "mkldnn", None), name, None)


def _activation_attr(act: nn.Module) -> Tuple[str, list] | None:
    if type(act) is nn.ReLU:
        return "relu", []
    if type(act) is nn.LeakyReLU:
        return "leaky_relu", [act.negative_slope]
    return None


class ConvAct(nn.Module):
    """``act(conv(x))`` as one oneDNN call: the activation runs as the convolution's post-op.

    Saves one pass over every activated map (a ReLU or LeakyReLU reads and writes the whole
    output again). The post-op is the same elementwise function on the same float32 values, so the
    result is bitwise the same as ``act(conv(x))`` (tested). Outside oneDNN's guards (float64,
    autocast, ``torch.compile``, no mkldnn) it computes ``act(conv(x))`` itself.
    """

    def __init__(self, conv: nn.Module, act: nn.Module):
        super().__init__()
        attr = _activation_attr(act)
        if (
            attr is None
            or not isinstance(conv, _CONVS + _DECONVS)
            or conv.padding_mode != "zeros"
            or isinstance(conv.padding, str)
        ):
            raise ValueError("conv, act: expected a zero-padded conv and a ReLU or LeakyReLU")
        self.conv, self.act = conv, act
        self.attr, self.scalars = attr
        self.transposed = isinstance(conv, _DECONVS)
        self._op = _pointwise_op(self.transposed)  # resolved once, not on every forward
        self.narrow = False  # set by optimize_for_inference(narrow_conv3d=True) where it pays
        self.depthwise = False  # set by optimize_for_inference(depthwise_conv=True) where it pays
        self.winograd = False  # set by optimize_for_inference(winograd=True) where it pays
        # a transposed conv's phase weights where winograd runs it (_phase_buffers)
        self.register_buffer("phase_weight", None, persistent=False)
        self.register_buffer("phase_bias", None, persistent=False)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        op = self._op
        c = self.conv
        if self.narrow and _cpp_ready(x, c.weight):
            return ops.narrow_conv3d(x, c.weight, c.bias, c.padding, self.attr, *self.scalars)
        if self.depthwise and _cpp_ready(x, c.weight):
            return ops.depthwise_conv(x, c.weight, c.bias, c.stride, c.padding, self.attr, *self.scalars)
        if self.winograd and _cpp_ready(x, c.weight):
            if self.transposed:
                return _winograd_phase_deconv(x, self, self.attr, self.scalars)
            if x.dim() == 5:
                return _winograd_depth_slices(x, c.weight, c.bias, self.attr, self.scalars)
            return ops.winograd_conv2d(x, c.weight, c.bias, self.attr, *self.scalars)
        if op is not None and _onednn_ok(x, c.weight) and not torch.is_grad_enabled():
            if self.transposed:
                return op(
                    x,
                    c.weight,
                    c.bias,
                    c.padding,
                    c.output_padding,
                    c.stride,
                    c.dilation,
                    c.groups,
                    self.attr,
                    self.scalars,
                    "",
                )
            return op(x, c.weight, c.bias, c.padding, c.stride, c.dilation, c.groups, self.attr, self.scalars, "")
        return self.act(c(x))


# (conv, bn, act) attribute triples whose forward is act(bn(conv(x))); bn is Identity once folded.
_ACT_TRIPLES: Dict[Type[nn.Module], Tuple[str, str, str]] = {
    BasicConv: ("conv", "bn", "act"),
    ConvBnReLU: ("conv", "bn", "act"),
    DeconvBnAct: ("conv", "bn", "act"),
    BasicConv3d: ("conv", "bn", "act"),
    DeconvBnAct3d: ("conv", "bn", "act"),
    GhostNetEncoder: ("conv_stem", "bn1", "act1"),
}


def _fuse_activations(model: nn.Module) -> int:
    """Replace each (conv, folded BN, ReLU/LeakyReLU) chain by :class:`ConvAct` + Identity."""
    n = 0
    for m in list(model.modules()):
        if isinstance(m, nn.Sequential):
            names: List[str] = list(m._modules)
            i = 0
            while i + 1 < len(names):
                conv = m._modules[names[i]]
                j = i + 1
                if isinstance(m._modules[names[j]], nn.Identity) and j + 1 < len(names):
                    j += 1
                act = m._modules[names[j]]
                if isinstance(conv, _CONVS + _DECONVS) and _activation_attr(act) is not None:
                    try:
                        m._modules[names[i]] = ConvAct(conv, act)
                    except ValueError:
                        i += 1
                        continue
                    m._modules[names[j]] = nn.Identity()
                    n += 1
                    i = j + 1
                else:
                    i += 1
        names3 = _ACT_TRIPLES.get(type(m))
        if names3 is not None:
            conv, bn, act = (getattr(m, a, None) for a in names3)
            if isinstance(bn, nn.Identity) and isinstance(conv, _CONVS + _DECONVS) and _activation_attr(act):
                try:
                    setattr(m, names3[0], ConvAct(conv, act))
                except ValueError:
                    continue
                setattr(m, names3[2], nn.Identity())
                n += 1
    return n


def optimize_for_inference(
    model: nn.Module,
    channels_last: bool = True,
    channels_last_3d: bool = True,
    rewrite_blocks: bool = True,
    onednn_2d: bool = True,
    phase_deconv: bool = True,
    fuse_activations: bool = True,
    shortcut_in_place: bool = True,
    fold_se: bool = True,
    narrow_conv3d: bool = True,
    depthwise_conv: bool = True,
    conv_transpose_x2: bool = True,
    softmax_upsample: bool = True,
    ghost_cheap_cat: bool = True,
    winograd: bool = True,
) -> nn.Module:
    """:func:`fold_batchnorm`, then exact layout and data-movement rewrites (all on the copy).

    channels_last: store 2D conv weights channels_last, so oneDNN runs every 2D conv (and the
        tensors between them) in NHWC, several times faster on CPU for the depthwise and stem
        convs of this network.
    channels_last_3d: store 3D conv weights channels_last_3d. oneDNN then writes every 3D conv
        output in that layout, so the hourglass stays in it after CGF's broadcast ``s + cost``
        (which returns NCDHW and left the whole upper half of the hourglass, 3x slower, in NCDHW).
    rewrite_blocks: replace each Ghost bottleneck by :class:`InferenceGhostBottleneck`.
    onednn_2d: replace each ``nn.Conv2d`` outside squeeze-excitation by :class:`OneDNNConv2d`
        (single-threaded dispatch sends the 1x1 convs to ``_slow_conv2d_forward``).
    phase_deconv: replace each single-output-channel transposed conv by :class:`PhaseConvTranspose`.
    fuse_activations: run each ReLU / LeakyReLU that follows a conv as that conv's oneDNN post-op
        (:class:`ConvAct`), in no-grad inference.
    shortcut_in_place: with ``rewrite_blocks``, add ghost2's halves into a conv shortcut's channel
        slices in place (no ``cat``; see :class:`InferenceGhostBottleneck`).
    fold_se: with ``rewrite_blocks``, fold each squeeze-excitation gate into the next 1x1 conv's
        weights (no gated map; float rounding differs, see the tests for the tolerance).
    narrow_conv3d: run the stride-1 3D convs to 8 channels (Ghost-CVE's two convs, the 1x1x1
        convs to 8 channels, the last upsampling's phase conv where ``conv_transpose_x2`` is off)
        with :func:`ops.narrow_conv3d` (:data:`NARROW_CHANNELS`); float rounding differs from
        oneDNN's summation order.
    depthwise_conv: run the depthwise convs where :func:`ops.depthwise_conv` beats oneDNN (3D
        ones to :data:`DEPTHWISE_CHANNELS_3D` channels, strided 2D ones to
        :data:`DEPTHWISE_STRIDED_2D_CHANNELS`) with it; float rounding differs from oneDNN's
        summation order.
    conv_transpose_x2: run the single-output-channel 2x transposed convs (Ghost-CVA's last
        upsampling) with :func:`ops.conv_transpose_x2` instead of ``phase_deconv``'s phase conv;
        float rounding differs.
    softmax_upsample: take the upsampling weights' softmax inside the upsampling
        (:class:`SoftmaxUpsampleHead`, :func:`ops.softmax_context_upsample`); float rounding differs.
    ghost_cheap_cat: with ``rewrite_blocks``, compute the 2D Ghost modules' cheap operation and
        concatenation as one :func:`ops.ghost_cheap_cat` pass (:data:`GHOST_CHEAP_CAT_DIMS`), so the
        cheap half is never a map of its own; the same summation order as oneDNN's depthwise conv
        (taps, then bias: the same bits on the Zen 4 of docs/SPEED.md), tested within 1e-3 px.
    winograd: run with :func:`ops.winograd_conv2d` the dense 3x3 conv2ds and 1x5x5 conv3ds (per depth
        slice) of at least :data:`WINOGRAD_MIN_CHANNELS` input channels and, as phase conv + pixel
        shuffle, the 2x deconvs to at most :data:`WINOGRAD_DECONV_MAX_CHANNELS`; float rounding differs.
    """
    folded = fold_batchnorm(model)
    if softmax_upsample:
        _replace_heads(folded)
    if rewrite_blocks:
        _replace_bottlenecks(folded, shortcut_in_place, fold_se)
    for m in folded.modules():
        if channels_last and isinstance(m, (nn.Conv2d, nn.ConvTranspose2d)):
            m.weight.data = m.weight.data.contiguous(memory_format=torch.channels_last)
        if channels_last_3d and isinstance(m, (nn.Conv3d, nn.ConvTranspose3d)):
            m.weight.data = m.weight.data.contiguous(memory_format=torch.channels_last_3d)
    # after the layout pass: the phase conv inherits the deconv weight's memory format
    _replace_convs(folded, onednn_2d, phase_deconv, conv_transpose_x2)
    if fuse_activations:
        _fuse_activations(folded)
    if narrow_conv3d:
        _route_narrow(folded)
    if depthwise_conv:
        _route_depthwise(folded)
    if ghost_cheap_cat and rewrite_blocks:
        _route_ghost_cheap_cat(folded)
    if winograd:
        _route_winograd(folded)
    return folded


# Inductor options per mode of compile_for_inference; "freezing" folds the weights into the graph
# as constants, which lets inductor prepack them for oneDNN and fuse the elementwise ops around
# the convolutions.
COMPILE_MODES: Dict[str, Dict[str, bool]] = {
    "default": {},
    "freezing": {"freezing": True},
    "max-autotune": {"freezing": True, "max_autotune": True},
    "cpp-wrapper": {"freezing": True, "cpp_wrapper": True},
}


def compile_for_inference(model: nn.Module, mode: str = "freezing", **optimize_kwargs) -> nn.Module:
    """``torch.compile`` (inductor, CPU) of :func:`optimize_for_inference`'s copy, for repeated same-size calls.

    mode: a key of ``COMPILE_MODES``. The first call at each input size compiles (minutes on a
    small CPU) and the compiled code is kept per size (dynamo's recompile limit applies), so
    it pays only for many calls at one size. Call the result under ``torch.inference_mode()`` or
    ``torch.no_grad()`` (freezing requires it). The fused C++ ops enter the graph as they are (they
    have fake kernels: no graph break); the oneDNN routing of the eager copy steps aside while
    compiling (``torch.compiler.is_compiling``), so inductor chooses its own conv kernels.
    ``optimize_kwargs`` go to :func:`optimize_for_inference`. Opt-in: on the 2-core AMD EPYC of
    docs/SPEED.md every mode ran slower than the eager copy.
    """
    if not isinstance(mode, str) or mode not in COMPILE_MODES:
        raise ValueError(f"mode: expected one of {sorted(COMPILE_MODES)}, got {mode!r}")
    fast = optimize_for_inference(model, **optimize_kwargs)
    return torch.compile(fast, dynamic=False, options=dict(COMPILE_MODES[mode]))

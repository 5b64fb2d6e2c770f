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
from typing import Dict, List, Tuple, Type

import torch
import torch.nn as nn

from ghoststereo.models.blocks2d import BasicConv, ConvBnReLU, DeconvBnAct
from ghoststereo.models.blocks3d import BasicConv3d, DeconvBnAct3d, Ghost3DBottleneck
from ghoststereo.models.ghostnet import GhostBottleneck, GhostNetEncoder

__all__ = ["fold_batchnorm", "count_batchnorm", "FOLDED_ATTR"]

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
        w64 = (w64.reshape(g, cin // g, cout_g, *w.shape[2:])
               * scale.reshape(g, 1, cout_g, *spatial)).reshape(w.shape)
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
        raise ValueError("model: expected a model in eval mode (call model.eval() first); BatchNorm folding "
                         "uses the running statistics, which a training-mode forward does not")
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


class InferenceGhostBottleneck(nn.Module):
    """A folded GhostBottleneck / Ghost3DBottleneck, computed with fewer full-size copies.

    Same arithmetic as the original, in a different order of memory traffic:
    - with a stride-2 depthwise conv after ghost1, that conv is per channel, so
      ``dw(cat(x1, x2)) == cat(dw_a(x1), dw_b(x2))``: the concatenation happens at the strided
      (4x / 8x smaller) resolution instead of the full one;
    (Writing ``cat(y1, y2) + shortcut`` as two adds into channel slices of one output was
    measured too: no faster than the copy + add on this CPU, so it is not done.)
    Built only from a BN-folded block (:func:`fold_batchnorm`); inference only.
    """

    def __init__(self, block: nn.Module):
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

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        shortcut = self.shortcut(x)
        x1 = self.primary1(x)
        x2 = self.cheap1(x1)
        if self.dw_a is not None:
            x = torch.cat([self.dw_a(x1), self.dw_b(x2[:, : self.mid_chs - self.split])], dim=1)
        else:
            x = torch.cat([x1, x2], dim=1)
            if x.shape[1] != self.mid_chs:
                x = x[:, : self.mid_chs]
        if self.se is not None:
            x = self.se(x)
        y1 = self.primary2(x)
        y2 = self.cheap2(y1)
        y = torch.cat([y1, y2], dim=1)
        return (y if y.shape[1] == self.out_chs else y[:, : self.out_chs]) + shortcut


def _replace_bottlenecks(model: nn.Module) -> int:
    n = 0
    for parent in list(model.modules()):
        for name, child in list(parent._modules.items()):
            if type(child) in (GhostBottleneck, Ghost3DBottleneck):
                parent._modules[name] = InferenceGhostBottleneck(child)
                n += 1
    return n


def optimize_for_inference(model: nn.Module, channels_last: bool = True, channels_last_3d: bool = True,
                           rewrite_blocks: bool = True) -> nn.Module:
    """:func:`fold_batchnorm`, then exact layout and data-movement rewrites (all on the copy).

    channels_last: store 2D conv weights channels_last, so oneDNN runs every 2D conv (and the
        tensors between them) in NHWC, several times faster on CPU for the depthwise and stem
        convs of this network.
    channels_last_3d: store 3D conv weights channels_last_3d. oneDNN then writes every 3D conv
        output in that layout, so the hourglass stays in it after CGF's broadcast ``s + cost``
        (which returns NCDHW and left the whole upper half of the hourglass, 3x slower, in NCDHW).
    rewrite_blocks: replace each Ghost bottleneck by :class:`InferenceGhostBottleneck`.
    """
    folded = fold_batchnorm(model)
    if rewrite_blocks:
        _replace_bottlenecks(folded)
    for m in folded.modules():
        if channels_last and isinstance(m, (nn.Conv2d, nn.ConvTranspose2d)):
            m.weight.data = m.weight.data.contiguous(memory_format=torch.channels_last)
        if channels_last_3d and isinstance(m, (nn.Conv3d, nn.ConvTranspose3d)):
            m.weight.data = m.weight.data.contiguous(memory_format=torch.channels_last_3d)
    return folded

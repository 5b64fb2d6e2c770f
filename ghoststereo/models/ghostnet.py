"""GhostNet-1.0x encoder (Han et al. 2020) with timm's ``ghostnet_100`` module names.

The module tree and parameter names follow timm's layout (``conv_stem``, ``bn1``,
``blocks.i.j.ghost1.primary_conv.0`` ...) so that an ImageNet state dict of timm's
``ghostnet_100`` loads from a local file with :meth:`GhostNetEncoder.load_backbone_weights`.
We keep only what a dense-prediction encoder needs: the 1x1 ``blocks.9`` conv, the head
and the classifier are dropped, and so is every stage after the last feature tap.
"""

from __future__ import annotations

import math
import os
from typing import Dict, List, Mapping, Sequence, Tuple

import torch
import torch.nn as nn
import torch.nn.functional as F

from ghoststereo.models.norm import BatchNorm2d

__all__ = [
    "GHOSTNET_100_CFGS",
    "FEATURE_TAPS",
    "make_divisible",
    "SqueezeExcite",
    "GhostModule",
    "GhostBottleneck",
    "GhostNetEncoder",
    "read_state_dict",
    "BackboneLoadReport",
]

# (kernel, expansion width, output width, SE ratio, stride) per bottleneck; one inner list per
# entry of ``blocks``. Width multiplier 1.0, identical to timm's ghostnet_100.
GHOSTNET_100_CFGS: Tuple[Tuple[Tuple[int, int, int, float, int], ...], ...] = (
    ((3, 16, 16, 0.0, 1),),
    ((3, 48, 24, 0.0, 2),),
    ((3, 72, 24, 0.0, 1),),
    ((5, 72, 40, 0.25, 2),),
    ((5, 120, 40, 0.25, 1),),
    ((3, 240, 80, 0.0, 2),),
    ((3, 200, 80, 0.0, 1), (3, 184, 80, 0.0, 1), (3, 184, 80, 0.0, 1), (3, 480, 112, 0.25, 1), (3, 672, 112, 0.25, 1)),
    ((5, 672, 160, 0.25, 2),),
    ((5, 960, 160, 0.0, 1), (5, 960, 160, 0.25, 1), (5, 960, 160, 0.0, 1), (5, 960, 160, 0.25, 1)),
)

# Which ``blocks`` entry feeds the x4, x8, x16 and x32 features.
# "stage_ends": the last block at each stride (24/40/112/160 channels), the way CGI-Stereo
# slices MobileNetV2. "timm": timm's own feature taps (24/40/80/160).
FEATURE_TAPS: Dict[str, Tuple[int, int, int, int]] = {
    "stage_ends": (2, 4, 6, 8),
    "timm": (1, 3, 5, 7),
}


def make_divisible(v: float, divisor: int = 8, min_value: int | None = None, round_limit: float = 0.9) -> int:
    """Round a channel count to a multiple of ``divisor`` without losing more than 10 %."""
    min_value = min_value or divisor
    new_v = max(min_value, int(v + divisor / 2) // divisor * divisor)
    if new_v < round_limit * v:
        new_v += divisor
    return new_v


class SqueezeExcite(nn.Module):
    """Channel gate: mean pool, 1x1 reduce, ReLU, 1x1 expand, hard-sigmoid."""

    def __init__(self, channels: int, rd_ratio: float = 0.25):
        super().__init__()
        rd = make_divisible(channels * rd_ratio, 4)
        self.conv_reduce = nn.Conv2d(channels, rd, 1, bias=True)
        self.act1 = nn.ReLU(inplace=True)
        self.conv_expand = nn.Conv2d(rd, channels, 1, bias=True)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        s = x.mean((2, 3), keepdim=True)
        s = self.conv_expand(self.act1(self.conv_reduce(s)))
        return x * F.hardsigmoid(s)


class GhostModule(nn.Module):
    """ceil(out/2) intrinsic maps by a 1x1 conv, as many "ghost" maps by a cheap depthwise 3x3 conv."""

    def __init__(self, in_chs: int, out_chs: int, relu: bool = True, dw_size: int = 3):
        super().__init__()
        self.out_chs = out_chs
        init_chs = math.ceil(out_chs / 2)
        self.primary_conv = nn.Sequential(
            nn.Conv2d(in_chs, init_chs, 1, bias=False),
            BatchNorm2d(init_chs),
            nn.ReLU(inplace=True) if relu else nn.Identity(),
        )
        self.cheap_operation = nn.Sequential(
            nn.Conv2d(init_chs, init_chs, dw_size, 1, dw_size // 2, groups=init_chs, bias=False),
            BatchNorm2d(init_chs),
            nn.ReLU(inplace=True) if relu else nn.Identity(),
        )

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x1 = self.primary_conv(x)
        x2 = self.cheap_operation(x1)
        out = torch.cat([x1, x2], dim=1)
        return out if out.shape[1] == self.out_chs else out[:, : self.out_chs]


class GhostBottleneck(nn.Module):
    """ghost1 (expand, ReLU) -> [depthwise stride-2] -> [SE] -> ghost2 (project, linear) + shortcut."""

    def __init__(
        self, in_chs: int, mid_chs: int, out_chs: int, dw_kernel_size: int = 3, stride: int = 1, se_ratio: float = 0.0
    ):
        super().__init__()
        self.stride = stride
        pad = (dw_kernel_size - 1) // 2
        self.ghost1 = GhostModule(in_chs, mid_chs, relu=True)
        if stride > 1:
            self.conv_dw = nn.Conv2d(mid_chs, mid_chs, dw_kernel_size, stride, pad, groups=mid_chs, bias=False)
            self.bn_dw = BatchNorm2d(mid_chs)
        else:
            self.conv_dw = None
            self.bn_dw = None
        self.se = SqueezeExcite(mid_chs, rd_ratio=se_ratio) if se_ratio > 0 else None
        self.ghost2 = GhostModule(mid_chs, out_chs, relu=False)
        if in_chs == out_chs and stride == 1:
            self.shortcut = nn.Sequential()
        else:
            self.shortcut = nn.Sequential(
                nn.Conv2d(in_chs, in_chs, dw_kernel_size, stride, pad, groups=in_chs, bias=False),
                BatchNorm2d(in_chs),
                nn.Conv2d(in_chs, out_chs, 1, bias=False),
                BatchNorm2d(out_chs),
            )

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        shortcut = self.shortcut(x)
        x = self.ghost1(x)
        if self.conv_dw is not None:
            x = self.bn_dw(self.conv_dw(x))
        if self.se is not None:
            x = self.se(x)
        return self.ghost2(x) + shortcut


class BackboneLoadReport(dict):
    """What :meth:`GhostNetEncoder.load_backbone_weights` did: ``loaded`` and ``ignored`` key lists."""


# timm keys that exist in an ImageNet ghostnet_100 checkpoint but have no place in the encoder.
_TIMM_HEAD_PREFIXES = ("blocks.9.", "conv_head.", "classifier.")


def read_state_dict(path: str | os.PathLike) -> Dict[str, torch.Tensor]:
    """Tensors from a ``.safetensors`` file or a torch file (loaded with ``weights_only=True``).

    A torch file may hold the state dict itself or wrap it under ``"state_dict"`` or ``"model"``.
    """
    path = os.fspath(path)
    if not os.path.isfile(path):
        raise ValueError(f"path: expected an existing weights file, got {path!r}")
    if path.endswith(".safetensors"):
        from safetensors.torch import load_file

        return dict(load_file(path, device="cpu"))
    obj = torch.load(path, map_location="cpu", weights_only=True)
    if isinstance(obj, Mapping):
        for key in ("state_dict", "model"):
            if key in obj and isinstance(obj[key], Mapping):
                obj = obj[key]
                break
    if not isinstance(obj, Mapping) or not all(isinstance(v, torch.Tensor) for v in obj.values()):
        raise ValueError(f"path: expected a state dict (str -> Tensor) in {path!r}, got {type(obj).__name__}")
    return dict(obj)


class GhostNetEncoder(nn.Module):
    """Shared-weight feature encoder: (B,3,H,W) -> [x4, x8, x16, x32].

    ``taps`` names the ``blocks`` entries whose outputs are returned (see ``FEATURE_TAPS``);
    blocks after the last tap are not built.
    """

    def __init__(
        self,
        taps: Sequence[int] = FEATURE_TAPS["stage_ends"],
        cfgs: Sequence[Sequence[Tuple[int, int, int, float, int]]] = GHOSTNET_100_CFGS,
    ):
        super().__init__()
        taps = tuple(int(t) for t in taps)
        if len(taps) != 4 or list(taps) != sorted(taps) or taps[-1] >= len(cfgs) or taps[0] < 0:
            raise ValueError(f"taps: expected 4 increasing block indices below {len(cfgs)}, got {taps}")
        self.taps = taps
        stem_chs = make_divisible(16, 4)
        self.conv_stem = nn.Conv2d(3, stem_chs, 3, 2, 1, bias=False)
        self.bn1 = BatchNorm2d(stem_chs)
        self.act1 = nn.ReLU(inplace=True)
        prev = stem_chs
        stages: List[nn.Module] = []
        widths: List[int] = []
        for cfg in cfgs[: taps[-1] + 1]:
            layers = []
            for k, exp, c, se_ratio, s in cfg:
                out = make_divisible(c, 4)
                layers.append(GhostBottleneck(prev, make_divisible(exp, 4), out, k, s, se_ratio))
                prev = out
            stages.append(nn.Sequential(*layers))
            widths.append(prev)
        self.blocks = nn.Sequential(*stages)
        self.out_channels: Tuple[int, ...] = tuple(widths[t] for t in taps)

    def forward(self, x: torch.Tensor) -> List[torch.Tensor]:
        x = self.act1(self.bn1(self.conv_stem(x)))
        feats = []
        for i, stage in enumerate(self.blocks):
            x = stage(x)
            if i in self.taps:
                feats.append(x)
        return feats

    def load_backbone_weights(self, path: str | os.PathLike) -> BackboneLoadReport:
        """Load timm ``ghostnet_100`` ImageNet weights from a local file (never downloads).

        Keys the encoder has no use for (``blocks.9``, ``conv_head``, ``classifier`` and the
        stages after the last tap) are ignored and listed in the report; any other difference,
        missing keys, unexpected keys or a shape mismatch, raises ``ValueError`` naming them.
        """
        state = read_state_dict(path)
        own = self.state_dict()
        unused = tuple(f"blocks.{i}." for i in range(len(self.blocks), 10)) + _TIMM_HEAD_PREFIXES
        ignored = sorted(k for k in state if k not in own and k.startswith(unused))
        missing = sorted(k for k in own if k not in state)
        unexpected = sorted(k for k in state if k not in own and k not in ignored)
        bad_shape = sorted(
            f"{k}: file {tuple(state[k].shape)} vs model {tuple(own[k].shape)}"
            for k in own
            if k in state and state[k].shape != own[k].shape
        )
        if missing or unexpected or bad_shape:
            lines = [f"path: {os.fspath(path)!r} is not a ghostnet_100 state dict matching this encoder"]
            for title, keys in (
                ("missing keys", missing),
                ("unexpected keys", unexpected),
                ("shape mismatches", bad_shape),
            ):
                if keys:
                    shown = ", ".join(keys[:20]) + (f", ... ({len(keys) - 20} more)" if len(keys) > 20 else "")
                    lines.append(f"  {len(keys)} {title}: {shown}")
            raise ValueError("\n".join(lines))
        self.load_state_dict({k: state[k] for k in own}, strict=True)
        return BackboneLoadReport(loaded=sorted(own), ignored=ignored)

"""Ghost-Stereo (Jiang, Bian, Guo): GhostNet U-features, Ghost-CVE, Ghost-CVA, top-k regression,
learned 3x3 context upsampling. Layer by layer as in ARCHITECTURE.md; every place where the paper
is silent is a field of :class:`GhostStereoConfig`.

Data flow (B = batch, D = max_disp / 4 bins, h x w = H/4 x W/4):

    encoder (shared) -> U-decoder      f4 f8 f16 f32
    stem (bypass)                      stem2 @1/2, stem4 @1/4
    fused = cat(f4, stem4)             @1/4
    V = gwc_volume(desc(fusedL), desc(fusedR), D, G, normalize=True)   (B,G,D,h,w)
    Ghost-CVE (or a plain 3x3x3 volume stem) -> Ghost-CVA (or a plain hourglass) -> cost (B,D,h,w)
    disp4 = topk_regression(cost, k); disp = 4 * context_upsample(disp4, softmax(head(fusedL, stem2L)))
"""

from __future__ import annotations

import copy
import dataclasses
import math
import warnings
from dataclasses import dataclass
from typing import Any, Dict, List, Sequence, Tuple

import numpy as np
import torch
import torch.nn as nn

from ghoststereo import ops, reference
from ghoststereo.data.transforms import image_to_tensor, normalize, pad_to_multiple, unpad
from ghoststereo.models.blocks2d import BasicConv, ConvBnReLU, UpBlock
from ghoststereo.models.blocks3d import CGF, BasicConv3d, DeconvBnAct3d, Ghost3DBottleneck, set_force_onednn
from ghoststereo.models.ghostnet import FEATURE_TAPS, BackboneLoadReport, GhostNetEncoder

__all__ = [
    "GhostStereoConfig",
    "GhostStereo",
    "prepare_pair",
    "UDecoder",
    "BypassStem",
    "Descriptor",
    "GhostCVE",
    "VolumeStem",
    "GhostCVA",
    "PlainHourglass",
    "UpsampleHead",
    "VARIANTS",
]

# Paper Table 1. "cve": Ghost-CVE on, "cva": Ghost-CVA on.
VARIANTS: Dict[str, Dict[str, bool]] = {
    "baseline": dict(cve=False, cva=False),
    "cve": dict(cve=True, cva=False),
    "cva": dict(cve=False, cva=True),
    "full": dict(cve=True, cva=True),
}

# Input sizes must be multiples of this: the encoder reaches 1/32.
SIZE_MULTIPLE = 32


@dataclass
class GhostStereoConfig:
    """Every choice of the reconstruction. JSON-able through :meth:`to_dict` / :meth:`from_dict`.

    max_disp: disparity range in full-resolution pixels; D = max_disp / 4 bins at 1/4. Must be
        a multiple of 32 because the 3D hourglass halves D three times (no silent rounding).
    groups: group-wise correlation groups G (must divide the correlated channel count).
    k: top-k of the regression.
    variant: "baseline" (plain GwcNet-style hourglass, no CVE product, no CGF), "cve", "cva", "full".
    use_fused_ops: call ``ghoststereo.ops`` (fused C++ when built) for the cost volume, the
        regression and the upsampling; False calls ``ghoststereo.reference``.
    feature_taps: "stage_ends" (24/40/112/160 ch, default) or "timm" (24/40/80/160 ch).
    correlate: "descriptor" (48-ch desc(conv(fused)), default) or "fused" (the 96-ch maps).
    cve_order: "conv_first" (CGI-Stereo: conv3d(V) * F2D, default) or "product_first"
        (eq. 2 literally: conv3d(V * F2D)).
    cva_channels: hourglass widths at 1/8, 1/16, 1/32.
    cva_down_expansion / cva_up_expansion: Ghost3D-Bottleneck mid width = expansion x input width,
        on the stride-2 way down and on the stride-1 aggregation way up.
    se3d: SE3D in every Ghost3D-Bottleneck.
    ghost3d_dw_size: kernel of the Ghost3D cheap (depthwise) operation and bottleneck depthwise convs.
    conv3d_onednn: route 3D convs through oneDNN on CPU float32 (see blocks3d.Conv3d).
    channels_last_3d: run the 3D part (cost volume to cost) in the channels_last_3d memory
        format; oneDNN's depthwise and 1x1x1 convs on 8-16 channel volumes are several times
        faster in that layout on CPU. Same math.
    """

    variant: str = "full"
    max_disp: int = 192
    groups: int = 8
    k: int = 2
    use_fused_ops: bool = True
    feature_taps: str = "stage_ends"
    correlate: str = "descriptor"
    cve_order: str = "conv_first"
    cva_channels: Tuple[int, int, int] = (16, 32, 48)
    cva_down_expansion: float = 2.0
    cva_up_expansion: float = 1.0
    se3d: bool = True
    ghost3d_dw_size: int = 3
    conv3d_onednn: bool = True
    channels_last_3d: bool = True

    def __post_init__(self) -> None:
        if not isinstance(self.cva_channels, (list, tuple)):
            raise ValueError(f"cva_channels: expected 3 positive integers, got {self.cva_channels!r}")
        self.cva_channels = tuple(self.cva_channels)
        for name in (
            "variant",
            "feature_taps",
            "correlate",
            "cve_order",
        ):  # before the `in` tests: a list is unhashable
            if not isinstance(getattr(self, name), str):
                raise ValueError(f"{name}: expected a string, got {getattr(self, name)!r}")
        if self.variant not in VARIANTS:
            raise ValueError(f"variant: expected one of {sorted(VARIANTS)}, got {self.variant!r}")
        for name in ("max_disp", "groups", "k", "ghost3d_dw_size"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or v < 1:
                raise ValueError(f"{name}: expected an integer >= 1, got {v!r}")
        if self.max_disp % SIZE_MULTIPLE != 0:
            raise ValueError(
                f"max_disp: expected a multiple of {SIZE_MULTIPLE} (D = max_disp/4 bins is halved three "
                f"times by the 3D hourglass), got {self.max_disp}; e.g. {max(32, self.max_disp // 32 * 32)}"
            )
        if self.k > self.max_disp // 4:
            raise ValueError(f"k: expected at most D = max_disp/4 = {self.max_disp // 4}, got {self.k}")
        if self.feature_taps not in FEATURE_TAPS:
            raise ValueError(f"feature_taps: expected one of {sorted(FEATURE_TAPS)}, got {self.feature_taps!r}")
        if self.correlate not in ("descriptor", "fused"):
            raise ValueError(f"correlate: expected 'descriptor' or 'fused', got {self.correlate!r}")
        if self.cve_order not in ("conv_first", "product_first"):
            raise ValueError(f"cve_order: expected 'conv_first' or 'product_first', got {self.cve_order!r}")
        if len(self.cva_channels) != 3 or not all(
            isinstance(c, int) and not isinstance(c, bool) and c >= 1 for c in self.cva_channels
        ):
            raise ValueError(f"cva_channels: expected 3 positive integers, got {self.cva_channels!r}")
        for name in ("cva_down_expansion", "cva_up_expansion"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) or v <= 0:
                raise ValueError(f"{name}: expected a positive finite number, got {v!r}")
        if self.ghost3d_dw_size % 2 != 1:
            raise ValueError(f"ghost3d_dw_size: expected an odd kernel size, got {self.ghost3d_dw_size}")
        for name in ("use_fused_ops", "se3d", "conv3d_onednn", "channels_last_3d"):
            if not isinstance(getattr(self, name), bool):
                raise ValueError(f"{name}: expected a bool, got {getattr(self, name)!r}")
        corr_chs = 48 if self.correlate == "descriptor" else 96
        if corr_chs % self.groups != 0:
            raise ValueError(f"groups: expected a divisor of the {corr_chs} correlated channels, got {self.groups}")

    @property
    def num_bins(self) -> int:
        return self.max_disp // 4

    def to_dict(self) -> Dict[str, Any]:
        d = dataclasses.asdict(self)
        d["cva_channels"] = list(self.cva_channels)
        return d

    @classmethod
    def from_dict(cls, d: Dict[str, Any]) -> GhostStereoConfig:
        if not isinstance(d, dict):
            raise ValueError(f"d: expected a dict of config fields, got {type(d).__name__}")
        known = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(d) - known)
        if unknown:
            raise ValueError(f"d: unknown GhostStereoConfig keys {unknown}; known keys are {sorted(known)}")
        return cls(**d)


class UDecoder(nn.Module):
    """CGI-Stereo's FeatUp on GhostNet widths: three up-blocks from 1/32 to 1/4, then a 3x3 conv."""

    def __init__(self, enc_chs: Sequence[int]):
        super().__init__()
        c4, c8, c16, c32 = enc_chs
        self.up32_16 = UpBlock(c32, c16)
        self.up16_8 = UpBlock(2 * c16, c8)
        self.up8_4 = UpBlock(2 * c8, c4)
        self.conv4 = BasicConv(2 * c4, 2 * c4, 3)
        self.out_channels = (2 * c4, 2 * c8, 2 * c16, c32)

    def forward(self, feats: List[torch.Tensor]) -> List[torch.Tensor]:
        x4, x8, x16, x32 = feats
        f16 = self.up32_16(x32, x16)
        f8 = self.up16_8(f16, x8)
        f4 = self.conv4(self.up8_4(f8, x4))
        return [f4, f8, f16, x32]


class BypassStem(nn.Module):
    """The paper's "two sets of two convolutions" on the image: stem2 (32 ch @1/2), stem4 (48 ch @1/4)."""

    def __init__(self, chs2: int = 32, chs4: int = 48):
        super().__init__()
        self.stem2 = nn.Sequential(BasicConv(3, chs2, 3, 2), ConvBnReLU(chs2))
        self.stem4 = nn.Sequential(BasicConv(chs2, chs4, 3, 2), ConvBnReLU(chs4))
        self.out_channels = (chs2, chs4)

    def forward(self, x: torch.Tensor) -> Tuple[torch.Tensor, torch.Tensor]:
        s2 = self.stem2(x)
        return s2, self.stem4(s2)


class Descriptor(nn.Module):
    """Matching descriptor: BasicConv 3x3 then a 1x1 conv with bias (paper eq. 1's features)."""

    def __init__(self, in_chs: int = 96, out_chs: int = 48):
        super().__init__()
        self.conv = BasicConv(in_chs, out_chs, 3)
        self.desc = nn.Conv2d(out_chs, out_chs, 1, bias=True)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.desc(self.conv(x))


class VolumeStem(nn.Module):
    """Without Ghost-CVE: one 3x3x3 BasicConv3d on the correlation volume (GwcNet-style pre-filter)."""

    def __init__(self, groups: int):
        super().__init__()
        self.corr_stem = BasicConv3d(groups, groups, 3)

    def forward(self, volume: torch.Tensor, fused_left: torch.Tensor) -> torch.Tensor:
        return self.corr_stem(volume)


class GhostCVE(nn.Module):
    """Ghost-CVE (eq. 2): agg_1x5x5( conv3d_3x3x3(V) * F2D(fusedL) ), F2D broadcast along D.

    ``order="product_first"`` reads eq. 2 literally: agg_1x5x5( conv3d_3x3x3(V * F2D) ).
    """

    def __init__(self, groups: int, fused_chs: int, order: str = "conv_first"):
        super().__init__()
        self.order = order
        self.corr_stem = BasicConv3d(groups, groups, 3)
        self.semantic = nn.Sequential(BasicConv(fused_chs, 32, 3), nn.Conv2d(32, groups, 1, bias=False))
        self.agg = BasicConv3d(groups, groups, (1, 5, 5), 1, (0, 2, 2))

    def forward(self, volume: torch.Tensor, fused_left: torch.Tensor) -> torch.Tensor:
        f2d = self.semantic(fused_left).unsqueeze(2)
        if self.order == "conv_first":
            v = self.corr_stem(volume)
            # without autograd, into the conv's own fresh output: no second full-size volume
            v = v * f2d if torch.is_grad_enabled() else v.mul_(f2d)
        else:
            v = self.corr_stem(volume * f2d)
        return self.agg(v)


class GhostCVA(nn.Module):
    """Ghost-CVA: an hourglass of Ghost3D-Bottlenecks with CGF at 1/32, 1/16 and 1/8 -> (B,1,D,h,w)."""

    def __init__(
        self,
        in_chs: int,
        image_chs: Sequence[int],
        channels: Sequence[int] = (16, 32, 48),
        down_expansion: float = 2.0,
        up_expansion: float = 1.0,
        se: bool = True,
        dw_size: int = 3,
    ):
        super().__init__()
        c1, c2, c3 = channels
        i8, i16, i32 = image_chs

        def g3b(cin, cout, stride, expansion):
            return Ghost3DBottleneck(cin, max(1, int(round(cin * expansion))), cout, stride, se, dw_size)

        self.down1 = g3b(in_chs, c1, 2, down_expansion)
        self.down2 = g3b(c1, c2, 2, down_expansion)
        self.down3 = g3b(c2, c3, 2, down_expansion)
        self.cgf32 = CGF(c3, i32)
        self.up3 = DeconvBnAct3d(c3, c2)
        self.agg0 = g3b(2 * c2, c2, 1, up_expansion)
        self.cgf16 = CGF(c2, i16)
        self.up2 = DeconvBnAct3d(c2, c1)
        self.agg1 = g3b(2 * c1, c1, 1, up_expansion)
        self.cgf8 = CGF(c1, i8)
        self.up1 = DeconvBnAct3d(c1, 1, last=True)

    def forward(self, volume: torch.Tensor, feats: List[torch.Tensor]) -> torch.Tensor:
        _, f8, f16, f32 = feats
        d1 = self.down1(volume)
        d2 = self.down2(d1)
        d3 = self.cgf32(self.down3(d2), f32)
        x = self.cgf16(self.agg0(torch.cat([self.up3(d3), d2], 1)), f16)
        x = self.cgf8(self.agg1(torch.cat([self.up2(x), d1], 1)), f8)
        return self.up1(x)


class PlainHourglass(nn.Module):
    """Baseline aggregation: CGI-Stereo's 3D hourglass of plain BasicConv3d, without CGF (GwcNet-style)."""

    def __init__(self, in_chs: int, channels: Sequence[int] = (16, 32, 48)):
        super().__init__()
        c1, c2, c3 = channels
        self.down1 = nn.Sequential(BasicConv3d(in_chs, c1, 3, 2), BasicConv3d(c1, c1, 3))
        self.down2 = nn.Sequential(BasicConv3d(c1, c2, 3, 2), BasicConv3d(c2, c2, 3))
        self.down3 = nn.Sequential(BasicConv3d(c2, c3, 3, 2), BasicConv3d(c3, c3, 3))
        self.up3 = DeconvBnAct3d(c3, c2)
        self.agg0 = nn.Sequential(BasicConv3d(2 * c2, c2, 1), BasicConv3d(c2, c2, 3), BasicConv3d(c2, c2, 3))
        self.up2 = DeconvBnAct3d(c2, c1)
        self.agg1 = nn.Sequential(BasicConv3d(2 * c1, c1, 1), BasicConv3d(c1, c1, 3), BasicConv3d(c1, c1, 3))
        self.up1 = DeconvBnAct3d(c1, 1, last=True)

    def forward(self, volume: torch.Tensor, feats: List[torch.Tensor]) -> torch.Tensor:
        d1 = self.down1(volume)
        d2 = self.down2(d1)
        d3 = self.down3(d2)
        x = self.agg0(torch.cat([self.up3(d3), d2], 1))
        x = self.agg1(torch.cat([self.up2(x), d1], 1))
        return self.up1(x)


class UpsampleHead(nn.Module):
    """Per-pixel 3x3 upsampling logits at full resolution, spx(spx2(spx4(fusedL), stem2L)); the weights
    are their softmax over the 9, which :meth:`upsample` applies."""

    def __init__(self, fused_chs: int = 96, stem2_chs: int = 32, chs: int = 32):
        super().__init__()
        self.spx4 = nn.Sequential(BasicConv(fused_chs, chs, 3), ConvBnReLU(chs))
        self.spx2 = UpBlock(chs, chs, skip_chs=stem2_chs)
        self.spx = nn.ConvTranspose2d(chs + stem2_chs, 9, 4, 2, 1, bias=True)

    def forward(self, fused_left: torch.Tensor, stem2_left: torch.Tensor) -> torch.Tensor:
        x = self.spx2(self.spx4(fused_left), stem2_left)
        return self.spx(x)

    def upsample(self, logits: torch.Tensor, maps: Sequence[torch.Tensor], f=ops) -> List[torch.Tensor]:
        """``context_upsample(m, softmax(logits))`` for each (B, 1, h, w) map m, with the op module ``f``
        (ops or reference): one softmax, in the logits' dtype as trained (an inference copy may fuse
        it into each upsampling instead)."""
        weights = _at_least_float32(torch.softmax(logits, dim=1))
        return [f.context_upsample(m, weights) for m in maps]


def _same_device(requested: torch.device, actual: torch.device) -> bool:
    """Whether ``requested`` names ``actual``: a bare ``cuda`` means "the current CUDA device", which
    torch keeps apart from ``cuda:0`` (``torch.device('cuda') != torch.device('cuda:0')``), so the
    index is compared only when the caller gave one."""
    if requested.type != actual.type:
        return False
    # CPU tensors carry no index; "cpu:0" still names the one CPU device.
    return requested.index is None or requested.index == (0 if actual.index is None else actual.index)


def _at_least_float32(t: torch.Tensor) -> torch.Tensor:
    """A 16-bit float tensor (bf16 autocast's output) widened to float32, others as they are: the
    regression and the upsampling in bfloat16 would quantise the disparity (0.25 px steps near 50 px)."""
    return t.float() if t.dtype in (torch.bfloat16, torch.float16) else t


def prepare_pair(left_img, right_img, max_disp: int, stacklevel: int = 2):
    """(pair (2, 3, H', W') normalised and padded to a multiple of 32, pads) of one image pair as
    ``GhostStereo.infer`` takes it; warns when ``max_disp`` exceeds the width (``stacklevel`` as for
    ``warnings.warn``, counted from here)."""
    left = image_to_tensor(left_img)
    right = image_to_tensor(right_img)
    if left.shape != right.shape:
        raise ValueError(
            f"right_img: expected the same size as left_img {tuple(left.shape[1:])}, got {tuple(right.shape[1:])}"
        )
    width = left.shape[-1]
    if max_disp > width:
        warnings.warn(
            f"the search range (0-{max_disp} px) exceeds the image width ({width} px): "
            f"disparities of {width} px or more cannot be matched in this pair, so treat them as unknown",
            UserWarning,
            stacklevel=stacklevel,
        )
    return pad_to_multiple(normalize(torch.stack([left, right])), SIZE_MULTIPLE)


class GhostStereo(nn.Module):
    """Ghost-Stereo. ``forward(left, right)`` on ImageNet-normalised (B,3,H,W), H and W multiples of 32.

    eval: (B,H,W) disparity in pixels. train: (full (B,H,W), quarter (B,H/4,W/4)), both in
    full-resolution pixels (x4), and with ``return_cost=True`` the (B,D/4,H/4,W/4) cost as well.
    ``infer`` handles any image size.
    """

    def __init__(self, config: GhostStereoConfig | None = None):
        super().__init__()
        config = GhostStereoConfig() if config is None else config
        if not isinstance(config, GhostStereoConfig):
            raise ValueError(f"config: expected a GhostStereoConfig, got {type(config).__name__}")
        # a private copy: set_conv3d_onednn updates it, and configs may be shared between models
        self.config = dataclasses.replace(config)
        parts = VARIANTS[config.variant]
        self.encoder = GhostNetEncoder(FEATURE_TAPS[config.feature_taps])
        self.decoder = UDecoder(self.encoder.out_channels)
        self.stem = BypassStem()
        f4_chs, f8_chs, f16_chs, f32_chs = self.decoder.out_channels
        fused_chs = f4_chs + self.stem.out_channels[1]
        if config.correlate == "descriptor":
            self.descriptor = Descriptor(fused_chs, 48)
        else:
            self.descriptor = nn.Identity()
        if parts["cve"]:
            self.cve = GhostCVE(config.groups, fused_chs, config.cve_order)
        else:
            self.cve = VolumeStem(config.groups)
        if parts["cva"]:
            self.cva = GhostCVA(
                config.groups,
                (f8_chs, f16_chs, f32_chs),
                config.cva_channels,
                config.cva_down_expansion,
                config.cva_up_expansion,
                config.se3d,
                config.ghost3d_dw_size,
            )
        else:
            self.cva = PlainHourglass(config.groups, config.cva_channels)
        self.head = UpsampleHead(fused_chs, self.stem.out_channels[0])
        self._init_weights()
        self.set_conv3d_onednn(config.conv3d_onednn)

    def _init_weights(self) -> None:
        for m in self.modules():
            if isinstance(m, (nn.Conv2d, nn.Conv3d, nn.ConvTranspose2d, nn.ConvTranspose3d)):
                nn.init.kaiming_normal_(m.weight, mode="fan_out", nonlinearity="relu")
                if m.bias is not None:
                    nn.init.zeros_(m.bias)
            elif isinstance(m, (nn.BatchNorm2d, nn.BatchNorm3d)):
                nn.init.ones_(m.weight)
                nn.init.zeros_(m.bias)

    def set_conv3d_onednn(self, enabled: bool) -> None:
        """Switch the oneDNN route for 3D convs (also recorded in ``config``)."""
        self.config.conv3d_onednn = bool(enabled)
        set_force_onednn(self, enabled)

    def with_max_disp(self, max_disp: int) -> GhostStereo:
        """An independent copy of this network that searches disparities 0 .. ``max_disp`` px only.

        No parameter depends on the number of disparity bins, so a network trained at 192 runs
        at a narrower range with the same weights; the cost volume and everything 3D after it
        shrink in proportion. The output is not identical (SE3D averages over the range, and
        the zero padding at its top moves), and disparities beyond the range cannot be found:
        use it only when the scene's are known to be smaller. The accuracy cost measured on
        synthetic scenes is in docs/BENCHMARKS.md. ``max_disp`` must be a multiple of 32 and at most the
        current range (a range the network never searched is refused, not guessed).
        """
        if isinstance(max_disp, bool) or not isinstance(max_disp, int):
            raise ValueError(f"max_disp: expected an integer, got {max_disp!r}")
        if max_disp > self.config.max_disp:
            raise ValueError(
                f"max_disp: expected at most this network's range {self.config.max_disp} "
                f"(it can be narrowed, not widened), got {max_disp}"
            )
        config = dataclasses.replace(self.config, max_disp=max_disp)  # validates: multiple of 32, k <= D
        new = copy.deepcopy(self)
        new.config = config
        return new

    def load_backbone_weights(self, path) -> BackboneLoadReport:
        """Load timm ``ghostnet_100`` ImageNet weights into the encoder from a local file."""
        return self.encoder.load_backbone_weights(path)

    @property
    def _ops(self):
        return ops if self.config.use_fused_ops else reference

    def _check_inputs(self, left: torch.Tensor, right: torch.Tensor) -> None:
        for name, t in (("left", left), ("right", right)):
            if not isinstance(t, torch.Tensor) or t.dim() != 4 or t.shape[1] != 3 or not t.is_floating_point():
                shape = tuple(t.shape) if isinstance(t, torch.Tensor) else type(t).__name__
                raise ValueError(f"{name}: expected a float (B, 3, H, W) tensor, got {shape}")
        if left.shape != right.shape:
            raise ValueError(f"right: expected the same shape as left {tuple(left.shape)}, got {tuple(right.shape)}")
        if right.dtype != left.dtype or right.device != left.device:
            raise ValueError(
                f"right: expected left's dtype and device ({left.dtype}, {left.device}), "
                f"got {right.dtype}, {right.device}"
            )
        param = next(self.parameters(), None)
        if param is not None and left.device != param.device:
            raise ValueError(f"left: expected a tensor on the model's device {param.device}, got {left.device}")
        h, w = left.shape[-2:]
        if h < SIZE_MULTIPLE or w < SIZE_MULTIPLE or h % SIZE_MULTIPLE or w % SIZE_MULTIPLE:
            raise ValueError(
                f"left: expected H and W positive multiples of {SIZE_MULTIPLE}, got {h} x {w}; use infer() or "
                "ghoststereo.data.transforms.pad_to_multiple"
            )

    def forward(
        self, left: torch.Tensor, right: torch.Tensor, return_cost: bool = False, return_confidence: bool = False
    ):
        """Eval mode: the (B, H, W) disparity, and with ``return_confidence`` also a (B, H, W) confidence
        in [0, 1]: the softmax mass of the bins the regression used, upsampled with the disparity's own
        weights (a weight on a tap outside the map, which pulls the disparity towards 0, adds nothing to
        the confidence). Training mode: (full, quarter), both in full-resolution pixels, and with ``return_cost``
        also the (B, D/4, H/4, W/4) aggregated cost that the regression reads (for a loss on its
        distribution, ``losses.cost_distribution_loss``)."""
        if return_confidence and self.training:
            raise ValueError("return_confidence: eval mode only (call model.eval() first)")
        self._check_inputs(left, right)
        b = left.shape[0]
        both = torch.cat([left, right], 0)
        feats = self.decoder(self.encoder(both))
        stem2, stem4 = self.stem(both)
        fused = torch.cat([feats[0], stem4], 1)
        match = self.descriptor(fused)
        f = self._ops
        # NHWC features (an optimize_for_inference copy) give a channels_last_3d volume directly
        volume = f.gwc_volume(match[:b], match[b:], self.config.num_bins, self.config.groups, normalize=True)
        if self.config.channels_last_3d:
            volume = volume.contiguous(memory_format=torch.channels_last_3d)
        else:  # honoured even when NHWC features gave a channels_last_3d volume
            volume = volume.contiguous()
        fused_left = fused[:b]
        left_feats = [x[:b] for x in feats]
        volume = self.cve(volume, fused_left)
        cost = self.cva(volume, left_feats).squeeze(1).contiguous()
        disp4 = f.topk_regression(_at_least_float32(cost), self.config.k)
        logits = self.head(fused_left, stem2[:b])
        if return_confidence:
            # the regression's own bins: its top k of the cost, which softmax over all bins weighs
            top = torch.softmax(_at_least_float32(cost), 1).topk(self.config.k, dim=1).values.sum(1, keepdim=True)
            full, confidence = self.head.upsample(logits, (disp4, top), f)
            return full.squeeze(1) * 4, confidence.squeeze(1).clamp(0, 1)
        full = self.head.upsample(logits, (disp4,), f)[0].squeeze(1) * 4
        if self.training:
            if return_cost:
                return full, disp4.squeeze(1) * 4, cost
            return full, disp4.squeeze(1) * 4
        return full

    @torch.no_grad()
    def infer(self, left_img, right_img, device: torch.device | str | None = None, return_confidence: bool = False):
        """Disparity (H x W float32 numpy, pixels, left-referenced) for one pair of any size, and with
        ``return_confidence`` a (disparity, confidence) pair, confidence H x W float32 in [0, 1]
        (see ``forward``).

        Accepts uint8 HxWx3 / HxW arrays or tensors, or float (3,H,W) tensors in [0, 1]. Pads to a
        multiple of 32 (top and right, replicate), normalises, runs in eval mode without grad on
        ``device`` (default: where the parameters are), crops back. Restores the training flag.
        """
        param_device = next(self.parameters()).device
        device = param_device if device is None else torch.device(device)
        if not _same_device(device, param_device):
            raise ValueError(f"device: expected the model's device {param_device} (move the model first), got {device}")
        # stacklevel 4: past prepare_pair and torch.no_grad's wrapper, to the caller
        pair, pads = prepare_pair(left_img, right_img, self.config.max_disp, stacklevel=4)
        pair = pair.to(param_device)
        was_training = self.training
        self.eval()
        try:
            out = self(pair[0:1], pair[1:2], return_confidence=return_confidence)
        finally:
            self.train(was_training)
        as_numpy = lambda t: unpad(t, pads)[0].float().cpu().numpy().astype(np.float32, copy=False)
        return (as_numpy(out[0]), as_numpy(out[1])) if return_confidence else as_numpy(out)

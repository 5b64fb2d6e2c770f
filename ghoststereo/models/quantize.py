"""Post-training static int8 quantisation of an inference copy's convolutions (oneDNN kernels).

:func:`quantize_int8` takes a trained :class:`~ghoststereo.models.GhostStereo` (or its
:func:`~ghoststereo.models.inference.optimize_for_inference` copy) and a few calibration pairs, and
returns a *new* module in which the chosen convolutions run as oneDNN u8 x s8 convolutions
(``torch.ops.onednn.qconv_pointwise``):

- weights: int8, symmetric, one scale per output channel (max |w| / 127), BN already folded in;
- activations: uint8, one static (scale, zero point) per conv input, from the minimum and maximum
  that conv saw on the calibration pairs (the range always contains 0);
- each quantised conv reads a float32 tensor, quantises it (:func:`ghoststereo.ops.quantize_u8`, one
  pass), and writes float32 (oneDNN applies the output scales and the bias), so everything between
  convs (the Ghost modules' concatenations, SE, CGF's gating, the cost volume, regression,
  upsampling) stays float32, unchanged.

Which convs are quantised is a set of *kinds* (:data:`KINDS`), chosen by measurement
(docs/INT8.md): by default the dense convs with a spatial kernel, 3D (``corr_stem`` 3x3x3, the
1x5x5 convs of Ghost-CVE and CGF) and 2D (the 3x3 convs except those reading the image, and the
3x3 phase convs of the two 2x deconvs that the float copy runs on Winograd), which int8 runs
1.4-3x faster than float32 on a Zen 4 CPU; not the 1x1(x1) and depthwise convs, which are
memory-bound and get slower with a quantisation pass in front. Integer accumulation is exact, so
the result has the same bits for any thread count. Inference only (no autograd), float32 on CPU.
"""

from __future__ import annotations

import copy
from typing import Iterable, List, Sequence, Tuple

import torch
import torch.nn as nn

from ghoststereo import ops
from ghoststereo.data.synthetic import SyntheticStereo
from ghoststereo.data.transforms import image_to_tensor, normalize
from ghoststereo.models.ghostnet import SqueezeExcite
from ghoststereo.models.inference import FOLDED_ATTR, ConvAct, WinogradDeconv2d, optimize_for_inference

__all__ = [
    "KINDS",
    "DEFAULT_KINDS",
    "Int8Conv",
    "calibration_pairs",
    "int8_available",
    "quantize_int8",
    "count_int8",
]

# dense3d: groups 1, kernel volume > 1 (corr_stem, Ghost-CVE's and CGF's 1x5x5 convs);
# pointwise3d: 1x1x1 convs outside SE; depthwise3d: depthwise 3D convs;
# dense2d: groups-1 2D convs with a spatial kernel, except those reading the image;
# pointwise2d: 1x1 2D convs outside SE; depthwise2d: depthwise 2D convs;
# phase2d: the 3x3 phase convs of the 2x deconvs that the float copy runs on Winograd (the head's
# 64 -> 9 and the decoder's 80 -> 24), pixel-shuffled back.
KINDS = ("dense3d", "pointwise3d", "depthwise3d", "dense2d", "pointwise2d", "depthwise2d", "phase2d")
DEFAULT_KINDS = ("dense3d", "dense2d", "phase2d")

# Calibration scenes use their own seed, disjoint from the evaluation seeds in experiments/int8/.
CALIBRATION_SEED = 2401


def int8_available() -> bool:
    """Whether this torch build has oneDNN's quantised convolution (the kernels this module calls)."""
    onednn = getattr(torch.ops, "onednn", None)
    return (
        torch.backends.mkldnn.is_available() and hasattr(onednn, "qconv_pointwise") and hasattr(onednn, "qconv_prepack")
    )


def _require_int8() -> None:
    if not int8_available():
        raise RuntimeError(
            "int8 inference needs a PyTorch CPU build with oneDNN quantised convolutions "
            "(torch.ops.onednn.qconv_pointwise and torch.backends.mkldnn), which this one lacks"
        )


def calibration_pairs(
    n: int = 8, seed: int = CALIBRATION_SEED, size: Tuple[int, int] = (256, 512), max_disp: float = 192
) -> List[Tuple[torch.Tensor, torch.Tensor]]:
    """``n`` synthetic scenes as ImageNet-normalised (1, 3, H, W) float32 (left, right) pairs.

    H and W must be multiples of 32 (what ``GhostStereo.forward`` takes); scene ``i`` is a pure
    function of ``(seed, i)``.
    """
    if isinstance(n, bool) or not isinstance(n, int) or n < 1:
        raise ValueError(f"n: expected an integer >= 1, got {n!r}")
    if len(size) != 2 or any(isinstance(v, bool) or not isinstance(v, int) or v < 32 or v % 32 for v in size):
        raise ValueError(f"size: expected (H, W), both positive multiples of 32, got {size!r}")
    data = SyntheticStereo(n, size=tuple(size), max_disp=min(max_disp, size[1] - 1), seed=seed)
    pairs = []
    for i in range(n):
        s = data[i]
        both = normalize(torch.stack([image_to_tensor(s["left"]), image_to_tensor(s["right"])]))
        pairs.append((both[0:1].contiguous(), both[1:2].contiguous()))
    return pairs


def _phase_conv(module: nn.Module) -> nn.Module | None:
    """The 3x3 phase conv that a 2x transposed conv2d routed to Winograd runs (a ConvAct or a
    WinogradDeconv2d with phase buffers) as a plain Conv2d, else None."""
    w, b = getattr(module, "phase_weight", None), getattr(module, "phase_bias", None)
    if w is None or w.dim() != 4:
        return None
    conv = nn.Conv2d(w.shape[1], w.shape[0], tuple(w.shape[2:]), padding=w.shape[2] // 2, bias=b is not None)
    with torch.no_grad():
        conv.weight.copy_(w)
        if b is not None:
            conv.bias.copy_(b)
    conv.phase = True  # its output is pixel-shuffled back into the deconv's (_kind: "phase2d")
    return conv


def _conv_of(module: nn.Module):
    """(conv, attr, scalars) of a ConvAct, a plain conv or a Winograd-routed 2x deconv, else None."""
    if isinstance(module, ConvAct):
        if module.transposed:
            conv = _phase_conv(module) if module.winograd else None
            return None if conv is None else (conv, module.attr, list(module.scalars))
        return module.conv, module.attr, list(module.scalars)
    if isinstance(module, WinogradDeconv2d):
        conv = _phase_conv(module)
        return None if conv is None else (conv, "none", [])
    if isinstance(module, (nn.Conv2d, nn.Conv3d)):
        return module, "none", []
    return None


def _kind(conv: nn.Module) -> str | None:
    if getattr(conv, "phase", False):
        return "phase2d"
    if not isinstance(conv, (nn.Conv2d, nn.Conv3d)) or isinstance(conv, (nn.ConvTranspose2d, nn.ConvTranspose3d)):
        return None
    if conv.padding_mode != "zeros" or isinstance(conv.padding, str) or any(d != 1 for d in conv.dilation):
        return None
    dims = "3d" if isinstance(conv, nn.Conv3d) else "2d"
    if conv.groups == conv.in_channels == conv.out_channels and conv.groups > 1:
        return "depthwise" + dims
    if conv.groups != 1:
        return None
    if all(k == 1 for k in conv.kernel_size):
        return "pointwise" + dims
    if dims == "2d" and conv.in_channels <= 3:
        return None  # the convs reading the image: its 8-bit grid gains nothing from a u8 input
    return "dense" + dims


class _Observer(nn.Module):
    """Runs ``inner`` unchanged; records its input's minimum, maximum and an evenly strided sample."""

    SAMPLE = 1 << 18  # values kept per call: enough for the 1e-4 quantiles the range search tries

    def __init__(self, inner: nn.Module):
        super().__init__()
        self.inner = inner
        self.lo, self.hi, self.calls = 0.0, 0.0, 0
        self.samples: List[torch.Tensor] = []

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        flat = x.detach().reshape(-1)
        lo, hi = torch.aminmax(flat)
        self.lo, self.hi = min(self.lo, float(lo)), max(self.hi, float(hi))
        step = max(1, flat.numel() // self.SAMPLE)
        self.samples.append(flat[::step].clone())
        self.calls += 1
        return self.inner(x)


def _act_scale(lo: float, hi: float) -> Tuple[float, int]:
    """uint8 (scale, zero point) covering [min(lo, 0), max(hi, 0)]."""
    lo, hi = min(lo, 0.0), max(hi, 0.0)
    if hi - lo < 1e-12:
        return 1.0, 0
    scale = (hi - lo) / 255.0
    zp = int(round(-lo / scale))
    return scale, max(0, min(255, zp))


# Candidate clipping ranges of the range search: quantile pairs (the first is min/max itself).
_QUANTILES = (0.0, 1e-5, 1e-4, 1e-3)


def _searched_scale(obs: _Observer) -> Tuple[float, int]:
    """The (scale, zero point) among min/max and a few quantile clips with the least squared error on the sample."""
    sample = torch.cat(obs.samples).to(torch.float64)
    clips = [q for q in _QUANTILES if q > 0.0]
    # one sort for every clip: all quantiles in one call
    levels = torch.tensor(clips + [1 - q for q in clips], dtype=torch.float64)
    values = torch.quantile(sample[: 1 << 24], levels).tolist()
    bounds = {0.0: (obs.lo, obs.hi), **{q: (values[i], values[i + len(clips)]) for i, q in enumerate(clips)}}
    best, best_err = _act_scale(obs.lo, obs.hi), None
    for q in _QUANTILES:
        scale, zp = _act_scale(*bounds[q])
        deq = (torch.round(sample / scale) + zp).clamp_(0, 255).sub_(zp).mul_(scale)
        err = float(((deq - sample) ** 2).sum())
        if best_err is None or err < best_err:
            best, best_err = (scale, zp), err
    return best


class Int8Conv(nn.Module):
    """A float32 -> float32 conv (+ ReLU / LeakyReLU) computed by oneDNN in u8 x s8 with static scales.

    Input quantisation (ops.quantize_u8): ``q = clamp(round_half_even(fma(x, 1 / x_scale, x_zp)), 0,
    255)``; the int32 sums are rescaled per output channel to float32 and the bias added inside
    oneDNN, then the activation (if any) runs in place on that float32 output.
    """

    def __init__(self, conv: nn.Module, attr: str, scalars: Sequence[float], x_scale: float, x_zp: int):
        super().__init__()
        _require_int8()
        w = conv.weight.detach().to(torch.float32)
        dims = w.dim() - 2
        w_scale = (w.abs().amax(tuple(range(1, w.dim()))) / 127.0).clamp_min(1e-12).to(torch.float64)
        shape = (-1,) + (1,) * (w.dim() - 1)
        wq = torch.round(w / w_scale.to(torch.float32).reshape(shape)).clamp_(-127, 127).to(torch.int8)
        fmt = torch.channels_last if dims == 2 else torch.channels_last_3d
        wq = wq.contiguous(memory_format=fmt)
        self.dims, self.kind = dims, _kind(conv)
        self.stride, self.padding = list(conv.stride), list(conv.padding)
        self.dilation, self.groups = list(conv.dilation), conv.groups
        self.in_channels, self.out_channels = conv.in_channels, conv.out_channels
        self.kernel_size = tuple(conv.kernel_size)
        self.x_scale, self.x_zp = float(x_scale), int(x_zp)
        self.attr, self.scalars = attr, list(scalars)
        # oneDNN's int8 conv takes ReLU as a post-op in 2D only (not LeakyReLU, nothing in 3D)
        self._post_op = "relu" if attr == "relu" and dims == 2 else "none"
        self.register_buffer("w_int8", wq)
        self.register_buffer("w_scale", w_scale)
        self.register_buffer("w_zp", torch.zeros(w.shape[0], dtype=torch.long))
        bias = conv.bias.detach().to(torch.float32).clone() if conv.bias is not None else None
        self.register_buffer("bias", bias)
        self._packed = self._pack()

    def _pack(self) -> torch.Tensor:
        return torch.ops.onednn.qconv_prepack(
            self.w_int8,
            self.w_scale,
            self.x_scale,
            self.x_zp,
            self.stride,
            self.padding,
            self.dilation,
            self.groups,
            None,
        )

    def __getstate__(self):
        # oneDNN's packed weight is opaque (no storage to copy or pickle): rebuilt from w_int8
        state = self.__dict__.copy()
        state.pop("_packed", None)
        return state

    def __setstate__(self, state):
        super().__setstate__(state)
        self._packed = self._pack()

    def _apply(self, fn, *args, **kwargs):
        out = super()._apply(fn, *args, **kwargs)
        self._packed = self._pack()
        return out

    def extra_repr(self) -> str:
        return (
            f"{self.in_channels}, {self.out_channels}, kernel_size={self.kernel_size}, stride={tuple(self.stride)}, "
            f"groups={self.groups}, kind={self.kind}, x_scale={self.x_scale:.4g}, x_zp={self.x_zp}, act={self.attr}"
        )

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if x.dtype != torch.float32 or x.device.type != "cpu" or x.dim() != self.dims + 2:
            raise ValueError(
                f"x: expected a float32 CPU tensor with {self.dims + 2} dims for an int8 conv, "
                f"got {x.dtype} on {x.device} with {x.dim()} dims"
            )
        if torch.is_grad_enabled() and x.requires_grad:
            raise ValueError("x: an int8 conv is inference-only (run it under torch.no_grad())")
        fmt = torch.channels_last if self.dims == 2 else torch.channels_last_3d
        # oneDNN takes the plain uint8 values: quantize_per_tensor(...).int_repr() in one pass
        xq = ops.quantize_u8(x.contiguous(memory_format=fmt), self.x_scale, self.x_zp)
        y = torch.ops.onednn.qconv_pointwise(
            xq,
            self.x_scale,
            self.x_zp,
            self._packed,
            self.w_scale,
            self.w_zp,
            self.bias,
            self.stride,
            self.padding,
            self.dilation,
            self.groups,
            1.0,
            0,
            torch.float32,
            self._post_op,
            [],
            "",
        )
        if self.attr == "relu" and self._post_op == "none":
            y = y.relu_()
        elif self.attr == "leaky_relu":
            y = torch.nn.functional.leaky_relu_(y, self.scalars[0])
        # a phase conv's channels are ordered (out, 2, 2), pixel_shuffle's; the activation commutes with it
        return torch.nn.functional.pixel_shuffle(y, 2) if self.kind == "phase2d" else y


def _targets(model: nn.Module, kinds: Iterable[str], keep_float: Iterable[str]):
    """(parent, child name, qualified name, (conv, attr, scalars)) of every conv to quantise."""
    kinds, keep = set(kinds), tuple(keep_float)
    out = []
    for pname, parent in model.named_modules():
        if isinstance(parent, (SqueezeExcite, ConvAct, _Observer)) or type(parent).__name__ == "SE3D":
            continue  # SE's convs run on 1x1 pooled maps; ConvAct's conv is handled as a whole
        for name, child in parent._modules.items():
            qual = f"{pname}.{name}" if pname else name
            spec = _conv_of(child) if child is not None else None
            if spec is None or _kind(spec[0]) not in kinds:
                continue
            if any(qual == k or qual.startswith(k + ".") for k in keep):
                continue
            out.append((parent, name, qual, spec))
    return out


@torch.no_grad()
def quantize_int8(
    model: nn.Module,
    pairs: Sequence[Tuple[torch.Tensor, torch.Tensor]],
    kinds: Sequence[str] = DEFAULT_KINDS,
    keep_float: Sequence[str] = (),
    ranges: str = "search",
) -> nn.Module:
    """A new int8 inference module from ``model`` (left untouched), calibrated on ``pairs``.

    model: a GhostStereo in eval mode, or an ``optimize_for_inference`` copy of one (a plain
        model is optimised first; the result has the copy's layout).
    pairs: calibration (left, right) pairs, ImageNet-normalised (1, 3, H, W) float32 tensors with H
        and W multiples of 32 (:func:`calibration_pairs`); never the pairs it will be scored on.
    kinds: which convs to quantise, a subset of :data:`KINDS`.
    keep_float: qualified module names (and everything below them) left in float32.
    ranges: each conv input's uint8 range: ``"minmax"`` (what calibration saw) or ``"search"``
        (min/max or a 1e-5 / 1e-4 / 1e-3 quantile clip, whichever quantises the calibration
        values with the least squared error).
    """
    _require_int8()
    if not isinstance(model, nn.Module):
        raise ValueError(f"model: expected an nn.Module, got {type(model).__name__}")
    if isinstance(kinds, str) or not all(k in KINDS for k in kinds):
        raise ValueError(f"kinds: expected a sequence of {', '.join(KINDS)}, got {kinds!r}")
    if isinstance(keep_float, str):
        raise ValueError(f"keep_float: expected a sequence of module names, got the string {keep_float!r}")
    if ranges not in ("minmax", "search"):
        raise ValueError(f"ranges: expected 'minmax' or 'search', got {ranges!r}")
    pairs = list(pairs)
    if not pairs:
        raise ValueError("pairs: expected at least one calibration pair")
    for i, p in enumerate(pairs):
        ok = isinstance(p, (tuple, list)) and len(p) == 2 and all(isinstance(t, torch.Tensor) for t in p)
        if not ok or p[0].dtype != torch.float32 or p[0].dim() != 4 or p[0].shape != p[1].shape:
            raise ValueError(
                f"pairs: expected (left, right) float32 (B, 3, H, W) tensors of one shape, item {i} is not"
            )
    if getattr(model, FOLDED_ATTR, False):
        if model.training:
            raise ValueError("model: expected an inference copy in eval mode")
        qmodel = copy.deepcopy(model)
    else:
        qmodel = optimize_for_inference(model)  # a copy; raises for a model in training mode
    qmodel.eval()
    targets = _targets(qmodel, kinds, keep_float)
    observers = []
    for parent, name, qual, spec in targets:
        obs = _Observer(parent._modules[name])
        parent._modules[name] = obs
        observers.append((parent, name, qual, spec, obs))
    for left, right in pairs:
        qmodel(left, right)
    for parent, name, _qual, (conv, attr, scalars), obs in observers:
        if obs.calls == 0:
            parent._modules[name] = obs.inner  # never ran on these inputs: nothing to calibrate it with
            continue
        scale, zp = _act_scale(obs.lo, obs.hi) if ranges == "minmax" else _searched_scale(obs)
        parent._modules[name] = Int8Conv(conv, attr, scalars, scale, zp)
    qmodel.int8_kinds = tuple(kinds)
    return qmodel


def count_int8(model: nn.Module) -> int:
    """Number of :class:`Int8Conv` layers in ``model``."""
    return sum(isinstance(m, Int8Conv) for m in model.modules())

"""Self-supervised adaptation of the network to the user's own pairs, without ground truth.

``adapt(model, pairs, AdaptConfig(...))`` fine-tunes a copy of ``model`` on random crops of the
pairs with four terms (docs/ADAPT.md gives the method and the measurements behind each default):

- photometric: the right image warped by the predicted disparity against the left (SSIM + L1),
  on the pixels that have a match (inside the right image, not occluded by a nearer surface);
- edge-aware smoothness of the disparity;
- proxy labels: OpenCV SGBM's disparity (its left border searched too) where its uniqueness check, a
  left-right check (``geometry.left_right_consistent``) and an ambiguity check against the unadapted
  network keep it, under smooth-L1;
- anchor: on the pixels without a proxy label, the unadapted network's own disparity (or the labels'
  background fill), so that what no label supervises does not drift.

Against the known collapse of long adaptation runs, a random set of pixel blocks is held out of the
training loss; every ``eval_every`` steps the whole objective is measured on those pixels of the full
pairs, and the weights with the lowest held-out loss (the start weights included) are returned
(optionally with an early stop after ``patience`` evaluations without improvement). ``predict --adapt``
then writes the checked proxy labels where they survive (``output_ambiguity``) and the adapted network's
disparity elsewhere, blended with the labels' background fill in short holes (``fuse_proxy``). Ground truth
is never read.
"""

from __future__ import annotations

import copy
import dataclasses
import hashlib
import json
import math
import numbers
import platform
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Dict, Iterable, List, NamedTuple, Optional, Sequence, Tuple

import numpy as np
import torch
import torch.nn as nn

from ghoststereo import adapt_losses as L
from ghoststereo.adapt_cli import DEFAULT_FUSE, DEFAULT_STEPS, PARTS
from ghoststereo.data.io import file_sha256
from ghoststereo.data.transforms import array_to_tensor, normalize
from ghoststereo.losses import masked_smooth_l1
from ghoststereo.models.ghost_stereo import SIZE_MULTIPLE, GhostStereo

__all__ = [
    "AdaptConfig",
    "adapt",
    "adapt_with_report",
    "filter_proxy",
    "filter_disagreement",
    "filter_ambiguous",
    "proxy_labels",
    "kept_proxy_labels",
    "proxy_label_sets",
    "ProxyLabelSets",
    "PARTS",
    "DEFAULT_FUSE",
    "DEFAULT_STEPS",
    "adapting_method",
    "fuse_proxy",
    "FUSE_HOLES",
    "BLEND_MAX_RUN",
    "cmd_adapt",
    "hardware_record",
]


def _check_integer(cfg, name: str, low: int) -> None:
    v = getattr(cfg, name)
    if isinstance(v, bool) or not isinstance(v, numbers.Integral) or v < low:
        raise ValueError(f"{name}: expected an integer >= {low}, got {v!r}")
    setattr(cfg, name, int(v))


def _check_real(cfg, name: str, low: float, high: float = math.inf, low_open: bool = False) -> None:
    v = getattr(cfg, name)
    ok = (
        isinstance(v, numbers.Real)
        and not isinstance(v, bool)
        and math.isfinite(v)
        and (v > low if low_open else v >= low)
        and v <= high
    )
    if not ok:
        raise ValueError(
            f"{name}: expected a number {'>' if low_open else '>='} {low}"
            + (f" and <= {high}" if high != math.inf else "")
            + f", got {v!r}"
        )
    setattr(cfg, name, float(v))


@dataclass
class AdaptConfig:
    """Every choice of the adaptation; docs/ADAPT.md gives the measurement behind each default.

    steps: optimiser steps (one crop per pair batch each).
    lr: Adam learning rate.
    photometric_weight, smoothness_weight, proxy_weight: loss weights.
    ssim_alpha: share of (1 - SSIM) / 2 in the photometric error (the rest is L1).
    smoothness_edge: edge sharpness gamma of exp(-gamma |dI|) (images in [0, 1]).
    trainable: "all" or a tuple of parts from ``PARTS`` whose parameters adapt; the rest stays frozen.
    freeze_bn_stats: keep the batch-norm running statistics (batch-norm layers run in eval mode).
    crop: (h, w) of the random crops, rounded down to multiples of 32 and to the image.
    batch: crops per step.
    proxy: "sgbm" (OpenCV, needs the demo extra) or "none".
    proxy_mode: SGBM mode ("sgbm", "3way", "hh").
    proxy_max_disp: SGBM search range in px; None = from the unadapted network's disparity (its 99.5th
        percentile x 1.25, rounded up to 16).
    proxy_block: SGBM block size.
    proxy_uniqueness: SGBM uniquenessRatio (%).
    proxy_lr_tau: left-right check threshold in px for keeping a proxy pixel.
    proxy_max_disagreement: drop proxy pixels further than this (px) from the unadapted network's own
        disparity (None: keep them); SGBM matched at the wrong period of a periodic texture in both views.
    proxy_ambiguity: where a proxy label is more than ``proxy_agree`` px from the unadapted network's
        disparity, keep it only if its photometric error (7 x 7 mean) is below this share of the
        network's; both being good matches means the texture is ambiguous there (None: keep them).
    proxy_agree: px within which a proxy label counts as agreeing with the unadapted network.
    output_ambiguity: the same ambiguity check, at this ratio, for the labels ``predict --adapt`` writes into
        its output (None: every left-right-checked label); milder than the training's, since a wrong label
        there costs one pixel while in training it spreads.
    anchor_weight: weight of a smooth-L1 pull, on the pixels that have no proxy label (occlusions, what the
        checks dropped), towards ``anchor_source``: without it the network drifts where nothing supervises it
        (0: off).
    anchor_source: "network", the unadapted network's own disparity; or "fill", the kept labels' background
        fill (:func:`classical.fill_holes`; without any label, the network's disparity), better on real
        Middlebury pairs and far worse on the shifted synthetic scenes (docs/ADAPT.md).
    holdout_fraction: share of 32 x 32 pixel blocks held out of training for the model selection.
    eval_every: steps between held-out evaluations (0: none; the last weights are returned).
    patience: stop after this many evaluations without a lower held-out loss (0: never stop early).
    max_grad_norm: gradient clipping (0: none).
    seed: crops and held-out blocks are a pure function of it.
    """

    steps: int = DEFAULT_STEPS
    lr: float = 1e-3
    photometric_weight: float = 1.0
    smoothness_weight: float = 0.02
    proxy_weight: float = 1.0
    ssim_alpha: float = 0.85
    smoothness_edge: float = 10.0
    trainable: Any = ("decoder", "descriptor", "cve", "cva", "head")
    freeze_bn_stats: bool = True
    crop: Tuple[int, int] = (256, 512)
    batch: int = 1
    proxy: str = "sgbm"
    proxy_mode: str = "3way"
    proxy_max_disp: Optional[int] = None
    proxy_block: int = 5
    proxy_uniqueness: int = 10
    proxy_lr_tau: float = 1.0
    proxy_max_disagreement: Optional[float] = None
    proxy_ambiguity: Optional[float] = 0.5
    proxy_agree: float = 2.0
    output_ambiguity: Optional[float] = 0.8
    anchor_weight: float = 0.3
    anchor_source: str = "network"
    holdout_fraction: float = 0.1
    eval_every: int = 10
    patience: int = 0
    max_grad_norm: float = 1.0
    seed: int = 0

    def __post_init__(self) -> None:
        for name, low in (("steps", 1), ("batch", 1), ("proxy_block", 1), ("proxy_uniqueness", 0)):
            _check_integer(self, name, low)
        for name in ("eval_every", "patience", "seed"):
            _check_integer(self, name, 0)
        _check_real(self, "lr", 0, low_open=True)
        for name in (
            "photometric_weight",
            "smoothness_weight",
            "proxy_weight",
            "smoothness_edge",
            "proxy_lr_tau",
            "proxy_agree",
            "anchor_weight",
            "max_grad_norm",
        ):
            _check_real(self, name, 0)
        _check_real(self, "ssim_alpha", 0, 1)
        _check_real(self, "holdout_fraction", 0, 0.5)
        if self.photometric_weight == 0 and self.proxy_weight == 0:
            raise ValueError(
                "photometric_weight, proxy_weight: expected at least one above 0 (smoothness alone "
                "is lowest for a flat map)"
            )
        if self.proxy_block % 2 == 0:
            raise ValueError(f"proxy_block: expected an odd integer, got {self.proxy_block}")
        self._check_trainable()
        if not isinstance(self.freeze_bn_stats, bool):
            raise ValueError(f"freeze_bn_stats: expected a bool, got {self.freeze_bn_stats!r}")
        self._check_crop()
        self._check_proxy()

    def _check_trainable(self) -> None:
        if self.trainable == "all":
            return
        if isinstance(self.trainable, str) or not isinstance(self.trainable, (list, tuple)) or not self.trainable:
            raise ValueError(
                f"trainable: expected 'all' or a non-empty list of parts from {PARTS}, got {self.trainable!r}"
            )
        bad = [p for p in self.trainable if p not in PARTS]
        if bad:
            raise ValueError(f"trainable: unknown part {bad[0]!r}, expected parts from {PARTS}")
        self.trainable = tuple(self.trainable)

    def _check_crop(self) -> None:
        ok = (
            isinstance(self.crop, (list, tuple))
            and len(self.crop) == 2
            and all(
                isinstance(c, numbers.Integral) and not isinstance(c, bool) and c >= SIZE_MULTIPLE for c in self.crop
            )
        )
        if not ok:
            raise ValueError(f"crop: expected (h, w), both integers >= {SIZE_MULTIPLE}, got {self.crop!r}")
        self.crop = (int(self.crop[0]), int(self.crop[1]))

    def _check_proxy(self) -> None:
        if self.proxy not in ("sgbm", "none"):
            raise ValueError(f"proxy: expected 'sgbm' or 'none', got {self.proxy!r}")
        if self.proxy == "none" and self.photometric_weight == 0:
            raise ValueError("proxy: 'none' with photometric_weight 0 leaves nothing to learn from")
        from ghoststereo.classical import SGBM_MODES

        if self.proxy_mode not in SGBM_MODES:
            raise ValueError(f"proxy_mode: expected one of {SGBM_MODES}, got {self.proxy_mode!r}")
        if self.proxy_max_disp is not None:
            _check_integer(self, "proxy_max_disp", 1)
        if self.proxy_max_disagreement is not None:
            _check_real(self, "proxy_max_disagreement", 0, low_open=True)
        if self.proxy_ambiguity is not None:
            _check_real(self, "proxy_ambiguity", 0, 1, low_open=True)
        if self.output_ambiguity is not None:
            _check_real(self, "output_ambiguity", 0, 1, low_open=True)
        if self.anchor_source not in ("network", "fill"):
            raise ValueError(f"anchor_source: expected 'network' or 'fill', got {self.anchor_source!r}")

    def to_dict(self) -> Dict[str, Any]:
        d = dataclasses.asdict(self)
        d["crop"] = list(self.crop)
        d["trainable"] = self.trainable if self.trainable == "all" else list(self.trainable)
        return d


# ---- proxy labels ------------------------------------------------------------------------------


def filter_proxy(
    disp_left: np.ndarray, disp_right: np.ndarray, lr_tau: float = 1.0, max_disp: Optional[float] = None
) -> np.ndarray:
    """The proxy labels kept from a classical matcher's two views: ``disp_left`` where it is finite,
    above 0 (and below ``max_disp`` when given) and agrees with ``disp_right`` (right-referenced) within
    ``lr_tau`` px at its match; +inf elsewhere. float32 H x W."""
    from ghoststereo import geometry

    dl = np.asarray(disp_left, dtype=np.float32)
    keep = geometry.left_right_consistent(dl, disp_right, lr_tau) & np.isfinite(dl) & (dl > 0)
    if max_disp is not None:
        keep &= dl < max_disp
    return np.where(keep, dl, np.float32(np.inf)).astype(np.float32)


def proxy_labels(left: np.ndarray, right: np.ndarray, cfg: AdaptConfig, max_disp: int) -> np.ndarray:
    """SGBM on the pair and on its mirrored, swapped copy (the right view's disparity), then
    :func:`filter_proxy`; all +inf when the image is too narrow for any search. Both runs search their
    left border too (:func:`geometry.left_border_searched`): OpenCV leaves the first numDisparities columns
    without an estimate, a strip of 8-21 % of the pixels on the tuning pairs."""
    from ghoststereo import classical

    w = left.shape[1]
    num = min(int(math.ceil(max_disp / 16.0)) * 16, (w - 1) // 16 * 16)
    if num < 16:
        return np.full(left.shape[:2], np.inf, np.float32)
    kw = dict(max_disp=num, block_size=cfg.proxy_block, mode=cfg.proxy_mode, uniqueness=cfg.proxy_uniqueness)
    from ghoststereo.geometry import left_border_searched, right_view_disparity

    def match(a, b):
        return classical.sgbm(a, b, **kw)

    dr = right_view_disparity(match, left, right, border=num)
    return filter_proxy(left_border_searched(match, left, right, num), dr, cfg.proxy_lr_tau, max_disp=num)


def filter_disagreement(proxy: np.ndarray, reference: np.ndarray, max_disagreement: float) -> np.ndarray:
    """``proxy`` with +inf where it differs from ``reference`` (e.g. the unadapted network's disparity)
    by more than ``max_disagreement`` px or where ``reference`` is not finite. float32 H x W."""
    p = np.asarray(proxy, dtype=np.float32)
    ref = np.asarray(reference, dtype=np.float32)
    if ref.shape != p.shape:
        raise ValueError(f"reference: expected shape {p.shape} like proxy, got {ref.shape}")
    with np.errstate(invalid="ignore"):
        keep = np.abs(p - ref) <= max_disagreement
    return np.where(keep, p, np.float32(np.inf)).astype(np.float32)


def _window_photometric_error(left01: torch.Tensor, right01: torch.Tensor, disp: np.ndarray, size: int = 7):
    d = torch.from_numpy(np.ascontiguousarray(disp, dtype=np.float32))[None].to(left01.device)
    warped, inside = L.warp_right(right01, d)
    err = L.photometric_error(left01, warped)[:, None]
    err = torch.nn.functional.avg_pool2d(err, size, 1, size // 2, count_include_pad=False)[:, 0]
    return torch.where(inside, err, torch.full_like(err, math.inf))[0].cpu().numpy()


def filter_ambiguous(
    proxy: np.ndarray,
    reference: np.ndarray,
    left01: torch.Tensor,
    right01: torch.Tensor,
    ratio: float,
    agree: float = 2.0,
) -> np.ndarray:
    """``proxy`` with +inf where it disagrees with ``reference`` by more than ``agree`` px and does not
    explain the images clearly better: its windowed photometric error not below ``ratio`` times
    the reference's. ``left01``, ``right01``: (1, 3, H, W) in [0, 1]. float32 H x W."""
    p = np.asarray(proxy, dtype=np.float32)
    ref = np.asarray(reference, dtype=np.float32)
    if ref.shape != p.shape:
        raise ValueError(f"reference: expected shape {p.shape} like proxy, got {ref.shape}")
    finite = np.isfinite(p)
    e_proxy = _window_photometric_error(left01, right01, np.where(finite, p, np.nan_to_num(ref, posinf=0.0)))
    e_ref = _window_photometric_error(left01, right01, np.nan_to_num(ref, nan=0.0, posinf=0.0, neginf=0.0))
    with np.errstate(invalid="ignore"):
        # the 1e-3 margin: two matches at the float-rounding floor are equally good, not one better
        keep = (np.abs(p - ref) <= agree) | (e_proxy < ratio * e_ref - 1e-3)
    return np.where(finite & keep, p, np.float32(np.inf)).astype(np.float32)


def _unit_tensor(img: np.ndarray) -> torch.Tensor:
    """A uint8 HxWx3 image as a (1, 3, H, W) float tensor in [0, 1]."""
    return array_to_tensor(img).permute(2, 0, 1).float().div_(255)[None]


def _infer_quiet(model: GhostStereo, left: np.ndarray, right: np.ndarray) -> np.ndarray:
    import warnings

    with warnings.catch_warnings():  # a narrow pair's range warning is the user's to see from predict, not here
        warnings.simplefilter("ignore", UserWarning)
        return model.infer(left, right)


def _auto_proxy_range(d: np.ndarray) -> int:
    # the search range of the classical matcher from the network's own guess: no ground truth involved
    top = float(np.percentile(d[np.isfinite(d)], 99.5)) if np.isfinite(d).any() else 64.0
    return int(math.ceil(max(16.0, 1.25 * top) / 16.0)) * 16


# ---- pairs -------------------------------------------------------------------------------------


def _rgb(img, name: str) -> np.ndarray:
    a = np.asarray(img)
    if a.dtype != np.uint8:
        raise ValueError(f"{name}: expected a uint8 image, got {a.dtype}")
    if a.ndim == 2:
        a = np.repeat(a[:, :, None], 3, axis=2)
    elif a.ndim == 3 and a.shape[2] in (1, 3, 4):
        a = np.repeat(a, 3, axis=2) if a.shape[2] == 1 else a[:, :, :3]
    else:
        raise ValueError(f"{name}: expected an HxW or HxWx3 uint8 array, got shape {a.shape}")
    return np.ascontiguousarray(a)


class ProxyLabelSets(NamedTuple):
    """The proxy labels of one pair, float32 H x W with +inf where there is none."""

    checked: np.ndarray  # SGBM's left-right-checked labels (:func:`proxy_labels`)
    kept: np.ndarray  # what the adaptation trains on: ``checked`` after the filters ``proxy_*`` turn on
    output: np.ndarray  # what ``predict --adapt`` writes: ``checked`` after the filters ``output_ambiguity`` turns on
    max_disp: int  # the SGBM search range used


@dataclass
class _Pair:
    left01: torch.Tensor  # (1, 3, Hp, Wp) in [0, 1], replicate-padded bottom and right
    right01: torch.Tensor
    left_n: torch.Tensor  # ImageNet-normalised
    right_n: torch.Tensor
    real: torch.Tensor  # (1, Hp, Wp) bool, the image's own pixels
    holdout: torch.Tensor  # (1, Hp, Wp) bool
    proxy: torch.Tensor  # (1, Hp, Wp) float, +inf = no label
    size: Tuple[int, int]
    anchor: Optional[torch.Tensor] = None  # (1, Hp, Wp) the anchor's target (+inf in the padding), or None
    labels: Optional[ProxyLabelSets] = None  # at the pair's own size; None without a proxy

    @property
    def proxy_range(self) -> int:
        return 0 if self.labels is None else self.labels.max_disp

    @property
    def proxy_coverage(self) -> float:
        return 0.0 if self.labels is None else float(np.isfinite(self.labels.kept).mean())


def proxy_label_sets(
    model: GhostStereo, left: np.ndarray, right: np.ndarray, cfg: AdaptConfig, reference: Optional[np.ndarray] = None
) -> ProxyLabelSets:
    """SGBM's left-right-checked labels and the subsets the adaptation trains on and ``predict --adapt`` fuses,
    after the filters ``cfg`` turns on against ``reference`` (the unadapted network's disparity; computed when
    needed and not given). ``left``, ``right``: uint8 HxWx3."""
    needs_ref = (
        cfg.proxy_max_disp is None
        or cfg.proxy_max_disagreement is not None
        or cfg.proxy_ambiguity is not None
        or cfg.output_ambiguity is not None
    )
    if reference is None and needs_ref:
        reference = _infer_quiet(model, left, right)
    rng_used = min(cfg.proxy_max_disp or _auto_proxy_range(reference), model.config.max_disp)
    checked = proxy_labels(left, right, cfg, rng_used)
    if cfg.proxy_max_disagreement is not None:
        checked_near = filter_disagreement(checked, reference, cfg.proxy_max_disagreement)
    else:
        checked_near = checked
    l01 = r01 = None
    if cfg.proxy_ambiguity is not None or cfg.output_ambiguity is not None:
        l01, r01 = _unit_tensor(left), _unit_tensor(right)

    def unambiguous(ratio):
        if ratio is None:
            return checked_near
        return filter_ambiguous(checked_near, reference, l01, r01, ratio, cfg.proxy_agree)

    kept = unambiguous(cfg.proxy_ambiguity)
    output = kept if cfg.output_ambiguity == cfg.proxy_ambiguity else unambiguous(cfg.output_ambiguity)
    return ProxyLabelSets(checked, kept, output, rng_used)


def kept_proxy_labels(
    model: GhostStereo, left: np.ndarray, right: np.ndarray, cfg: AdaptConfig, reference: Optional[np.ndarray] = None
) -> Tuple[np.ndarray, int]:
    """The proxy labels the adaptation trains on: :func:`proxy_label_sets`' kept labels and search range."""
    sets = proxy_label_sets(model, left, right, cfg, reference)
    return sets.kept, sets.max_disp


def _prepare(model: GhostStereo, left, right, cfg: AdaptConfig, rng: np.random.Generator, device, index: int) -> _Pair:
    l, r = _rgb(left, f"pairs[{index}] left"), _rgb(right, f"pairs[{index}] right")
    if l.shape != r.shape:
        raise ValueError(
            f"pairs[{index}]: right {r.shape[1]}x{r.shape[0]} differs from left "
            f"{l.shape[1]}x{l.shape[0]}; a rectified pair needs equal sizes"
        )
    h, w = l.shape[:2]
    hp, wp = -(-h // SIZE_MULTIPLE) * SIZE_MULTIPLE, -(-w // SIZE_MULTIPLE) * SIZE_MULTIPLE

    def tensor(a):
        t = _unit_tensor(a)
        return torch.nn.functional.pad(t, (0, wp - w, 0, hp - h), mode="replicate").to(device)

    l01, r01 = tensor(l), tensor(r)
    real = torch.zeros(1, hp, wp, dtype=torch.bool, device=device)
    real[:, :h, :w] = True
    bh, bw = -(-hp // 32), -(-wp // 32)
    blocks = rng.random((bh, bw)) < cfg.holdout_fraction
    hold = torch.from_numpy(np.kron(blocks, np.ones((32, 32), bool))[:hp, :wp].copy())[None].to(device)
    proxy = np.full((hp, wp), np.inf, np.float32)
    labels, anchor = None, None
    # the unadapted network, run once for the anchor and the proxy filters (proxy_label_sets runs it when
    # only the filters need it)
    ref = _infer_quiet(model, l, r) if cfg.anchor_weight > 0 else None
    if cfg.proxy == "sgbm" and cfg.proxy_weight > 0:
        labels = proxy_label_sets(model, l, r, cfg, reference=ref)
        proxy[:h, :w] = labels.kept
    if cfg.anchor_weight > 0:
        from ghoststereo.classical import fill_holes

        a = np.full((hp, wp), np.inf, np.float32)
        # no label to fill from (no proxy, or none survived): the unadapted network's disparity instead
        use_fill = cfg.anchor_source == "fill" and labels is not None and bool(np.isfinite(labels.kept).any())
        a[:h, :w] = fill_holes(labels.kept) if use_fill else ref
        anchor = torch.from_numpy(a)[None].to(device)
    return _Pair(
        l01,
        r01,
        normalize(l01),
        normalize(r01),
        real,
        hold,
        torch.from_numpy(proxy)[None].to(device),
        (h, w),
        anchor,
        labels,
    )


# ---- the loop ----------------------------------------------------------------------------------


def _objective(
    net: GhostStereo, cfg: AdaptConfig, left01, right01_rows, x0: int, left_n, right_n, keep, proxy, anchor=None
):
    """Loss terms on one batch; ``right01_rows`` is the right image's full-width rows of the crop."""
    out = net(left_n, right_n)
    disp = out[0] if isinstance(out, tuple) else out
    if not bool(torch.isfinite(disp).all()):
        # also where the masks would drop it: grid_sample's backward must not see a NaN coordinate
        raise _Diverged()
    warped, inside = L.warp_right(right01_rows, disp, x_offset=x0)
    occluded = L.occlusion_mask(disp.detach())
    photo_mask = keep & inside & ~occluded
    terms = {}
    terms["photo"] = L.masked_mean(L.photometric_error(left01, warped, cfg.ssim_alpha), photo_mask)
    terms["smooth"] = L.smoothness(disp, left01, cfg.smoothness_edge, mask=keep)
    pm = keep & torch.isfinite(proxy)
    terms["proxy"] = masked_smooth_l1(disp, torch.where(pm, proxy, torch.zeros_like(proxy)), pm)
    total = (
        cfg.photometric_weight * terms["photo"]
        + cfg.smoothness_weight * terms["smooth"]
        + cfg.proxy_weight * terms["proxy"]
    )
    if anchor is not None:
        am = keep & ~torch.isfinite(proxy) & torch.isfinite(anchor)
        terms["anchor"] = masked_smooth_l1(disp, torch.where(am, anchor, torch.zeros_like(anchor)), am)
        total = total + cfg.anchor_weight * terms["anchor"]
    else:
        terms["anchor"] = torch.zeros((), device=disp.device)
    return total, terms


class _Diverged(Exception):
    pass


def _set_mode(net: GhostStereo, cfg: AdaptConfig) -> None:
    net.train()
    if cfg.freeze_bn_stats:
        for m in net.modules():
            if isinstance(m, nn.modules.batchnorm._BatchNorm):
                m.eval()


@torch.no_grad()
def _held_out(net: GhostStereo, cfg: AdaptConfig, pairs: Sequence[_Pair]) -> float:
    net.eval()
    total = 0.0
    for p in pairs:
        loss, _ = _objective(
            net, cfg, p.left01, p.right01, 0, p.left_n, p.right_n, p.real & p.holdout, p.proxy, p.anchor
        )
        total += float(loss)
    _set_mode(net, cfg)
    return total / max(len(pairs), 1)


def hardware_record() -> Dict[str, Any]:
    """What an adaptation's record says about the machine: CPU, torch and its threads, fused ops, Python."""
    from ghoststereo import ops
    from ghoststereo.cpu import cpu_name

    return {
        "cpu": cpu_name(),
        "torch_threads": torch.get_num_threads(),
        "torch": torch.__version__,
        "fused_ops": ops.has_fused(),
        "python": platform.python_version(),
    }


def _trainable_params(net: GhostStereo, cfg: AdaptConfig) -> List[torch.Tensor]:
    for p in net.parameters():
        p.requires_grad_(False)
    parts = PARTS if cfg.trainable == "all" else cfg.trainable
    params = [p for name in parts for p in getattr(net, name).parameters()]
    for p in params:
        p.requires_grad_(True)
    return params


def _pick_crops(prepared: Sequence[_Pair], order, step: int, cfg: AdaptConfig, rng: np.random.Generator):
    """The batch of one step: (pair, y0, x0) crops of one size, the largest that fits every pair picked."""
    picks = [prepared[order[(step * cfg.batch + k) % len(prepared)]] for k in range(cfg.batch)]
    ch = min([cfg.crop[0]] + [p.left01.shape[2] for p in picks]) // SIZE_MULTIPLE * SIZE_MULTIPLE
    cw = min([cfg.crop[1]] + [p.left01.shape[3] for p in picks]) // SIZE_MULTIPLE * SIZE_MULTIPLE
    crops = []
    for p in picks:
        y0 = int(rng.integers(0, p.left01.shape[2] - ch + 1))
        x0 = int(rng.integers(0, p.left01.shape[3] - cw + 1))
        crops.append((p, y0, x0))
    return crops, ch, cw


def _train_step(net: GhostStereo, cfg: AdaptConfig, opt, params, crops, ch: int, cw: int):
    """One optimiser step over ``crops``; -> (total loss, {term: value}). Raises _Diverged."""
    opt.zero_grad(set_to_none=True)
    total = 0.0
    terms_sum = {"photo": 0.0, "smooth": 0.0, "proxy": 0.0, "anchor": 0.0}
    for p, y0, x0 in crops:  # one crop at a time: different x0 need their own right rows
        ys, xs = slice(y0, y0 + ch), slice(x0, x0 + cw)
        keep = (p.real & ~p.holdout)[:, ys, xs]
        loss, terms = _objective(
            net,
            cfg,
            p.left01[:, :, ys, xs],
            p.right01[:, :, ys, :],
            x0,
            p.left_n[:, :, ys, xs],
            p.right_n[:, :, ys, xs],
            keep,
            p.proxy[:, ys, xs],
            None if p.anchor is None else p.anchor[:, ys, xs],
        )
        if not bool(torch.isfinite(loss)):
            raise _Diverged()
        (loss / cfg.batch).backward()
        total += float(loss.detach()) / cfg.batch
        for k in terms_sum:
            terms_sum[k] += float(terms[k].detach()) / cfg.batch
    if cfg.max_grad_norm > 0:
        torch.nn.utils.clip_grad_norm_(params, cfg.max_grad_norm)
    opt.step()
    return total, terms_sum


class _Selection:
    """The held-out model selection: the weights with the lowest held-out loss, the start included."""

    def __init__(self, start_loss: float):
        self.best_state, self.best_val, self.best_step, self.since_best = None, start_loss, 0, 0

    def update(self, step: int, val: float, net: GhostStereo) -> None:
        if val < self.best_val:
            self.best_val, self.best_step, self.since_best = val, step, 0
            self.best_state = {k: v.detach().clone() for k, v in net.state_dict().items()}
        else:
            self.since_best += 1


class _Loop:
    """The optimisation steps of one adaptation, with the held-out evaluations and the early stop."""

    def __init__(self, net, cfg: AdaptConfig, opt, params, val_pairs, sel: _Selection, evaluate: bool, callback):
        self.net, self.cfg, self.opt, self.params = net, cfg, opt, params
        self.val_pairs, self.sel, self.evaluate, self.callback = val_pairs, sel, evaluate, callback
        self.history: List[Dict[str, float]] = []
        # the held-out losses, the start's first
        self.validation: List[Dict[str, float]] = [{"step": 0, "held_out": sel.best_val}] if evaluate else []
        self.step_times: List[float] = []
        self.stopped_early = self.diverged = False

    def measure(self) -> float:
        return _held_out(self.net, self.cfg, self.val_pairs)

    def steps(self, prepared, order, rng, bar) -> None:
        cfg = self.cfg
        try:
            for step in range(1, cfg.steps + 1):
                if self.one_step(step, prepared, order, rng, bar):
                    self.stopped_early = True
                    break
        except _Diverged:
            # weights that give a non-finite loss are never returned (nor differentiated: the fused
            # backward ops do not expect NaN); the selection falls back to the best evaluated step
            self.diverged = True

    def one_step(self, step: int, prepared, order, rng, bar) -> bool:
        """One step and its evaluation; True when the early stop says to end the run."""
        cfg = self.cfg
        t0 = time.perf_counter()
        total, terms = _train_step(self.net, cfg, self.opt, self.params, *_pick_crops(prepared, order, step, cfg, rng))
        self.step_times.append(time.perf_counter() - t0)
        self.history.append({"step": step, "loss": total, **terms})
        post = {"loss": f"{total:.4f}", "photo": f"{terms['photo']:.4f}", "proxy": f"{terms['proxy']:.3f}"}
        val = None
        if self.evaluate and (step % cfg.eval_every == 0 or step == cfg.steps):
            val = self.measure()
            self.validation.append({"step": step, "held_out": val})
            self.sel.update(step, val, self.net)
            post["held_out"] = f"{val:.4f}"
        if self.callback is not None:
            self.callback(step, self.net, val, self.measure)
        if bar is not None:
            bar.set_postfix(post, refresh=False)
            bar.update(1)
        return bool(self.evaluate and cfg.patience and self.sel.since_best >= cfg.patience)


def _check_inputs(model, pairs, config) -> Tuple[AdaptConfig, list]:
    cfg = AdaptConfig() if config is None else config
    if not isinstance(cfg, AdaptConfig):
        raise ValueError(f"config: expected an AdaptConfig, got {type(cfg).__name__}")
    if not isinstance(model, GhostStereo):
        raise ValueError(f"model: expected a GhostStereo, got {type(model).__name__}")
    pairs = list(pairs)
    if not pairs:
        raise ValueError("pairs: expected at least one (left, right) pair")
    for i, p in enumerate(pairs):
        if not isinstance(p, (tuple, list)) or len(p) != 2:
            raise ValueError(f"pairs[{i}]: expected a (left, right) pair of images, got {type(p).__name__}")
    return cfg, pairs


def adapt_with_report(
    model: GhostStereo,
    pairs: Iterable,
    config: Optional[AdaptConfig] = None,
    progress: bool = False,
    max_val_pairs: int = 4,
    callback=None,
) -> Tuple[GhostStereo, Dict[str, Any]]:
    """:func:`adapt`, also returning a report: losses per step, held-out losses, selected step, times.

    ``callback(step, net, held_out, measure)``, when given, runs before the first step (step 0) and after
    every step on the network being adapted (``held_out``: that step's held-out loss or None;
    ``measure()`` computes it); it must not change ``net``.
    """
    t_start = time.perf_counter()
    cfg, pairs = _check_inputs(model, pairs, config)
    device = next(model.parameters()).device
    net = copy.deepcopy(model)
    net.eval()
    rng = np.random.default_rng(cfg.seed)
    prepared = [_prepare(net, l, r, cfg, rng, device, i) for i, (l, r) in enumerate(pairs)]
    t_prep = time.perf_counter() - t_start
    params = _trainable_params(net, cfg)
    fused = all(p.is_floating_point() and p.device.type in ("cpu", "cuda") for p in params)
    opt = torch.optim.Adam(params, lr=cfg.lr, fused=fused or None)
    _set_mode(net, cfg)

    val_pairs = prepared[:max_val_pairs]
    evaluate = cfg.eval_every > 0 and cfg.holdout_fraction > 0
    sel = _Selection(_held_out(net, cfg, val_pairs) if evaluate else math.inf)
    if callback is not None:
        callback(0, net, sel.best_val if evaluate else None, lambda: _held_out(net, cfg, val_pairs))
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=cfg.steps, desc="adapt", unit="step", file=sys.stderr, leave=False)
    order = rng.permutation(len(prepared))
    run = _Loop(net, cfg, opt, params, val_pairs, sel, evaluate, callback)
    try:
        run.steps(prepared, order, rng, bar)
    finally:
        if bar is not None:
            bar.close()
    history, validation, step_times = run.history, run.validation, run.step_times
    stopped_early, diverged = run.stopped_early, run.diverged
    best_step = sel.best_step
    if sel.best_state is not None:
        net.load_state_dict(sel.best_state)
    elif evaluate or diverged:  # no evaluation beat the start, or no evaluated weights to fall back on
        net.load_state_dict(model.state_dict())
    else:
        best_step = len(history)
    for p in net.parameters():
        p.requires_grad_(True)
    net.eval()
    report = {
        "steps_run": len(history),
        "selected_step": best_step,
        "stopped_early": stopped_early,
        "diverged": diverged,
        "held_out_best": None if not evaluate else sel.best_val,
        "seconds_total": time.perf_counter() - t_start,
        "seconds_prepare": t_prep,
        "seconds_per_step": float(np.mean(step_times)) if step_times else 0.0,
        "step_seconds": step_times,
        "losses": history,
        "validation": validation,
        "proxy": [{"max_disp": p.proxy_range, "coverage": p.proxy_coverage} for p in prepared],
        # arrays (None without a proxy), not for JSON: the trained-on labels, the same before the filters
        # against the network, and what predict --adapt fuses (output_ambiguity)
        **{
            key: [None if p.labels is None else getattr(p.labels, field) for p in prepared]
            for key, field in (("proxy_labels", "kept"), ("checked_labels", "checked"), ("output_labels", "output"))
        },
        "sizes": [list(p.size) for p in prepared],
        "config": cfg.to_dict(),
    }
    return net, report


def adapt(
    model: GhostStereo, pairs: Iterable, config: Optional[AdaptConfig] = None, progress: bool = False
) -> GhostStereo:
    """A new GhostStereo (eval mode) adapted to ``pairs``: an iterable of (left, right) uint8 HxWx3 or
    HxW arrays. ``model`` is left untouched; no ground truth is read. See the module doc."""
    return adapt_with_report(model, pairs, config, progress=progress)[0]


# ---- predict --adapt ---------------------------------------------------------------------------


FUSE_HOLES = ("blend", "network")
BLEND_MAX_RUN = 16  # px: a longer run of unlabelled pixels on a row keeps the network (docs/ADAPT.md)


def _hole_run_length(have: np.ndarray) -> np.ndarray:
    """For every pixel, the length of the run of unlabelled pixels on its row that it belongs to (0 on labels)."""
    h, w = have.shape
    cols = np.broadcast_to(np.arange(w), (h, w))
    last = np.maximum.accumulate(np.where(have, cols, -1), axis=1)
    nxt = np.minimum.accumulate(np.where(have, cols, w)[:, ::-1], axis=1)[:, ::-1]
    return np.where(have, 0, nxt - last - 1)


def fuse_proxy(
    disp: np.ndarray, labels: Optional[np.ndarray], holes: str = "blend", max_run: int = BLEND_MAX_RUN
) -> np.ndarray:
    """``disp`` (the network's disparity) with the proxy labels in place where there is one (finite): the
    classical matcher's checked matches are more exact than the network where they survive. ``holes`` says
    what the other pixels get: "network", the network's disparity; "blend" (docs/ADAPT.md measures it), in
    the runs of at most ``max_run`` unlabelled pixels on a row, the labels' background fill
    (:func:`classical.fill_holes`) combined with the network: on the pixels the fused map itself marks
    occluded (:func:`geometry.occluded`) the smaller of the two, since an occluded pixel lies on the farther
    surface, and elsewhere their mean; longer runs, where a row's fill reaches far from any label, keep the
    network. float32 H x W."""
    d = np.asarray(disp, dtype=np.float32)
    if holes not in FUSE_HOLES:
        raise ValueError(f"holes: expected one of {FUSE_HOLES}, got {holes!r}")
    if isinstance(max_run, bool) or not isinstance(max_run, numbers.Integral) or max_run < 0:
        raise ValueError(f"max_run: expected an integer >= 0, got {max_run!r}")
    if labels is None:
        return d
    p = np.asarray(labels, dtype=np.float32)
    if p.shape != d.shape:
        raise ValueError(f"labels: expected shape {d.shape} like disp, got {p.shape}")
    have = np.isfinite(p)
    fused = np.where(have, p, d).astype(np.float32)
    if holes == "blend" and have.any():
        from ghoststereo import classical, geometry

        hidden = geometry.occluded(fused) & ~have
        bg = classical.fill_holes(p)
        with np.errstate(invalid="ignore"):
            blend = np.where(hidden, np.fmin(d, bg), 0.5 * (d + bg))
        short = ~have & (_hole_run_length(have) <= max_run)
        fused = np.where(short, blend, fused).astype(np.float32)
    return fused


def adapting_method(model: GhostStereo, cfg: AdaptConfig, progress: bool = True, fuse: bool = False, **method_kw):
    """A ``predict.Method`` that adapts a fresh copy of ``model`` to each pair before predicting it
    (nothing carries from one pair to the next). ``fuse``: the output takes the report's ``output_labels``
    where there are any and the network, blended with their background fill in the short holes, elsewhere
    (:func:`fuse_proxy`); the confidence stays the network's."""
    from ghoststereo import geometry, predict

    # for its name and notes only: no inference copy, and no int8 calibration
    base = predict.ghoststereo_method(model, optimize=False, **{**method_kw, "int8": False})
    fuse = fuse and cfg.proxy == "sgbm" and cfg.proxy_weight > 0

    last: Dict[str, Any] = {}  # the last pair's adaptation, so its confidence and right view reuse it

    def adapted(left, right):
        l, r = np.ascontiguousarray(left), np.ascontiguousarray(right)
        key = (l.shape, l.dtype.str, r.shape, hashlib.sha256(l).digest(), hashlib.sha256(r).digest())
        if last.get("key") != key:
            last.clear()
            net, report = adapt_with_report(model, [(left, right)], cfg, progress=progress)
            last.update(key=key, value=(predict.ghoststereo_method(net, **method_kw), report["output_labels"][0]))
        return last["value"]

    def fn(left, right):
        method, labels = adapted(left, right)
        d = method.fn(left, right)
        return fuse_proxy(d, labels) if fuse else d

    def conf_fn(left, right):  # --format conf: the adapted network's confidence
        method, labels = adapted(left, right)
        d, c = method.conf_fn(left, right)
        return (fuse_proxy(d, labels) if fuse else d), c

    def right_view_fn(left, right):  # --lr-check: the network adapted to this pair, on the mirrored pair
        method, _ = adapted(left, right)
        return geometry.right_view_disparity(method.fn, left, right, method.left_border)

    note = (
        f"adapt: {cfg.steps} self-supervised steps on each pair before predicting it (photometric + "
        f"smoothness + {'SGBM proxy' if cfg.proxy == 'sgbm' and cfg.proxy_weight > 0 else 'no proxy'}), "
        "from the given weights every time"
    )
    if fuse:
        note += (
            "; the output keeps the checked SGBM labels where they survive and, in short runs without a label, "
            "blends the network's disparity with their background fill (the farther of the two in occlusions, "
            "the mean in the rest)"
        )
    return predict.Method(
        base.name + f" adapted {cfg.steps} steps" + (" + fused proxy" if fuse else ""),
        fn,
        base.max_disp,
        base.notes + [note],
        conf_fn=conf_fn,
        right_view_fn=right_view_fn,
    )


# ---- ghoststereo adapt -------------------------------------------------------------------------


def _config_from_args(args) -> AdaptConfig:
    names = (
        "steps",
        "lr",
        "proxy_weight",
        "proxy_ambiguity",
        "anchor_weight",
        "anchor_source",
        "photometric_weight",
        "smoothness_weight",
        "crop",
        "eval_every",
        "seed",
    )
    given = {k: getattr(args, k) for k in names if getattr(args, k, None) is not None}
    if given.get("proxy_ambiguity") == 0:  # the flag's way to turn the filter off
        given["proxy_ambiguity"] = None
    if args.trainable is not None:
        given["trainable"] = (
            "all"
            if args.trainable.strip() == "all"
            else tuple(s.strip() for s in args.trainable.split(",") if s.strip())
        )
    return AdaptConfig(**given)


def _provenance(cfg: AdaptConfig, start, out: Path, pairs, report: Dict[str, Any], wall: float) -> Dict[str, Any]:
    return {
        "format": "ghoststereo-adapt-v1",
        "written": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
        "start_weights": {"path": str(start), "sha256": file_sha256(start)},
        "weights": {"path": str(out), "sha256": file_sha256(out)},
        "pairs": [
            {
                "left": str(lp),
                "right": str(rp),
                "left_sha256": file_sha256(lp),
                "right_sha256": file_sha256(rp),
                "width": s[1],
                "height": s[0],
            }
            for (lp, rp), s in zip(pairs, report["sizes"])
        ],
        "settings": cfg.to_dict(),
        "steps": cfg.steps,
        "steps_run": report["steps_run"],
        "selected_step": report["selected_step"],
        "stopped_early": report["stopped_early"],
        "wall_seconds": wall,
        "seconds_per_step": report["seconds_per_step"],
        "hardware": hardware_record(),
        "proxy": report["proxy"],
        "losses": report["losses"],
        "held_out": report["validation"],
    }


def cmd_adapt(args) -> int:
    from ghoststereo import predict
    from ghoststereo.data import io
    from ghoststereo.models import save_model

    out = Path(args.output)
    if out.suffix != ".safetensors":
        raise ValueError(f"output: expected a .safetensors file name, got {args.output}")
    if out.exists() and out.is_dir():
        raise ValueError(f"output: {out} is a folder; expected a .safetensors file name")
    cfg = _config_from_args(args)
    pairs = predict.discover_pairs(args.left, args.right, args.list)
    predict.precheck_pairs(pairs)
    if args.threads:
        torch.set_num_threads(args.threads)
    start = args.checkpoint if args.checkpoint is not None else predict.default_checkpoint_path()
    if start is None:
        raise ValueError("checkpoint: no shipped weights in this installation; pass --checkpoint FILE")
    model = predict.build_model(str(start), None, args.device)
    images = [(predict._read(io, lp, "left"), predict._read(io, rp, "right")) for lp, rp in pairs]
    t0 = time.perf_counter()
    adapted, report = adapt_with_report(model, images, cfg, progress=not args.no_progress)
    wall = time.perf_counter() - t0
    out.parent.mkdir(parents=True, exist_ok=True)
    save_model(adapted, out)
    prov_path = out.with_suffix(".json")
    prov_path.write_text(json.dumps(_provenance(cfg, start, out, pairs, report, wall), indent=1))
    print(
        f"adapted on {len(pairs)} pair(s): {report['steps_run']} steps in {wall:.1f} s, kept the weights of step "
        f"{report['selected_step']} (lowest held-out loss); wrote {out} and {prov_path}",
        file=sys.stderr,
    )
    return 0

"""Stereo metrics with the protocol made explicit: mask rule, pixel set, averaging, resolution.

Conventions used by every function here:

- ``pred`` and ``gt`` are (H, W) numpy arrays or torch tensors (leading singleton dims are
  squeezed), in pixels; ``mask`` is a bool (H, W) selecting the pixels that are scored.
- The error of a pixel is ``|pred - gt|``. A non-finite prediction (NaN, +-inf) inside the mask is
  an error of +inf: it counts as wrong for every threshold metric and makes EPE infinite. A
  method that leaves pixels without an estimate is charged for them, never silently excused.
- The mask must only select pixels with finite ground truth (a ValueError says otherwise).
- An empty mask gives NaN: there is nothing to measure. Accumulators skip such images and
  report how many they skipped.
- Percentages are in [0, 100].
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass, replace
from typing import Dict, List, Optional, Sequence, Tuple

import numpy as np

__all__ = [
    "epe",
    "d1",
    "bad",
    "valid_mask",
    "abs_error",
    "Protocol",
    "PROTOCOLS",
    "get_protocol",
    "evaluate_image",
    "evaluate_batch",
    "MetricAccumulator",
    "summary_from_totals",
]


def _to_numpy(x, name: str) -> np.ndarray:
    if hasattr(x, "detach"):
        x = x.detach()
        if x.is_floating_point() and x.element_size() < 4:  # bfloat16 / float16 have no numpy dtype
            x = x.float()
        x = x.cpu().numpy()
    arr = np.asarray(x)
    while arr.ndim > 2 and arr.shape[0] == 1:
        arr = arr[0]
    if arr.ndim != 2:
        raise ValueError(f"{name}: expected an (H, W) array or tensor, got shape {arr.shape}")
    return arr


def _prepare(pred, gt, mask) -> Tuple[np.ndarray, np.ndarray]:
    p = _to_numpy(pred, "pred")
    g = _to_numpy(gt, "gt")
    m = _to_numpy(mask, "mask")
    if p.shape != g.shape or m.shape != g.shape:
        raise ValueError(f"pred, gt, mask: expected equal shapes, got {p.shape}, {g.shape}, {m.shape}")
    if m.dtype != bool:
        raise ValueError(f"mask: expected a bool array, got dtype {m.dtype}")
    gm = g[m].astype(np.float64)
    if not np.all(np.isfinite(gm)):
        raise ValueError("mask: selects pixels whose gt is not finite; build it with valid_mask(gt)")
    return p[m].astype(np.float64), gm


def abs_error(pred, gt, mask) -> Tuple[np.ndarray, np.ndarray]:
    """``(err, gt)`` over the masked pixels as float64 vectors; non-finite predictions give err = +inf."""
    p, g = _prepare(pred, gt, mask)
    err = np.abs(p - g)
    err[~np.isfinite(err)] = np.inf
    return err, g


def epe(pred, gt, mask) -> float:
    """End-point error: mean ``|pred - gt|`` in pixels over the mask (inf if a masked prediction is non-finite)."""
    err, _ = abs_error(pred, gt, mask)
    return float(err.mean()) if err.size else math.nan


def bad(pred, gt, mask, threshold: float) -> float:
    """Percent of masked pixels with ``|pred - gt| > threshold`` (Middlebury bad-2.0, ETH3D bad-1.0, ...)."""
    if not threshold >= 0:
        raise ValueError(f"threshold: expected a number >= 0, got {threshold}")
    err, _ = abs_error(pred, gt, mask)
    return float(100.0 * np.count_nonzero(err > threshold) / err.size) if err.size else math.nan


def d1(pred, gt, mask) -> float:
    """KITTI D1: percent of masked pixels with error > 3 px AND > 5 % of the ground truth."""
    err, g = abs_error(pred, gt, mask)
    wrong = (err > 3.0) & (err > 0.05 * np.abs(g))
    return float(100.0 * np.count_nonzero(wrong) / err.size) if err.size else math.nan


def valid_mask(gt, max_disp: Optional[float] = 192, inclusive: bool = False) -> np.ndarray:
    """Pixels with known ground truth: finite, ``gt > 0`` and ``gt < max_disp`` (``<=`` if inclusive).

    ``max_disp=None`` drops the upper bound (the official KITTI / Middlebury / ETH3D rule).
    """
    g = _to_numpy(gt, "gt").astype(np.float64)
    with np.errstate(invalid="ignore"):
        m = np.isfinite(g) & (g > 0)
        if max_disp is not None:
            m &= (g <= max_disp) if inclusive else (g < max_disp)
    return m


# --------------------------------------------------------------------------- protocols

_BAD_RE = re.compile(r"^bad[-_]?(\d+(?:\.\d+)?)$")


def _metric_kind(name: str) -> Tuple[str, float]:
    if name in ("epe", "d1"):
        return name, 0.0
    m = _BAD_RE.match(name)
    if m:
        return "bad", float(m.group(1))
    raise ValueError(f"metrics: unknown metric {name!r}, expected 'epe', 'd1' or 'badN' (e.g. 'bad2.0')")


@dataclass(frozen=True)
class Protocol:
    """How a number is computed. Every reported number should be printed next to ``describe()``.

    - ``max_disp``/``inclusive``: mask rule ``0 < gt < max_disp`` (``<=`` if inclusive); None = no upper bound.
    - ``pixels``: ``"all"`` (every pixel with known gt) or ``"noc"`` (also inside the non-occlusion mask).
    - ``averaging``: ``"per_image"`` (mean of per-image values) or ``"pooled"`` (all pixels of all
      images in one pool, as the KITTI devkit sums bad pixels over the set).
    - ``resolution``: which image resolution the numbers refer to (descriptive; the dataset loads it).
    - ``metrics``: names among ``epe``, ``d1``, ``badN``.
    """

    name: str = "custom"
    max_disp: Optional[float] = 192
    inclusive: bool = False
    pixels: str = "all"
    averaging: str = "per_image"
    resolution: str = "full"
    metrics: Tuple[str, ...] = ("epe", "d1", "bad1.0", "bad2.0", "bad3.0")

    def __post_init__(self):
        if self.pixels not in ("all", "noc"):
            raise ValueError(f"pixels: expected 'all' or 'noc', got {self.pixels!r}")
        if self.averaging not in ("per_image", "pooled"):
            raise ValueError(f"averaging: expected 'per_image' or 'pooled', got {self.averaging!r}")
        if self.max_disp is not None and not self.max_disp > 0:
            raise ValueError(f"max_disp: expected a positive number or None, got {self.max_disp}")
        if isinstance(self.metrics, str) or not self.metrics:
            raise ValueError(f"metrics: expected a non-empty tuple of metric names, got {self.metrics!r}")
        object.__setattr__(self, "metrics", tuple(self.metrics))
        for n in self.metrics:
            _metric_kind(n)

    @property
    def primary(self) -> str:
        """The headline metric (the first name)."""
        return self.metrics[0]

    def mask_rule(self) -> str:
        if self.max_disp is None:
            return "finite gt > 0"
        return f"0 < gt {'<=' if self.inclusive else '<'} {self.max_disp:g}"

    def describe(self) -> str:
        """One line, e.g. ``sceneflow: pixels=all, mask 0 < gt < 192, per-image mean, resolution full; epe, d1``."""
        avg = "per-image mean" if self.averaging == "per_image" else "pooled over all pixels"
        return (
            f"{self.name}: pixels={self.pixels}, mask {self.mask_rule()}, {avg}, "
            f"resolution {self.resolution}; {', '.join(self.metrics)}; non-finite predictions count as errors"
        )

    def mask(self, gt, valid=None, noc=None) -> np.ndarray:
        """The scored pixels: ``valid_mask`` rule, AND ``valid`` if given, AND ``noc`` when pixels == 'noc'."""
        m = valid_mask(gt, self.max_disp, self.inclusive)
        if valid is not None:
            v = _to_numpy(valid, "valid").astype(bool)
            if v.shape != m.shape:
                raise ValueError(f"valid: expected shape {m.shape}, got {v.shape}")
            m &= v
        if self.pixels == "noc":
            if noc is None:
                raise ValueError(f"noc: protocol {self.name!r} scores non-occluded pixels, but no noc mask was given")
            n = _to_numpy(noc, "noc").astype(bool)
            if n.shape != m.shape:
                raise ValueError(f"noc: expected shape {m.shape}, got {n.shape}")
            m &= n
        return m

    def with_(self, **changes) -> Protocol:
        """A copy with some fields changed (e.g. ``pixels="noc"``)."""
        return replace(self, **changes)


PROTOCOLS: Dict[str, Protocol] = {
    # The paper / CGI-Stereo SceneFlow protocol.
    "sceneflow": Protocol(
        "sceneflow", 192, False, "all", "per_image", "full (960x540)", ("epe", "d1", "bad1.0", "bad3.0")
    ),
    # KITTI 2015 devkit: every pixel with gt (no upper bound), bad pixels summed over the whole set.
    "kitti": Protocol("kitti", None, False, "all", "pooled", "full", ("d1", "epe", "bad3.0")),
    # KITTI 2012 devkit: absolute thresholds (no 5 % rule), each image's rate first, then the mean
    # over images; the table's headline is Out-Noc at 3 px (disp_noc).
    "kitti12": Protocol(
        "kitti12", None, False, "noc", "per_image", "full", ("bad3.0", "bad2.0", "bad4.0", "bad5.0", "epe")
    ),
    # Middlebury 2014 training set as papers score it: half resolution, non-occluded, plain mean over
    # images, thresholds in pixels of the scored size (MiddEval3's table: full-resolution pixels, weights).
    "middlebury": Protocol(
        "middlebury", None, False, "noc", "per_image", "half (H)", ("bad2.0", "bad1.0", "bad4.0", "epe")
    ),
    # ETH3D two-view: non-occluded pixels, mean over images.
    "eth3d": Protocol("eth3d", None, False, "noc", "per_image", "full", ("bad1.0", "bad2.0", "epe")),
}
_ALIASES = {
    "kitti15": "kitti",
    "kitti2012": "kitti12",
    "kitti2015": "kitti",
    "middlebury2014": "middlebury",
    "folder": "sceneflow",
    "synthetic": "sceneflow",
}


def get_protocol(name: str, **overrides) -> Protocol:
    """A preset by name (``sceneflow``, ``kitti``/``kitti15`` (2015), ``kitti12``, ``middlebury``, ``eth3d``,
    ``folder``/``synthetic`` = the SceneFlow rule), optionally with fields overridden."""
    key = _ALIASES.get(name, name)
    if key not in PROTOCOLS:
        raise ValueError(f"name: unknown protocol {name!r}, expected one of {sorted(set(PROTOCOLS) | set(_ALIASES))}")
    proto = PROTOCOLS[key]
    if name != key:
        proto = replace(proto, name=name)
    return replace(proto, **overrides) if overrides else proto


# --------------------------------------------------------------------------- accumulation


def _sums(err: np.ndarray, g: np.ndarray, names: Sequence[str]) -> Dict[str, float]:
    """Per-metric numerators over one image: error sum for EPE, wrong-pixel counts otherwise."""
    out = {}
    for n in names:
        kind, t = _metric_kind(n)
        if kind == "epe":
            out[n] = float(err.sum())
        elif kind == "d1":
            out[n] = float(np.count_nonzero((err > 3.0) & (err > 0.05 * np.abs(g))))
        else:
            out[n] = float(np.count_nonzero(err > t))
    return out


def _value(kind: str, s: float, n: int) -> float:
    if n == 0:
        return math.nan
    return s / n if kind == "epe" else 100.0 * s / n


def evaluate_image(pred, gt, protocol: Protocol, valid=None, noc=None, name: Optional[str] = None) -> dict:
    """One row: ``{"name", metric: value, ..., "pixels": n}``; metrics NaN if no pixel is scored."""
    m = protocol.mask(gt, valid, noc)
    err, g = abs_error(pred, gt, m)
    sums = _sums(err, g, protocol.metrics)
    row = {"name": name if name is not None else ""}
    for n in protocol.metrics:
        row[n] = _value(_metric_kind(n)[0], sums[n], err.size)
    row["pixels"] = int(err.size)
    row["_sums"] = sums
    return row


class MetricAccumulator:
    """Collects per-image rows under one protocol and averages them the protocol's way.

    ``update(pred, gt, valid=None, noc=None, name=None)`` scores one image and returns its row;
    ``update_batch`` does it for (B, H, W) or (B, 1, H, W) stacks; ``summary()`` returns
    ``{metric: value, ..., "images": scored, "images_empty": skipped, "pixels": total,
    "protocol": describe()}``. Per-image averaging skips images with no scored pixel.
    """

    def __init__(self, protocol: Protocol):
        if not isinstance(protocol, Protocol):
            raise ValueError(f"protocol: expected a Protocol, got {type(protocol).__name__}")
        self.protocol = protocol
        self._rows: List[dict] = []

    def __len__(self) -> int:
        return len(self._rows)

    def reset(self) -> None:
        self._rows.clear()

    @property
    def rows(self) -> List[dict]:
        """Per-image rows (without the internal sums), in update order."""
        return [{k: v for k, v in r.items() if k != "_sums"} for r in self._rows]

    def update(self, pred, gt, valid=None, noc=None, name: Optional[str] = None) -> dict:
        row = evaluate_image(pred, gt, self.protocol, valid, noc, name if name is not None else str(len(self._rows)))
        self._rows.append(row)
        return {k: v for k, v in row.items() if k != "_sums"}

    def update_batch(self, preds, gts, valids=None, nocs=None, names: Optional[Sequence[str]] = None) -> List[dict]:
        preds, gts = _batch(preds, "preds"), _batch(gts, "gts")
        b = len(preds)
        if len(gts) != b:
            raise ValueError(f"gts: expected {b} images to match preds, got {len(gts)}")
        valids = _batch(valids, "valids") if valids is not None else [None] * b
        nocs = _batch(nocs, "nocs") if nocs is not None else [None] * b
        names = list(names) if names is not None else [None] * b
        if not (len(valids) == len(nocs) == len(names) == b):
            raise ValueError(f"valids, nocs, names: expected {b} entries each")
        return [self.update(p, g, v, n, nm) for p, g, v, n, nm in zip(preds, gts, valids, nocs, names)]

    def totals(self) -> Dict[str, float]:
        """The additive totals behind ``summary()``: per metric, the sum of the per-image values
        (per-image averaging) or of the per-pixel numerators (pooled), plus ``images``,
        ``images_empty`` and ``pixels``. Totals of disjoint shards (e.g. DDP ranks) add up
        key by key; ``summary_from_totals`` turns the sum into the summary."""
        proto = self.protocol
        scored = [r for r in self._rows if r["pixels"] > 0]
        out: Dict[str, float] = {}
        for n in proto.metrics:
            if proto.averaging == "pooled":
                out[n] = float(sum(r["_sums"][n] for r in scored))
            else:
                out[n] = float(sum(r[n] for r in scored))
        out["images"] = len(scored)
        out["images_empty"] = len(self._rows) - len(scored)
        out["pixels"] = int(sum(r["pixels"] for r in scored))
        return out

    def summary(self) -> dict:
        return summary_from_totals(self.protocol, self.totals())


def summary_from_totals(protocol: Protocol, totals: Dict[str, float]) -> dict:
    """``MetricAccumulator.summary()`` from its ``totals()`` (possibly summed over shards)."""
    if not isinstance(protocol, Protocol):
        raise ValueError(f"protocol: expected a Protocol, got {type(protocol).__name__}")
    missing = [k for k in (*protocol.metrics, "images", "pixels") if k not in totals]
    if missing:
        raise ValueError(f"totals: expected the keys of MetricAccumulator.totals(), missing {missing}")
    images, pixels = int(totals["images"]), int(totals["pixels"])
    out: dict = {}
    for n in protocol.metrics:
        if protocol.averaging == "pooled":
            out[n] = _value(_metric_kind(n)[0], float(totals[n]), pixels)
        else:
            out[n] = float(totals[n]) / images if images else math.nan
    out["images"] = images
    out["images_empty"] = int(totals.get("images_empty", 0))
    out["pixels"] = pixels
    out["protocol"] = protocol.describe()
    return out


def _batch(x, name: str) -> list:
    if isinstance(x, (list, tuple)):
        return list(x)
    if hasattr(x, "detach"):
        x = x.detach()
        if x.is_floating_point() and x.element_size() < 4:
            x = x.float()
        x = x.cpu().numpy()
    arr = np.asarray(x)
    if arr.ndim == 4 and arr.shape[1] == 1:
        arr = arr[:, 0]
    if arr.ndim == 2:
        arr = arr[None]
    if arr.ndim != 3:
        raise ValueError(f"{name}: expected (B, H, W), (B, 1, H, W) or a list of (H, W), got shape {arr.shape}")
    return list(arr)


def evaluate_batch(
    preds, gts, protocol: Protocol, valids=None, nocs=None, names: Optional[Sequence[str]] = None
) -> dict:
    """Score a set of images in one call: the accumulator's ``summary()`` plus ``"rows"`` (per-image rows)."""
    acc = MetricAccumulator(protocol)
    acc.update_batch(preds, gts, valids, nocs, names)
    out = acc.summary()
    out["rows"] = acc.rows
    return out

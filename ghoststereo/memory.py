"""A memory budget known before the work starts: the peak of predict/evaluate/demo from the input size.

``estimate_pair`` adds what one pair costs at its size (the decoded images, the network at the
size it runs at, the disparity and the largest writer) to the process's present resident memory;
``check_budget`` refuses, with the size, the estimate and the limit in one line, when the sum
exceeds the limit: ``--max-memory`` or, by default, what this process may grow to (its resident
memory plus 90 % of the machine's available memory, within a cgroup limit if one is set).

The per-pixel costs are measured peaks (docs/ROBUSTNESS.md has the table and the CPU), rounded
up: the estimate errs on the side of refusing.
"""

from __future__ import annotations

import math
import os
import re
import sys
from dataclasses import dataclass, field
from typing import Dict, Iterable, Optional, Sequence, Tuple

__all__ = [
    "MemoryBudgetError",
    "Estimate",
    "parse_size",
    "format_size",
    "available_bytes",
    "current_rss",
    "default_limit",
    "estimate_pair",
    "check_budget",
]

# Network peak above the loaded model, per padded input pixel: a fixed part (features, 2D decoder)
# and a part per disparity bin range px (the 4D cost volume and its hourglass).
NET_FIXED = 32 << 20
NET_BYTES_PER_PIXEL = 720.0
NET_BYTES_PER_PIXEL_PER_DISP = 0.6
# Writers run one after the other, so only the largest counts; bytes per pixel of the disparity.
WRITER_BYTES_PER_PIXEL = {"pfm": 8.0, "png16": 36.0, "npy": 4.0, "color": 120.0, "ply": 48.0}
IMAGE_BYTES_PER_PIXEL = 13.0  # both uint8 views (6) and one decode in flight (Pillow's 4-byte RGBX + copy)
DISP_BYTES_PER_PIXEL = 17.0  # the disparity, its unknown mask and the summary's temporaries
SGBM_BYTES_PER_PIXEL = 48.0
UPSAMPLE_BYTES_PER_PIXEL = 16.0  # --scale: the disparity brought back to full size
LR_CHECK_BYTES_PER_PIXEL = 24.0  # the mirrored pair and the right view's disparity
RUNTIME_BYTES = 300 << 20  # torch and the loaded network, when the estimate is made before either is in memory
AVAILABLE_FRACTION = 0.9
_SIZE_MULTIPLE = 32


class MemoryBudgetError(ValueError):
    """The estimated peak exceeds the limit; the message names the size, the estimate and the limit."""


_UNITS = {"": 1, "b": 1, "k": 1 << 10, "m": 1 << 20, "g": 1 << 30, "t": 1 << 40}


def parse_size(text: str) -> int:
    """``8G``, ``512M``, ``1.5GiB``, ``2e9`` (bytes) -> bytes; binary units (K = 1024)."""
    m = re.fullmatch(r"\s*([0-9]*\.?[0-9]+(?:[eE][+-]?[0-9]+)?)\s*([kKmMgGtT]?)(?:i?[bB])?\s*", str(text))
    if not m:
        raise ValueError(f"max-memory: expected a size such as 8G, 512M or 2e9 (bytes), got {text!r}")
    value = float(m.group(1)) * _UNITS[m.group(2).lower()]
    if not math.isfinite(value) or value < 1 << 20:
        raise ValueError(f"max-memory: expected at least 1M, got {text!r}")
    return int(value)


def format_size(n: float) -> str:
    for unit, scale in (("GiB", 1 << 30), ("MiB", 1 << 20)):
        if n >= scale or unit == "MiB":
            return f"{n / scale:.1f} {unit}"
    return f"{n:.0f} B"


def _meminfo(key: str) -> Optional[int]:
    try:
        with open("/proc/meminfo") as fh:
            for line in fh:
                if line.startswith(key + ":"):
                    return int(line.split()[1]) * 1024
    except (OSError, ValueError, IndexError):
        return None
    return None


def _cgroup_room() -> Optional[int]:
    """Bytes left under this process's cgroup v2 limit, None when there is none."""
    try:
        with open("/sys/fs/cgroup/memory.max") as fh:
            limit = fh.read().strip()
        if limit == "max":
            return None
        with open("/sys/fs/cgroup/memory.current") as fh:
            return max(0, int(limit) - int(fh.read().strip()))
    except (OSError, ValueError):
        return None


def available_bytes() -> int:
    """Memory this process could still take: MemAvailable, within the cgroup's room when smaller."""
    avail = _meminfo("MemAvailable")
    if avail is None:
        try:
            avail = os.sysconf("SC_AVPHYS_PAGES") * os.sysconf("SC_PAGE_SIZE")
        except (ValueError, OSError, AttributeError):
            avail = 8 << 30  # no way to ask: assume a small machine rather than none
    room = _cgroup_room()
    return min(avail, room) if room is not None else avail


def current_rss() -> int:
    """This process's resident memory now, in bytes (0 where /proc is absent)."""
    try:
        with open("/proc/self/statm") as fh:
            return int(fh.read().split()[1]) * os.sysconf("SC_PAGE_SIZE")
    except (OSError, ValueError, IndexError):
        return 0


def default_limit() -> int:
    """The process's resident memory plus ``AVAILABLE_FRACTION`` of the memory still available."""
    return current_rss() + int(AVAILABLE_FRACTION * available_bytes())


@dataclass
class Estimate:
    """An estimated peak: ``parts`` in bytes (``resident`` is what the process holds already)."""

    height: int
    width: int
    parts: Dict[str, float] = field(default_factory=dict)

    @property
    def total(self) -> int:
        return int(sum(self.parts.values()))

    def describe(self) -> str:
        return ", ".join(f"{k} {format_size(v)}" for k, v in self.parts.items() if v >= 1 << 20)


def _padded(n: int) -> int:
    return -(-n // _SIZE_MULTIPLE) * _SIZE_MULTIPLE


def estimate_pair(
    height: int,
    width: int,
    formats: Iterable[str] = ("pfm", "png16", "npy", "color"),
    method: str = "ghoststereo",
    max_disp: int = 192,
    scale: float = 1.0,
    lr_check: bool = False,
    resident: Optional[int] = None,
) -> Estimate:
    """The peak of predicting one ``height`` x ``width`` pair and writing ``formats``."""
    for name, v in (("height", height), ("width", width)):
        if isinstance(v, bool) or not isinstance(v, int) or v < 1:
            raise ValueError(f"{name}: expected a positive integer, got {v!r}")
    px = height * width
    sh, sw = max(1, round(height * scale)), max(1, round(width * scale))
    est = Estimate(height, width)
    est.parts["resident"] = current_rss() if resident is None else resident
    if resident is None and "torch" not in sys.modules and method != "sgbm":
        est.parts["runtime"] = RUNTIME_BYTES
    est.parts["images"] = IMAGE_BYTES_PER_PIXEL * px
    if method == "sgbm":
        est.parts["sgbm"] = SGBM_BYTES_PER_PIXEL * sh * sw
    else:
        net_px = _padded(sh) * _padded(sw)
        est.parts["network"] = NET_FIXED + net_px * (NET_BYTES_PER_PIXEL + NET_BYTES_PER_PIXEL_PER_DISP * max_disp)
    if lr_check:
        est.parts["lr_check"] = LR_CHECK_BYTES_PER_PIXEL * sh * sw
    if scale != 1:
        est.parts["upsample"] = UPSAMPLE_BYTES_PER_PIXEL * px
    est.parts["disparity"] = DISP_BYTES_PER_PIXEL * px
    # a grouped format (depth.pfm, conf.png16) costs what its file type costs
    writers = [WRITER_BYTES_PER_PIXEL.get(f.rsplit(".", 1)[-1], 0.0) for f in formats]
    est.parts["writers"] = max(writers, default=0.0) * px
    return est


def check_budget(est: Estimate, limit: Optional[int] = None, what: str = "pair") -> None:
    """Raise MemoryBudgetError when ``est`` exceeds ``limit`` (default: ``default_limit()``)."""
    explicit = limit is not None
    limit = default_limit() if limit is None else int(limit)
    if est.total <= limit:
        return
    source = (
        "--max-memory" if explicit else f"{AVAILABLE_FRACTION:.0%} of the available memory; --max-memory changes it"
    )
    hint = ""
    network = est.parts.get("network", 0.0)
    room = limit - (est.total - network)
    if network and room > NET_FIXED * 2:  # the network shrinks with --scale, the full-size outputs do not
        hint = f"; --scale {min(0.95, 0.9 * math.sqrt(room / network)):.2f} would fit"
    raise MemoryBudgetError(
        f"memory: the {est.width}x{est.height} {what} ({est.height * est.width / 1e6:.1f} Mpx) needs about "
        f"{format_size(est.total)} ({est.describe()}), more than the limit of {format_size(limit)} ({source}){hint}"
    )


def check_pairs(
    pairs,
    formats: Iterable[str],
    method: str = "ghoststereo",
    max_disp: int = 192,
    scale: float = 1.0,
    lr_check: bool = False,
    ply: bool = False,
    limit: Optional[int] = None,
    sizes: Optional[Sequence[Tuple[int, int]]] = None,
) -> Estimate:
    """Check the largest of ``pairs`` (sizes from the left images' headers, nothing decoded; or
    ``sizes``, their (w, h) as the caller read them) against the budget; returns its estimate."""
    from ghoststereo.data import io

    sizes = sizes if sizes is not None else [io.image_size(left) for left, _ in pairs]
    biggest = max(sizes, key=lambda wh: wh[0] * wh[1])
    formats = list(formats) + (["ply"] if ply else [])
    est = estimate_pair(biggest[1], biggest[0], formats, method, max_disp, scale, lr_check)
    check_budget(est, limit)
    return est

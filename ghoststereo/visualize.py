"""Pictures of disparity maps: a colour map, error maps and labelled side-by-side panels.

Colour map (``DISPARITY_COLORS``): piecewise-linear through dark blue, blue, cyan, green, yellow,
red and dark red at equal steps (sampled at ``LUT_STEPS`` steps per segment) from ``vmin`` to
``vmax``; values outside are clipped, unknown (non-finite) pixels are magenta (``UNKNOWN_COLOR``,
a colour the map never reaches). ``robust_range`` gives a map's own range (its 1st and 99th
percentiles), what ``ghoststereo predict`` colours by unless ``--color-range`` fixes one. The range
and unit are stored in the PNG's text metadata (keys ``disparity_vmin``, ``disparity_vmax``,
``disparity_unit``, ``colormap``); ``save_disparity_png`` writes the map row block by row block
(bounded memory, any size) with an optional labelled colour bar below it.

Error map (``error_map``): absolute error |pred - gt| in px in fixed bins, KITTI-devkit style:
< 0.5 dark blue, < 1 blue, < 2 light blue/green (2 px is the bad-2.0 threshold), < 4 yellow,
< 8 orange, >= 8 red; a missing prediction on valid ground truth is magenta; pixels without
ground truth are black.
"""

from __future__ import annotations

import os
import struct
import zlib
from pathlib import Path
from typing import Dict, Optional, Sequence, Union

import numpy as np
from PIL import Image, ImageDraw, ImageFont, PngImagePlugin

__all__ = [
    "DISPARITY_COLORS",
    "ERROR_BINS",
    "UNKNOWN_COLOR",
    "colorize_disparity",
    "robust_range",
    "save_disparity_png",
    "error_map",
    "colorbar",
    "side_by_side",
    "save_png",
    "label",
]

PathLike = Union[str, Path]

DISPARITY_COLORS = np.array(
    [
        [0, 0, 128],
        [0, 0, 255],
        [0, 255, 255],
        [0, 255, 0],
        [255, 255, 0],
        [255, 0, 0],
        [128, 0, 0],
    ],
    dtype=np.float64,
)

# (upper bound in px, colour); the last bound is +inf
ERROR_BINS = (
    (0.5, (49, 54, 149)),
    (1.0, (69, 117, 180)),
    (2.0, (116, 173, 209)),
    (4.0, (254, 224, 144)),
    (8.0, (244, 109, 67)),
    (np.inf, (215, 48, 39)),
)
MISSING_COLOR = (255, 0, 255)


UNKNOWN_COLOR = (255, 0, 255)  # red and blue both full: no colour of the map has that
LUT_STEPS = 1020  # per segment: finer than 8-bit colour, and every control point is an entry
_CHUNK_PIXELS = 1 << 20  # pixels per row block: bounds the float temporaries to a few MB


def _lut() -> np.ndarray:
    pos = np.arange(LUT_STEPS * (len(DISPARITY_COLORS) - 1) + 1) / LUT_STEPS
    i0 = np.minimum(pos.astype(np.int64), len(DISPARITY_COLORS) - 2)
    frac = (pos - i0)[:, None]
    return np.round(DISPARITY_COLORS[i0] * (1 - frac) + DISPARITY_COLORS[i0 + 1] * frac).astype(np.uint8)


_LUT = _lut()


def _check_range(vmin, vmax) -> None:
    if not (np.isfinite(vmin) and np.isfinite(vmax)):
        raise ValueError(f"vmin, vmax: expected finite numbers, got {vmin} and {vmax}")
    if not vmax > vmin:
        raise ValueError(f"vmax: expected vmax > vmin ({vmin}), got {vmax}")


def _colorize_rows(d: np.ndarray, vmin: float, vmax: float, unknown) -> np.ndarray:
    known = np.isfinite(d)
    t = (np.where(known, d, vmin).astype(np.float32) - np.float32(vmin)) * np.float32(1.0 / (vmax - vmin))
    idx = np.rint(np.clip(t, 0, 1) * np.float32(len(_LUT) - 1)).astype(np.int32)
    rgb = _LUT[idx]
    rgb[~known] = unknown
    return rgb


def colorize_disparity(disp, vmin: float = 0.0, vmax: float = 192.0, unknown=UNKNOWN_COLOR) -> np.ndarray:
    """HxW disparity -> HxWx3 uint8 with the colour map over [vmin, vmax]; unknown -> ``unknown``."""
    d = np.asarray(disp)
    if d.ndim != 2:
        raise ValueError(f"disp: expected an HxW map, got shape {d.shape}")
    _check_range(vmin, vmax)
    out = np.empty(d.shape + (3,), np.uint8)
    step = max(1, _CHUNK_PIXELS // max(d.shape[1], 1))
    for y in range(0, d.shape[0], step):
        out[y : y + step] = _colorize_rows(d[y : y + step], vmin, vmax, unknown)
    return out


def robust_range(disp, low: float = 1.0, high: float = 99.0, max_samples: int = 1 << 22):
    """(vmin, vmax): the ``low`` and ``high`` percentiles of the finite values of ``disp``, on a
    regular sample of at most ``max_samples`` pixels for larger maps (no copy of the whole map).
    (0, 1) when nothing is finite; a constant map gets +-0.5 around its value."""
    d = np.asarray(disp)
    if d.ndim != 2:
        raise ValueError(f"disp: expected an HxW map, got shape {d.shape}")
    if not 0 <= low < high <= 100:
        raise ValueError(f"low, high: expected 0 <= low < high <= 100, got {low} and {high}")
    flat = d.reshape(-1)
    sample = flat[:: max(1, -(-flat.size // max_samples))]
    sample = sample[np.isfinite(sample)]
    if sample.size == 0:
        return 0.0, 1.0
    lo, hi = (float(v) for v in np.percentile(sample.astype(np.float64), [low, high]))
    if not hi > lo:
        return lo - 0.5, lo + 0.5
    return lo, hi


def _png_chunk(kind: bytes, data: bytes) -> bytes:
    return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data) & 0xFFFFFFFF)


def _text_chunk(key: str, value: str) -> bytes:
    return _png_chunk(
        b"tEXt", str(key)[:79].encode("latin-1", "replace") + b"\0" + str(value).encode("latin-1", "replace")
    )


def save_disparity_png(
    path: PathLike,
    disp,
    vmin: float,
    vmax: float,
    metadata: Optional[Dict[str, str]] = None,
    color_bar: bool = False,
    unit: str = "px",
) -> None:
    """Write ``colorize_disparity(disp, vmin, vmax)`` as an 8-bit RGB PNG a block of rows at a time
    (memory a few MB whatever the map's size), with ``metadata`` as tEXt chunks and, with
    ``color_bar``, a labelled colour bar (ticks in ``unit``) below the map; atomically, as ``save_png``."""
    d = np.asarray(disp)
    if d.ndim != 2 or 0 in d.shape:
        raise ValueError(f"disp: expected a non-empty HxW map, got shape {d.shape}")
    _check_range(vmin, vmax)
    h, w = d.shape
    bar = None
    if color_bar:
        bar = colorbar(w, vmin, vmax, unit=unit)
        bar = np.concatenate([np.full((4, w, 3), 255, np.uint8), bar])
    rows_total = h + (0 if bar is None else bar.shape[0])
    path = Path(path)
    tmp = temp_file_beside(path)
    try:
        with open(tmp, "wb") as f:
            f.write(b"\x89PNG\r\n\x1a\n")
            f.write(_png_chunk(b"IHDR", struct.pack(">IIBBBBB", w, rows_total, 8, 2, 0, 0, 0)))
            for k, v in (metadata or {}).items():
                f.write(_text_chunk(k, v))
            z = zlib.compressobj(6)
            prev = np.zeros((1, w * 3), np.uint8)
            step = max(1, _CHUNK_PIXELS // w)

            def blocks():
                for y in range(0, h, step):
                    yield colorize_disparity(d[y : y + step], vmin, vmax)
                if bar is not None:
                    yield bar

            for rgb in blocks():
                rows = rgb.reshape(rgb.shape[0], w * 3)
                # PNG filter 2 ("Up"): each row minus the one above, modulo 256; smooth maps become mostly zeros
                up = np.empty((rows.shape[0], w * 3 + 1), np.uint8)
                up[:, 0] = 2
                np.subtract(rows, np.concatenate([prev, rows[:-1]]), out=up[:, 1:])
                prev = rows[-1:].copy()
                data = z.compress(up.tobytes())
                if data:
                    f.write(_png_chunk(b"IDAT", data))
            f.write(_png_chunk(b"IDAT", z.flush()))
            f.write(_png_chunk(b"IEND", b""))
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def error_map(pred, gt, valid=None) -> np.ndarray:
    """Colour the absolute error in the fixed ``ERROR_BINS``; missing predictions magenta, no ground truth black."""
    p = np.asarray(pred, dtype=np.float64)
    g = np.asarray(gt, dtype=np.float64)
    if p.shape != g.shape or p.ndim != 2:
        raise ValueError(f"pred: expected an HxW map of the ground truth's shape {g.shape}, got {p.shape}")
    has_gt = np.isfinite(g) if valid is None else (np.asarray(valid, dtype=bool) & np.isfinite(g))
    out = np.zeros(p.shape + (3,), dtype=np.uint8)
    missing = has_gt & ~np.isfinite(p)
    err = np.abs(np.where(np.isfinite(p), p, 0) - np.where(has_gt, g, 0))
    lower = 0.0
    for upper, color in ERROR_BINS:
        out[has_gt & ~missing & (err >= lower) & (err < upper)] = color
        lower = upper
    out[missing] = MISSING_COLOR
    return out


def _font(size: int = 14):
    try:
        return ImageFont.load_default(size=size)
    except TypeError:  # Pillow < 10.1 has one fixed-size default font
        return ImageFont.load_default()


def label(image: np.ndarray, text: str) -> np.ndarray:
    """Put a caption bar above an RGB image (text height 1/40 of the width, at least 14 px)."""
    img = np.asarray(image)
    size = max(14, img.shape[1] // 40)  # readable on large pictures, 14 px minimum
    bar_h = size + 8
    out = Image.new("RGB", (img.shape[1], img.shape[0] + bar_h), (255, 255, 255))
    out.paste(Image.fromarray(img), (0, bar_h))
    ImageDraw.Draw(out).text((4, 3), text, fill=(0, 0, 0), font=_font(size))
    return np.asarray(out)


def colorbar(
    width: int, vmin: float = 0.0, vmax: float = 192.0, height: int = 40, ticks: int = 5, unit: str = "px"
) -> np.ndarray:
    """A horizontal colour bar for ``colorize_disparity`` with tick labels in ``unit``."""
    ramp = np.linspace(vmin, vmax, max(width, 2))[None, :].repeat(16, axis=0)
    out = Image.new("RGB", (width, height), (255, 255, 255))
    out.paste(Image.fromarray(colorize_disparity(ramp, vmin, vmax)), (0, 0))
    draw = ImageDraw.Draw(out)
    font = _font(12)
    for i in range(ticks):
        v = vmin + (vmax - vmin) * i / (ticks - 1)
        x = int(round((width - 1) * i / (ticks - 1)))
        draw.line([(x, 16), (x, 20)], fill=(0, 0, 0))
        text = f"{v:.4g}" + (f" {unit}" if i == ticks - 1 else "")
        tw = draw.textlength(text, font=font)
        draw.text((min(max(x - tw / 2, 0), width - tw), 21), text, fill=(0, 0, 0), font=font)
    return np.asarray(out)


def side_by_side(
    images: Sequence[np.ndarray], labels: Optional[Sequence[str]] = None, columns: Optional[int] = None, gap: int = 4
) -> np.ndarray:
    """Tile RGB images (each optionally captioned) in a grid of ``columns``; each row as tall as its tallest tile, each column as wide as its widest; tiles top-left aligned."""
    if not images:
        raise ValueError("images: expected at least one image")
    tiles = [label(im, labels[i]) if labels else np.asarray(im) for i, im in enumerate(images)]
    tiles = [np.repeat(t[:, :, None], 3, axis=2) if t.ndim == 2 else t[:, :, :3] for t in tiles]
    cols = columns or len(tiles)
    rows = (len(tiles) + cols - 1) // cols
    row_h = [max(t.shape[0] for t in tiles[r * cols : (r + 1) * cols]) for r in range(rows)]
    col_w = [max(t.shape[1] for t in tiles[c::cols]) for c in range(cols)]
    out = np.full((sum(row_h) + (rows - 1) * gap, sum(col_w) + (cols - 1) * gap, 3), 255, np.uint8)
    for i, t in enumerate(tiles):
        r, c = divmod(i, cols)
        y, x = sum(row_h[:r]) + r * gap, sum(col_w[:c]) + c * gap
        out[y : y + t.shape[0], x : x + t.shape[1]] = t
    return out


def temp_file_beside(final: PathLike) -> str:
    """Create an empty temporary file in ``final``'s folder with the permissions a normal file gets
    (0666 minus the umask, unlike ``mkstemp``'s 0600), for write-then-rename."""
    final = Path(final)
    for _ in range(100):
        tmp = final.parent / f".{final.name}.{os.getpid()}.{os.urandom(4).hex()}.tmp"
        try:
            os.close(os.open(tmp, os.O_CREAT | os.O_EXCL | os.O_WRONLY, 0o666))
            return str(tmp)
        except FileExistsError:
            continue
    raise OSError(f"cannot create a temporary file beside {final}")


def save_png(path: PathLike, image: np.ndarray, metadata: Optional[Dict[str, str]] = None) -> None:
    """Write an 8-bit RGB (or 16-bit grey) PNG atomically: a temporary file in the same folder, then rename."""
    path = Path(path)
    info = PngImagePlugin.PngInfo()
    for k, v in (metadata or {}).items():
        info.add_text(str(k), str(v))
    tmp = temp_file_beside(path)
    try:
        Image.fromarray(np.asarray(image)).save(tmp, format="PNG", pnginfo=info)
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def disparity_png_metadata(vmin: float, vmax: float, unit: str = "px", source: Optional[str] = None) -> Dict[str, str]:
    """The colour PNG's tEXt keys: the range ``vmin``..``vmax`` in ``unit``, where it came from, the colour map."""
    meta = {"disparity_vmin": f"{vmin:.6g}", "disparity_vmax": f"{vmax:.6g}", "disparity_unit": unit}
    if source:
        meta["disparity_range"] = source
    meta["colormap"] = (
        "ghoststereo piecewise-linear darkblue-blue-cyan-green-yellow-red-darkred, clipped to the "
        "range; magenta (255,0,255) = unknown"
    )
    return meta

"""Pictures of disparity maps: a fixed colour map, error maps and labelled side-by-side panels.

Colour map (``DISPARITY_COLORS``): piecewise-linear through dark blue, blue, cyan, green, yellow,
red and dark red at equal steps, from ``vmin`` (default 0 px) to ``vmax`` (default: the model's
``max_disp``, 192 px, so colours mean the same disparity in every picture); values outside are
clipped, unknown (non-finite) pixels are black. The range is stored in the PNG's text metadata
(keys ``disparity_vmin``, ``disparity_vmax``, ``colormap``) and panels get a labelled colour bar.

Error map (``error_map``): absolute error |pred - gt| in px in fixed bins, KITTI-devkit style:
< 0.5 dark blue, < 1 blue, < 2 light blue/green (2 px is the bad-2.0 threshold), < 4 yellow,
< 8 orange, >= 8 red; a missing prediction on valid ground truth is magenta; pixels without
ground truth are black.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Dict, Optional, Sequence, Union

import numpy as np
from PIL import Image, ImageDraw, ImageFont, PngImagePlugin

__all__ = ["DISPARITY_COLORS", "ERROR_BINS", "colorize_disparity", "error_map", "colorbar",
           "side_by_side", "save_png", "label"]

PathLike = Union[str, Path]

DISPARITY_COLORS = np.array([
    [0, 0, 128], [0, 0, 255], [0, 255, 255], [0, 255, 0], [255, 255, 0], [255, 0, 0], [128, 0, 0],
], dtype=np.float64)

# (upper bound in px, colour); the last bound is +inf
ERROR_BINS = (
    (0.5, (49, 54, 149)), (1.0, (69, 117, 180)), (2.0, (116, 173, 209)),
    (4.0, (254, 224, 144)), (8.0, (244, 109, 67)), (np.inf, (215, 48, 39)),
)
MISSING_COLOR = (255, 0, 255)


def colorize_disparity(disp, vmin: float = 0.0, vmax: float = 192.0) -> np.ndarray:
    """HxW disparity -> HxWx3 uint8 with the fixed colour map over [vmin, vmax]; unknown -> black."""
    d = np.asarray(disp, dtype=np.float64)
    if d.ndim != 2:
        raise ValueError(f"disp: expected an HxW map, got shape {d.shape}")
    if not vmax > vmin:
        raise ValueError(f"vmax: expected vmax > vmin ({vmin}), got {vmax}")
    known = np.isfinite(d)
    t = np.clip((np.where(known, d, vmin) - vmin) / (vmax - vmin), 0.0, 1.0)
    pos = t * (len(DISPARITY_COLORS) - 1)
    i0 = np.minimum(np.floor(pos).astype(np.int64), len(DISPARITY_COLORS) - 2)
    frac = (pos - i0)[..., None]
    rgb = DISPARITY_COLORS[i0] * (1 - frac) + DISPARITY_COLORS[i0 + 1] * frac
    rgb[~known] = 0
    return np.round(rgb).astype(np.uint8)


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


def colorbar(width: int, vmin: float = 0.0, vmax: float = 192.0, height: int = 40, ticks: int = 5) -> np.ndarray:
    """A horizontal colour bar for ``colorize_disparity`` with tick labels in px."""
    ramp = np.linspace(vmin, vmax, max(width, 2))[None, :].repeat(16, axis=0)
    out = Image.new("RGB", (width, height), (255, 255, 255))
    out.paste(Image.fromarray(colorize_disparity(ramp, vmin, vmax)), (0, 0))
    draw = ImageDraw.Draw(out)
    font = _font(12)
    for i in range(ticks):
        v = vmin + (vmax - vmin) * i / (ticks - 1)
        x = int(round((width - 1) * i / (ticks - 1)))
        draw.line([(x, 16), (x, 20)], fill=(0, 0, 0))
        text = f"{v:g}" + (" px" if i == ticks - 1 else "")
        tw = draw.textlength(text, font=font)
        draw.text((min(max(x - tw / 2, 0), width - tw), 21), text, fill=(0, 0, 0), font=font)
    return np.asarray(out)


def side_by_side(images: Sequence[np.ndarray], labels: Optional[Sequence[str]] = None,
                 columns: Optional[int] = None, gap: int = 4) -> np.ndarray:
    """Tile RGB images (each optionally captioned) in a grid of ``columns``; each row as tall as its tallest tile, each column as wide as its widest; tiles top-left aligned."""
    if not images:
        raise ValueError("images: expected at least one image")
    tiles = [label(im, labels[i]) if labels else np.asarray(im) for i, im in enumerate(images)]
    tiles = [np.repeat(t[:, :, None], 3, axis=2) if t.ndim == 2 else t[:, :, :3] for t in tiles]
    cols = columns or len(tiles)
    rows = (len(tiles) + cols - 1) // cols
    row_h = [max(t.shape[0] for t in tiles[r * cols:(r + 1) * cols]) for r in range(rows)]
    col_w = [max(t.shape[1] for t in tiles[c::cols]) for c in range(cols)]
    out = np.full((sum(row_h) + (rows - 1) * gap, sum(col_w) + (cols - 1) * gap, 3), 255, np.uint8)
    for i, t in enumerate(tiles):
        r, c = divmod(i, cols)
        y, x = sum(row_h[:r]) + r * gap, sum(col_w[:c]) + c * gap
        out[y:y + t.shape[0], x:x + t.shape[1]] = t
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


def disparity_png_metadata(vmin: float, vmax: float) -> Dict[str, str]:
    return {"disparity_vmin": f"{vmin:g}", "disparity_vmax": f"{vmax:g}", "disparity_unit": "px",
            "colormap": "ghoststereo piecewise-linear darkblue-blue-cyan-green-yellow-red-darkred; black = unknown"}

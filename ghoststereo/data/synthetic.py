"""Procedural stereo scenes with exact ground truth, for training and tests without any download.

A scene is a stack of textured surface layers seen by a rectified pair:

- a background surface covering the whole view: slanted plane (ground-plane-like vertical
  gradient, horizontal slant) and optionally a curved (quadratic) term;
- foreground shapes (ellipses, blobs, convex polygons, rotated rectangles, rings with holes),
  each a slanted plane at its own disparity, nearer than what is behind it;
- thin structures (1-4 px bars, fences of repeated bars).

Each layer has a texture fixed to its surface (so a point looks the same in both views):
scikit-image's bundled photographs (astronaut, coffee, chelsea, rocket, camera, brick, grass, ...),
multi-scale noise, repetitive patterns (stripes, checkers, grids) or flat colour, with its own
affine mapping, tint and shading ramp.

Rendering is a per-pixel z-buffer in each view: disparity is larger for nearer surfaces, so every
pixel shows the layer with the largest disparity covering it. In the right view a layer is
sampled by inverting ``x_r = x_l - d(x_l, y)`` (Newton, exact for planes), so occlusions and
disocclusions are geometrically correct. The left-view disparity is the ground truth; ``noc`` marks
left pixels whose point is visible in the right view (both right pixels around ``x - d`` show the same
layer and lie inside the image). Photometric differences (gain, gamma, bias, colour balance,
noise, a mild optical blur half the time) are applied per view after rendering.

Every sample is a pure function of ``(seed, index)``.
"""

from __future__ import annotations

import functools
import math
import numbers
import warnings
from typing import Callable, List, Optional, Sequence, Tuple

import numpy as np
import torch
import torch.nn.functional as F
from torch.utils.data import Dataset

__all__ = ["SyntheticStereo", "photo_textures", "procedural_textures", "warp_right_to_left"]

_PHOTOS = (
    "astronaut",
    "coffee",
    "chelsea",
    "rocket",
    "camera",
    "brick",
    "grass",
    "gravel",
    "immunohistochemistry",
    "hubble_deep_field",
    "retina",
    "page",
    "moon",
    "text",
    "coins",
    "cell",
    "logo",
)


def _as_rgb_float(img: np.ndarray, max_side: int) -> np.ndarray:
    img = np.asarray(img)
    if img.dtype == bool:
        img = img.astype(np.uint8) * 255
    if img.ndim == 2:
        img = np.repeat(img[:, :, None], 3, axis=2)
    img = img[:, :, :3]
    step = int(math.ceil(max(img.shape[:2]) / max_side))
    if step > 1:
        h, w = (img.shape[0] // step) * step, (img.shape[1] // step) * step
        img = img[:h, :w].reshape(h // step, step, w // step, step, 3).mean(axis=(1, 3))
    return np.ascontiguousarray(img, dtype=np.float32) / 255.0 if img.dtype != np.float32 else img / 255.0


@functools.lru_cache(maxsize=2)
def _photo_bank(max_side: int) -> Tuple[np.ndarray, ...]:
    out = []
    for t in _load_photos(max_side):
        t.setflags(write=False)  # shared between datasets: read-only
        out.append(t)
    return tuple(out)


def photo_textures(max_side: int = 512) -> List[np.ndarray]:
    """scikit-image's bundled photographs as read-only float32 RGB in [0, 1] (none without scikit-image).

    Decoded once per process (a read-only cache; decoding takes about a second). The Motorcycle
    stereo pair is deliberately left out: it is the evaluation/demo pair.
    """
    return list(_photo_bank(int(max_side)))


def _load_photos(max_side: int) -> List[np.ndarray]:
    try:
        from skimage import data as skdata
    except ImportError:
        # the scenes still render, but not the ones the shipped weights were trained on
        warnings.warn(
            "scikit-image is not installed: synthetic scenes use procedural textures only, and differ "
            "from the shipped run's (pip install 'ghoststereo[demo]')",
            RuntimeWarning,
            stacklevel=3,
        )
        return []
    out = []
    for name in _PHOTOS:
        try:
            out.append(_as_rgb_float(getattr(skdata, name)(), max_side))
        except Exception:  # a file that needs an optional downloader (pooch) in some versions: skip it
            continue
    return out


def _upsample(grid: np.ndarray, size: int) -> np.ndarray:
    """Bilinear periodic upsampling of a small (g, g, C) grid to (size, size, C)."""
    g = grid.shape[0]
    t = np.arange(size, dtype=np.float32) * (g / size)
    i0 = np.floor(t).astype(np.int64)
    f = (t - i0)[:, None]
    i1 = (i0 + 1) % g
    rows = grid[i0] * (1 - f)[:, :, None] + grid[i1] * f[:, :, None]
    cols = rows[:, i0] * (1 - f.T)[:, :, None] + rows[:, i1] * f.T[:, :, None]
    return cols


def procedural_textures(seed: int = 0, size: int = 256) -> List[np.ndarray]:
    """Seeded noise and repetitive textures, float32 RGB (size, size, 3) in [0, 1]."""
    rng = np.random.default_rng(seed)
    out = []
    for k in range(6):  # multi-scale value noise with different spectral slopes
        tex = np.zeros((size, size, 3), np.float32)
        slope = 0.4 + 0.25 * k
        for octave in range(1, 7):
            g = 2 ** (octave + 1)
            if g > size:
                break
            tex += _upsample(rng.standard_normal((g, g, 3)).astype(np.float32), size) * (2.0 ** (-slope * octave))
        tex -= tex.mean()
        tex /= tex.std() * 4 + 1e-6
        out.append(np.clip(tex + 0.5, 0, 1))
    y, x = np.mgrid[0:size, 0:size].astype(np.float32)
    for period in (6, 11, 23):
        stripes = 0.5 + 0.45 * np.sin(2 * np.pi * x / period)
        out.append(np.repeat(stripes[:, :, None], 3, axis=2))
        checker = ((x // period + y // period) % 2).astype(np.float32) * 0.8 + 0.1
        out.append(np.repeat(checker[:, :, None], 3, axis=2))
        grid = np.where((x % period < 2) | (y % period < 2), 0.15, 0.85).astype(np.float32)
        out.append(np.repeat(grid[:, :, None], 3, axis=2))
    # hard-edged patterns are softened (about a 1-texel Gaussian), as a lens would: point-sampling a
    # step would alias and make the two views disagree by more than sub-pixel interpolation can fix
    return [np.ascontiguousarray(_soften(t) if i >= 6 else t, dtype=np.float32) for i, t in enumerate(out)]


def _soften(t: np.ndarray, passes: int = 2) -> np.ndarray:
    for _ in range(passes):
        for axis in (0, 1):
            t = 0.25 * np.roll(t, 1, axis) + 0.5 * t + 0.25 * np.roll(t, -1, axis)
    return t


class _Layer:
    """One surface: its disparity function, its silhouette in left coordinates and its appearance."""

    __slots__ = (
        "a",
        "b",
        "c",
        "qx",
        "qy",
        "cx",
        "cy",
        "lo",
        "hi",
        "shape",
        "box",
        "tex",
        "tex_a",
        "tex_t",
        "gain",
        "bias",
        "shade",
    )

    def disparity(self, x, y):
        dx, dy = x - self.cx, y - self.cy
        d = self.a + self.b * dx + self.c * dy
        if self.qx or self.qy:
            d = d + self.qx * dx * dx + self.qy * dy * dy
        return np.clip(d, self.lo, self.hi)

    def ddx(self, x, y):
        g = self.b + 2 * self.qx * (x - self.cx) if self.qx else np.full_like(x, self.b)
        d = self.disparity(x, y)
        return np.where((d <= self.lo) | (d >= self.hi), 0.0, g).astype(np.float32)

    def left_x(self, xr, y):
        """Solve ``x_l - d(x_l, y) = x_r`` for x_l (Newton; |dd/dx| <= 0.5 keeps it well posed)."""
        if self.qx or self.qy:
            xl, steps = xr + self.disparity(xr, y), 4
        else:  # a plane: the closed form, with one Newton step that only matters where d is clipped
            xl, steps = (xr + self.a - self.b * self.cx + self.c * (y - self.cy)) / (1.0 - self.b), 1
        for _ in range(steps):
            f = xl - self.disparity(xl, y) - xr
            xl = xl - f / (1.0 - self.ddx(xl, y))
        return xl

    def covers(self, u, v):
        kind, p = self.shape
        if kind == "all":
            return np.ones(u.shape, bool)
        cx, cy, cos, sin = p["cx"], p["cy"], p["cos"], p["sin"]
        du, dv = u - cx, v - cy
        ru = du * cos + dv * sin
        rv = -du * sin + dv * cos
        if kind == "ellipse":
            return (ru / p["ra"]) ** 2 + (rv / p["rb"]) ** 2 <= 1.0
        if kind == "ring":
            e = (ru / p["ra"]) ** 2 + (rv / p["rb"]) ** 2
            return (e <= 1.0) & (e >= p["hole"] ** 2)
        if kind == "blob":
            r = np.sqrt((ru / p["ra"]) ** 2 + (rv / p["rb"]) ** 2)
            phi = np.arctan2(rv, ru)
            bound = 1.0 + sum(amp * np.cos(k * phi + ph) for k, amp, ph in p["harm"])
            return r <= bound
        if kind == "rect":
            return (np.abs(ru) <= p["ra"]) & (np.abs(rv) <= p["rb"])
        if kind == "polygon":
            m = (ru / (1.2 * p["ra"])) ** 2 + (
                rv / (1.2 * p["rb"])
            ) ** 2 <= 1.0  # bounded even if the normals leave a gap
            for nx, ny, off in p["edges"]:
                m &= ru * nx + rv * ny <= off
            return m
        if kind == "fence":
            period, width = p["period"], p["width"]
            inside = (np.abs(ru) <= p["ra"]) & (np.abs(rv) <= p["rb"])
            return inside & (np.mod(ru, period) < width)
        raise ValueError(f"shape: unknown kind {kind!r}")


def _build_atlas(textures: Sequence[np.ndarray]):
    """All textures and their 2x box-filtered copies stacked in one (1, 3, Ha, Wa) float32 image.

    Strongly minified layers sample the filtered copy so the rendered views stay band-limited like a
    real camera's (and warping between the views stays exact). Each texture gets a replicated row and
    column of padding so bilinear reads at its last texel never touch its neighbour.
    Returns ``(atlas, row_offset, width, height)``.
    """
    textures = list(textures) + [_halve(t) for t in textures]
    wa = max(t.shape[1] for t in textures) + 1
    rows, off, ws, hs = [], [], [], []
    total = 0
    for t in textures:
        padded = np.pad(np.asarray(t, np.float32), ((0, 1), (0, wa - t.shape[1]), (0, 0)), mode="edge")
        rows.append(padded)
        off.append(total)
        ws.append(t.shape[1])
        hs.append(t.shape[0])
        total += padded.shape[0]
    atlas = torch.from_numpy(np.ascontiguousarray(np.concatenate(rows, axis=0).transpose(2, 0, 1)))[None]
    return atlas, np.array(off, np.float32), np.array(ws, np.float32), np.array(hs, np.float32)


@functools.lru_cache(maxsize=1)
def _default_patterns() -> Tuple[np.ndarray, ...]:
    return tuple(procedural_textures(0))


@functools.lru_cache(maxsize=1)
def _default_atlas():
    return _build_atlas(tuple(photo_textures()) + _default_patterns())


def _halve(t: np.ndarray) -> np.ndarray:
    h, w = (t.shape[0] // 2) * 2, (t.shape[1] // 2) * 2
    return t[:h, :w].reshape(h // 2, 2, w // 2, 2, 3).mean(axis=(1, 3)).astype(np.float32)


def _reflect(t: np.ndarray, last: np.ndarray) -> np.ndarray:
    """Mirror-tile a coordinate into [0, last] (triangle wave); floor-based, much faster than np.mod."""
    period = 2.0 * last
    t = t - period * np.floor(t / period)
    return np.minimum(np.where(t > last, period - t, t), last)


def _blur3(img: np.ndarray, t: np.float32) -> np.ndarray:
    """Separable [t, 1 - 2t, t] blur (t <= 0.5) with edge replication."""
    out = img * (1 - 2 * t)
    out[1:] += t * img[:-1]
    out[:-1] += t * img[1:]
    out[0] += t * img[0]
    out[-1] += t * img[-1]
    res = out * (1 - 2 * t)
    res[:, 1:] += t * out[:, :-1]
    res[:, :-1] += t * out[:, 1:]
    res[:, 0] += t * out[:, 0]
    res[:, -1] += t * out[:, -1]
    return res


def _to_uint8(img: np.ndarray) -> np.ndarray:
    return (np.clip(img, 0.0, 1.0) * 255.0 + 0.5).astype(np.uint8)


def warp_right_to_left(right: np.ndarray, disp: np.ndarray) -> Tuple[np.ndarray, np.ndarray]:
    """Reconstruct the left view by sampling ``right`` at ``x - disp`` (linear in x).

    Returns ``(image float32 (H, W, C), inside bool (H, W))``; ``inside`` is False where ``x - d``
    leaves the image.
    """
    right = np.asarray(right, dtype=np.float32)
    if right.ndim == 2:
        right = right[:, :, None]
    h, w = disp.shape
    xs = np.arange(w, dtype=np.float32)[None, :] - disp
    inside = (xs >= 0) & (xs <= w - 1)
    xc = np.clip(xs, 0, w - 1)
    x0 = np.floor(xc).astype(np.int64)
    x1 = np.minimum(x0 + 1, w - 1)
    f = (xc - x0)[:, :, None]
    rows = np.arange(h)[:, None]
    img = right[rows, x0] * (1 - f) + right[rows, x1] * f
    return img.astype(np.float32), inside


class SyntheticStereo(Dataset):
    """Procedural stereo pairs with exact disparity and occlusion ground truth.

    Args:
        length: number of samples.
        size: (H, W) of each pair.
        max_disp: disparities lie in ``[min_disp, max_disp)`` (background near ``max_disp * Beta(1, 7)``,
            foreground layers in front of it, between that and max_disp).
        seed: sample ``i`` is a pure function of ``(seed, i)``.
        transform: optional callable applied to the sample dict.
        num_layers: inclusive range of foreground shapes per scene.
        thin: add thin bars and fences.
        curved: allow a quadratic term on the background surface.
        photometric: per-view blur / gain / gamma / bias / colour balance / noise (off = both views render
            the same radiance, which is what the warping test checks).
        min_disp: smallest disparity (> 0, so every pixel passes the ``0 < gt`` rule).
        textures: optional list of float32 RGB (H, W, 3) textures in [0, 1] replacing the default
            bank (scikit-image photos + procedural noise / stripes / checkers / grids).
        range_scale: optional ``(lo, hi)`` with ``0 < lo <= hi <= 1``: each scene then has its own top
            disparity ``max_disp * s``, ``s`` log-uniform in ``[lo, hi]``, and every other draw scaled to it.
            Real scenes put most pixels far below a network's 192 levels; this moves the mass there
            while keeping some scenes over the whole range. ``None`` (default) and ``(1, 1)`` give the
            same scenes as before the option existed.

    Each item: ``left``/``right`` uint8 (H, W, 3), ``disp`` float32 (H, W), ``valid`` (all True: the
    disparity is known everywhere, occluded pixels included), ``noc`` bool (visible in the right
    view), ``name`` ``"synthetic_<seed>_<index>"``.
    """

    def __init__(
        self,
        length: int,
        size: Tuple[int, int] = (256, 512),
        max_disp: float = 192,
        seed: int = 0,
        transform: Optional[Callable[[dict], dict]] = None,
        num_layers: Tuple[int, int] = (3, 10),
        thin: bool = True,
        curved: bool = True,
        photometric: bool = True,
        min_disp: float = 0.5,
        textures: Optional[Sequence[np.ndarray]] = None,
        range_scale: Optional[Tuple[float, float]] = None,
    ):
        if int(length) != length or length < 0:
            raise ValueError(f"length: expected an integer >= 0, got {length}")
        if len(size) != 2 or min(size) < 8:
            raise ValueError(f"size: expected (H, W) with both >= 8, got {size}")
        if not 0 < min_disp < max_disp:
            raise ValueError(f"max_disp, min_disp: expected 0 < min_disp < max_disp, got {min_disp}, {max_disp}")
        if max_disp >= size[1]:
            raise ValueError(f"max_disp: expected less than the width {size[1]}, got {max_disp}")
        if len(num_layers) != 2 or not 0 <= num_layers[0] <= num_layers[1]:
            raise ValueError(f"num_layers: expected (lo, hi) with 0 <= lo <= hi, got {num_layers}")
        if range_scale is not None:
            ok = (
                isinstance(range_scale, (tuple, list))
                and len(range_scale) == 2
                and all(isinstance(v, numbers.Real) and not isinstance(v, bool) for v in range_scale)
            )
            if not ok or not 0 < range_scale[0] <= range_scale[1] <= 1:
                raise ValueError(f"range_scale: expected (lo, hi) with 0 < lo <= hi <= 1, got {range_scale!r}")
            if max_disp * range_scale[0] <= min_disp + 1:
                raise ValueError(
                    f"range_scale: the smallest top disparity max_disp * lo = {max_disp * range_scale[0]:g} "
                    f"must exceed min_disp + 1 = {min_disp + 1:g}"
                )
            range_scale = (float(range_scale[0]), float(range_scale[1]))
        self.range_scale = range_scale
        if transform is not None and not callable(transform):
            raise ValueError(f"transform: expected a callable, got {type(transform).__name__}")
        self.length, self.size = int(length), (int(size[0]), int(size[1]))
        self.max_disp, self.min_disp, self.seed = float(max_disp), float(min_disp), int(seed)
        self.transform, self.num_layers = transform, (int(num_layers[0]), int(num_layers[1]))
        self.thin, self.curved, self.photometric = thin, curved, photometric
        if textures is None:
            self.photos, self.patterns = photo_textures(), list(_default_patterns())
        else:
            self.photos, self.patterns = [np.asarray(t, np.float32) for t in textures], []
            if not self.photos:
                raise ValueError("textures: expected at least one texture")
            for t in self.photos:
                if t.ndim != 3 or t.shape[2] != 3 or min(t.shape[:2]) < 4:
                    raise ValueError(f"textures: expected (H, W, 3) float arrays of at least 4x4, got shape {t.shape}")
        self._n_tex = len(self.photos) + len(self.patterns)
        self._custom = textures is not None
        self._set_atlas(_default_atlas() if not self._custom else _build_atlas(tuple(self.photos)))

    def _set_atlas(self, atlas) -> None:
        self._atlas, self._atlas_off, self._atlas_w, self._atlas_h = atlas

    def __getstate__(self):
        # DataLoader workers started with "spawn" receive a pickled copy: the default texture bank
        # (~100 MB) is rebuilt there from scikit-image's files instead of being serialised
        state = dict(self.__dict__)
        if not self._custom:
            for k in ("_atlas", "_atlas_off", "_atlas_w", "_atlas_h", "photos", "patterns"):
                state.pop(k)
        return state

    def __setstate__(self, state):
        self.__dict__.update(state)
        if not self._custom:
            self.photos, self.patterns = photo_textures(), list(_default_patterns())
            self._set_atlas(_default_atlas())

    def __len__(self) -> int:
        return self.length

    def __repr__(self) -> str:
        return (
            f"SyntheticStereo(length={self.length}, size={self.size}, max_disp={self.max_disp:g}, "
            f"seed={self.seed}, photos={len(self.photos)}"
            + (f", range_scale={self.range_scale}" if self.range_scale else "")
            + ")"
        )

    # ------------------------------------------------------------------ scene sampling

    def _appearance(self, rng, layer: _Layer) -> None:
        r = rng.random()
        if (r < 0.6 and self.photos) or not self.patterns:
            layer.tex = int(rng.integers(len(self.photos)))
        elif r < 0.88:
            layer.tex = len(self.photos) + int(rng.integers(len(self.patterns)))
        else:
            layer.tex = None  # flat: textureless regions are a real failure case
        scale = math.exp(rng.uniform(math.log(0.35), math.log(2.5)))
        theta = rng.uniform(0, 2 * math.pi) if rng.random() < 0.5 else rng.normal(0, 0.15)
        aspect = math.exp(rng.normal(0, 0.2))
        cos, sin = math.cos(theta), math.sin(theta)
        layer.tex_a = np.array([[cos * scale * aspect, -sin * scale], [sin * scale * aspect, cos * scale]], np.float32)
        layer.tex_t = rng.uniform(0, 1000, size=2).astype(np.float32)
        tint = rng.uniform(0.5, 1.1, size=3)
        if rng.random() < 0.5:
            tint[:] = tint.mean()
        contrast = rng.uniform(0.25, 1.2)
        base = rng.uniform(0.05, 0.9, size=3)
        layer.gain = (tint * contrast).astype(np.float32)
        layer.bias = ((1 - contrast) * base * (0.6 if layer.tex is not None else 1.0)).astype(np.float32)
        if layer.tex is None:
            layer.gain = (layer.gain * 0.08).astype(np.float32)  # faint texture only
            layer.bias = base.astype(np.float32)
            layer.tex = len(self.photos) if self.patterns else 0  # the smoothest noise texture
        layer.shade = rng.normal(0, 0.35, size=2).astype(np.float32) / max(self.size)
        if scale > 1.25:
            layer.tex += self._n_tex
            layer.tex_a = (layer.tex_a * 0.5).astype(np.float32)
            layer.tex_t = (layer.tex_t * 0.5).astype(np.float32)

    def _background(self, rng, top: float) -> _Layer:
        h, w = self.size
        lay = _Layer()
        lay.cx, lay.cy = w / 2.0, h / 2.0
        lay.lo, lay.hi = self.min_disp, top - 1e-3
        base = self.min_disp + (top - self.min_disp) * rng.beta(1.0, 7.0)
        # slants scale with the disparity range per image size (the same look at any size / max_disp),
        # capped so |dd/dx| stays small enough for a unique right-view inversion
        sx = min(1.0, top / 192.0 * 512.0 / w)
        sy = min(1.0, top / 192.0 * 256.0 / h)
        lay.b = float(rng.uniform(-0.12, 0.12) * sx) if rng.random() < 0.7 else 0.0
        lay.c = float(rng.uniform(-0.05, 0.3) * sy) if rng.random() < 0.6 else 0.0
        lay.qx = lay.qy = 0.0
        if self.curved and rng.random() < 0.4:
            amp = rng.uniform(-0.12, 0.12) * top
            lay.qx = float(amp / (w / 2.0) ** 2)
            lay.qy = float(rng.uniform(-0.1, 0.1) * top / (h / 2.0) ** 2)
            lay.qx = float(np.clip(lay.qx, -0.2 / w, 0.2 / w))  # keeps |dd/dx| <= 0.5 with the slant
        # keep the surface inside the range by shifting, not clipping, where possible
        ys, xs = np.array([0, h - 1, 0, h - 1, h / 2], np.float32), np.array([0, 0, w - 1, w - 1, w / 2], np.float32)
        lay.a = 0.0
        lay.a = float(base - _unclipped(lay).disparity(xs, ys).min())
        lay.shape = ("all", None)
        lay.box = (0, h, 0, w)
        self._appearance(rng, lay)
        return lay

    def _foreground(self, rng, bg: _Layer, thin: bool, top: float) -> _Layer:
        h, w = self.size
        lay = _Layer()
        cx = rng.uniform(-0.05 * w, 1.05 * w)
        cy = rng.uniform(-0.05 * h, 1.05 * h)
        lay.cx, lay.cy = cx, cy
        lay.lo, lay.hi = self.min_disp, top - 1e-3
        behind = float(bg.disparity(np.float32(cx), np.float32(cy)))
        room = max(top - 1.0 - behind, 0.0)
        lay.a = float(min(behind + 0.5 + room * rng.beta(1.0, 3.5), lay.hi))
        slant = rng.random() < 0.6
        sx = min(1.0, top / 192.0 * 512.0 / w)
        sy = min(1.0, top / 192.0 * 256.0 / h)
        lay.b = float(rng.uniform(-0.2, 0.2) * sx) if slant else 0.0
        lay.c = float(rng.uniform(-0.2, 0.2) * sy) if slant else 0.0
        lay.qx = lay.qy = 0.0
        theta = rng.uniform(0, math.pi)
        p = {"cx": cx, "cy": cy, "cos": math.cos(theta), "sin": math.sin(theta)}
        diag = math.hypot(h, w)
        if thin:
            width = rng.uniform(1.0, 4.0)
            length = rng.uniform(0.15, 0.7) * diag
            if rng.random() < 0.5:
                p.update(ra=width / 2, rb=length / 2)
                kind = "rect"
            else:
                period = rng.uniform(width + 3, 25)
                p.update(ra=rng.uniform(0.1, 0.35) * diag, rb=rng.uniform(0.05, 0.3) * diag, period=period, width=width)
                kind = "fence"
        else:
            size = math.exp(rng.uniform(math.log(0.03), math.log(0.35))) * diag
            ra, rb = size, size * math.exp(rng.normal(0, 0.45))
            p.update(ra=ra, rb=rb)
            kind = rng.choice(["ellipse", "blob", "polygon", "rect", "ring"], p=[0.22, 0.25, 0.25, 0.18, 0.10])
            if kind == "ring":
                p["hole"] = rng.uniform(0.3, 0.8)
            elif kind == "blob":
                p["harm"] = [(k, rng.uniform(0, 0.25 / k), rng.uniform(0, 2 * math.pi)) for k in range(2, 6)]
            elif kind == "polygon":
                n = int(rng.integers(3, 8))
                angles = np.sort(rng.uniform(0, 2 * math.pi, size=n))
                p["edges"] = [(math.cos(t), math.sin(t) * ra / rb, ra * rng.uniform(0.5, 1.0)) for t in angles]
        lay.shape = (str(kind), p)
        # tight axis-aligned box of the rotated silhouette (+1 px): the rendering only visits it
        c, sn = abs(p["cos"]), abs(p["sin"])
        if kind in ("rect", "fence"):
            ex, ey = p["ra"] * c + p["rb"] * sn, p["ra"] * sn + p["rb"] * c
        else:
            f = {"blob": 1.0 + sum(amp for _, amp, _ in p.get("harm", ())), "polygon": 1.2}.get(kind, 1.0)
            ra, rb = f * p["ra"], f * p["rb"]
            ex, ey = math.hypot(ra * c, rb * sn), math.hypot(ra * sn, rb * c)
        lay.box = (
            int(max(0, math.floor(cy - ey - 1))),
            int(min(h, math.ceil(cy + ey) + 2)),
            int(max(0, math.floor(cx - ex - 1))),
            int(min(w, math.ceil(cx + ex) + 2)),
        )
        self._appearance(rng, lay)
        return lay

    def scene(self, index: int) -> List[_Layer]:
        """The layers of sample ``index``, background first."""
        rng = np.random.default_rng([self.seed, int(index)])
        top = self.scene_top(index)
        bg = self._background(rng, top)
        layers = [bg]
        n = int(rng.integers(self.num_layers[0], self.num_layers[1] + 1))
        n_thin = int(rng.integers(0, 4)) if self.thin and rng.random() < 0.6 else 0
        kinds = [False] * n + [True] * n_thin
        rng.shuffle(kinds)
        for thin in kinds:
            layers.append(self._foreground(rng, bg, thin, top))
        return layers

    def scene_top(self, index: int) -> float:
        """The top disparity (exclusive) of sample ``index``: ``max_disp`` unless ``range_scale`` is set."""
        if self.range_scale is None:
            return self.max_disp
        lo, hi = self.range_scale
        # its own stream, so the layout draws stay those of the unscaled scene
        u = np.random.default_rng([self.seed, int(index), 1]).random()
        return self.max_disp * math.exp(math.log(lo) + u * (math.log(hi) - math.log(lo)))

    # ------------------------------------------------------------------ rendering

    def _render_view(self, layers: List[_Layer], right: bool):
        h, w = self.size
        zbuf = np.full((h, w), -np.inf, np.float32)
        ids = np.zeros((h, w), np.int16)
        xl_buf = np.zeros((h, w), np.float32)
        for k, lay in enumerate(layers):
            y0, y1, x0, x1 = lay.box
            if y1 <= y0 or x1 <= x0:
                continue
            corners = lay.disparity(np.array([x0, x1, x0, x1], np.float32), np.array([y0, y0, y1, y1], np.float32))
            curved = bool(lay.qx or lay.qy)
            # a plane that stays inside [lo, hi] over its silhouette's box needs no clipping (and outside
            # the box the silhouette is empty, so the unclipped value is never used there)
            plane = not curved and lay.lo <= corners.min() and corners.max() <= lay.hi
            if right and not curved:
                x0r = int(max(0, math.floor(x0 - corners.max()) - 1))
                x1r = int(min(w, math.ceil(x1 - corners.min()) + 2))
            elif right:
                x0r, x1r = 0, w
            else:
                x0r, x1r = x0, x1
            if x1r <= x0r:
                continue
            ys = np.arange(y0, y1, dtype=np.float32)[:, None]
            xs = np.arange(x0r, x1r, dtype=np.float32)[None, :]
            if plane:
                row = np.float32(lay.a - lay.b * lay.cx) + np.float32(lay.c) * (ys - np.float32(lay.cy))
                if right:  # x_l = x_r + d(x_l) solved in closed form; then d = x_l - x_r
                    inv = np.float32(1.0 / (1.0 - lay.b))
                    xl = (row + xs) * inv
                    d = xl - xs
                else:
                    xl = np.broadcast_to(xs, (y1 - y0, x1r - x0r))
                    d = row + np.float32(lay.b) * xs
            else:
                ysf, xsf = np.broadcast_arrays(ys, xs)
                xl = lay.left_x(xsf, ysf) if right else xsf
                d = lay.disparity(xl, ysf)
            m = lay.covers(xl, ys)
            zwin = zbuf[y0:y1, x0r:x1r]
            m &= d > zwin
            zwin[m] = d[m]
            ids[y0:y1, x0r:x1r][m] = k
            xl_buf[y0:y1, x0r:x1r][m] = xl[m]
        img = self._shade(layers, ids, xl_buf)
        return img, zbuf, ids

    def _shade(self, layers: List[_Layer], ids: np.ndarray, xl: np.ndarray) -> np.ndarray:
        """Texture every pixel from its layer in one vectorised bilinear read of the texture atlas."""
        h, w = ids.shape
        table = np.array(
            [
                [
                    l.tex_a[0, 0],
                    l.tex_a[0, 1],
                    l.tex_t[0],
                    l.tex_a[1, 0],
                    l.tex_a[1, 1],
                    l.tex_t[1],
                    self._atlas_w[l.tex] - 1,
                    self._atlas_h[l.tex] - 1,
                    self._atlas_off[l.tex],
                    l.shade[0],
                    l.shade[1],
                    1.0 - l.shade[0] * l.cx - l.shade[1] * l.cy,
                    *l.gain,
                    *l.bias,
                ]
                for l in layers
            ],
            np.float32,
        ).T.copy()
        p = np.take(table, ids.ravel().astype(np.intp), axis=1)  # (18, N): one contiguous row per parameter
        u = xl.ravel()
        v = np.repeat(np.arange(h, dtype=np.float32), w)
        tu = _reflect(p[0] * u + p[1] * v + p[2], p[6])
        tv = _reflect(p[3] * u + p[4] * v + p[5], p[7]) + p[8]
        ha, wa = self._atlas.shape[-2:]
        grid = np.empty((1, h, w, 2), np.float32)
        grid[0, :, :, 0] = (tu * np.float32(2.0 / (wa - 1)) - 1.0).reshape(h, w)
        grid[0, :, :, 1] = (tv * np.float32(2.0 / (ha - 1)) - 1.0).reshape(h, w)
        col = (
            F.grid_sample(
                self._atlas, torch.from_numpy(grid), mode="bilinear", padding_mode="border", align_corners=True
            )[0]
            .numpy()
            .reshape(3, -1)
        )
        shading = p[9] * u + p[10] * v + p[11]
        out = np.empty((h * w, 3), np.float32)
        for c in range(3):
            out[:, c] = (col[c] * p[12 + c] + p[15 + c]) * shading
        return out.reshape(h, w, 3)

    def _photometric(self, rng, img: np.ndarray) -> np.ndarray:
        """Per-view camera response: optical blur (half the time), then colour balance, gain, bias and
        gamma folded into one 256-entry table per channel, then sensor noise; -> uint8."""
        gain = rng.uniform(0.85, 1.15) * rng.uniform(0.93, 1.07, size=3)
        bias = rng.normal(0, 0.02)
        gamma = math.exp(rng.normal(0, 0.12))
        amp = int(round(rng.uniform(0, 0.012) * math.sqrt(12.0) * 255 / 2))  # uniform noise of std <= 3 levels
        blur = rng.uniform(0.0, 0.5) if rng.random() < 0.5 else 0.0
        if blur > 0:  # a 3-tap lens blur softens the aliased silhouette edges into mixed pixels
            img = _blur3(img, np.float32(blur))
        levels = np.arange(256) / 255.0
        tables = np.clip(levels[None, :] * gain[:, None] + bias, 0.0, 1.0) ** gamma  # (3, 256)
        lut = np.clip(np.round(tables * 255.0), 0, 255).astype(np.uint8).ravel()
        q = _to_uint8(img).astype(np.intp)
        q += np.arange(3, dtype=np.intp) * 256  # channel c reads table c
        out = np.take(lut, q)
        if amp > 0:
            noise = rng.integers(-amp, amp + 1, size=img.shape[:2] + (1,), dtype=np.int16)
            out = np.clip(out.astype(np.int16) + noise, 0, 255).astype(np.uint8)
        return out

    def render(self, index: int, right_disparity: bool = False) -> dict:
        """The sample before ``transform``; ``right_disparity=True`` adds ``disp_right`` (the right view's
        disparity, right-referenced: its left match is x + d)."""
        if not 0 <= index < self.length:
            raise IndexError(f"index: {index} out of range for SyntheticStereo of length {self.length}")
        layers = self.scene(index)
        left, disp, ids_l = self._render_view(layers, right=False)
        right, disp_r, ids_r = self._render_view(layers, right=True)
        h, w = self.size
        xr = np.arange(w, dtype=np.float32)[None, :] - disp
        inside = (xr >= 0) & (xr <= w - 1)
        x0 = np.clip(np.floor(xr), 0, w - 1).astype(np.int64)
        x1 = np.minimum(x0 + 1, w - 1)
        rows = np.arange(h)[:, None]
        noc = inside & (ids_r[rows, x0] == ids_l) & (ids_r[rows, x1] == ids_l)
        if self.photometric:
            prng = np.random.default_rng([self.seed, int(index), 1])
            left, right = self._photometric(prng, left), self._photometric(prng, right)
        else:
            left, right = _to_uint8(left), _to_uint8(right)
        disp = disp.astype(np.float32)
        out = {
            "left": left,
            "right": right,
            "disp": disp,
            "valid": np.isfinite(disp) & (disp > 0),
            "noc": noc,
            "name": f"synthetic_{self.seed}_{index}",
        }
        if right_disparity:
            out["disp_right"] = disp_r.astype(np.float32)
        return out

    def __getitem__(self, index: int) -> dict:
        if index < 0:
            index += self.length
        sample = self.render(index)
        return self.transform(sample) if self.transform is not None else sample


def _unclipped(layer: _Layer) -> _Layer:
    """A view of ``layer`` without its range clip (to measure the raw surface before shifting it)."""
    free = _Layer()
    for name in ("b", "c", "qx", "qy", "cx", "cy", "a"):
        setattr(free, name, getattr(layer, name))
    free.lo, free.hi = -np.inf, np.inf
    return free

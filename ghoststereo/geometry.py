"""Disparity -> depth -> point cloud, PLY files and stereo calibration.

Conventions (see ARCHITECTURE.md, "File formats"): disparity is left-referenced, the right-image
match of left pixel x is x - d, and depth is Z = f * B / (d + doffs). Z comes out in the unit of
the baseline B (millimetres for Middlebury/ETH3D calib.txt, metres for KITTI), f and doffs are in
pixels. Non-finite values mark unknown disparity everywhere in this module.
"""

from __future__ import annotations

import numbers
import re
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Dict, Optional, Tuple, Union

import numpy as np

__all__ = [
    "Calibration",
    "disparity_to_depth",
    "disparity_to_points",
    "write_ply",
    "read_ply",
    "calibration_from_middlebury",
    "calibration_from_kitti",
    "load_calibration",
    "left_right_consistent",
    "occluded",
    "left_border_searched",
    "right_view_disparity",
]

PathLike = Union[str, Path]


@dataclass(frozen=True)
class Calibration:
    """Rectified stereo calibration of the left camera.

    ``fx, fy, cx, cy`` and ``doffs`` (x-difference of the principal points, right minus left
    convention of Middlebury: Z = f B / (d + doffs)) are in pixels; ``baseline`` is in ``unit``.
    """

    fx: float
    baseline: float
    cx: float
    cy: float
    fy: Optional[float] = None
    doffs: float = 0.0
    unit: str = "mm"

    def __post_init__(self):
        if not np.isfinite(self.fx) or self.fx <= 0:
            raise ValueError(f"fx: expected a positive focal length in pixels, got {self.fx}")
        if not np.isfinite(self.baseline) or self.baseline <= 0:
            raise ValueError(f"baseline: expected a positive baseline, got {self.baseline}")
        if self.fy is not None and not (np.isfinite(self.fy) and self.fy > 0):
            raise ValueError(f"fy: expected a positive focal length in pixels, got {self.fy}")
        for name in ("cx", "cy", "doffs"):
            if not np.isfinite(getattr(self, name)):
                raise ValueError(f"{name}: expected a finite number of pixels, got {getattr(self, name)}")

    @property
    def focal_y(self) -> float:
        return self.fx if self.fy is None else self.fy

    def scaled(self, factor: float) -> Calibration:
        """Calibration of the same rig after resizing the images by ``factor`` (0.5 = half size).

        Pixel centres sit at integer coordinates, and a resize maps pixel *areas* (block means,
        ``cv2.resize``, PIL): old coordinate u lands on (u + 0.5) * factor - 0.5, so the principal
        point moves by that map, not by ``cx * factor``. ``doffs``, a difference of two principal
        points, and the focal lengths scale by ``factor``.
        """
        if isinstance(factor, bool) or not isinstance(factor, numbers.Real):
            raise ValueError(f"factor: expected a positive number, got {factor!r}")
        factor = float(factor)
        if not np.isfinite(factor) or factor <= 0:
            raise ValueError(f"factor: expected a positive scale, got {factor}")
        return replace(
            self,
            fx=self.fx * factor,
            fy=None if self.fy is None else self.fy * factor,
            cx=(self.cx + 0.5) * factor - 0.5,
            cy=(self.cy + 0.5) * factor - 0.5,
            doffs=self.doffs * factor,
        )


def disparity_to_depth(disp, focal_px: float, baseline: float, doffs: float = 0.0) -> np.ndarray:
    """Depth Z = focal_px * baseline / (disp + doffs), in the unit of ``baseline``.

    ``disp`` and ``doffs`` are in pixels, ``focal_px`` in pixels. Pixels whose disparity is not
    finite, or where ``disp + doffs <= 0`` (a point at or beyond infinity), get ``+inf``.
    """
    if focal_px <= 0:
        raise ValueError(f"focal_px: expected a positive focal length in pixels, got {focal_px}")
    if baseline <= 0:
        raise ValueError(f"baseline: expected a positive baseline, got {baseline}")
    d = np.asarray(disp, dtype=np.float64) + float(doffs)
    ok = np.isfinite(d) & (d > 0)
    depth = np.full(d.shape, np.inf, dtype=np.float64)
    depth[ok] = focal_px * baseline / d[ok]
    return depth.astype(np.float32)


def left_border_searched(match, left, right, border: int) -> np.ndarray:
    """``match(left, right) -> HxW`` run on the pair with ``border`` replicated columns added on the left of
    both views, and cropped off again: a matcher that leaves its first ``border`` columns unsearched (SGBM)
    spends them on the copies, so the image's own left columns get an estimate too. Their search reaches the
    copies of the right view's edge for the disparities that run off it; a left-right check rejects those."""
    width = ((0, 0), (int(border), 0), (0, 0))  # [:2] for (H, W) images
    pl, pr = (np.ascontiguousarray(np.pad(im, width[: im.ndim], mode="edge")) for im in (left, right))
    out = match(pl, pr)
    if out.shape != pl.shape[:2]:
        raise RuntimeError(f"the matcher returned shape {out.shape} for a {pl.shape[:2]} image")
    return out[:, int(border) :]


def right_view_disparity(match, left, right, border: int = 0) -> np.ndarray:
    """The right view's disparity from a left-referenced matcher ``match(left, right) -> HxW``: run on
    the mirrored, swapped pair. A matcher that leaves its first ``border`` columns unsearched (SGBM)
    gets replicated columns to spend there instead (:func:`left_border_searched`), so the image's right
    edge is searched too."""
    mirrored = left_border_searched(
        match, np.ascontiguousarray(right[:, ::-1]), np.ascontiguousarray(left[:, ::-1]), border
    )
    return mirrored[:, ::-1]


def left_right_consistent(disp_left, disp_right, tau: float = 1.0) -> np.ndarray:
    """Where the left view's disparity agrees with the right view's at its match (bool, H x W).

    Left pixel x matches right position x - d_left(x); the right disparity there is interpolated
    linearly between its two columns (the nearer one alone when the other is unknown), and the
    pixel passes when it is known and differs from d_left by at most ``tau`` px. Interpolating
    rather than rounding keeps a consistent slanted surface consistent at small ``tau`` (a run on a
    downscaled pair checks at ``tau`` times the scale). Matches outside the right image, or next to
    unknown right disparities only, fail: occluded and out-of-view pixels are the usual failures.
    ``disp_right`` is right-referenced (its pixel x matches left x + d).
    """
    dl = np.asarray(disp_left, dtype=np.float64)
    dr = np.asarray(disp_right, dtype=np.float64)
    if dl.ndim != 2:
        raise ValueError(f"disp_left: expected an (H, W) map, got shape {dl.shape}")
    if dr.shape != dl.shape:
        raise ValueError(f"disp_right: expected the shape of disp_left {dl.shape}, got {dr.shape}")
    if not (isinstance(tau, numbers.Real) and not isinstance(tau, bool) and tau >= 0):
        raise ValueError(f"tau: expected a number >= 0, got {tau!r}")
    h, w = dl.shape
    known = np.isfinite(dl)
    xs = np.arange(w)[None, :] - np.where(known, dl, 0.0)
    inside = known & (xs >= 0) & (xs <= w - 1)
    xs = np.clip(xs, 0, w - 1)
    c0 = np.floor(xs).astype(np.int64)
    c1 = np.minimum(c0 + 1, w - 1)
    t = xs - c0
    r0 = np.take_along_axis(dr, c0, axis=1)
    r1 = np.take_along_axis(dr, c1, axis=1)
    k0, k1 = np.isfinite(r0), np.isfinite(r1)
    with np.errstate(invalid="ignore"):  # inf * 0 and inf - inf where values are unknown: masked below
        both = (1 - t) * np.where(k0, r0, 0.0) + t * np.where(k1, r1, 0.0)
        nearer = np.where(t < 0.5, r0, r1)
        at_match = np.where(k0 & k1, both, nearer)
        return inside & np.isfinite(at_match) & (np.abs(dl - at_match) <= tau)


def occluded(disp, tol: float = 1.0) -> np.ndarray:
    """Left-view pixels that ``disp`` itself says the right view cannot see (bool, H x W), by a z-buffer:
    each pixel x with disparity d lands on right column round(x - d), and it is hidden when another pixel
    landing on that column has a disparity more than ``tol`` px larger (a nearer surface). Pixels with an
    unknown (non-finite) disparity, or landing outside the right image, are never flagged and hide nothing.
    Unlike the ordering test of ``adapt_losses.occlusion_mask`` (a torch mask for the photometric loss), a pixel
    behind a thin occluder's far end, which the right view does see, is not flagged."""
    d = np.asarray(disp, dtype=np.float64)
    if d.ndim != 2:
        raise ValueError(f"disp: expected an (H, W) map, got shape {d.shape}")
    if not (isinstance(tol, numbers.Real) and not isinstance(tol, bool) and tol >= 0):
        raise ValueError(f"tol: expected a number >= 0, got {tol!r}")
    h, w = d.shape
    known = np.isfinite(d)
    col = np.rint(np.arange(w)[None, :] - np.where(known, d, 0.0))
    lands = known & (col >= 0) & (col <= w - 1)
    flat = (np.arange(h)[:, None] * w + np.clip(col, 0, w - 1)).astype(np.int64)
    nearest = np.full(h * w, -np.inf)
    np.maximum.at(nearest, flat[lands], d[lands])
    with np.errstate(invalid="ignore"):
        return lands & (d < nearest[flat] - tol)


def disparity_to_points(
    disp, calib: Calibration, image=None, valid=None, max_depth: Optional[float] = None
) -> Tuple[np.ndarray, np.ndarray]:
    """Back-project a left disparity map into 3-D points in the left camera frame.

    Returns ``(points (N,3) float32 [x right, y down, z forward] in calib.unit, colors (N,3) uint8)``.
    Dropped: non-finite or non-positive ``disp + doffs``, pixels whose match ``x - d`` falls
    left of the right image (x - d < 0), pixels outside ``valid`` and, if given, beyond ``max_depth``.
    Without ``image`` the colour is mid-grey.
    """
    d = np.asarray(disp, dtype=np.float64)
    if d.ndim != 2:
        raise ValueError(f"disp: expected an HxW disparity map, got shape {d.shape}")
    h, w = d.shape
    ys, xs = np.mgrid[0:h, 0:w]
    keep = np.isfinite(d) & (d + calib.doffs > 0) & (xs - d >= 0)
    if valid is not None:
        valid = np.asarray(valid, dtype=bool)
        if valid.shape != d.shape:
            raise ValueError(f"valid: expected shape {d.shape} like disp, got {valid.shape}")
        keep &= valid
    z = np.zeros_like(d)
    z[keep] = calib.fx * calib.baseline / (d[keep] + calib.doffs)
    if max_depth is not None:
        keep &= z <= max_depth
    z = z[keep]
    x = (xs[keep] - calib.cx) * z / calib.fx
    y = (ys[keep] - calib.cy) * z / calib.focal_y
    points = np.stack([x, y, z], axis=1).astype(np.float32)
    if image is None:
        colors = np.full((points.shape[0], 3), 128, dtype=np.uint8)
    else:
        img = np.asarray(image)
        if img.shape[:2] != d.shape:
            raise ValueError(f"image: expected {h}x{w} like disp, got shape {img.shape}")
        if img.ndim == 2:
            img = np.repeat(img[:, :, None], 3, axis=2)
        if img.dtype != np.uint8:
            raise ValueError(f"image: expected uint8 colours, got {img.dtype}")
        colors = np.ascontiguousarray(img[:, :, :3][keep])
    return points, colors


def write_ply(path: PathLike, points, colors=None, binary: bool = True, comments: Tuple[str, ...] = ()) -> None:
    """Write a PLY point cloud with vertex properties ``x y z`` (float32) and ``red green blue`` (uint8).

    ``binary=True`` writes ``binary_little_endian``, otherwise ``ascii``; each of ``comments`` (one
    line of ASCII, e.g. the unit) becomes a ``comment`` line of the header.
    """
    for c in comments:
        if any(ch in c for ch in "\r\n") or not c.isascii():
            raise ValueError(f"comments: expected lines of ASCII, got {c!r}")
    pts = np.asarray(points, dtype=np.float32)
    if pts.ndim != 2 or pts.shape[1] != 3:
        raise ValueError(f"points: expected an (N, 3) array, got shape {pts.shape}")
    if colors is None:
        cols = np.full(pts.shape, 128, dtype=np.uint8)
    else:
        cols = np.asarray(colors)
        if cols.shape != pts.shape:
            raise ValueError(f"colors: expected shape {pts.shape} like points, got {cols.shape}")
        cols = cols.astype(np.uint8)
    fmt = "binary_little_endian" if binary else "ascii"
    header = (
        f"ply\nformat {fmt} 1.0\ncomment written by ghoststereo\n"
        + "".join(f"comment {c}\n" for c in comments)
        + f"element vertex {len(pts)}\n"
        "property float x\nproperty float y\nproperty float z\n"
        "property uchar red\nproperty uchar green\nproperty uchar blue\nend_header\n"
    )
    with open(path, "wb") as f:
        f.write(header.encode("ascii"))
        if binary:
            rec = np.empty(
                len(pts), dtype=[("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("r", "u1"), ("g", "u1"), ("b", "u1")]
            )
            rec["x"], rec["y"], rec["z"] = pts[:, 0], pts[:, 1], pts[:, 2]
            rec["r"], rec["g"], rec["b"] = cols[:, 0], cols[:, 1], cols[:, 2]
            f.write(rec.tobytes())
        else:
            lines = [f"{p[0]:.9g} {p[1]:.9g} {p[2]:.9g} {c[0]} {c[1]} {c[2]}\n" for p, c in zip(pts, cols)]
            f.write("".join(lines).encode("ascii"))


def read_ply(path: PathLike) -> Tuple[np.ndarray, np.ndarray]:
    """Read back a PLY written by :func:`write_ply` -> (points (N,3) float32, colors (N,3) uint8)."""
    with open(path, "rb") as f:
        data = f.read()
    end = data.find(b"end_header\n")
    if not data.startswith(b"ply\n") or end < 0:
        raise ValueError(f"path: {path} is not a PLY file")
    header = data[:end].decode("ascii").splitlines()
    body = data[end + len(b"end_header\n") :]
    fmt = next(line.split()[1] for line in header if line.startswith("format"))
    n = int(next(line.split()[2] for line in header if line.startswith("element vertex")))
    if fmt == "binary_little_endian":
        rec = np.frombuffer(
            body, dtype=[("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("r", "u1"), ("g", "u1"), ("b", "u1")], count=n
        )
        pts = np.stack([rec["x"], rec["y"], rec["z"]], axis=1)
        cols = np.stack([rec["r"], rec["g"], rec["b"]], axis=1)
    elif fmt == "ascii":
        table = np.loadtxt(body.decode("ascii").splitlines(), ndmin=2) if n else np.zeros((0, 6))
        pts, cols = table[:, :3].astype(np.float32), table[:, 3:6].astype(np.uint8)
    else:
        raise ValueError(f"path: unsupported PLY format {fmt!r}")
    return pts.astype(np.float32), cols.astype(np.uint8)


# ---- calibration -------------------------------------------------------------------------------


def _numbers(value) -> np.ndarray:
    """Numbers out of a calib value: an array, a list, or text such as ``[f 0 cx; 0 f cy; 0 0 1]``."""
    if isinstance(value, str):
        return np.array([float(t) for t in re.findall(r"[-+]?(?:\d+\.?\d*|\.\d+)(?:[eE][-+]?\d+)?", value)])
    return np.asarray(value, dtype=np.float64).ravel()


def _from_keys(keys: Dict, unit: str) -> Calibration:
    """The one place a Calibration is built: from the keys ``data.io`` derives (f, fy, cx, cy, baseline, doffs)."""

    def number(key, default=None):
        value = keys.get(key, default)
        try:
            return float(value)
        except (TypeError, ValueError):
            raise ValueError(f"calib: {key} must be a number, got {value!r}") from None

    return Calibration(
        fx=number("f"),
        fy=number("fy"),
        cx=number("cx"),
        cy=number("cy"),
        baseline=number("baseline"),
        doffs=number("doffs", 0.0),
        unit=unit,
    )


def calibration_from_middlebury(calib: Dict) -> Calibration:
    """Middlebury 2014 / ETH3D ``calib.txt`` values (keys cam0, doffs, baseline; baseline in mm), e.g. from
    ``data.io.read_calib``; matrices may be arrays, lists or ``[a b c; ...]`` text. The derived values
    (doffs from cam1 when the file lacks it) come from ``data.io.middlebury_calib_keys``."""
    from ghoststereo.data import io

    if "cam0" not in calib:
        raise ValueError("calib: expected a 'cam0' entry (Middlebury/ETH3D calib.txt)")
    if "baseline" not in calib:
        raise ValueError("calib: expected a 'baseline' entry (Middlebury/ETH3D calib.txt)")
    values = {}
    for key in ("cam0", "cam1"):
        if key in calib:
            k = _numbers(calib[key])
            if k.size != 9:
                raise ValueError(f"calib: expected {key} to be a 3x3 matrix, got {k.size} numbers")
            values[key] = k.reshape(3, 3)
    if "doffs" in calib:
        values["doffs"] = float(_numbers(calib["doffs"])[0])
    keys = io.middlebury_calib_keys(values)
    keys["baseline"] = float(_numbers(calib["baseline"])[0])
    return _from_keys(keys, "mm")


def calibration_from_kitti(calib: Dict, left: str = "2", right: str = "3") -> Calibration:
    """KITTI projection matrices: ``P2/P3`` (odometry/object calib) or ``P_rect_02/P_rect_03`` (cam_to_cam),
    e.g. from ``data.io.read_kitti_calib``. Focal, principal point, baseline (metres, from the x
    translations) and doffs come from ``data.io.kitti_calib_keys``; swapped cameras give a negative
    baseline and a ValueError rather than a silently mirrored rig."""
    from ghoststereo.data import io

    for kl, kr in ((f"P{left}", f"P{right}"), (f"P_rect_0{left}", f"P_rect_0{right}")):
        if kl in calib and kr in calib:
            pl, pr = _numbers(calib[kl]), _numbers(calib[kr])
            if pl.size != 12 or pr.size != 12:
                raise ValueError(f"calib: expected 3x4 projection matrices for {kl}/{kr}")
            return _from_keys(io.kitti_calib_keys(pl.reshape(3, 4), pr.reshape(3, 4)), "m")
    raise ValueError(f"calib: expected KITTI projection matrices P{left}/P{right} or P_rect_0{left}/P_rect_0{right}")


def load_calibration(path: PathLike) -> Calibration:
    """Read a Middlebury/ETH3D ``calib.txt`` or a KITTI calibration file (told apart by a ``cam0=`` line).

    UTF-8 with or without a byte-order mark and UTF-16/32 with one are read; every error names the file."""
    from ghoststereo.data import io

    p = Path(path)
    if not p.is_file():
        raise ValueError(f"calib: file not found: {path}")
    try:
        text = io.read_text(p, "calib")
        if re.search(r"^\s*cam0\s*=", text, flags=re.M):
            calib = io.read_calib(p, text=text)
            if "baseline" not in calib:
                raise ValueError("expected a 'baseline' entry (Middlebury/ETH3D calib.txt)")
            return _from_keys(calib, "mm")
        if re.search(r"^\s*(P2|P_rect_02)\s*:", text, flags=re.M):
            return _from_keys(io.read_kitti_calib(p, text=text), "m")
    except io.FormatError as exc:
        raise ValueError(f"calib: {str(path)!r} {exc.problem}") from None
    except ValueError as exc:  # the values parsed but do not make a rig (a zero focal length, ...)
        raise ValueError(f"calib: {str(path)!r}: {str(exc).removeprefix('calib: ')}") from None
    raise ValueError(
        f"calib: {path} is neither a Middlebury/ETH3D calib.txt (cam0=...) nor a KITTI calib (P2:/P_rect_02:)"
    )

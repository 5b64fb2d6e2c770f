"""Classical baseline: OpenCV semi-global block matching, and KITTI-style hole filling.

``sgbm`` returns float32 left-referenced disparity in px with ``+inf`` where OpenCV found no
estimate (uniqueness / left-right check failures, and the left border: for columns
x < min_disparity + num_disparities the full search range runs off the right image, and OpenCV
leaves most of those pixels invalid).
"""

from __future__ import annotations

import numpy as np

__all__ = ["SGBM_MODES", "sgbm", "sgbm_left_border", "sgbm_default_max_disp", "sgbm_penalties", "fill_holes"]

SGBM_MODES = ("sgbm", "3way", "hh")
SGBM_AUTO_MAX = 256  # the widest default search: wider pairs get --max-disp or --scale


def _gray_or_color(img: np.ndarray, name: str) -> np.ndarray:
    a = np.asarray(img)
    if a.dtype != np.uint8:
        raise ValueError(f"{name}: expected a uint8 image, got {a.dtype}")
    if a.ndim == 3 and a.shape[2] == 4:
        a = a[:, :, :3]
    if a.ndim not in (2, 3) or (a.ndim == 3 and a.shape[2] != 3):
        raise ValueError(f"{name}: expected an HxW or HxWx3 image, got shape {a.shape}")
    return np.ascontiguousarray(a)


def sgbm_left_border(max_disp: int, min_disp: int = 0) -> int:
    """Width in px of the left band where SGBM cannot search the full range (num_disparities + min_disp)."""
    return int(np.ceil(max_disp / 16.0)) * 16 + min_disp


def sgbm_default_max_disp(width: int) -> int:
    """The search range SGBM gets when none is given: an eighth of the image width rounded up to a
    multiple of 16, at least 16 and at most 256 (``SGBM_AUTO_MAX``), and lowered to leave at least
    one column with a full search. An eighth covers typical rectified pairs (Middlebury and KITTI
    disparities mostly stay below W / 8 at their quarter and full sizes) while leaving most of the
    image outside the unsearched left border."""
    w = int(width)
    if w < 1:
        raise ValueError(f"width: expected a positive number of pixels, got {width!r}")
    n = min(SGBM_AUTO_MAX, max(16, -(-w // 128) * 16))  # ceil(w / 8) rounded up to 16 = 16 * ceil(w / 128)
    return max(16, min(n, (w - 1) // 16 * 16))


def sgbm_penalties(block_size: int, channels: int = 3) -> tuple:
    """OpenCV's suggested smoothness penalties (P1, P2) = (8, 32) * channels * block_size^2."""
    return 8 * channels * block_size**2, 32 * channels * block_size**2


def sgbm(
    left,
    right,
    max_disp: int = 64,
    block_size: int = 5,
    mode: str = "sgbm",
    min_disp: int = 0,
    uniqueness: int = 10,
    speckle_window: int = 100,
    speckle_range: int = 2,
    disp12_max_diff: int = 1,
    p1: int | None = None,
    p2: int | None = None,
) -> np.ndarray:
    """OpenCV StereoSGBM with the usual defaults; returns float32 HxW disparity, ``inf`` = no estimate.

    ``num_disparities`` is ``max_disp`` rounded up to a multiple of 16; ``p1``/``p2`` (the penalties
    for a disparity change of 1 and of more than 1 between neighbours, ``p1 < p2``) default to
    ``sgbm_penalties(block_size, cn)``, cn = 1 for grey and 3 for colour input; ``mode`` 'sgbm' (5
    directions), '3way' (OpenCV's faster MODE_SGBM_3WAY) or 'hh' (full 8 directions). OpenCV's
    fixed-point int16 output is divided by 16.
    """
    from ghoststereo._optional import require

    cv2 = require("cv2", "the SGBM baseline")

    l = _gray_or_color(left, "left")
    r = _gray_or_color(right, "right")
    if l.shape != r.shape:
        raise ValueError(f"right: expected the same shape as left {l.shape}, got {r.shape}")
    if not isinstance(max_disp, (int, np.integer)) or max_disp < 1:
        raise ValueError(f"max_disp: expected an integer >= 1, got {max_disp!r}")
    if not isinstance(block_size, (int, np.integer)) or block_size < 1 or block_size % 2 == 0:
        raise ValueError(f"block_size: expected an odd integer >= 1, got {block_size!r}")
    if mode not in SGBM_MODES:
        raise ValueError(f"mode: expected one of {SGBM_MODES}, got {mode!r}")
    cv_mode = {
        "sgbm": cv2.STEREO_SGBM_MODE_SGBM,
        "3way": cv2.STEREO_SGBM_MODE_SGBM_3WAY,
        "hh": cv2.STEREO_SGBM_MODE_HH,
    }[mode]
    num = int(np.ceil(max_disp / 16.0)) * 16
    if num + min_disp >= l.shape[1]:
        raise ValueError(
            f"max_disp: {max_disp} (numDisparities {num}) leaves no column with a full search on a "
            f"{l.shape[1]} px wide image; expected at most {(l.shape[1] - 1 - min_disp) // 16 * 16}"
        )
    cn = 1 if l.ndim == 2 else 3
    d1, d2 = sgbm_penalties(int(block_size), cn)
    p1 = d1 if p1 is None else p1
    p2 = d2 if p2 is None else p2
    for name, v in (("p1", p1), ("p2", p2)):
        if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < 0:
            raise ValueError(f"{name}: expected an integer >= 0, got {v!r}")
    if not p2 > p1:
        raise ValueError(f"p2: expected more than p1 ({p1}), got {p2}")
    matcher = cv2.StereoSGBM_create(
        minDisparity=int(min_disp),
        numDisparities=num,
        blockSize=int(block_size),
        P1=int(p1),
        P2=int(p2),
        disp12MaxDiff=disp12_max_diff,
        uniquenessRatio=uniqueness,
        speckleWindowSize=speckle_window,
        speckleRange=speckle_range,
        mode=cv_mode,
    )
    raw = matcher.compute(l, r)  # int16, disparity * 16; invalid = (min_disp - 1) * 16
    disp = raw.astype(np.float32) / 16.0
    disp[raw < min_disp * 16] = np.inf
    return disp


def _fill_rows(d: np.ndarray) -> np.ndarray:
    out = d.copy()
    for row in out:
        bad = ~np.isfinite(row)
        if not bad.any() or bad.all():
            continue
        # run boundaries of invalid pixels
        edges = np.diff(np.concatenate([[0], bad.view(np.int8), [0]]))
        starts, ends = np.flatnonzero(edges == 1), np.flatnonzero(edges == -1)
        for s, e in zip(starts, ends):
            lv = row[s - 1] if s > 0 else np.inf
            rv = row[e] if e < row.size else np.inf
            row[s:e] = min(lv, rv)  # the farther (smaller-disparity) neighbour: occlusions are background
    return out


def fill_holes(disp) -> np.ndarray:
    """KITTI-devkit-style background interpolation: every run of unknown (non-finite) pixels on a
    row takes the smaller of its two valid neighbours (the only one at an image border). Rows with
    no valid pixel are then filled the same way along columns; an all-unknown map becomes 0.
    The result has no unknown pixel."""
    d = np.asarray(disp, dtype=np.float32)
    if d.ndim != 2:
        raise ValueError(f"disp: expected an HxW map, got shape {d.shape}")
    out = _fill_rows(d)
    if not np.isfinite(out).all():
        out = _fill_rows(out.T).T
    out = np.ascontiguousarray(out)
    out[~np.isfinite(out)] = 0.0
    return out

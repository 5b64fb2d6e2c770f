"""Shared pieces of the adaptation measurements: the shifted synthetic scenes and the scores.

Lab notebook, not the product: run from the repository root with PYTHONPATH set.
"""

from __future__ import annotations

import numpy as np
from PIL import Image, ImageFilter

from ghoststereo import metrics
from ghoststereo.data.synthetic import SyntheticStereo


def shifted_textures(seed: int, n: int = 12, size: int = 192):
    """Textures unlike the training bank: sums of oriented colour sinusoids over smooth colour noise,
    with sparse dark speckle; float32 RGB in [0, 1]."""
    rng = np.random.default_rng([seed, 77])
    yy, xx = np.mgrid[0:size, 0:size].astype(np.float32)
    out = []
    for _ in range(n):
        img = np.zeros((size, size, 3), np.float32)
        for _ in range(int(rng.integers(2, 5))):
            th = rng.uniform(0, np.pi)
            f = rng.uniform(0.02, 0.25)
            phase = rng.uniform(0, 2 * np.pi)
            wave = np.sin(2 * np.pi * f * (np.cos(th) * xx + np.sin(th) * yy) + phase)
            img += wave[:, :, None] * rng.uniform(0.05, 0.25, size=3)[None, None]
        coarse = rng.random((6, 6, 3)).astype(np.float32)
        low = (
            np.asarray(Image.fromarray((coarse * 255).astype(np.uint8)).resize((size, size), Image.BICUBIC), np.float32)
            / 255
        )
        img += low * rng.uniform(0.3, 0.8)
        speck = rng.random((size, size)) < rng.uniform(0.0, 0.02)
        img[speck] *= 0.3
        img -= img.min()
        img /= max(img.max(), 1e-6)
        out.append(img.astype(np.float32))
    return out


def _camera(img: np.ndarray, rng, blur: float, gain: float, gamma: float, noise: float) -> np.ndarray:
    im = Image.fromarray(img)
    if blur > 0:
        im = im.filter(ImageFilter.GaussianBlur(blur))
    a = np.asarray(im, np.float32) / 255
    a = np.clip(a * gain, 0, 1) ** gamma
    a = a * 255 + rng.normal(0, noise, size=a.shape[:2] + (1,))
    return np.clip(np.rint(a), 0, 255).astype(np.uint8)


def shifted_scenes(n: int, size=(128, 256), max_disp: float = 64, seed: int = 1000):
    """n scenes (left, right, gt): the generator with other textures, a lens blur on both views,
    sensor noise and an exposure (gain, gamma) difference between the views."""
    ds = SyntheticStereo(
        n,
        size=size,
        max_disp=max_disp,
        seed=seed,
        textures=shifted_textures(seed),
        photometric=False,
        num_layers=(2, 6),
    )
    rng = np.random.default_rng([seed, 5])
    scenes = []
    for i in range(n):
        s = ds[i]
        blur = rng.uniform(0.6, 1.4)
        gl, gr = rng.uniform(0.85, 1.15), rng.uniform(0.65, 1.35)
        ml, mr = np.exp(rng.normal(0, 0.15)), np.exp(rng.normal(0, 0.15))
        nl, nr = rng.uniform(2, 6), rng.uniform(2, 6)
        scenes.append(
            (
                _camera(s["left"], rng, blur, gl, ml, nl),
                _camera(s["right"], rng, blur, gr, mr, nr),
                s["disp"].astype(np.float32),
            )
        )
    return scenes


def scores(pred: np.ndarray, gt: np.ndarray) -> dict:
    valid = np.isfinite(gt) & (gt > 0)
    pred = np.asarray(pred, np.float32)
    out = {
        "bad1": float(metrics.bad(pred, gt, valid, 1.0)),
        "bad2": float(metrics.bad(pred, gt, valid, 2.0)),
        "epe": float(metrics.epe(pred, gt, valid)),
    }
    est = valid & np.isfinite(pred)
    out["coverage"] = float(100 * est.sum() / max(valid.sum(), 1))
    return out


def finite_gt_scores(pred: np.ndarray, gt: np.ndarray) -> dict:
    """Motorcycle's scores: every pixel with finite ground truth (missing estimates count as errors),
    and the EPE over the estimated ones."""
    valid = np.isfinite(gt)
    est = valid & np.isfinite(pred)
    return {
        "bad1": float(metrics.bad(pred, gt, valid, 1.0)),
        "bad2": float(metrics.bad(pred, gt, valid, 2.0)),
        "epe": float(metrics.epe(pred, gt, valid)),
        "coverage": float(100 * est.sum() / valid.sum()),
        "epe_estimated": float(metrics.epe(pred, gt, est)),
    }


def fused_vs_reference_step_seconds(model, left, right, steps: int = 6) -> dict:
    """Adaptation step times with the fused ops, the reference ops and the fused ops again, in one run
    (AdaptConfig's crop and parts, batch 1, no held-out evaluations): {"fused": [s, ...], ...}."""
    import copy

    from ghoststereo import ops
    from ghoststereo.adapt import AdaptConfig, adapt_with_report

    out = {}
    for name in ("fused", "reference", "fused_again"):
        m = copy.deepcopy(model)
        saved = ops._FUSED
        if name == "reference":
            m.config.use_fused_ops = False
            ops._FUSED = False
        try:
            _, r = adapt_with_report(m, [(left, right)], AdaptConfig(steps=steps, eval_every=0))
        finally:
            ops._FUSED = saved
        out[name] = [round(s, 3) for s in r["step_seconds"]]
    return out


MOTORCYCLE = "Motorcycle (scikit-image copy), 741 x 500, all pixels with finite GT"


def motorcycle_record(cfg, **extra) -> dict:
    """The header every Motorcycle scoring run writes: the image, hardware, threads, load, settings, ``extra``."""
    import os

    import torch

    from ghoststereo.adapt import hardware_record

    res = {"image": MOTORCYCLE, "hardware": hardware_record(), "threads": torch.get_num_threads()}
    res.update(loadavg_start=os.getloadavg(), config=cfg.to_dict(), **extra)
    res["rows"] = {}
    return res


def save_record(res: dict, path: str) -> None:
    import json
    import os

    res["loadavg_end"] = os.getloadavg()
    json.dump(res, open(path, "w"), indent=1)


def motorcycle_baselines(model, left, right, gt):
    """The rows every Motorcycle run starts with, timed: the unadapted network and OpenCV SGBM_3WAY raw and
    filled at the demo's settings. -> (rows, the unadapted disparity)."""
    import time

    from ghoststereo import classical, predict
    from ghoststereo.demo import SGBM_FULL_RES_MAX_DISP

    rows = {}
    t = time.perf_counter()
    unadapted = predict.ghoststereo_method(model).fn(left, right)
    rows["unadapted"] = dict(finite_gt_scores(unadapted, gt), seconds=time.perf_counter() - t)
    t = time.perf_counter()
    sg = classical.sgbm(left, right, max_disp=SGBM_FULL_RES_MAX_DISP, block_size=5, mode="3way")
    t_sg = time.perf_counter() - t
    rows["sgbm_3way_raw"] = dict(finite_gt_scores(sg, gt), seconds=t_sg)
    t = time.perf_counter()
    rows["sgbm_3way_filled"] = dict(
        finite_gt_scores(classical.fill_holes(sg), gt), seconds=t_sg + time.perf_counter() - t
    )
    return rows, unadapted


def predict_adapt_row(model, cfg, left, right, gt) -> dict:
    """``predict --adapt`` exactly as the command builds it (its default fused output), timed on one pair:
    {"predict_adapt_default_<steps>": scores, seconds, name}."""
    import time

    from ghoststereo.adapt import DEFAULT_FUSE, adapting_method

    method = adapting_method(model, cfg, progress=False, fuse=DEFAULT_FUSE)
    t = time.perf_counter()
    d = method.fn(left, right)
    row = dict(finite_gt_scores(d, gt), seconds_pair=time.perf_counter() - t, name=method.name)
    return {f"predict_adapt_default_{cfg.steps}": row}

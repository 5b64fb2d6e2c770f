"""``ghoststereo demo``: the network and OpenCV SGBM on the real Middlebury 2014 Motorcycle pair.

The pair ships inside scikit-image (quarter resolution, 741 x 500, ground truth with +inf where
unknown), so the demo needs no download. Scores: EPE and bad-2.0 over every pixel with finite
ground truth (occluded pixels included: the shipped pair has no occlusion mask), full demo
resolution, missing predictions counted as errors (for EPE of SGBM's raw output, which has holes,
the EPE is over the pixels it estimated and its coverage is given beside it).

Both methods are built the way ``ghoststereo predict`` builds them (``predict.MethodSpec``), and the
demo writes the pair it ran on (``left.png``, ``right.png``) and each disparity (``NAME.pfm``), so
``ghoststereo predict OUT/left.png OUT/right.png`` with the flags it prints (``predict_flags`` in
the JSON) gives the same SGBM maps, bit for bit.
"""

from __future__ import annotations

import json
import sys
import time
from pathlib import Path
from typing import Dict, Optional, Tuple

import numpy as np

from ghoststereo import classical, geometry, visualize

__all__ = ["load_motorcycle", "score", "main"]

SGBM_FULL_RES_MAX_DISP = 64  # finite ground truth of the shipped pair spans 7.2 .. 59.9 px


def _motorcycle() -> Tuple[np.ndarray, np.ndarray, np.ndarray, geometry.Calibration]:
    from ghoststereo.data.datasets import motorcycle_pair

    left, right, gt, valid, calib = motorcycle_pair()
    gt = np.where(valid, gt, np.inf).astype(np.float32)
    h, w = gt.shape
    # the data layer gives f, doffs, baseline; the principal point is not published for this size: centre
    cal = geometry.Calibration(
        fx=float(calib["f"]),
        baseline=float(calib["baseline"]),
        cx=(w - 1) / 2,
        cy=(h - 1) / 2,
        doffs=float(calib.get("doffs", 0.0)),
        unit=str(calib.get("baseline_unit", "mm")),
    )
    return left, right, gt, cal


def _downscale_image(img: np.ndarray, k: int) -> np.ndarray:
    # k x k block mean (area average, no aliasing); downscale_disparity samples the GT at the same block centres
    h, w = img.shape[0] // k, img.shape[1] // k
    blocks = img[: k * h, : k * w].astype(np.float32).reshape(h, k, w, k, *img.shape[2:])
    return np.clip(np.rint(blocks.mean(axis=(1, 3))), 0, 255).astype(np.uint8)


def load_motorcycle(max_size: Optional[int] = None):
    """(left, right, gt, calib, factor): the shipped pair, downscaled by the smallest integer k that makes
    its longer side <= max_size (factor = 1/k; k x k block means, GT through ``downscale_disparity``)."""
    from ghoststereo.data.transforms import downscale_disparity

    left, right, gt, calib = _motorcycle()
    factor = 1.0
    if max_size is not None and max(left.shape[:2]) > max_size:
        k = -(-max(left.shape[:2]) // max_size)
        if min(left.shape[:2]) // k < 1:
            raise ValueError(
                f"max_size: expected at least {-(-max(left.shape[:2]) // min(left.shape[:2]))}, got {max_size}"
            )
        factor = 1.0 / k
        left, right = _downscale_image(left, k), _downscale_image(right, k)
        gt = downscale_disparity(gt, k)
        calib = calib.scaled(factor)
    return left, right, gt, calib, factor


def score(pred: np.ndarray, gt: np.ndarray) -> Dict[str, float]:
    """EPE and bad-2.0 (%) over finite ground truth; predictions that are not finite count as errors."""
    from ghoststereo.scoring import pair_scores

    scores = pair_scores(pred, gt, np.isfinite(gt), names=("bad2.0", "epe"))
    keys = ("bad2.0_percent", "epe_px", "epe_estimated_px", "bad2.0_estimated_percent", "coverage_percent")
    return {k: scores[k] for k in keys}  # scores.json keeps this key order


def _timed(fn):
    t0 = time.perf_counter()
    out = fn()
    return out, time.perf_counter() - t0


def sgbm_spec(
    width: int,
    factor: float = 1.0,
    block_size: Optional[int] = None,
    mode: Optional[str] = None,
    p1: Optional[int] = None,
    p2: Optional[int] = None,
):
    """The demo's SGBM baseline as a ``predict.MethodSpec``: numDisparities covering the shipped
    pair's 60 px at this scale (``SGBM_FULL_RES_MAX_DISP * factor``, rounded up to 16), MODE_SGBM_3WAY
    (the baseline the shipped weights' provenance scores too) and block 5 unless given."""
    from ghoststereo import predict

    sgbm_max = int(np.ceil(SGBM_FULL_RES_MAX_DISP * factor / 16.0)) * 16
    if (width - 1) // 16 * 16 < sgbm_max:  # before the network runs: SGBM would refuse this width
        raise ValueError(
            f"max_size: the SGBM baseline needs an image at least {sgbm_max + 1} px wide, got {width} px; "
            "raise --max-size"
        )
    return predict.MethodSpec(
        "sgbm", max_disp=sgbm_max, block_size=5 if block_size is None else block_size, mode=mode or "3way", p1=p1, p2=p2
    )


def _run_methods(left, right, gt, sgbm, checkpoint, device: str, bf16: bool, say):
    """Both methods on the pair: ``(results, disparities, trained)``."""
    import dataclasses

    from ghoststereo import predict

    ckpt = checkpoint if checkpoint is not None else predict.default_checkpoint_path()
    trained = ckpt is not None
    if not trained:
        say(
            "No trained GhostStereo checkpoint ships with this package yet: the network below has UNTRAINED "
            "weights, so its scores show the pipeline, not the method. Pass --checkpoint FILE for real weights."
        )
    quiet = lambda m: None  # noqa: E731  (the rows below describe both methods)
    network = predict.build_method(
        predict.MethodSpec("ghoststereo", checkpoint=ckpt, device=device, bf16=bf16),
        log=quiet,
        warn=lambda m: print(m, file=sys.stderr),
    )
    results = {}
    gs_disp, gs_time = _timed(lambda: network.fn(left, right))
    results["ghoststereo"] = dict(
        score(gs_disp, gt),
        seconds=gs_time,
        trained=trained,
        bf16_autocast=bf16,
        checkpoint=None if ckpt is None else str(ckpt),
        max_disp=int(network.max_disp),
    )
    baseline = predict.build_method(sgbm, log=quiet)
    sg_disp, sg_time = _timed(lambda: baseline.fn(left, right))
    filled, fill_time = _timed(lambda: classical.fill_holes(sg_disp))
    filled_spec = dataclasses.replace(sgbm, fill_holes=True)
    results["sgbm"] = dict(
        score(sg_disp, gt),
        seconds=sg_time,
        num_disparities=sgbm.max_disp,
        block_size=sgbm.block_size,
        mode=sgbm.mode,
        p1=sgbm.p1,
        p2=sgbm.p2,
        predict_flags=sgbm.predict_flags(),
    )
    results["sgbm_filled"] = dict(
        score(filled, gt), seconds=sg_time + fill_time, predict_flags=filled_spec.predict_flags()
    )
    return results, {"ghoststereo": gs_disp, "sgbm": sg_disp, "sgbm_filled": filled, "gt": gt}, trained


def _write_maps(out: Path, left, right, images, results, sgbm, trained: bool, bf16: bool) -> None:
    """The colour and error maps, the disparities (.pfm), the pair and the panel of all of them."""
    from ghoststereo.data import io

    gt = images["gt"]
    vmax = float(sgbm.max_disp)
    meta = visualize.disparity_png_metadata(0.0, vmax, "px", "fixed: 0 to the SGBM search range, for every map")
    for name, disp in images.items():
        visualize.save_disparity_png(out / f"{name}_color.png", disp, 0.0, vmax, meta)
        if name != "gt":
            io.write_pfm(out / f"{name}.pfm", disp)
    for name, img in (("left", left), ("right", right)):
        visualize.save_png(out / f"{name}.png", img)
    errors = {k: visualize.error_map(images[k], gt) for k in ("ghoststereo", "sgbm", "sgbm_filled")}
    for name, err in errors.items():
        visualize.save_png(out / f"{name}_error.png", err)

    def caption(k, title):
        r = results[k]
        epe = f", EPE {r['epe_px']:.2f} px" if np.isfinite(r["epe_px"]) else ""
        return f"{title}: bad-2.0 {r['bad2.0_percent']:.1f} %{epe}"

    gs_title = "GhostStereo" + ("" if trained else " (UNTRAINED)") + (" bf16" if bf16 else "")
    tiles = [left, visualize.colorize_disparity(gt, 0, vmax), right]
    tiles += [visualize.colorize_disparity(images[k], 0, vmax) for k in ("ghoststereo", "sgbm", "sgbm_filled")]
    tiles += [errors["ghoststereo"], errors["sgbm"], errors["sgbm_filled"]]
    sg_title = f"SGBM_{sgbm.mode.upper()}"
    labels = [
        "left",
        "ground truth (magenta: unknown)",
        "right",
        gs_title,
        f"{sg_title} raw: {results['sgbm']['coverage_percent']:.0f} % estimated",
        f"{sg_title} + hole filling",
        caption("ghoststereo", "error"),
        caption("sgbm", "error (holes count)"),
        caption("sgbm_filled", "error"),
    ]
    grid = visualize.side_by_side(tiles, labels, columns=3)
    legend = visualize.label(
        visualize.colorbar(min(grid.shape[1], 3 * gt.shape[1]), 0, vmax),
        "disparity colour map (px), magenta = unknown; error: <0.5 <1 <2 <4 <8 >=8 px, magenta = missing",
    )
    panel = visualize.side_by_side([grid, legend], columns=1)
    visualize.save_png(out / "panel.png", panel, meta)


def _print_table(say, protocol: str, results, sgbm, trained: bool, bf16: bool, device: str, threads: int, out):
    sg_title = f"SGBM_{sgbm.mode.upper()}"
    rows = [
        ("GhostStereo" + ("" if trained else " (untrained)") + (", bf16 autocast" if bf16 else ""), "ghoststereo"),
        (f"{sg_title} raw (numDisparities {sgbm.max_disp}, block {sgbm.block_size})", "sgbm"),
        (f"{sg_title} + hole filling", "sgbm_filled"),
    ]
    say(f"\nscores: {protocol}")
    say(f"{'method':<42} {'bad-2.0 %':>9} {'EPE px':>8} {'estimated %':>11} {'time s':>7}")
    for title, key in rows:
        r = results[key]
        say(
            f"{title:<42} {r['bad2.0_percent']:>9.2f} {r['epe_px']:>8.2f} {r['coverage_percent']:>11.1f} {r['seconds']:>7.2f}"
        )
    sgbm_raw = results["sgbm"]
    say(
        f"SGBM raw on the pixels it estimated: bad-2.0 {sgbm_raw['bad2.0_estimated_percent']:.2f} %, "
        f"EPE {sgbm_raw['epe_estimated_px']:.2f} px (EPE is infinite when holes count)"
    )
    precision = "bfloat16 autocast for the network" if bf16 else "float32"
    say(
        f"timing: one run each, {device}, {precision}, {threads} torch threads; the network's time includes its first-call setup"
    )
    say(
        f"the SGBM rows again: ghoststereo predict {out / 'left.png'} {out / 'right.png'} "
        + " ".join(sgbm.predict_flags())
        + " [--fill-holes]"
    )
    say(f"wrote {out / 'panel.png'}, the colour / error maps, the disparities (.pfm) and the pair in {out}/")


def main(
    out_dir="out/demo",
    max_size: Optional[int] = None,
    checkpoint: Optional[str] = None,
    device: str = "cpu",
    as_json: bool = False,
    bf16: bool = False,
    sgbm_block: Optional[int] = None,
    sgbm_mode: Optional[str] = None,
    sgbm_p1: Optional[int] = None,
    sgbm_p2: Optional[int] = None,
    max_memory: Optional[int] = None,
) -> int:
    import torch

    from ghoststereo import memory
    from ghoststereo._optional import require

    for module in ("skimage", "cv2"):  # before any work: the demo's stereo pair and its SGBM baseline
        require(module, "demo")
    say = (lambda m: print(m, file=sys.stderr)) if as_json else print
    out = Path(out_dir)
    if out.exists() and not out.is_dir():
        raise ValueError(f"output: {out} exists and is not a folder")
    out.mkdir(parents=True, exist_ok=True)
    left, right, gt, calib, factor = load_motorcycle(max_size)
    sgbm = sgbm_spec(left.shape[1], factor, sgbm_block, sgbm_mode, sgbm_p1, sgbm_p2)
    h, w = gt.shape
    # the network, SGBM and the colour PNGs run one after the other: the network's peak is the largest
    memory.check_budget(memory.estimate_pair(h, w, ("color",)), max_memory, "Motorcycle pair")
    valid = np.isfinite(gt)
    say(
        f"Middlebury 2014 Motorcycle (the copy shipped in scikit-image), {w} x {h}"
        + (f" (downscaled x{factor:.3f})" if factor != 1 else "")
        + f"; ground truth on {100 * valid.mean():.1f} % of pixels, {np.min(gt[valid]):.1f} .. {np.max(gt[valid]):.1f} px"
    )
    results, images, trained = _run_methods(left, right, gt, sgbm, checkpoint, device, bf16, say)
    _write_maps(out, left, right, images, results, sgbm, trained, bf16)
    threads = torch.get_num_threads()
    protocol = (
        f"all pixels with finite ground truth ({int(valid.sum())} of {h * w}, occluded included), "
        f"{w} x {h}, one image, missing predictions counted as errors"
    )
    _print_table(say, protocol, results, sgbm, trained, bf16, device, threads, out)
    summary = {
        "image": "middlebury2014/Motorcycle (scikit-image copy)",
        "width": w,
        "height": h,
        "scale": factor,
        "protocol": protocol,
        "device": device,
        "threads": threads,
        "bf16_autocast": bf16,
        "results": results,
        "panel": str(out / "panel.png"),
    }
    (out / "scores.json").write_text(json.dumps(summary, indent=2, allow_nan=True))
    if as_json:
        print(json.dumps(summary))
    return 0

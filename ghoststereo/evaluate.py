"""Protocol-exact evaluation: per-image rows, summary, timing, predictions in each benchmark's format.

``evaluate(predictor, dataset, protocol)`` scores any predictor ``(left_uint8, right_uint8) -> (H, W)``
disparity (a GhostStereo model is wrapped through its ``infer``) on raw dataset items
``{"left", "right", "disp", "valid", "name", optional "noc"}``. ``main(argv)`` is
``ghoststereo evaluate``: it builds the method (the network, or SGBM with its settings) from the
same flags and with the same code as ``ghoststereo predict`` (``predict.MethodSpec``). Every number
printed comes with the protocol's one-line description.
"""

from __future__ import annotations

import argparse
import csv
import math
import os
import statistics
import sys
import time
from dataclasses import dataclass, field
from typing import Any, Callable, Dict, List, Optional, Sequence

import numpy as np

from ghoststereo import metrics, scoring

__all__ = [
    "Predictor",
    "EvalResult",
    "as_predictor",
    "evaluate",
    "save_prediction",
    "halve_resolution",
    "SAVE_FORMATS",
    "DATASET_FORMATS",
    "main",
]

Predictor = Callable[[np.ndarray, np.ndarray], np.ndarray]

SAVE_FORMATS = ("kitti", "kitti12", "middlebury", "eth3d", "pfm")
DATASET_FORMATS = {
    "kitti12": "kitti12",
    "kitti15": "kitti",
    "middlebury": "middlebury",
    "eth3d": "eth3d",
    "sceneflow": "pfm",
    "folder": "pfm",
    "synthetic": "pfm",
    "motorcycle": "pfm",
}
DATASETS = tuple(DATASET_FORMATS)


def as_predictor(model_or_fn, device: Optional[str] = None) -> Predictor:
    """A GhostStereo-like object (has ``infer``), a ``predict.Method`` or a plain callable ->
    ``(left, right) -> (H, W) float32``."""
    if hasattr(model_or_fn, "conf_fn") and callable(getattr(model_or_fn, "fn", None)):
        return model_or_fn.fn
    if hasattr(model_or_fn, "infer"):
        model = model_or_fn

        def predict(left, right):
            return model.infer(left, right) if device is None else model.infer(left, right, device=device)

        return predict
    if callable(model_or_fn):
        return model_or_fn
    raise ValueError(
        f"predictor: expected a model with .infer or a callable (left, right) -> disparity, "
        f"got {type(model_or_fn).__name__}"
    )


@dataclass
class EvalResult:
    """Rows (one per image: name, metrics, pixels, seconds), the protocol's summary and the timing setup."""

    protocol: metrics.Protocol
    rows: List[Dict[str, Any]]
    summary: Dict[str, Any]
    threads: int
    device: str
    warmup: int = 0
    saved: List[str] = field(default_factory=list)
    # one entry per --confidence threshold: the protocol's summary over the pixels the network is at
    # least that confident of, and their share of the scored pixels ("coverage", %, pooled)
    confidence: List[Dict[str, Any]] = field(default_factory=list)

    @property
    def seconds(self) -> List[float]:
        return [r["seconds"] for r in self.rows]

    def timing_line(self) -> str:
        s = self.seconds
        if not s:
            return "time per image: no images"
        return (
            f"time per image: mean {statistics.fmean(s):.4f} s, median {statistics.median(s):.4f} s over "
            f"{len(s)} image(s) (device {self.device}, {self.threads} thread(s), {self.warmup} untimed warm-up "
            f"run(s), wall-clock of the predictor call incl. padding and copies)"
        )

    def format_rows(self) -> str:
        names = self.protocol.metrics
        width = max([len("image")] + [len(str(r["name"])) for r in self.rows])
        lines = [f"{'image':<{width}}  " + "  ".join(f"{n:>8}" for n in names) + f"  {'pixels':>9}  {'seconds':>8}"]
        for r in self.rows:
            lines.append(
                f"{str(r['name']):<{width}}  "
                + "  ".join(_fmt(r[n]) for n in names)
                + f"  {r['pixels']:>9d}  {r['seconds']:>8.4f}"
            )
        return "\n".join(lines)

    def format_summary(self) -> str:
        names = self.protocol.metrics
        avg = "per-image mean" if self.protocol.averaging == "per_image" else "pooled"
        lines = [
            "summary (" + avg + f", {self.summary['images']} image(s) scored, "
            f"{self.summary['images_empty']} without valid pixels)",
            "  ".join(f"{n:>8}" for n in names),
            "  ".join(_fmt(self.summary[n]) for n in names),
        ]
        return "\n".join(lines)

    def format_confidence(self) -> str:
        """One line per threshold: coverage and the protocol's metrics over the confident pixels."""
        if not self.confidence:
            return ""
        names = self.protocol.metrics
        lines = [
            "by confidence (each row scores only the pixels whose confidence is at least C, under the same "
            "protocol; coverage: their share of all scored pixels; images: those with any such pixel)",
            f"{'C':>6}  {'coverage':>8}  " + "  ".join(f"{n:>8}" for n in names) + f"  {'images':>6}",
        ]
        for r in self.confidence:
            lines.append(
                f"{r['min_confidence']:>6g}  {r['coverage']:>7.2f}%  "
                + "  ".join(_fmt(r[n]) for n in names)
                + f"  {r['images']:>6d}"
            )
        return "\n".join(lines)

    def report(self) -> str:
        parts = [
            f"protocol: {self.protocol.describe()}",
            self.format_rows(),
            "",
            f"protocol: {self.protocol.describe()}",
            self.format_summary(),
        ]
        if self.confidence:
            parts.append(self.format_confidence())
        return "\n".join(parts + [self.timing_line()])

    def to_csv(self, path: str) -> None:
        """Per-image rows over every scored pixel (the confidence table is printed, not written here)."""
        names = list(self.protocol.metrics)
        os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
        with open(path, "w", newline="") as f:
            w = csv.writer(f)
            w.writerow(["name"] + names + ["pixels", "seconds"])
            for r in self.rows:
                w.writerow([r["name"]] + [repr(float(r[n])) for n in names] + [r["pixels"], f"{r['seconds']:.6f}"])


def _fmt(v: float) -> str:
    return f"{v:>8.4f}" if math.isfinite(v) else f"{str(v):>8}"


def _safe_name(name: str) -> str:
    parts = [p for p in str(name).replace("\\", "/").split("/") if p not in ("", ".", "..")]
    if not parts:
        raise ValueError(f"name: cannot build a file name from {name!r}")
    return os.path.join(*parts)


def save_prediction(
    out_dir: str, name: str, disp: np.ndarray, fmt: str, seconds: Optional[float] = None, method: str = "GhostStereo"
) -> str:
    """Write one prediction in a benchmark's own layout and return its path.

    kitti: ``disp_0/<name>.png`` 16-bit (round(d * 256), 0 = invalid), the KITTI 2015 submission folder;
    kitti12: ``<name>.png``, the same encoding at the top of the folder (KITTI 2012's submission zip);
    middlebury: ``<name>/disp0<method>.pfm`` + ``<name>/time<method>.txt`` (MiddEval3);
    eth3d: ``<name>.pfm`` + ``<name>.txt`` holding ``runtime <seconds>`` (ETH3D two-view);
    pfm: ``<name>.pfm`` (SceneFlow, folder, synthetic; names with '/' become subfolders).
    """
    from ghoststereo.data.io import write_kitti_disparity, write_pfm

    if fmt not in SAVE_FORMATS:
        raise ValueError(f"fmt: expected one of {SAVE_FORMATS}, got {fmt!r}")
    disp = np.asarray(disp, dtype=np.float32)
    rel = _safe_name(name)
    if fmt in ("kitti", "kitti12"):
        path = os.path.join(out_dir, *(("disp_0",) if fmt == "kitti" else ()), rel + ".png")
        os.makedirs(os.path.dirname(path), exist_ok=True)
        write_kitti_disparity(path, disp)
        return path
    if fmt == "middlebury":
        folder = os.path.join(out_dir, rel)
        os.makedirs(folder, exist_ok=True)
        path = os.path.join(folder, f"disp0{method}.pfm")
        write_pfm(path, disp)
        if seconds is not None:
            with open(os.path.join(folder, f"time{method}.txt"), "w") as f:
                f.write(f"{seconds:.6f}\n")
        return path
    path = os.path.join(out_dir, rel + ".pfm")
    os.makedirs(os.path.dirname(path), exist_ok=True)
    write_pfm(path, disp)
    if fmt == "eth3d" and seconds is not None:
        with open(os.path.join(out_dir, rel + ".txt"), "w") as f:
            f.write(f"runtime {seconds:.6f}\n")
    return path


def halve_resolution(item: Dict[str, Any]) -> Dict[str, Any]:
    """Full (F) -> half resolution: images 2x2 box-averaged, disparity and masks through
    :func:`ghoststereo.data.transforms.downscale_disparity` (sampled at each block's centre, so aligned
    with the averaged images; unknown where any centre pixel is unknown) and the disparity divided by 2.

    Odd sizes drop the last row/column. This is a fallback: MiddEval3's own H images are the reference
    for the Middlebury protocol.
    """
    from ghoststereo.data.transforms import downscale_disparity

    out = dict(item)
    h, w = np.asarray(item["left"]).shape[:2]
    h2, w2 = h // 2, w // 2
    for key in ("left", "right"):
        img = np.asarray(item[key])[: 2 * h2, : 2 * w2].astype(np.float32)
        img = img.reshape(h2, 2, w2, 2, *img.shape[2:]).mean(axis=(1, 3))
        out[key] = np.clip(np.rint(img), 0, 255).astype(np.uint8)
    if item.get("disp") is not None:
        out["disp"] = downscale_disparity(item["disp"], 2)
    for key in ("valid", "noc"):
        if item.get(key) is not None:
            mask = np.asarray(item[key], dtype=bool)
            out[key] = np.isfinite(downscale_disparity(np.where(mask, 0.0, np.inf), 2))
    return out


def _array(x) -> np.ndarray:
    if hasattr(x, "detach") and hasattr(x, "cpu"):  # a torch tensor, without importing torch for arrays
        x = x.detach().cpu().numpy()
    return np.asarray(x)


def _torch_threads() -> int:
    import torch

    return torch.get_num_threads()


def _check_thresholds(confidence: Sequence[float]) -> List[float]:
    try:
        thresholds = [float(c) for c in confidence if not isinstance(c, (bool, str))]
        ok = len(thresholds) == len(confidence) and all(0 <= c <= 1 for c in thresholds)
    except (TypeError, ValueError):
        ok = False
    if not ok:
        raise ValueError(f"confidence: expected a sequence of thresholds in [0, 1], got {confidence!r}")
    return thresholds


def _prediction_fn(predictor, with_confidence: bool):
    """``(left, right) -> (disparity, confidence or None)`` for a predictor that evaluate accepts."""
    if with_confidence and getattr(predictor, "conf_fn", None) is not None:
        return predictor.conf_fn
    if with_confidence:
        if not hasattr(predictor, "infer"):
            raise ValueError(
                f"confidence: needs a GhostStereo model (its infer gives a confidence), got "
                f"{getattr(predictor, 'name', None) or type(predictor).__name__}"
            )
        model = predictor
        return lambda left, right: model.infer(left, right, return_confidence=True)
    plain = as_predictor(predictor)
    return lambda left, right: (plain(left, right), None)


def _budget_check(predictor, max_memory, save_formats: Sequence[str]):
    """``check(item, index)``: refuses, before the predictor runs, a pair over ``max_memory``."""
    if max_memory is None:
        return lambda item, i: None
    from ghoststereo import memory

    # a predict.Method (the CLI's) knows its range and kind; a bare model its config's range
    method = "sgbm" if str(getattr(predictor, "name", "")).startswith("sgbm") else "ghoststereo"
    max_disp = int(getattr(predictor, "max_disp", None) or getattr(getattr(predictor, "config", None), "max_disp", 192))
    limit = None if max_memory == "auto" else max_memory

    def check(item, i):
        h, w = item["left"].shape[:2]
        est = memory.estimate_pair(h, w, list(save_formats), method=method, max_disp=max_disp)
        memory.check_budget(est, limit, f"image {item.get('name', i)!r}")

    return check


def _raw_items(dataset, n: int, halve: bool, progress: bool):
    """``(index, item)`` with numpy images, float32 ground truth (or None) and bool masks."""
    iterator = range(n)
    if progress:
        from tqdm import tqdm

        iterator = tqdm(iterator, desc="evaluate", file=sys.stderr, dynamic_ncols=True)
    for i in iterator:
        item = dataset[i]
        if halve:
            item = halve_resolution(item)
        out = dict(item, left=_array(item["left"]), right=_array(item["right"]))
        if out["left"].dtype != np.uint8 or out["right"].dtype != np.uint8:
            raise ValueError(
                f"dataset: expected raw uint8 images (no transform), got {out['left'].dtype}/{out['right'].dtype}"
            )
        out["disp"] = _array(item["disp"]).astype(np.float32) if item.get("disp") is not None else None
        for key in ("valid", "noc"):
            out[key] = None if item.get(key) is None else _array(item[key]).astype(bool)
        yield i, out


def _checked(pred, conf, item, name) -> tuple:
    pred = np.squeeze(_array(pred).astype(np.float32))
    if pred.shape != item["left"].shape[:2]:
        raise ValueError(
            f"predictor: returned shape {pred.shape} for image {name!r}, expected the image shape "
            f"{item['left'].shape[:2]}"
        )
    if conf is not None:
        conf = np.squeeze(_array(conf))
        if conf.shape != pred.shape:
            raise ValueError(
                f"predictor: returned confidence shape {conf.shape} for image {name!r}, expected the "
                f"image shape {pred.shape}"
            )
    return pred, conf


def evaluate(
    predictor,
    dataset,
    protocol: metrics.Protocol,
    *,
    limit: Optional[int] = None,
    save_predictions: Optional[str] = None,
    save_format: str = "pfm",
    method: str = "GhostStereo",
    halve: bool = False,
    warmup: int = 0,
    progress: bool = False,
    device: str = "cpu",
    csv_path: Optional[str] = None,
    confidence: Sequence[float] = (),
    max_memory: Optional[Any] = None,
) -> EvalResult:
    """Score ``predictor`` on ``dataset`` under ``protocol`` (through ``scoring.score_items``).

    predictor: a model with ``infer`` or a callable ``(left_uint8 HxWx3, right_uint8) -> (H, W)``.
    dataset: indexable raw items (uint8 images, float32 disparity, bool valid, name, optional noc).
    halve: evaluate at half resolution (see :func:`halve_resolution`), for Middlebury F data.
    warmup: untimed predictor calls on the first pair before timing (first-call allocations).
    confidence: thresholds C in [0, 1]; for each, the protocol's metrics again over only the pixels
    whose confidence (``infer(..., return_confidence=True)``, so the predictor must be a GhostStereo
    model or a ``predict.Method`` with a ``conf_fn``) is at least C, and their coverage
    (``EvalResult.confidence``). The rows and the summary stay those of every pixel.
    max_memory: bytes, or "auto" (``memory.default_limit()``): refuse, before the predictor runs on
    it, an image whose estimated peak (``ghoststereo.memory``) exceeds it; None checks nothing.
    """
    if not isinstance(protocol, metrics.Protocol):
        raise ValueError(f"protocol: expected a metrics.Protocol, got {type(protocol).__name__}")
    if limit is not None and limit < 1:
        raise ValueError(f"limit: expected an integer >= 1, got {limit}")
    if save_predictions is not None and save_format not in SAVE_FORMATS:
        raise ValueError(f"save_format: expected one of {SAVE_FORMATS}, got {save_format!r}")
    thresholds = _check_thresholds(confidence)
    predict = _prediction_fn(predictor, bool(thresholds))
    check_budget = _budget_check(predictor, max_memory, [save_format] if save_predictions else [])
    n = len(dataset) if limit is None else min(limit, len(dataset))
    scorer = scoring.Scorer(protocol, thresholds)
    rows: List[Dict[str, Any]] = []
    saved: List[str] = []
    seconds: List[float] = []

    def items():
        for i, item in _raw_items(dataset, n, halve, progress):
            check_budget(item, i)
            if i == 0:
                for _ in range(warmup):
                    predict(item["left"], item["right"])
            item.setdefault("name", i)
            yield str(item["name"]), item

    def timed(item):
        start = time.perf_counter()
        pred, conf = predict(item["left"], item["right"])
        seconds.append(time.perf_counter() - start)
        return _checked(pred, conf, item, item["name"])

    def keep(name, item, pred, row):
        row["seconds"] = seconds[-1]
        rows.append(row)
        if save_predictions:
            saved.append(save_prediction(save_predictions, name, pred, save_format, seconds[-1], method))

    scoring.score_items(items(), [(timed, [scorer])], on_row=keep)
    result = EvalResult(protocol, rows, scorer.summary(), _torch_threads(), str(device), warmup, saved)
    result.confidence.extend(scorer.confidence_summaries())
    if csv_path:
        result.to_csv(csv_path)
    return result


# --------------------------------------------------------------------------- command line


DESCRIPTION = "Evaluate under a benchmark's protocol (printed with every number)."


def build_parser() -> argparse.ArgumentParser:
    from ghoststereo._cli_util import OneLineParser

    p = OneLineParser(prog="ghoststereo evaluate", description=DESCRIPTION)
    add_arguments(p)
    return p


def add_arguments(p: argparse.ArgumentParser) -> None:
    """The flags of ``ghoststereo evaluate``: the data set and its protocol's overrides, the method
    (``predict.add_method_arguments``), timing and outputs."""
    from ghoststereo._cli_util import memory_size, non_negative_int, positive_int, unit_interval
    from ghoststereo.predict import add_method_arguments

    p.description = DESCRIPTION
    p.add_argument("--dataset", required=True, choices=DATASETS)
    p.add_argument("--root", help="dataset root (not needed for synthetic)")
    p.add_argument("--csv", help="write per-image rows to this CSV file")
    p.add_argument(
        "--save-predictions",
        metavar="DIR",
        help="write predictions in the dataset's format (KITTI disp_0/*.png 16-bit, PFM otherwise)",
    )
    p.add_argument(
        "--max-disp",
        type=float,
        help="override the protocol's upper bound of the mask 0 < gt < max_disp (0: no bound); "
        "scoring only, it does not change the synthetic scenes (see --synthetic-max-disp)",
    )
    p.add_argument(
        "--synthetic-max-disp",
        type=positive_int,
        default=192,
        metavar="N",
        help="synthetic dataset only: largest disparity the generated scenes contain (default 192)",
    )
    p.add_argument("--inclusive", action="store_true", help="use gt <= max_disp")
    p.add_argument("--pixels", choices=["all", "noc"], help="override the protocol's pixel set")
    p.add_argument("--averaging", choices=["per_image", "pooled"], help="override the protocol's averaging")
    p.add_argument(
        "--split",
        help="dataset split passed to build_dataset (KITTI: all/train/val/test, default "
        "all; SceneFlow: test by default; Middlebury/ETH3D: train/test)",
    )
    p.add_argument(
        "--resolution",
        default="H",
        choices=["F", "H", "Q"],
        help="Middlebury resolution to load (default H, the protocol's half resolution)",
    )
    p.add_argument(
        "--halve",
        action="store_true",
        help="downsample loaded data by 2 (images 2x2 box-averaged, disparity at the blocks' centres and / 2); "
        "use with --resolution F for a half-resolution Middlebury evaluation from F data",
    )
    p.add_argument(
        "--max-memory",
        type=memory_size,
        metavar="SIZE",
        help="refuse an image whose estimated peak memory exceeds SIZE (e.g. 8G; default: 90%% of the "
        "available memory)",
    )
    p.add_argument("--threads", type=positive_int, help="torch intra-op threads")
    p.add_argument(
        "--limit", type=positive_int, help="evaluate the first N images only (synthetic: number of scenes, default 16)"
    )
    p.add_argument("--seed", type=int, default=12345, help="synthetic scenes' seed")
    p.add_argument("--size", type=int, nargs=2, default=[256, 512], metavar=("H", "W"), help="synthetic scene size")
    p.add_argument("--warmup", type=non_negative_int, default=1, help="untimed warm-up calls before timing")
    add_method_arguments(p, search_flag="--search-max-disp", search_dest="search_max_disp")
    p.add_argument(
        "--method-name",
        metavar="NAME",
        help="method name in Middlebury file names (default GhostStereo, or SGBM with --method sgbm)",
    )
    p.add_argument(
        "--confidence",
        type=unit_interval,
        nargs="+",
        metavar="C",
        help="also score, for each C in [0, 1], only the pixels whose confidence is at least C, with "
        "their coverage (the network's confidence: see predict --min-confidence)",
    )
    p.add_argument("--no-progress", action="store_true")


def _load_predictor(spec):
    # the construction `ghoststereo predict` runs: shipped weights by default, a ValueError for a bad
    # checkpoint or an unavailable device, the exact inference rewrite; or SGBM with its settings
    from ghoststereo.predict import build_method

    return build_method(spec, log=lambda m: print(m, file=sys.stderr))


def _build_eval_set(args):
    from ghoststereo.data.datasets import build_dataset

    kwargs: Dict[str, Any] = {}
    if args.dataset == "synthetic":
        kwargs = {
            "length": 16 if args.limit is None else args.limit,
            "size": tuple(args.size),
            "seed": args.seed,
            "max_disp": args.synthetic_max_disp,
        }
    if args.dataset == "middlebury":
        kwargs["resolution"] = args.resolution
    split = args.split or {"kitti12": "all", "kitti15": "all", "sceneflow": "test"}.get(args.dataset)
    if split:
        kwargs["split"] = split
    return build_dataset(args.dataset, args.root, **kwargs)


def _protocol(args) -> metrics.Protocol:
    """The data set's protocol with the flags' overrides and the resolution this run scores."""
    overrides: Dict[str, Any] = {}
    if args.max_disp is not None:
        overrides["max_disp"] = None if args.max_disp == 0 else args.max_disp
    if args.inclusive:
        overrides["inclusive"] = True
    if args.pixels:
        overrides["pixels"] = args.pixels
    if args.averaging:
        overrides["averaging"] = args.averaging
    if args.dataset == "middlebury":
        res = {"F": "full (F)", "H": "half (H)", "Q": "quarter (Q)"}[args.resolution]
        if args.halve:
            res = {
                "F": "half (F downsampled by 2)",
                "H": "quarter (H downsampled by 2)",
                "Q": "eighth (Q downsampled by 2)",
            }[args.resolution]
        overrides["resolution"] = res
    elif args.halve:
        overrides["resolution"] = "half (downsampled by 2)"
    elif args.dataset == "synthetic":
        overrides["resolution"] = f"full ({args.size[1]}x{args.size[0]} synthetic)"
    elif args.dataset == "folder":
        overrides["resolution"] = "full (as stored)"
    if args.dataset == "motorcycle":
        # scikit-image's Middlebury pair ships without a noc mask: the preset's bad-2.0 (pixels of this
        # quarter-size pair, not MiddEval3's full-resolution thresholds) over all known pixels.
        protocol = metrics.get_protocol("middlebury").with_(
            name="motorcycle", pixels="all", resolution="quarter (scikit-image copy, 741x500)"
        )
        return protocol.with_(**overrides) if overrides else protocol
    return metrics.get_protocol(args.dataset, **overrides)


def main(argv: Optional[Sequence[str]] = None) -> int:
    """``ghoststereo evaluate``. Bad input raises ValueError and bad usage ``_cli_util.UsageError``;
    ``cli.main`` turns them into one ``error:`` line with exit 1 and 2."""
    return run(build_parser().parse_args(argv))


def run(args: argparse.Namespace) -> int:
    """Evaluate as the parsed flags say and print the rows, the summary and the timing."""
    from ghoststereo._cli_util import UsageError
    from ghoststereo.predict import method_spec_from_args

    spec = method_spec_from_args(args, search_dest="search_max_disp")  # a UsageError before torch loads
    if args.confidence and spec.method == "sgbm":
        raise UsageError("confidence: --method sgbm has no confidence (it is the network's)")
    if args.threads is not None:
        import torch

        torch.set_num_threads(args.threads)
    protocol = _protocol(args)
    dataset = _build_eval_set(args)
    model = _load_predictor(spec)
    if args.dataset == "middlebury" and args.resolution != "H" and not (args.resolution == "F" and args.halve):
        print(
            f"note: the Middlebury protocol is half resolution; this run scores {protocol.resolution}", file=sys.stderr
        )
    print(f"protocol: {protocol.describe()}")
    result = evaluate(
        model,
        dataset,
        protocol,
        limit=None if args.dataset == "synthetic" else args.limit,
        save_predictions=args.save_predictions,
        save_format=DATASET_FORMATS[args.dataset],
        method=args.method_name or {"ghoststereo": "GhostStereo", "sgbm": "SGBM"}[spec.method],
        halve=args.halve,
        warmup=args.warmup,
        progress=not args.no_progress,
        device=args.device,
        csv_path=args.csv,
        confidence=args.confidence or (),
        max_memory=args.max_memory or "auto",
    )
    print(result.format_rows())
    print()
    print(f"protocol: {protocol.describe()}")
    print(result.format_summary())
    if result.confidence:
        print(result.format_confidence())
    print(result.timing_line())
    if args.csv:
        print(f"per-image rows: {args.csv}")
    if args.save_predictions:
        print(f"predictions ({DATASET_FORMATS[args.dataset]} format): {args.save_predictions}")
    return 0


if __name__ == "__main__":
    from ghoststereo._cli_util import exit_with

    exit_with(main)

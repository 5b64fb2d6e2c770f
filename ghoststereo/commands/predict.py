"""``ghoststereo predict``: disparity (and depth, confidence, point clouds) for rectified pairs."""

from __future__ import annotations

import argparse
import math
from pathlib import Path

from ghoststereo._cli_util import UsageError, memory_size, non_negative_float, positive_int, unit_fraction
from ghoststereo.commands._common import set_threads

__all__ = ["add_arguments", "run", "check_usage"]

DESCRIPTION = (
    "Disparity (left-referenced, px) for rectified pairs. LEFT/RIGHT: two image files, two "
    "folders (pairs matched by file name), or two quoted glob patterns (paired by what their wildcards "
    "matched; in sorted order, with a warning, only where no name pairs that way)."
)


def _formats(text: str):
    from ghoststereo.predict import parse_formats

    try:
        return parse_formats(text)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(str(exc).removeprefix("format: ")) from None


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """The pairs, the outputs, the method (``predict.add_method_arguments``), the left-right check,
    the colour PNG, the calibration and ``--adapt``."""
    from ghoststereo import adapt_cli
    from ghoststereo import predict as predict_mod  # numpy and PIL, no torch: the method flags are shared

    parser.description = DESCRIPTION
    parser.add_argument("left", nargs="?", metavar="LEFT")
    parser.add_argument("right", nargs="?", metavar="RIGHT")
    parser.add_argument(
        "--list", metavar="FILE", help="text file with 'LEFT RIGHT' per line (paths relative to the file)"
    )
    parser.add_argument("-o", "--output", metavar="OUT", default="out", help="output folder (default: ./out)")
    parser.add_argument(
        "--format",
        type=_formats,
        default=("pfm", "png16", "npy", "color"),
        metavar="LIST",
        help="comma-separated list from pfm,png16,npy,color (the disparity; default: these four), "
        "depth (NAME_depth.pfm and .npy in the calibration's unit; needs --calib or "
        "--focal/--baseline; depth.pfm or depth.npy for one of them) and conf (the network's "
        "confidence in [0, 1]: NAME_conf.pfm, .npy and 16-bit .png, round(c * 65535); conf.pfm, "
        "conf.npy or conf.png16 for one of them)",
    )
    predict_mod.add_method_arguments(parser)
    parser.add_argument(
        "--lr-check",
        type=non_negative_float,
        metavar="TAU",
        help="left-right consistency check: run again on the mirrored, swapped pair and mark pixels whose "
        "two views disagree by more than TAU px as unknown (occlusions, mismatches; twice the time)",
    )
    parser.add_argument(
        "--scale",
        type=unit_fraction,
        default=1.0,
        metavar="S",
        help="run on the pair resized by S in (0, 1] and bring the disparity back to full size (for pairs "
        "whose disparities exceed the search range, e.g. 0.5 covers 2x max-disp; default 1)",
    )
    _add_output_arguments(parser)
    _add_calibration_arguments(parser)
    parser.add_argument("--no-progress", action="store_true", help="no progress bar for many pairs")
    parser.add_argument(
        "--max-memory",
        type=memory_size,
        metavar="SIZE",
        help="refuse, before any work, a pair whose estimated peak memory exceeds SIZE (e.g. 8G; default: "
        "90%% of the available memory)",
    )
    adapt_cli.add_predict_arguments(parser)  # the adaptation's flags, kept beside it


def _add_output_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--color-range",
        type=float,
        nargs=2,
        metavar=("MIN", "MAX"),
        help="disparity range in px of the colour PNG (default: the map's own 1st to 99th percentile; "
        "the range is written into the PNG's text metadata)",
    )
    parser.add_argument("--color-bar", action="store_true", help="add a labelled colour bar below the colour PNG's map")
    parser.add_argument(
        "--threads", type=positive_int, metavar="N", help="CPU threads for torch (default: torch's choice)"
    )


def _add_calibration_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--calib",
        metavar="FILE",
        help="Middlebury/ETH3D calib.txt or KITTI calib file (for --ply and "
        "--format depth; depth comes out in its unit: mm for Middlebury "
        "and ETH3D, m for KITTI)",
    )
    parser.add_argument("--focal", type=float, metavar="PX", help="focal length in px (instead of --calib)")
    parser.add_argument(
        "--baseline", type=float, metavar="B", help="baseline; depth comes out in its unit (instead of --calib)"
    )
    parser.add_argument(
        "--doffs", type=float, default=0.0, metavar="PX", help="principal-point x offset cx_right - cx_left (default 0)"
    )
    parser.add_argument("--cx", type=float, metavar="PX", help="principal point x (default: image centre)")
    parser.add_argument("--cy", type=float, metavar="PX", help="principal point y (default: image centre)")
    parser.add_argument(
        "--ply", action="store_true", help="also write NAME.ply (x y z red green blue), needs a calibration"
    )
    parser.add_argument(
        "--ply-ascii", action="store_true", help="write the PLY as ASCII instead of binary little-endian"
    )


def _check_pairs_and_method(args):
    from ghoststereo import predict

    if args.list is not None and (args.left is not None or args.right is not None):
        raise UsageError("list: give either LEFT RIGHT or --list FILE, not both")
    if args.list is None and (args.left is None or args.right is None):
        raise UsageError(
            "right: expected LEFT and RIGHT (files, folders or glob patterns) or --list FILE"
            if args.left is not None
            else "left: expected LEFT and RIGHT (files, folders or glob patterns) or --list FILE"
        )
    spec = predict.method_spec_from_args(args)
    if spec.method == "sgbm" and any(f.startswith("conf") for f in args.format):
        raise UsageError("format: conf is the network's confidence; --method sgbm has none")
    return spec


def _check_calibration(args) -> None:
    if args.calib and (args.focal is not None or args.baseline is not None):
        raise UsageError("calib: give either --calib FILE or --focal/--baseline, not both")
    if (args.focal is None) != (args.baseline is None):
        raise UsageError("calib: --focal and --baseline go together")
    if args.focal is not None and not (
        math.isfinite(args.focal) and args.focal > 0 and math.isfinite(args.baseline) and args.baseline > 0
    ):
        raise UsageError(
            f"calib: --focal and --baseline must be positive numbers, got {args.focal} and {args.baseline}"
        )
    for flag in ("doffs", "cx", "cy"):
        value = getattr(args, flag)
        if value is not None and not math.isfinite(value):
            raise UsageError(f"calib: --{flag} must be a finite number of pixels, got {value}")
    has_calib = args.calib is not None or args.focal is not None
    if args.ply and not has_calib:
        raise UsageError("ply: a point cloud needs a calibration (--calib FILE, or --focal PX --baseline B)")
    if any(f.startswith("depth") for f in args.format) and not has_calib:
        raise UsageError("format: depth needs a calibration (--calib FILE, or --focal PX --baseline B)")


def check_usage(args):
    """Every predict flag combination that cannot run, as a UsageError, before torch or a model loads;
    returns the MethodSpec."""
    spec = _check_pairs_and_method(args)
    _check_calibration(args)
    if args.color_range is not None:
        lo, hi = args.color_range
        if not (math.isfinite(lo) and math.isfinite(hi) and hi > lo):
            raise UsageError(f"color_range: expected finite MIN < MAX, got {lo:g} {hi:g}")
    if (args.color_range is not None or args.color_bar) and "color" not in args.format:
        raise UsageError(
            "color_range: --color-range and --color-bar apply to the colour PNG; add color to --format"
            if args.color_range is not None
            else "color_bar: --color-bar applies to the colour PNG; add color to --format"
        )
    if args.adapt is not None and spec.method == "sgbm":
        raise UsageError("adapt: --method sgbm has no weights to adapt (it is the network's option)")
    if args.adapt_fuse is not None and args.adapt is None:
        raise UsageError("adapt-fuse: only with --adapt (it fuses the adaptation's proxy labels)")
    return spec


def _calibration(args):
    from ghoststereo import geometry

    if args.calib:
        return geometry.load_calibration(args.calib)
    if args.focal is None:
        return None

    def for_size(shape):
        h, w = shape
        return geometry.Calibration(
            fx=args.focal,
            baseline=args.baseline,
            doffs=args.doffs,
            unit="baseline unit",
            cx=(w - 1) / 2 if args.cx is None else args.cx,
            cy=(h - 1) / 2 if args.cy is None else args.cy,
        )

    return for_size


def run(args: argparse.Namespace) -> int:
    from ghoststereo import memory, predict

    spec = check_usage(args)
    pairs = predict.discover_pairs(args.left, args.right, args.list)
    calib = _calibration(args)
    sizes = predict.precheck_pairs(pairs)
    predict.check_scale(sizes, args.scale)
    # before any weights load, at the range asked for; again below if the checkpoint's is wider
    assumed = args.max_disp or predict.DEFAULT_MAX_DISP
    budget = (args.format, args.method, assumed, args.scale, args.lr_check is not None, args.ply, args.max_memory)
    memory.check_pairs(pairs, *budget, sizes=sizes)
    set_threads(args.threads)
    method = predict.build_method(
        spec,
        lr_check=args.lr_check,
        scale=args.scale,
        adapt=args.adapt,
        progress=not args.no_progress,
        adapt_fuse=args.adapt_fuse,
    )
    if method.max_disp is not None and int(method.max_disp) > assumed:  # a checkpoint with a wider range
        memory.check_pairs(pairs, args.format, args.method, int(method.max_disp), *budget[3:], sizes=sizes)
    predict.run(
        pairs,
        Path(args.output),
        method,
        args.format,
        calib=calib,
        ply=args.ply,
        ply_binary=not args.ply_ascii,
        progress=not args.no_progress,
        color_range=None if args.color_range is None else tuple(args.color_range),
        color_bar=args.color_bar,
    )
    return 0

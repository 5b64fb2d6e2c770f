"""The ``ghoststereo`` command: predict, demo, bench, export, train, evaluate.

Exit codes: 0 success; 1 bad input or a failed run (unreadable or mismatched images, missing
checkpoint, no CUDA); 2 bad command-line usage (unknown flag, unknown format name); 130 interrupted.
Every failure prints exactly one line on stderr starting with ``error:`` and no traceback
(set ``GHOSTSTEREO_DEBUG=1`` to get the traceback as well); every Python warning prints as one
``warning: ...`` line. Usage errors (exit 2) that need no image or model are found before torch
is imported or a model loads.

Every command but ``train`` runs with freed memory kept for reuse (``ghoststereo.allocator``: no
page faults on the activations of the second and later passes); ``GHOSTSTEREO_MALLOC=default``
turns that off, ``GHOSTSTEREO_MALLOC=reuse`` turns it on for ``train`` too.
"""

from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path
from typing import List, Optional

__all__ = ["main", "build_parser"]

EXIT_INPUT = 1
EXIT_USAGE = 2


from ghoststereo._cli_util import OneLineParser as _Parser  # noqa: E402  (shared with train/evaluate)
from ghoststereo._cli_util import UsageError, memory_size, run_main  # noqa: E402
from ghoststereo._cli_util import non_negative_float as _non_negative_float  # noqa: E402
from ghoststereo._cli_util import non_negative_int as _non_negative_int  # noqa: E402
from ghoststereo._cli_util import positive_int as _positive_int  # noqa: E402
from ghoststereo._cli_util import unit_fraction as _unit_fraction  # noqa: E402


def _formats(text: str):
    from ghoststereo.predict import parse_formats

    try:
        return parse_formats(text)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(str(exc).removeprefix("format: ")) from None


def build_parser() -> argparse.ArgumentParser:
    from ghoststereo import predict as predict_mod  # numpy and PIL, no torch: the method flags are shared

    p = _Parser(
        prog="ghoststereo",
        description="Ghost-Stereo stereo matching: disparity, depth and point clouds from rectified pairs.",
    )
    p.add_argument("--version", action="version", version=f"ghoststereo {__import__('ghoststereo').__version__}")
    sub = p.add_subparsers(dest="command", metavar="COMMAND", parser_class=_Parser)

    pr = sub.add_parser(
        "predict",
        help="disparity for one pair, two folders, two glob patterns or a list file",
        description="Disparity (left-referenced, px) for rectified pairs. LEFT/RIGHT: two image files, two "
        "folders (pairs matched by file name), or two quoted glob patterns (paired by what their wildcards "
        "matched; in sorted order, with a warning, only where no name pairs that way).",
    )
    pr.add_argument("left", nargs="?", metavar="LEFT")
    pr.add_argument("right", nargs="?", metavar="RIGHT")
    pr.add_argument("--list", metavar="FILE", help="text file with 'LEFT RIGHT' per line (paths relative to the file)")
    pr.add_argument("-o", "--output", metavar="OUT", default="out", help="output folder (default: ./out)")
    pr.add_argument(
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
    predict_mod.add_method_arguments(pr)
    pr.add_argument(
        "--lr-check",
        type=_non_negative_float,
        metavar="TAU",
        help="left-right consistency check: run again on the mirrored, swapped pair and mark pixels whose "
        "two views disagree by more than TAU px as unknown (occlusions, mismatches; twice the time)",
    )
    pr.add_argument(
        "--scale",
        type=_unit_fraction,
        default=1.0,
        metavar="S",
        help="run on the pair resized by S in (0, 1] and bring the disparity back to full size (for pairs "
        "whose disparities exceed the search range, e.g. 0.5 covers 2x max-disp; default 1)",
    )
    pr.add_argument(
        "--color-range",
        type=float,
        nargs=2,
        metavar=("MIN", "MAX"),
        help="disparity range in px of the colour PNG (default: the map's own 1st to 99th percentile; "
        "the range is written into the PNG's text metadata)",
    )
    pr.add_argument("--color-bar", action="store_true", help="add a labelled colour bar below the colour PNG's map")
    pr.add_argument(
        "--threads", type=_positive_int, metavar="N", help="CPU threads for torch (default: torch's choice)"
    )
    pr.add_argument(
        "--calib",
        metavar="FILE",
        help="Middlebury/ETH3D calib.txt or KITTI calib file (for --ply and "
        "--format depth; depth comes out in its unit: mm for Middlebury "
        "and ETH3D, m for KITTI)",
    )
    pr.add_argument("--focal", type=float, metavar="PX", help="focal length in px (instead of --calib)")
    pr.add_argument(
        "--baseline", type=float, metavar="B", help="baseline; depth comes out in its unit (instead of --calib)"
    )
    pr.add_argument(
        "--doffs", type=float, default=0.0, metavar="PX", help="principal-point x offset cx_right - cx_left (default 0)"
    )
    pr.add_argument("--cx", type=float, metavar="PX", help="principal point x (default: image centre)")
    pr.add_argument("--cy", type=float, metavar="PX", help="principal point y (default: image centre)")
    pr.add_argument(
        "--ply", action="store_true", help="also write NAME.ply (x y z red green blue), needs a calibration"
    )
    pr.add_argument("--ply-ascii", action="store_true", help="write the PLY as ASCII instead of binary little-endian")
    pr.add_argument("--no-progress", action="store_true", help="no progress bar for many pairs")
    pr.add_argument(
        "--max-memory",
        type=memory_size,
        metavar="SIZE",
        help="refuse, before any work, a pair whose estimated peak memory exceeds SIZE (e.g. 8G; default: "
        "90%% of the available memory)",
    )
    from ghoststereo import adapt_cli as _adapt  # the adaptation's flags, kept beside it

    _adapt.add_predict_arguments(pr)

    de = sub.add_parser("demo", help="run on the built-in Middlebury Motorcycle pair and score against ground truth")
    de.add_argument("-o", "--output", metavar="OUT", default="out/demo", help="output folder (default: ./out/demo)")
    de.add_argument(
        "--max-size",
        type=_positive_int,
        metavar="N",
        help="downscale by the smallest integer factor that makes the longer side at most N px",
    )
    predict_mod.add_method_arguments(de, choose=False, search_flag=None, confidence=False, fill=False)
    de.add_argument("--threads", type=_positive_int, metavar="N", help="CPU threads for torch")
    de.add_argument("--json", action="store_true", help="print the scores as one JSON object on stdout")
    de.add_argument(
        "--max-memory",
        type=memory_size,
        metavar="SIZE",
        help="refuse, before the network runs, if the estimated peak memory exceeds SIZE (default: 90%% of "
        "the available memory)",
    )

    be = sub.add_parser("bench", help="latency of the whole model and of the three ops, fused vs reference")
    be.add_argument("--json", action="store_true", help="one JSON object on stdout, progress on stderr")
    be.add_argument(
        "--quick", action="store_true", help="small inputs and one repeat (a smoke test, not the paper's sizes)"
    )
    be.add_argument(
        "--threads", type=_positive_int, metavar="N", help="CPU threads for torch (default: torch's choice)"
    )
    be.add_argument(
        "--repeat",
        type=_positive_int,
        metavar="N",
        help="timed runs per measurement, median reported (default 5; 1 with --quick)",
    )
    be.add_argument(
        "--warmup", type=_non_negative_int, metavar="N", help="untimed runs first (default 2; 1 with --quick)"
    )
    be.add_argument("--no-model", action="store_true", help="per-op latency only")
    be.add_argument(
        "--bf16",
        action="store_true",
        help="whole model under bfloat16 autocast (both paths; the per-op rows stay float32; minutes on a "
        "CPU without hardware bf16)",
    )
    be.add_argument(
        "--max-disp",
        type=_positive_int,
        default=192,
        metavar="N",
        help="disparity range of the whole-model rows, a multiple of 32 (default 192; the op rows stay at 192)",
    )
    be.add_argument(
        "--no-fold",
        action="store_true",
        help="time the network as trained, without the exact inference rewrites (BN folding, layouts)",
    )
    be.add_argument(
        "--train",
        action="store_true",
        help="also time one training step (forward, loss, backward, Adam; float32) at 256x512, batch 2 "
        "(64x128, batch 1 with --quick)",
    )

    ex = sub.add_parser("export", help="export to ONNX with the plain-tensor reference ops")
    ex.add_argument("--onnx", required=True, metavar="FILE", help="output .onnx file")
    ex.add_argument(
        "--height", type=_positive_int, default=384, metavar="H", help="input height, multiple of 32 (default 384)"
    )
    ex.add_argument(
        "--width", type=_positive_int, default=1248, metavar="W", help="input width, multiple of 32 (default 1248)"
    )
    ex.add_argument(
        "--checkpoint",
        metavar="FILE",
        help="weights to export (default: the shipped weights; untrained, seeded, when none are shipped)",
    )
    ex.add_argument(
        "--max-disp",
        type=_positive_int,
        metavar="N",
        help="disparity range, a multiple of 32 (default 192; a checkpoint's can be narrowed, not widened)",
    )
    ex.add_argument("--opset", type=_positive_int, default=17, help="ONNX opset (default 17)")

    _adapt.add_adapt_parser(sub)

    sub.add_parser("train", help="train (options: ghoststereo train --help)", add_help=False)
    sub.add_parser("evaluate", help="evaluate on a benchmark (options: ghoststereo evaluate --help)", add_help=False)
    return p


def _set_threads(n: Optional[int]) -> None:
    if n:
        import torch

        torch.set_num_threads(n)


def _check_predict_usage(args):
    """Every predict flag combination that cannot run, as a UsageError, before torch or a model loads;
    returns the MethodSpec."""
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


def _cmd_predict(args) -> int:
    from ghoststereo import predict

    spec = _check_predict_usage(args)
    pairs = predict.discover_pairs(args.left, args.right, args.list)
    calib = _calibration(args)
    predict.precheck_pairs(pairs)
    predict.check_scale(pairs, args.scale)
    from ghoststereo import memory

    # before any weights load, at the range asked for; again below if the checkpoint's is wider
    assumed = args.max_disp or predict.DEFAULT_MAX_DISP
    budget = (args.format, args.method, assumed, args.scale, args.lr_check is not None, args.ply, args.max_memory)
    memory.check_pairs(pairs, *budget)
    _set_threads(args.threads)
    method = predict.build_method(
        spec, lr_check=args.lr_check, scale=args.scale, adapt=args.adapt, progress=not args.no_progress
    )
    if method.max_disp is not None and int(method.max_disp) > assumed:  # a checkpoint with a wider range
        memory.check_pairs(pairs, args.format, args.method, int(method.max_disp), *budget[3:])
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


def _cmd_demo(args) -> int:
    from ghoststereo import demo, predict

    # the demo runs both methods: its SGBM flags are checked as an SGBM spec's, before anything loads
    sgbm = predict.method_spec_from_args(
        argparse.Namespace(**{k: getattr(args, k) for k in ("sgbm_block", "sgbm_mode", "sgbm_p1", "sgbm_p2")}),
        method="sgbm",
    )
    _set_threads(args.threads)
    return demo.main(
        out_dir=args.output,
        max_size=args.max_size,
        checkpoint=args.checkpoint,
        device=args.device,
        as_json=args.json,
        bf16=args.bf16,
        sgbm_block=sgbm.block_size,
        sgbm_mode=sgbm.mode,
        sgbm_p1=sgbm.p1,
        sgbm_p2=sgbm.p2,
        max_memory=args.max_memory,
    )


def _cmd_bench(args) -> int:
    from ghoststereo import bench

    if args.bf16 and args.no_model:
        raise ValueError("bf16: applies to the whole-model rows, which --no-model leaves out")
    if args.max_disp % 32:
        raise UsageError(f"max_disp: the network searches a multiple of 32 px, got {args.max_disp}")

    return bench.main(
        as_json=args.json,
        quick=args.quick,
        threads=args.threads,
        repeat=args.repeat,
        warmup=args.warmup,
        model=not args.no_model,
        fold=not args.no_fold,
        bf16=args.bf16,
        train=args.train,
        max_disp=args.max_disp,
    )


def _cmd_export(args) -> int:
    from ghoststereo import export

    if args.max_disp is not None and args.max_disp % 32:
        raise UsageError(f"max_disp: the network searches a multiple of 32 px, got {args.max_disp}")

    info = export.export_onnx(
        args.onnx,
        height=args.height,
        width=args.width,
        checkpoint=args.checkpoint,
        max_disp=args.max_disp,
        opset=args.opset,
    )
    print(
        f"wrote {info['path']} (inputs left, right: 1x3xHxW ImageNet-normalised float32, H and W any multiples "
        f"of 32, traced at {args.height}x{args.width}; output disparity 1xHxW px; opset {info['opset']}; "
        "normalisation, padding, max_disp and weights hash in its metadata: docs/EXPORT.md)"
    )
    return 0


def _dispatch(argv: List[str]) -> int:
    from ghoststereo import allocator

    try:
        # Training gained nothing from it (its step is compute-bound) and runs for hours: left as is.
        allocator.apply_from_env(default="default" if argv[:1] == ["train"] else "reuse")
    except ValueError as exc:
        raise UsageError(str(exc)) from None
    if argv and argv[0] in ("train", "evaluate"):
        if argv[0] == "train":
            from ghoststereo.train import main as sub_main
        else:
            from ghoststereo.evaluate import main as sub_main
        return int(sub_main(argv[1:]) or 0)
    parser = build_parser()
    args = parser.parse_args(argv)
    if args.command is None:
        parser.print_help(sys.stdout)
        raise UsageError("ghoststereo: expected a command (predict, adapt, demo, bench, export, train, evaluate)")
    if args.command == "adapt":
        from ghoststereo import adapt

        _set_threads(args.threads)
        return adapt.cmd_adapt(args)
    return {"predict": _cmd_predict, "demo": _cmd_demo, "bench": _cmd_bench, "export": _cmd_export}[args.command](args)


def main(argv: Optional[List[str]] = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    return run_main(lambda: _dispatch(argv))

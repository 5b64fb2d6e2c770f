"""The ``ghoststereo`` command: predict, demo, bench, export, train, evaluate.

Exit codes: 0 success; 1 bad input or a failed run (unreadable or mismatched images, missing
checkpoint, no CUDA); 2 bad command-line usage (unknown flag, unknown format name); 130 interrupted.
Every failure prints exactly one line on stderr starting with ``error:`` and no traceback
(set ``GHOSTSTEREO_DEBUG=1`` to get the traceback as well).

Every command but ``train`` runs with freed memory kept for reuse (``ghoststereo.allocator``: no
page faults on the activations of the second and later passes); ``GHOSTSTEREO_MALLOC=default``
turns that off, ``GHOSTSTEREO_MALLOC=reuse`` turns it on for ``train`` too.
"""

from __future__ import annotations

import argparse
import math
import os
import sys
import traceback
from pathlib import Path
from typing import List, Optional

__all__ = ["main", "build_parser"]

EXIT_INPUT = 1
EXIT_USAGE = 2


from ghoststereo._cli_util import OneLineParser as _Parser, UsageError  # noqa: E402  (shared with train/evaluate)
from ghoststereo._cli_util import non_negative_int as _non_negative_int  # noqa: E402
from ghoststereo._cli_util import positive_int as _positive_int  # noqa: E402
from ghoststereo._cli_util import non_negative_float as _non_negative_float  # noqa: E402
from ghoststereo._cli_util import unit_fraction as _unit_fraction  # noqa: E402
from ghoststereo._cli_util import unit_interval as _unit_interval  # noqa: E402




def _formats(text: str):
    from ghoststereo.predict import parse_formats

    try:
        return parse_formats(text)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(str(exc).removeprefix("format: ")) from None


def build_parser() -> argparse.ArgumentParser:
    p = _Parser(prog="ghoststereo", description="Ghost-Stereo stereo matching: disparity, depth and point clouds from rectified pairs.")
    p.add_argument("--version", action="version", version=f"ghoststereo {__import__('ghoststereo').__version__}")
    sub = p.add_subparsers(dest="command", metavar="COMMAND", parser_class=_Parser)

    pr = sub.add_parser("predict", help="disparity for one pair, two folders, two glob patterns or a list file",
                        description="Disparity (left-referenced, px) for rectified pairs. LEFT/RIGHT: two image files, two "
                                    "folders (pairs matched by file name), or two quoted glob patterns (paired by what their wildcards "
                                    "matched; in sorted order, with a warning, only where no name pairs that way).")
    pr.add_argument("left", nargs="?", metavar="LEFT")
    pr.add_argument("right", nargs="?", metavar="RIGHT")
    pr.add_argument("--list", metavar="FILE", help="text file with 'LEFT RIGHT' per line (paths relative to the file)")
    pr.add_argument("-o", "--output", metavar="OUT", default="out", help="output folder (default: ./out)")
    pr.add_argument("--format", type=_formats, default=("pfm", "png16", "npy", "color"), metavar="LIST",
                    help="comma-separated subset of pfm,png16,npy,color (default: all four)")
    pr.add_argument("--method", choices=("ghoststereo", "sgbm"), default="ghoststereo",
                    help="the network (default) or OpenCV StereoSGBM, the classical baseline")
    pr.add_argument("--checkpoint", metavar="FILE", help=".safetensors model or training .pt checkpoint (default: the shipped weights)")
    pr.add_argument("--max-disp", type=_positive_int, metavar="N",
                    help="disparity range in px (default 192; for the network a multiple of 32, at most the "
                         "checkpoint's: a smaller range is faster, but cannot find larger disparities)")
    pr.add_argument("--lr-check", type=_non_negative_float, metavar="TAU",
                    help="left-right consistency check: run again on the mirrored, swapped pair and mark pixels whose "
                         "two views disagree by more than TAU px as unknown (occlusions, mismatches; twice the time)")
    pr.add_argument("--min-confidence", type=_unit_interval, metavar="C",
                    help="the network only: mark pixels whose confidence (the softmax mass of the disparity bins it "
                         "regressed, 0..1) is below C as unknown; the README's table gives error and coverage per C")
    pr.add_argument("--scale", type=_unit_fraction, default=1.0, metavar="S",
                    help="run on the pair resized by S in (0, 1] and bring the disparity back to full size (for pairs "
                         "whose disparities exceed the search range, e.g. 0.5 covers 2x max-disp; default 1)")
    pr.add_argument("--device", default="cpu", help="cpu or cuda (default cpu)")
    pr.add_argument("--threads", type=_positive_int, metavar="N", help="CPU threads for torch (default: torch's choice)")
    pr.add_argument("--bf16", action="store_true",
                    help="run the network under bfloat16 autocast (about 1.5x faster on CPUs with AMX, slower on "
                         "CPUs without hardware bf16, tens of times on AVX2, which get a warning; slightly less "
                         "accurate)")
    pr.add_argument("--calib", metavar="FILE", help="Middlebury/ETH3D calib.txt or KITTI calib file (for --ply)")
    pr.add_argument("--focal", type=float, metavar="PX", help="focal length in px (instead of --calib)")
    pr.add_argument("--baseline", type=float, metavar="B", help="baseline; depth comes out in its unit (instead of --calib)")
    pr.add_argument("--doffs", type=float, default=0.0, metavar="PX", help="principal-point x offset cx_right - cx_left (default 0)")
    pr.add_argument("--cx", type=float, metavar="PX", help="principal point x (default: image centre)")
    pr.add_argument("--cy", type=float, metavar="PX", help="principal point y (default: image centre)")
    pr.add_argument("--ply", action="store_true", help="also write NAME.ply (x y z red green blue), needs a calibration")
    pr.add_argument("--ply-ascii", action="store_true", help="write the PLY as ASCII instead of binary little-endian")
    pr.add_argument("--no-progress", action="store_true", help="no progress bar for many pairs")
    from ghoststereo import adapt_cli as _adapt  # the adaptation's flags, kept beside it

    _adapt.add_predict_arguments(pr)

    de = sub.add_parser("demo", help="run on the built-in Middlebury Motorcycle pair and score against ground truth")
    de.add_argument("-o", "--output", metavar="OUT", default="out/demo", help="output folder (default: ./out/demo)")
    de.add_argument("--max-size", type=_positive_int, metavar="N", help="downscale by the smallest integer factor that makes the longer side at most N px")
    de.add_argument("--checkpoint", metavar="FILE", help="network weights, .safetensors or a training .pt (default: the shipped weights)")
    de.add_argument("--device", default="cpu", help="cpu or cuda (default cpu)")
    de.add_argument("--threads", type=_positive_int, metavar="N", help="CPU threads for torch")
    de.add_argument("--bf16", action="store_true",
                    help="run the network under bfloat16 autocast (slow without hardware bf16: see predict --help)")
    de.add_argument("--json", action="store_true", help="print the scores as one JSON object on stdout")

    be = sub.add_parser("bench", help="latency of the whole model and of the three ops, fused vs reference")
    be.add_argument("--json", action="store_true", help="one JSON object on stdout, progress on stderr")
    be.add_argument("--quick", action="store_true", help="small inputs and one repeat (a smoke test, not the paper's sizes)")
    be.add_argument("--threads", type=_positive_int, metavar="N", help="CPU threads for torch (default: torch's choice)")
    be.add_argument("--repeat", type=_positive_int, metavar="N", help="timed runs per measurement, median reported (default 5; 1 with --quick)")
    be.add_argument("--warmup", type=_non_negative_int, metavar="N", help="untimed runs first (default 2; 1 with --quick)")
    be.add_argument("--no-model", action="store_true", help="per-op latency only")
    be.add_argument("--bf16", action="store_true",
                    help="whole model under bfloat16 autocast (both paths; the per-op rows stay float32; minutes on a "
                         "CPU without hardware bf16)")
    be.add_argument("--max-disp", type=_positive_int, default=192, metavar="N",
                    help="disparity range of the whole-model rows, a multiple of 32 (default 192; the op rows "
                         "stay at 192)")
    be.add_argument("--no-fold", action="store_true",
                    help="time the network as trained, without the exact inference rewrites (BN folding, layouts)")
    be.add_argument("--train", action="store_true",
                    help="also time one training step (forward, loss, backward, Adam; float32) at 256x512, batch 2 "
                         "(64x128, batch 1 with --quick)")

    ex = sub.add_parser("export", help="export to ONNX with the plain-tensor reference ops")
    ex.add_argument("--onnx", required=True, metavar="FILE", help="output .onnx file")
    ex.add_argument("--height", type=_positive_int, default=384, metavar="H", help="input height, multiple of 32 (default 384)")
    ex.add_argument("--width", type=_positive_int, default=1248, metavar="W", help="input width, multiple of 32 (default 1248)")
    ex.add_argument("--checkpoint", metavar="FILE", help="weights to export (default: the shipped weights; untrained, seeded, when none are shipped)")
    ex.add_argument("--max-disp", type=_positive_int, metavar="N", help="disparity range, a multiple of 32 (default 192; a checkpoint's can be narrowed, not widened)")
    ex.add_argument("--opset", type=_positive_int, default=17, help="ONNX opset (default 17)")

    _adapt.add_adapt_parser(sub)

    sub.add_parser("train", help="train (options: ghoststereo train --help)", add_help=False)
    sub.add_parser("evaluate", help="evaluate on a benchmark (options: ghoststereo evaluate --help)", add_help=False)
    return p


def _set_threads(n: Optional[int]) -> None:
    if n:
        import torch

        torch.set_num_threads(n)


def _calibration(args):
    from ghoststereo import geometry

    if args.calib:
        if args.focal is not None or args.baseline is not None:
            raise ValueError("calib: give either --calib FILE or --focal/--baseline, not both")
        return geometry.load_calibration(args.calib)
    if args.focal is None and args.baseline is None:
        return None
    if args.focal is None or args.baseline is None:
        raise ValueError("calib: --focal and --baseline go together")
    if not (math.isfinite(args.focal) and args.focal > 0 and math.isfinite(args.baseline) and args.baseline > 0):
        raise ValueError(f"calib: --focal and --baseline must be positive numbers, got {args.focal} and {args.baseline}")
    for flag in ("doffs", "cx", "cy"):
        value = getattr(args, flag)
        if value is not None and not math.isfinite(value):
            raise ValueError(f"calib: --{flag} must be a finite number of pixels, got {value}")

    def for_size(shape):
        h, w = shape
        return geometry.Calibration(fx=args.focal, baseline=args.baseline, doffs=args.doffs, unit="baseline unit",
                                    cx=(w - 1) / 2 if args.cx is None else args.cx,
                                    cy=(h - 1) / 2 if args.cy is None else args.cy)
    return for_size


def _cmd_predict(args) -> int:
    from ghoststereo import predict

    pairs = predict.discover_pairs(args.left, args.right, args.list)
    calib = _calibration(args)
    if args.ply and calib is None:
        raise ValueError("ply: a point cloud needs a calibration (--calib FILE, or --focal PX --baseline B)")
    predict.precheck_pairs(pairs)
    _set_threads(args.threads)
    if args.method == "sgbm":
        if args.checkpoint:
            raise ValueError("checkpoint: --method sgbm takes no checkpoint")
        if args.bf16:
            raise ValueError("bf16: --method sgbm has no bfloat16 mode (it is the network's option)")
        if args.min_confidence is not None:
            raise ValueError("min_confidence: --method sgbm has no confidence (it is the network's option)")
        if args.adapt is not None:
            raise ValueError("adapt: --method sgbm has no weights to adapt (it is the network's option)")
        method = predict.sgbm_method(args.max_disp)
        for note in method.notes:
            print(note, file=sys.stderr)
    elif args.adapt is not None:
        from ghoststereo import adapt

        method = adapt.adapting_method(predict.build_model(args.checkpoint, args.max_disp, args.device),
                                       adapt.AdaptConfig(steps=args.adapt), progress=not args.no_progress,
                                       bf16=args.bf16, min_confidence=args.min_confidence)
        for note in method.notes:
            print(note, file=sys.stderr)
    else:
        method = predict.ghoststereo_method(predict.build_model(args.checkpoint, args.max_disp, args.device),
                                            bf16=args.bf16, min_confidence=args.min_confidence)
        for note in method.notes:
            print(note, file=sys.stderr)
    if args.lr_check is not None:  # on the pair the method sees, so TAU is in that pair's pixels
        method = predict.lr_checked_method(method, args.lr_check * args.scale)
        print(method.notes[-1] if args.scale == 1 else
              f"left-right check: pixels whose two views disagree by more than {args.lr_check:g} px of the input "
              f"({args.lr_check * args.scale:g} px of the pair at scale {args.scale:g}) are unknown; twice the time",
              file=sys.stderr)
    if args.scale != 1:
        method = predict.scaled_method(method, args.scale)
        print(method.notes[-1], file=sys.stderr)
    predict.run(pairs, Path(args.output), method, args.format, calib=calib, ply=args.ply,
                ply_binary=not args.ply_ascii, progress=not args.no_progress)
    return 0


def _cmd_demo(args) -> int:
    from ghoststereo import demo

    _set_threads(args.threads)
    return demo.main(out_dir=args.output, max_size=args.max_size, checkpoint=args.checkpoint,
                     device=args.device, as_json=args.json, bf16=args.bf16)


def _cmd_bench(args) -> int:
    from ghoststereo import bench

    if args.bf16 and args.no_model:
        raise ValueError("bf16: applies to the whole-model rows, which --no-model leaves out")

    return bench.main(as_json=args.json, quick=args.quick, threads=args.threads, repeat=args.repeat,
                      warmup=args.warmup, model=not args.no_model, fold=not args.no_fold, bf16=args.bf16,
                      train=args.train, max_disp=args.max_disp)


def _cmd_export(args) -> int:
    from ghoststereo import export

    info = export.export_onnx(args.onnx, height=args.height, width=args.width, checkpoint=args.checkpoint,
                              max_disp=args.max_disp, opset=args.opset)
    print(f"wrote {info['path']} (inputs left, right: 1x3x{args.height}x{args.width} ImageNet-normalised float32; "
          f"output disparity 1x{args.height}x{args.width} px; opset {info['opset']})")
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


def _one_line(exc) -> str:
    """The first non-empty line of an exception's message (some libraries raise multi-line essays)."""
    lines = [l.strip() for l in str(exc).splitlines() if l.strip()]
    return lines[0] if lines else type(exc).__name__


def main(argv: Optional[List[str]] = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    debug = bool(os.environ.get("GHOSTSTEREO_DEBUG"))
    try:
        return _dispatch(argv)
    except SystemExit as exc:  # --help / --version, or a sub-main that exits itself
        code = exc.code
        if code is None:
            return 0
        if isinstance(code, int):
            return code
        print(f"error: {code}", file=sys.stderr)
        return EXIT_INPUT
    except UsageError as exc:
        print(f"error: {_one_line(exc)}", file=sys.stderr)
        return EXIT_USAGE
    except KeyboardInterrupt:
        print("error: interrupted", file=sys.stderr)
        return 130
    except (ValueError, FileNotFoundError, OSError) as exc:
        if debug:
            traceback.print_exc()
        print(f"error: {_one_line(exc)}", file=sys.stderr)
        return EXIT_INPUT
    except Exception as exc:  # a bug: still one line, the traceback on request
        if debug:
            traceback.print_exc()
        print(f"error: internal error ({type(exc).__name__}: {_one_line(exc)}); rerun with GHOSTSTEREO_DEBUG=1 for the traceback",
              file=sys.stderr)
        return EXIT_INPUT

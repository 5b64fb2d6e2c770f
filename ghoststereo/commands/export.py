"""``ghoststereo export``: the network as ONNX, with the plain-tensor reference ops."""

from __future__ import annotations

import argparse

from ghoststereo._cli_util import UsageError, positive_int

__all__ = ["add_arguments", "run"]


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--onnx", required=True, metavar="FILE", help="output .onnx file")
    parser.add_argument(
        "--height", type=positive_int, default=384, metavar="H", help="input height, multiple of 32 (default 384)"
    )
    parser.add_argument(
        "--width", type=positive_int, default=1248, metavar="W", help="input width, multiple of 32 (default 1248)"
    )
    parser.add_argument(
        "--checkpoint",
        metavar="FILE",
        help="weights to export (default: the shipped weights; untrained, seeded, when none are shipped)",
    )
    parser.add_argument(
        "--max-disp",
        type=positive_int,
        metavar="N",
        help="disparity range, a multiple of 32 (default 192; a checkpoint's can be narrowed, not widened)",
    )
    parser.add_argument("--opset", type=positive_int, default=17, help="ONNX opset (default 17)")


def run(args: argparse.Namespace) -> int:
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

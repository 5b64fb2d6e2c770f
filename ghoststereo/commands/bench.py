"""``ghoststereo bench``: latency of the whole model and of the three ops, fused vs reference."""

from __future__ import annotations

import argparse

from ghoststereo._cli_util import UsageError, non_negative_int, positive_int

__all__ = ["add_arguments", "run"]


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--json", action="store_true", help="one JSON object on stdout, progress on stderr")
    parser.add_argument(
        "--quick", action="store_true", help="small inputs and one repeat (a smoke test, not the paper's sizes)"
    )
    parser.add_argument(
        "--threads", type=positive_int, metavar="N", help="CPU threads for torch (default: torch's choice)"
    )
    parser.add_argument(
        "--repeat",
        type=positive_int,
        metavar="N",
        help="timed runs per measurement, median reported (default 5; 1 with --quick)",
    )
    parser.add_argument(
        "--warmup", type=non_negative_int, metavar="N", help="untimed runs first (default 2; 1 with --quick)"
    )
    parser.add_argument("--no-model", action="store_true", help="per-op latency only")
    parser.add_argument(
        "--bf16",
        action="store_true",
        help="whole model under bfloat16 autocast (both paths; the per-op rows stay float32; minutes on a "
        "CPU without hardware bf16)",
    )
    parser.add_argument(
        "--int8",
        action="store_true",
        help="also time an int8 copy of the whole model (dense 2D and 3D convs in oneDNN int8) against "
        "the float32 one, in the same run",
    )
    parser.add_argument(
        "--max-disp",
        type=positive_int,
        default=192,
        metavar="N",
        help="disparity range of the whole-model rows, a multiple of 32 (default 192; the op rows stay at 192)",
    )
    parser.add_argument(
        "--no-fold",
        action="store_true",
        help="time the network as trained, without the exact inference rewrites (BN folding, layouts)",
    )
    parser.add_argument(
        "--train",
        action="store_true",
        help="also time one training step (forward, loss, backward, Adam; float32) at 256x512, batch 2 "
        "(64x128, batch 1 with --quick)",
    )


def run(args: argparse.Namespace) -> int:
    from ghoststereo import bench

    if args.bf16 and args.no_model:
        raise ValueError("bf16: applies to the whole-model rows, which --no-model leaves out")
    if args.int8 and (args.no_model or args.bf16):
        raise UsageError("int8: times the whole model in float32 against int8; drop --no-model and --bf16")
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
        int8=args.int8,
    )

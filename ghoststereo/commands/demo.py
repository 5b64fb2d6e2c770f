"""``ghoststereo demo``: the network and SGBM on the built-in Middlebury Motorcycle pair, scored."""

from __future__ import annotations

import argparse

from ghoststereo._cli_util import memory_size, positive_int
from ghoststereo.commands._common import set_threads

__all__ = ["add_arguments", "run"]


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from ghoststereo import predict

    parser.add_argument("-o", "--output", metavar="OUT", default="out/demo", help="output folder (default: ./out/demo)")
    parser.add_argument(
        "--max-size",
        type=positive_int,
        metavar="N",
        help="downscale by the smallest integer factor that makes the longer side at most N px",
    )
    predict.add_method_arguments(parser, choose=False, search_flag=None, confidence=False, fill=False)
    parser.add_argument("--threads", type=positive_int, metavar="N", help="CPU threads for torch")
    parser.add_argument("--json", action="store_true", help="print the scores as one JSON object on stdout")
    parser.add_argument(
        "--max-memory",
        type=memory_size,
        metavar="SIZE",
        help="refuse, before the network runs, if the estimated peak memory exceeds SIZE (default: 90%% of "
        "the available memory)",
    )


def run(args: argparse.Namespace) -> int:
    from ghoststereo import demo, predict

    # the demo runs both methods: its SGBM flags are checked as an SGBM spec's, before anything loads
    sgbm = predict.method_spec_from_args(
        argparse.Namespace(**{k: getattr(args, k) for k in ("sgbm_block", "sgbm_mode", "sgbm_p1", "sgbm_p2")}),
        method="sgbm",
    )
    set_threads(args.threads)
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

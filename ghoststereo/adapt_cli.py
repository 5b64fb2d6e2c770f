"""Command-line flags of ``ghoststereo adapt`` and ``predict --adapt`` (no torch import: the parser stays light).

The defaults of the adaptation itself live in ``adapt.AdaptConfig``; a flag left out keeps them.
"""

from __future__ import annotations

import argparse

from ghoststereo._cli_util import non_negative_float, non_negative_int, positive_int

__all__ = ["DEFAULT_FUSE", "DEFAULT_STEPS", "PARTS", "add_predict_arguments", "add_arguments", "run"]

DEFAULT_STEPS = 60
# predict --adapt's output: the checked proxy labels where they survive (AdaptConfig.output_ambiguity), the adapted
# network elsewhere, blended with the labels' background fill in short holes (adapt.fuse_proxy)
DEFAULT_FUSE = True
# the network's top-level parts, in data-flow order (ghost_stereo.GhostStereo.__init__)
PARTS = ("encoder", "decoder", "stem", "descriptor", "cve", "cva", "head")
SIZE_MULTIPLE = 32


def add_predict_arguments(parser) -> None:
    parser.add_argument(
        "--adapt",
        type=positive_int,
        nargs="?",
        const=DEFAULT_STEPS,
        metavar="N",
        help=f"adapt the network to each pair for N self-supervised steps before predicting it, "
        f"from the given weights every time (default N {DEFAULT_STEPS}; no ground truth; "
        "see docs/ADAPT.md)",
    )
    parser.add_argument(
        "--adapt-fuse",
        action=argparse.BooleanOptionalAction,
        default=None,
        help="with --adapt: write the checked SGBM labels where they survive (a milder ambiguity check than the "
        "training's) and the adapted network's disparity elsewhere, blended with the labels' background fill in "
        "short holes "
        f"(default {'on' if DEFAULT_FUSE else 'off'}; "
        "--no-adapt-fuse: the network's disparity everywhere)",
    )


def _crop_arg(text: str):
    try:
        h, w = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected HxW, e.g. 256x512, got {text!r}") from None
    if h < SIZE_MULTIPLE or w < SIZE_MULTIPLE:
        raise argparse.ArgumentTypeError(f"expected both sides >= {SIZE_MULTIPLE}, got {text!r}")
    return (h, w)


def add_arguments(ad) -> None:
    """The flags of ``ghoststereo adapt``."""
    ad.description = (
        "Self-supervised adaptation (photometric + smoothness + SGBM proxy labels) on "
        "pairs given as for predict: two files, two folders, two glob patterns or --list. "
        "Writes weights for predict --checkpoint and a provenance JSON beside them. "
        "Unset flags keep AdaptConfig's defaults (docs/ADAPT.md)."
    )
    ad.add_argument("left", nargs="?", metavar="LEFT")
    ad.add_argument("right", nargs="?", metavar="RIGHT")
    ad.add_argument("--list", metavar="FILE", help="text file with 'LEFT RIGHT' per line (paths relative to the file)")
    ad.add_argument("-o", "--output", required=True, metavar="FILE", help="output .safetensors file")
    ad.add_argument("--checkpoint", metavar="FILE", help="start weights (default: the shipped weights)")
    ad.add_argument("--steps", type=positive_int, metavar="N", help=f"optimiser steps (default {DEFAULT_STEPS})")
    ad.add_argument("--lr", type=non_negative_float, metavar="LR", help="Adam learning rate (default 1e-3)")
    ad.add_argument(
        "--proxy-weight",
        type=non_negative_float,
        metavar="W",
        help="weight of the SGBM proxy labels (default 1; 0: photometric only)",
    )
    ad.add_argument(
        "--proxy-ambiguity",
        type=non_negative_float,
        metavar="R",
        help="keep a proxy label that disagrees with the unadapted network only if its photometric error is "
        "below R times the network's (0 < R <= 1; default 0.5; 0 turns the filter off)",
    )
    ad.add_argument(
        "--anchor-weight",
        type=non_negative_float,
        metavar="W",
        help="pull towards --anchor-source where there is no proxy label (default 0.3; 0: off)",
    )
    ad.add_argument(
        "--anchor-source",
        choices=("network", "fill"),
        help="what the anchor pulls towards: the unadapted network's disparity (default) or the proxy labels' "
        "background fill",
    )
    ad.add_argument("--photometric-weight", type=non_negative_float, metavar="W")
    ad.add_argument("--smoothness-weight", type=non_negative_float, metavar="W")
    ad.add_argument("--trainable", metavar="PARTS", help=f"'all' or comma-separated parts of {','.join(PARTS)}")
    ad.add_argument("--crop", type=_crop_arg, metavar="HxW", help="random crop size")
    ad.add_argument(
        "--eval-every",
        type=non_negative_int,
        metavar="N",
        help="steps between held-out evaluations for the model selection (0: off, keep the last weights)",
    )
    ad.add_argument("--seed", type=non_negative_int, metavar="S")
    ad.add_argument("--device", default="cpu", help="cpu or cuda (default cpu)")
    ad.add_argument("--threads", type=positive_int, metavar="N", help="CPU threads for torch")
    ad.add_argument("--no-progress", action="store_true", help="no progress bar")


def run(args) -> int:
    from ghoststereo import adapt

    if args.threads:
        import torch

        torch.set_num_threads(args.threads)
    return adapt.cmd_adapt(args)

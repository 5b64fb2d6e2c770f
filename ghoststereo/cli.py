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
import importlib
import sys
from typing import List, Optional

from ghoststereo._cli_util import OneLineParser, UsageError, run_main

__all__ = ["main", "build_parser", "COMMANDS"]

EXIT_INPUT = 1
EXIT_USAGE = 2

# (name, module, help): each module exposes add_arguments(parser) and run(args) -> int.
COMMANDS = (
    (
        "predict",
        "ghoststereo.commands.predict",
        "disparity for one pair, two folders, two glob patterns or a list file",
    ),
    (
        "demo",
        "ghoststereo.commands.demo",
        "run on the built-in Middlebury Motorcycle pair and score against ground truth",
    ),
    ("bench", "ghoststereo.commands.bench", "latency of the whole model and of the three ops, fused vs reference"),
    ("export", "ghoststereo.commands.export", "export to ONNX with the plain-tensor reference ops"),
    ("adapt", "ghoststereo.adapt_cli", "adapt the network to your own pairs without ground truth, write the weights"),
    ("train", "ghoststereo.train.cli", "train (options: ghoststereo train --help)"),
    ("evaluate", "ghoststereo.evaluate", "evaluate on a benchmark (options: ghoststereo evaluate --help)"),
)


def build_parser(command: Optional[str] = None) -> argparse.ArgumentParser:
    """The ``ghoststereo`` parser; the flags of ``command`` only, or of every command when None (a
    command's module is imported only when its flags are added: train's imports torch)."""
    p = OneLineParser(
        prog="ghoststereo",
        description="Ghost-Stereo stereo matching: disparity, depth and point clouds from rectified pairs.",
    )
    p.add_argument("--version", action="version", version=f"ghoststereo {__import__('ghoststereo').__version__}")
    sub = p.add_subparsers(dest="command", metavar="COMMAND", parser_class=OneLineParser)
    p.command_parsers = {}
    for name, module, help_text in COMMANDS:
        parser = p.command_parsers[name] = sub.add_parser(name, help=help_text)
        if command is None or command == name:
            importlib.import_module(module).add_arguments(parser)
    return p


def _dispatch(argv: List[str]) -> int:
    from ghoststereo import allocator

    try:
        # Training gained nothing from it (its step is compute-bound) and runs for hours: left as is.
        allocator.apply_from_env(default="default" if argv[:1] == ["train"] else "reuse")
    except ValueError as exc:
        raise UsageError(str(exc)) from None
    modules = {name: module for name, module, _ in COMMANDS}
    selected = argv[0] if argv and argv[0] in modules else ""
    parser = build_parser(selected)
    args, extra = parser.parse_known_args(argv)
    if extra:  # named by the command's parser: "ghoststereo train: unrecognized arguments: ..."
        parser.command_parsers.get(args.command, parser).error(f"unrecognized arguments: {' '.join(extra)}")
    if args.command is None:
        parser.print_help(sys.stdout)
        raise UsageError(f"ghoststereo: expected a command ({', '.join(modules)})")
    return int(importlib.import_module(modules[args.command]).run(args) or 0)


def main(argv: Optional[List[str]] = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    return run_main(lambda: _dispatch(argv))

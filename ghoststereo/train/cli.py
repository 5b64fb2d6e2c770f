"""``ghoststereo train``: flags generated from ``TrainConfig``'s fields, on top of an optional ``--config`` file."""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
from typing import Any, Optional, Sequence

from ghoststereo.train.config import TrainConfig, packaged_configs, read_config

__all__ = ["build_parser", "add_arguments", "config_from_args", "run", "main"]

PROG = "ghoststereo train"
DESCRIPTION = (
    "Train Ghost-Stereo. Settings come from --config (a JSON object of the fields below) "
    "and flags; flags override the file. Run under torchrun for data-parallel training."
)


def _key_value(text: str):
    if "=" not in text:
        raise argparse.ArgumentTypeError(f"expected KEY=VALUE, got {text!r}")
    key, value = text.split("=", 1)
    try:
        return key, json.loads(value)
    except json.JSONDecodeError:
        return key, value


def _scalar_type(annotation) -> Any:
    text = str(annotation)
    if "float" in text:
        return float
    if "int" in text:
        return int
    return str


def add_arguments(p: argparse.ArgumentParser) -> None:
    """``--config``, ``--print-config`` and one flag per ``TrainConfig`` field (defaults suppressed, so
    that a flag left out keeps the file's value)."""
    p.description = DESCRIPTION
    p.add_argument(
        "--config",
        help="JSON file with TrainConfig fields, or a packaged config name: " + ", ".join(packaged_configs()),
    )
    p.add_argument("--print-config", action="store_true", help="print the resolved config as JSON and exit")
    defaults = dataclasses.asdict(TrainConfig())
    for f in dataclasses.fields(TrainConfig):
        flag = "--" + f.name.replace("_", "-")
        kw = dict(f.metadata.get("argparse", {}))
        help_text = f"{f.metadata.get('help', '')} (default: {json.dumps(defaults[f.name])})"
        common = {"dest": f.name, "default": argparse.SUPPRESS, "help": help_text}
        if f.type in ("bool", bool):
            p.add_argument(flag, action=argparse.BooleanOptionalAction, **common)
        elif "Dict" in str(f.type):
            p.add_argument(flag, action="append", type=_key_value, metavar="KEY=VALUE", **common)
        else:
            p.add_argument(flag, type=_scalar_type(f.type), **common, **kw)


def build_parser() -> argparse.ArgumentParser:
    from ghoststereo._cli_util import OneLineParser

    p = OneLineParser(prog=PROG, description=DESCRIPTION)
    add_arguments(p)
    return p


def _config(args: argparse.Namespace) -> TrainConfig:
    """File values first, then flags on top; KEY=VALUE dict flags merge into the file's dict."""
    values = dict(vars(args))
    values.pop("print_config", None)
    values.pop("command", None)  # the subcommand's name, when the ghoststereo parser read the flags
    path = values.pop("config", None)
    merged = read_config(path) if path else {}
    for key, value in values.items():
        if isinstance(value, list) and value and isinstance(value[0], tuple):
            merged[key] = {**merged.get(key, {}), **dict(value)}
        else:
            merged[key] = value
    return TrainConfig.from_dict(merged)


def config_from_args(argv: Optional[Sequence[str]] = None) -> TrainConfig:
    """The ``TrainConfig`` a ``ghoststereo train`` command line resolves to."""
    return _config(build_parser().parse_args(argv))


def run(args: argparse.Namespace) -> int:
    """Train as the parsed flags say; prints the outcome on rank 0."""
    from ghoststereo import train as package  # looked up at call time, so a replaced package.train is used

    cfg = _config(args)
    if args.print_config:
        print(json.dumps(cfg.to_dict(), indent=2))
        return 0
    if not cfg.checkpoint_dir:
        # a run of hours that keeps nothing is never what the user meant, but a quick try is fine
        print("warning: no --checkpoint-dir: this run saves no weights, checkpoints or log", file=sys.stderr)
    summary = package.train(cfg)
    if summary["rank"] == 0:
        best = summary["best_val_epe"]
        last_loss = summary["losses"][-1] if summary["losses"] else float("nan")
        print(
            f"trained {summary['steps']} steps in {summary['seconds']:.1f} s on {summary['world_size']} "
            f"process(es); last loss {last_loss:.4f}"
            + (f"; best validation EPE {best:.4f} px at step {summary['best_step']}" if best is not None else "")
        )
        for k, v in summary["checkpoints"].items():
            if v:
                print(f"{k}: {v}")
    return 0


def main(argv: Optional[Sequence[str]] = None) -> int:
    """``ghoststereo train``. Bad input raises ValueError and bad usage ``_cli_util.UsageError``;
    ``cli.main`` turns them into one ``error:`` line with exit 1 and 2."""
    argv = list(sys.argv[1:] if argv is None else argv)
    return run(build_parser().parse_args(argv))

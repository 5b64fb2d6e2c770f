"""Command-line plumbing shared by ``cli``, ``train`` and ``evaluate`` (bottom layer: imports nothing of ours).

``UsageError`` means bad command-line usage (exit 2); ``ValueError`` means bad input (exit 1).
"""

from __future__ import annotations

import argparse
import contextlib
import sys
import warnings
from typing import Callable, Iterator, NoReturn

__all__ = ["UsageError", "OneLineParser", "exit_with", "run_main", "one_line", "one_line_warnings", "memory_size"]


def positive_int(text: str) -> int:
    """argparse type: an integer >= 1."""
    return _int_at_least(text, 1, "a positive integer")


def non_negative_int(text: str) -> int:
    """argparse type: an integer >= 0."""
    return _int_at_least(text, 0, "an integer >= 0")


def _int_at_least(text: str, low: int, what: str) -> int:
    try:
        v = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected {what}, got {text!r}") from None
    if v < low:
        raise argparse.ArgumentTypeError(f"expected {what}, got {text!r}")
    return v


def non_negative_float(text: str) -> float:
    """argparse type: a finite number >= 0."""
    return _float_where(text, lambda v: 0 <= v < float("inf"), "a finite number >= 0")


def unit_fraction(text: str) -> float:
    """argparse type: a number in (0, 1]."""
    return _float_where(text, lambda v: 0 < v <= 1, "a number in (0, 1]")


def unit_interval(text: str) -> float:
    """argparse type: a number in [0, 1]."""
    return _float_where(text, lambda v: 0 <= v <= 1, "a number in [0, 1]")


def _float_where(text: str, ok, what: str) -> float:
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected {what}, got {text!r}") from None
    if not ok(v):  # NaN fails every comparison
        raise argparse.ArgumentTypeError(f"expected {what}, got {text!r}")
    return v


class UsageError(Exception):
    pass


class OneLineParser(argparse.ArgumentParser):
    def error(self, message):  # one 'error:' line instead of argparse's usage block
        raise UsageError(f"{self.prog}: {message}")


def memory_size(text: str) -> int:
    """argparse type: a byte count such as 8G or 512M (``memory.parse_size``)."""
    from ghoststereo.memory import parse_size

    try:
        return parse_size(text)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(str(exc).removeprefix("max-memory: ")) from None


def _show_warning(message, category, filename, lineno, file=None, line=None) -> None:
    text = " ".join(str(message).split())  # one line, as errors are; no source path or code line
    try:
        print(f"warning: {text}", file=sys.stderr if file is None else file)
    except (OSError, ValueError):  # a closed stderr must not turn a warning into a failure
        pass


@contextlib.contextmanager
def one_line_warnings() -> Iterator[None]:
    """Within it, Python warnings print as one ``warning: MESSAGE`` line on stderr (restored after)."""
    with warnings.catch_warnings():
        warnings.showwarning = _show_warning
        yield


def one_line(exc: BaseException) -> str:
    """The first non-empty line of an exception's message (some libraries raise multi-line essays)."""
    lines = [l.strip() for l in str(exc).splitlines() if l.strip()]
    return lines[0] if lines else type(exc).__name__


def run_main(main: Callable[[], int]) -> int:
    """``main()``'s exit code under the ``ghoststereo`` command's rules: usage errors 2, bad input
    (ValueError, OSError, a missing optional dependency) 1, an interrupt 130, a bug 1 as "internal
    error"; each one ``error:`` line, the traceback only with ``GHOSTSTEREO_DEBUG`` set; warnings as
    one ``warning:`` line."""
    import os
    import traceback

    from ghoststereo._optional import MissingDependency

    debug = bool(os.environ.get("GHOSTSTEREO_DEBUG"))
    try:
        with one_line_warnings():
            return main()
    except SystemExit as exc:  # --help / --version, or a sub-main that exits itself
        if exc.code is None or isinstance(exc.code, int):
            return exc.code or 0
        print(f"error: {exc.code}", file=sys.stderr)
        return 1
    except UsageError as exc:
        print(f"error: {one_line(exc)}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("error: interrupted", file=sys.stderr)
        return 130
    except (ValueError, OSError, MissingDependency) as exc:
        if debug:
            traceback.print_exc()
        print(f"error: {one_line(exc)}", file=sys.stderr)
        return 1
    except Exception as exc:  # a bug: still one line, the traceback on request
        if debug:
            traceback.print_exc()
        print(
            f"error: internal error ({type(exc).__name__}: {one_line(exc)}); rerun with GHOSTSTEREO_DEBUG=1 "
            "for the traceback",
            file=sys.stderr,
        )
        return 1


def exit_with(main: Callable[[], int]) -> NoReturn:
    """Run a ``main`` as ``python -m`` does, with the ``ghoststereo`` command's exit codes (``run_main``)."""
    sys.exit(run_main(main))

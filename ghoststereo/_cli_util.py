"""Command-line plumbing shared by ``cli``, ``train`` and ``evaluate`` (bottom layer: imports nothing of ours).

``UsageError`` means bad command-line usage (exit 2); ``ValueError`` means bad input (exit 1).
"""

from __future__ import annotations

import argparse

__all__ = ["UsageError", "OneLineParser"]


class UsageError(Exception):
    pass


class OneLineParser(argparse.ArgumentParser):
    def error(self, message):  # one 'error:' line instead of argparse's usage block
        raise UsageError(f"{self.prog}: {message}")

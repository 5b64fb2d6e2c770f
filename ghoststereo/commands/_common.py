"""Small pieces the command modules share."""

from __future__ import annotations

from typing import Optional


def set_threads(n: Optional[int]) -> None:
    """``torch.set_num_threads(n)`` when ``n`` is given (torch is imported only then)."""
    if n:
        import torch

        torch.set_num_threads(n)

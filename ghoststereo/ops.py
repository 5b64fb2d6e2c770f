"""Fused CPU ops (thin Python face over ``torch.ops.ghoststereo``).

PLACEHOLDER until the C++ extension lands: every op runs the reference path.
The ops helper replaces this file with the real registration.
"""

from __future__ import annotations

import torch

from ghoststereo import reference

__all__ = ["gwc_volume", "topk_regression", "context_upsample", "has_fused"]


def has_fused() -> bool:
    return False


def gwc_volume(left: torch.Tensor, right: torch.Tensor, max_disp: int, num_groups: int,
               normalize: bool = False) -> torch.Tensor:
    return reference.gwc_volume(left, right, max_disp, num_groups, normalize)


def topk_regression(cost: torch.Tensor, k: int = 2) -> torch.Tensor:
    return reference.topk_regression(cost, k)


def context_upsample(disp: torch.Tensor, weights: torch.Tensor) -> torch.Tensor:
    return reference.context_upsample(disp, weights)

"""Training loss of Ghost-Stereo (CGI-Stereo's recipe).

Smooth-L1 (beta 1) on the full-resolution disparity plus a weighted term on the
quarter-resolution disparity. Both predictions arrive already in full-resolution
pixels (the network multiplies by 4), so the quarter ground truth is the full one
nearest-downsampled with its values left as they are.
"""

from __future__ import annotations

from typing import Dict, Optional, Sequence, Tuple

import torch
import torch.nn.functional as F

__all__ = [
    "DEFAULT_WEIGHTS",
    "cost_distribution_loss",
    "disparity_mask",
    "downsample_disparity",
    "masked_smooth_l1",
    "stereo_loss",
]

DEFAULT_WEIGHTS: Tuple[float, float] = (1.0, 0.3)


def disparity_mask(gt: torch.Tensor, max_disp: float, valid: Optional[torch.Tensor] = None) -> torch.Tensor:
    """Pixels that supervise: 0 < gt < max_disp (strict on both sides), and ``valid`` when given.

    NaN and +inf compare false, so unknown ground truth drops out without a special case.
    """
    mask = (gt > 0) & (gt < max_disp)
    if valid is not None:
        mask = mask & valid.bool()
    return mask


def downsample_disparity(gt: torch.Tensor, size: Sequence[int]) -> torch.Tensor:
    """Nearest-neighbour resize of a (B, H, W) disparity to ``size`` (h, w) without rescaling the values.

    Nearest sampling keeps +inf / 0 markers intact (an average would smear them into neighbours).
    For H = 4h this picks gt[:, ::4, ::4].
    """
    if gt.dim() != 3:
        raise ValueError(f"gt: expected a (B, H, W) tensor, got shape {tuple(gt.shape)}")
    size = tuple(int(s) for s in size)
    if tuple(gt.shape[-2:]) == size:
        return gt
    return F.interpolate(gt[:, None].float(), size=size, mode="nearest")[:, 0]


def masked_smooth_l1(pred: torch.Tensor, gt: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """Mean smooth-L1 (beta 1) over the masked pixels; 0 (still attached to the graph) when none are valid."""
    if pred.shape != gt.shape or mask.shape != gt.shape:
        raise ValueError(
            f"pred/gt/mask: expected equal shapes, got pred {tuple(pred.shape)}, gt {tuple(gt.shape)}, "
            f"mask {tuple(mask.shape)}"
        )
    if not bool(mask.any()):
        # Multiplying by zero keeps a gradient path so DDP sees every parameter used.
        return pred.sum() * 0.0
    return F.smooth_l1_loss(pred[mask].float(), gt[mask].float(), beta=1.0, reduction="mean")


def stereo_loss(
    full: torch.Tensor,
    quarter: Optional[torch.Tensor],
    gt: torch.Tensor,
    valid: Optional[torch.Tensor] = None,
    max_disp: float = 192,
    weights: Sequence[float] = DEFAULT_WEIGHTS,
) -> Tuple[torch.Tensor, Dict[str, torch.Tensor]]:
    """Weighted sum ``w_full * L(full) + w_quarter * L(quarter)``.

    full: (B, H, W) prediction; quarter: (B, H/4, W/4) prediction already in full-resolution pixels
    (or None to train on the full term only); gt: (B, H, W) disparity; valid: optional bool (B, H, W)
    extra mask (e.g. the dataset's own validity), applied at both scales. The mask 0 < gt < max_disp
    is recomputed at each scale from the downsampled ground truth.
    Returns (total, {"full": ..., "quarter": ...}) with the unweighted terms detached.
    """
    if len(weights) != 2:
        raise ValueError(f"weights: expected two numbers (full, quarter), got {list(weights)!r}")
    if full.dim() == 4 and full.shape[1] == 1:
        full = full[:, 0]
    if gt.shape != full.shape:
        raise ValueError(f"gt: expected the shape of full {tuple(full.shape)}, got {tuple(gt.shape)}")
    if valid is not None and valid.shape != gt.shape:
        raise ValueError(f"valid: expected the shape of gt {tuple(gt.shape)}, got {tuple(valid.shape)}")
    w_full, w_quarter = float(weights[0]), float(weights[1])

    full_term = masked_smooth_l1(full, gt, disparity_mask(gt, max_disp, valid))
    total = w_full * full_term
    parts = {"full": full_term.detach()}
    if quarter is not None:
        if quarter.dim() == 4 and quarter.shape[1] == 1:
            quarter = quarter[:, 0]
        if quarter.dim() != 3 or quarter.shape[0] != gt.shape[0]:
            raise ValueError(f"quarter: expected a (B, h, w) tensor with B={gt.shape[0]}, got {tuple(quarter.shape)}")
        size = quarter.shape[-2:]
        gt_q = downsample_disparity(gt, size)
        valid_q = None if valid is None else downsample_disparity(valid.float(), size) > 0.5
        quarter_term = masked_smooth_l1(quarter, gt_q, disparity_mask(gt_q, max_disp, valid_q))
        total = total + w_quarter * quarter_term
        parts["quarter"] = quarter_term.detach()
    return total, parts


def cost_distribution_loss(
    cost: torch.Tensor,
    gt: torch.Tensor,
    valid: Optional[torch.Tensor] = None,
    max_disp: float = 192,
) -> torch.Tensor:
    """Cross-entropy of the softmax over the cost's disparity bins against a two-hot target.

    cost: (B, D, h, w) logits, bin d standing for d * (W / w) full-resolution pixels (the network's
    aggregated cost, ``GhostStereo.forward(..., return_cost=True)``); gt: (B, H, W) full-resolution
    disparity; valid as in ``stereo_loss``. A ground truth g bins at ``g / (W / w)`` and its mass is split
    between the two bins around it in proportion to closeness, so the target's top two bins regress to g
    exactly under top-2 regression. The smooth-L1 terms only see the top bins; this term also pushes
    down every other bin, where a second mode (the nearer surface at an edge) would otherwise survive.
    Mean over the supervised quarter-resolution pixels; 0 (attached) when none are.
    """
    if cost.dim() != 4 or cost.shape[1] < 2:
        raise ValueError(f"cost: expected a (B, D, h, w) tensor with D >= 2, got shape {tuple(cost.shape)}")
    if gt.dim() != 3 or gt.shape[0] != cost.shape[0]:
        raise ValueError(f"gt: expected a (B, H, W) tensor with B={cost.shape[0]}, got shape {tuple(gt.shape)}")
    if valid is not None and valid.shape != gt.shape:
        raise ValueError(f"valid: expected the shape of gt {tuple(gt.shape)}, got {tuple(valid.shape)}")
    bins, size = cost.shape[1], cost.shape[-2:]
    scale = gt.shape[-1] / size[-1]
    gt_q = downsample_disparity(gt, size)
    valid_q = None if valid is None else downsample_disparity(valid.float(), size) > 0.5
    mask = disparity_mask(gt_q, max_disp, valid_q)
    dtype = torch.promote_types(cost.dtype, torch.float32)  # float32 at least; float64 stays (gradcheck)
    logp = torch.log_softmax(cost.to(dtype), dim=1)
    if not bool(mask.any()):
        return logp.sum() * 0.0
    g = torch.where(mask, gt_q.to(dtype) / scale, torch.zeros((), dtype=dtype)).clamp(0, bins - 1)
    low = g.floor().clamp(max=bins - 2)
    frac = g - low
    low = low.long()[:, None]
    ce = -((1 - frac) * logp.gather(1, low)[:, 0] + frac * logp.gather(1, low + 1)[:, 0])
    return ce[mask].mean()

"""Self-supervised losses for adapting the network to unlabelled pairs (``ghoststereo.adapt``).

- ``warp_right``: the left view rebuilt by sampling the right image at ``x - d`` (linear in x).
- ``ssim``: structural similarity on 3x3 windows (Wang et al. 2004; the form Godard et al. 2017 use).
- ``photometric_error``: per pixel ``alpha * (1 - SSIM) / 2 + (1 - alpha) * |L1|``.
- ``occlusion_mask``: pixels whose match in the right view is covered by a nearer surface.
- ``smoothness``: edge-aware first-order smoothness of the mean-normalised disparity.
- ``masked_mean``: a mean over the pixels of a mask, 0 (attached) when the mask is empty.

Images here are float (B, C, H, W) in [0, 1]; disparities (B, H, W) in pixels, left-referenced.
"""

from __future__ import annotations

from typing import Tuple

import torch
import torch.nn.functional as F

__all__ = ["warp_right", "ssim", "photometric_error", "occlusion_mask", "smoothness", "masked_mean"]

SSIM_C1 = 0.01**2
SSIM_C2 = 0.03**2


def _check_pair(img: torch.Tensor, disp: torch.Tensor, name: str = "image") -> None:
    if img.dim() != 4:
        raise ValueError(f"{name}: expected a (B, C, H, W) tensor, got shape {tuple(img.shape)}")
    if disp.dim() != 3 or disp.shape[0] != img.shape[0] or disp.shape[1:] != img.shape[2:]:
        raise ValueError(
            f"disp: expected a (B, H, W) tensor matching {name} {tuple(img.shape)}, got {tuple(disp.shape)}"
        )


def warp_right(right: torch.Tensor, disp: torch.Tensor, x_offset: int = 0) -> Tuple[torch.Tensor, torch.Tensor]:
    """(warped (B, C, H, W), inside bool (B, H, W)): ``right`` sampled at ``(x_offset + x - disp, y)``.

    Linear interpolation between the two columns around the match (rows are sampled exactly), so a
    right view shifted by an integer or sub-pixel amount warps back onto the left where it is linear;
    ``inside`` is False where the match leaves ``right`` (there its nearest column is read).
    ``right`` may be wider than ``disp`` (B, H, W): a crop whose left edge is column ``x_offset`` of
    ``right`` then finds matches left of the crop. Differentiable in ``disp`` and ``right``.
    """
    if right.dim() != 4:
        raise ValueError(f"right: expected a (B, C, H, W) tensor, got shape {tuple(right.shape)}")
    if (
        disp.dim() != 3
        or disp.shape[0] != right.shape[0]
        or disp.shape[1] != right.shape[2]
        or disp.shape[2] + x_offset > right.shape[3]
        or x_offset < 0
    ):
        raise ValueError(
            f"disp: expected a (B, H, W) tensor within right {tuple(right.shape)} at column "
            f"{x_offset}, got {tuple(disp.shape)}"
        )
    b, _, h, wr = right.shape
    w = disp.shape[2]
    xs = torch.arange(w, dtype=disp.dtype, device=disp.device).view(1, 1, w) + float(x_offset) - disp
    ys = torch.arange(h, dtype=disp.dtype, device=disp.device).view(1, h, 1).expand(b, h, w)
    inside = (xs >= 0) & (xs <= wr - 1)
    gx = 2.0 * xs / max(wr - 1, 1) - 1.0
    gy = 2.0 * ys / max(h - 1, 1) - 1.0
    grid = torch.stack([gx, gy], dim=-1).to(right.dtype)
    warped = F.grid_sample(right, grid, mode="bilinear", padding_mode="border", align_corners=True)
    return warped, inside


def ssim(x: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
    """Per-pixel SSIM (B, C, H, W) on 3x3 windows with reflected borders; 1 where ``x == y``."""
    if x.shape != y.shape or x.dim() != 4:
        raise ValueError(f"y: expected the (B, C, H, W) shape of x {tuple(x.shape)}, got {tuple(y.shape)}")
    xp = F.pad(x, (1, 1, 1, 1), mode="reflect")
    yp = F.pad(y, (1, 1, 1, 1), mode="reflect")
    mu_x, mu_y = F.avg_pool2d(xp, 3, 1), F.avg_pool2d(yp, 3, 1)
    sxx = F.avg_pool2d(xp * xp, 3, 1) - mu_x**2
    syy = F.avg_pool2d(yp * yp, 3, 1) - mu_y**2
    sxy = F.avg_pool2d(xp * yp, 3, 1) - mu_x * mu_y
    num = (2 * mu_x * mu_y + SSIM_C1) * (2 * sxy + SSIM_C2)
    den = (mu_x**2 + mu_y**2 + SSIM_C1) * (sxx + syy + SSIM_C2)
    return num / den


def photometric_error(left: torch.Tensor, warped: torch.Tensor, alpha: float = 0.85) -> torch.Tensor:
    """Per-pixel (B, H, W) ``alpha * clamp((1 - SSIM) / 2, 0, 1) + (1 - alpha) * |left - warped|``, channel mean."""
    if not 0 <= alpha <= 1:
        raise ValueError(f"alpha: expected a number in [0, 1], got {alpha!r}")
    l1 = (left - warped).abs().mean(1)
    if alpha == 0:
        return l1
    dssim = ((1 - ssim(left, warped)) / 2).clamp(0, 1).mean(1)
    return alpha * dssim + (1 - alpha) * l1


@torch.no_grad()
def occlusion_mask(disp: torch.Tensor, margin: float = 0.25) -> torch.Tensor:
    """Bool (B, H, W), True where the left pixel is hidden in the right view by a nearer surface.

    Left pixel x lands on right column ``x - d(x)``; a pixel further right whose landing column is
    more than ``margin`` px further left has passed in front of it (the order of the two swapped).
    """
    if disp.dim() != 3:
        raise ValueError(f"disp: expected a (B, H, W) tensor, got shape {tuple(disp.shape)}")
    w = disp.shape[-1]
    land = torch.arange(w, dtype=disp.dtype, device=disp.device).view(1, 1, w) - disp
    # minimum landing column over the pixels strictly to the right of each pixel
    rev_min = torch.cummin(land.flip(-1), dim=-1).values.flip(-1)
    right_min = torch.cat([rev_min[..., 1:], torch.full_like(rev_min[..., :1], float("inf"))], dim=-1)
    return right_min < land - margin


def smoothness(
    disp: torch.Tensor, image: torch.Tensor, edge_weight: float = 10.0, mask: torch.Tensor | None = None
) -> torch.Tensor:
    """Edge-aware smoothness: mean over neighbouring pixel pairs of ``|d_a - d_b| / mean(d) *
    exp(-edge_weight * mean_c |I_a - I_b|)``, horizontal and vertical pairs summed.

    The disparity is divided by its per-image mean (detached) so the term cannot be lowered by
    shrinking every disparity; a constant map scores 0. ``mask`` (B, H, W) keeps only pairs whose
    two pixels are both in it.
    """
    _check_pair(image, disp, "image")
    scale = disp.detach().abs().mean(dim=(1, 2), keepdim=True).clamp(min=1e-3)
    d = disp / scale
    ddx = (d[:, :, 1:] - d[:, :, :-1]).abs()
    ddy = (d[:, 1:, :] - d[:, :-1, :]).abs()
    wx = torch.exp(-edge_weight * (image[:, :, :, 1:] - image[:, :, :, :-1]).abs().mean(1))
    wy = torch.exp(-edge_weight * (image[:, :, 1:, :] - image[:, :, :-1, :]).abs().mean(1))
    if mask is None:
        return (ddx * wx).mean() + (ddy * wy).mean()
    mask = mask.bool()
    mx = mask[:, :, 1:] & mask[:, :, :-1]
    my = mask[:, 1:, :] & mask[:, :-1, :]
    return masked_mean(ddx * wx, mx) + masked_mean(ddy * wy, my)


def masked_mean(values: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """Mean of ``values`` over ``mask``; 0 (still attached to the graph) when the mask is empty."""
    if values.shape != mask.shape:
        raise ValueError(f"mask: expected the shape of values {tuple(values.shape)}, got {tuple(mask.shape)}")
    mask = mask.bool()
    if not bool(mask.any()):
        return values.sum() * 0.0
    return values[mask].mean()

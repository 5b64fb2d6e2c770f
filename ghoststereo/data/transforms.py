"""Image preparation shared by training, evaluation and inference."""

from __future__ import annotations

from typing import Tuple

import numpy as np
import torch
import torch.nn.functional as F

IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)

Pads = Tuple[int, int, int, int]  # (top, bottom, left, right)


def image_to_tensor(image) -> torch.Tensor:
    """uint8 HxWx3 / HxW array or tensor (or float CHW tensor in [0, 1]) -> float32 (3, H, W) in [0, 1]."""
    if isinstance(image, np.ndarray):
        image = torch.from_numpy(np.ascontiguousarray(image))
    if not isinstance(image, torch.Tensor):
        raise ValueError(f"image: expected a numpy array or torch.Tensor, got {type(image).__name__}")
    if image.dtype == torch.uint8:
        if image.dim() == 2:
            image = image[:, :, None].expand(-1, -1, 3)
        if image.dim() != 3 or image.shape[2] not in (1, 3, 4):
            raise ValueError(f"image: expected a uint8 HxW or HxWx3 array, got shape {tuple(image.shape)}")
        if image.shape[2] == 1:
            image = image.expand(-1, -1, 3)
        image = image[:, :, :3].permute(2, 0, 1).float() / 255.0
    elif image.is_floating_point():
        if image.dim() == 2:
            image = image[None].expand(3, -1, -1)
        if image.dim() != 3 or image.shape[0] != 3:
            raise ValueError(f"image: expected a float (3, H, W) tensor in [0, 1], got shape {tuple(image.shape)}")
        image = image.float()
    else:
        raise ValueError(f"image: expected uint8 or floating-point data, got {image.dtype}")
    return image.contiguous()


def normalize(image: torch.Tensor) -> torch.Tensor:
    """ImageNet mean/std normalisation of a (..., 3, H, W) tensor in [0, 1]."""
    mean = image.new_tensor(IMAGENET_MEAN).view(3, 1, 1)
    std = image.new_tensor(IMAGENET_STD).view(3, 1, 1)
    return (image - mean) / std


def pad_to_multiple(x: torch.Tensor, multiple: int = 32) -> Tuple[torch.Tensor, Pads]:
    """Pad the last two dims up to a multiple, at the top and on the right (KITTI convention).

    Replicate padding keeps the border statistics; a pad of 0 returns ``x`` unchanged.
    """
    if multiple < 1:
        raise ValueError(f"multiple: expected an integer >= 1, got {multiple}")
    h, w = x.shape[-2:]
    top = (-h) % multiple
    right = (-w) % multiple
    pads = (top, 0, 0, right)
    if top == 0 and right == 0:
        return x, pads
    squeeze = x.dim() == 3
    y = x[None] if squeeze else x
    y = F.pad(y, (0, right, top, 0), mode="replicate")
    return (y[0] if squeeze else y), pads


def unpad(x: torch.Tensor, pads: Pads) -> torch.Tensor:
    """Undo ``pad_to_multiple`` on the last two dims; explicit end indices so a pad of 0 never yields an empty crop."""
    top, bottom, left, right = pads
    h, w = x.shape[-2:]
    return x[..., top : h - bottom, left : w - right]

"""2D building blocks shared by the decoder, the stem and the upsampling head (CGI-Stereo style)."""

from __future__ import annotations

import torch
import torch.nn as nn

from ghoststereo.models.norm import BatchNorm2d

__all__ = ["BasicConv", "DeconvBnAct", "UpBlock", "ConvBnReLU"]

LEAKY_SLOPE = 0.01


class BasicConv(nn.Module):
    """Conv (no bias) + BN + LeakyReLU(0.01)."""

    def __init__(self, in_chs: int, out_chs: int, kernel_size: int = 3, stride: int = 1, padding: int | None = None):
        super().__init__()
        padding = kernel_size // 2 if padding is None else padding
        self.conv = nn.Conv2d(in_chs, out_chs, kernel_size, stride, padding, bias=False)
        self.bn = BatchNorm2d(out_chs)
        self.act = nn.LeakyReLU(LEAKY_SLOPE, inplace=True)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.act(self.bn(self.conv(x)))


class DeconvBnAct(nn.Module):
    """4x4 stride-2 transposed conv (no bias) + BN + LeakyReLU: exact 2x upsampling."""

    def __init__(self, in_chs: int, out_chs: int):
        super().__init__()
        self.conv = nn.ConvTranspose2d(in_chs, out_chs, 4, 2, 1, bias=False)
        self.bn = BatchNorm2d(out_chs)
        self.act = nn.LeakyReLU(LEAKY_SLOPE, inplace=True)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.act(self.bn(self.conv(x)))


class UpBlock(nn.Module):
    """Up-block(in, out): 2x transposed conv in->out, concat the skip (out channels), 3x3 conv 2out->2out."""

    def __init__(self, in_chs: int, out_chs: int, skip_chs: int | None = None):
        super().__init__()
        skip_chs = out_chs if skip_chs is None else skip_chs
        self.up = DeconvBnAct(in_chs, out_chs)
        self.conv = BasicConv(out_chs + skip_chs, out_chs + skip_chs, 3)
        self.out_channels = out_chs + skip_chs

    def forward(self, x: torch.Tensor, skip: torch.Tensor) -> torch.Tensor:
        x = self.up(x)
        if x.shape[-2:] != skip.shape[-2:]:
            raise ValueError(
                f"skip: expected spatial size {tuple(x.shape[-2:])} (2x the coarser map), got "
                f"{tuple(skip.shape[-2:])}; input H and W must be multiples of 32"
            )
        return self.conv(torch.cat([x, skip], dim=1))


class ConvBnReLU(nn.Module):
    """3x3 conv (no bias) + BN + ReLU: the second conv of CGI-Stereo's "two convolutions" pairs."""

    def __init__(self, chs: int):
        super().__init__()
        self.conv = nn.Conv2d(chs, chs, 3, 1, 1, bias=False)
        self.bn = BatchNorm2d(chs)
        self.act = nn.ReLU(inplace=True)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.act(self.bn(self.conv(x)))

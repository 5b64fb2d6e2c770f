"""BatchNorm layers whose training-mode forward runs ``ops.batch_norm_train`` (C++ on CPU).

``nn.BatchNorm2d`` / ``nn.BatchNorm3d`` with the same parameters, buffers, state-dict keys and
semantics; only the training-mode computation of a float32/float64 CPU batch goes through the
fused op, faster than PyTorch's kernel on the network's larger maps (most on the
channels-last 8-channel cost volumes) and summed in double. Evaluation, small batches of maps
(below ``FUSED_MIN_NUMEL`` values), other dtypes and devices, autocast and ``torch.compile``
tracing take ``nn.BatchNorm``'s own path. The running statistics are
updated as ``nn.BatchNorm`` does: momentum (or the cumulative average when momentum is None),
the unbiased batch variance (recovered from the op's invstd, so exact up to the float rounding
of var + eps, and never negative).
"""

from __future__ import annotations

import torch
import torch.nn as nn

from ghoststereo import ops

__all__ = ["BatchNorm2d", "BatchNorm3d", "FUSED_MIN_NUMEL"]

# Below this many values the fused op's Python autograd wrapper costs more than its kernel saves.
FUSED_MIN_NUMEL = 1 << 17


class _FusedTrainingBatchNorm:
    def _fused_ok(self, x: torch.Tensor) -> bool:
        return (
            self.training
            and x.device.type == "cpu"
            and x.dtype in (torch.float32, torch.float64)
            and ops.has_fused()
            and x.dim() >= 2
            and x.numel() >= max(FUSED_MIN_NUMEL, x.shape[1] + 1)
            and (self.weight is None or self.weight.dtype == x.dtype)
            and not torch.is_autocast_enabled("cpu")
            and not torch.compiler.is_compiling()
        )

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if not self._fused_ok(x):
            return super().forward(x)
        self._check_input_dim(x)
        out, mean, invstd = ops.batch_norm_train(x, self.weight, self.bias, self.eps)
        if self.track_running_stats:
            with torch.no_grad():
                self.num_batches_tracked.add_(1)
                factor = 1.0 / float(self.num_batches_tracked) if self.momentum is None else self.momentum
                n = x.numel() // x.shape[1]
                # the biased variance back from invstd: exact up to float rounding of var + eps
                var = (invstd.double().pow(-2) - self.eps).clamp_(min=0) * (n / (n - 1))
                self.running_mean.mul_(1 - factor).add_(mean.to(self.running_mean.dtype), alpha=factor)
                self.running_var.mul_(1 - factor).add_(var.to(self.running_var.dtype), alpha=factor)
        return out


class BatchNorm2d(_FusedTrainingBatchNorm, nn.BatchNorm2d):
    """``nn.BatchNorm2d`` with the fused training-mode forward (see the module doc)."""


class BatchNorm3d(_FusedTrainingBatchNorm, nn.BatchNorm3d):
    """``nn.BatchNorm3d`` with the fused training-mode forward (see the module doc)."""

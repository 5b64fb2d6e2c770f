"""What this CPU runs natively: the facts behind the ``--bf16`` option.

bfloat16 autocast pays off only where the CPU computes in bfloat16 (AVX512-BF16 or AMX): on a
2-core AMX Xeon the network ran 1.5x faster than in float32. Without them there are two cases:

- ``"emulated"``: oneDNN still has bfloat16 kernels (any AVX-512 CPU), which convert to float32
  and back; expect no gain, likely a loss.
- ``"fallback"``: oneDNN has no bfloat16 support (an AVX2 CPU such as AMD Zen 3), so PyTorch sends
  bfloat16 convolutions to its own slow path (``slow_conv2d`` / ``slow_conv3d``: im2col and an
  unvectorised bfloat16 matrix product). On a 2-core AMD EPYC (Zen 3) a 544 x 960 pass took about
  40 s that way, against 0.9 s in float32.

The commands that take ``--bf16`` warn before they start on the last two, since what a user asks
for with it is speed.
"""

from __future__ import annotations

import warnings

__all__ = ["bf16_support", "native_bf16", "warn_if_bf16_emulated"]


def bf16_support() -> str:
    """``"native"`` (AVX512-BF16 or AMX), ``"emulated"`` (oneDNN's bf16 kernels without hardware
    bf16) or ``"fallback"`` (no oneDNN bf16: PyTorch's slow convolutions)."""
    import torch

    if torch.cpu._is_avx512_bf16_supported() or torch.cpu._is_amx_tile_supported():
        return "native"
    try:
        onednn = bool(torch.ops.mkldnn._is_mkldnn_bf16_supported())
    except (AttributeError, RuntimeError):  # a build without oneDNN
        onednn = False
    return "emulated" if onednn else "fallback"


def native_bf16() -> bool:
    """True when the CPU computes in bfloat16 (AVX512-BF16 or AMX)."""
    return bf16_support() == "native"


def warn_if_bf16_emulated(what: str = "bf16 autocast") -> bool:
    """Warn (``RuntimeWarning``) when ``what`` would run bfloat16 on a CPU without hardware bf16;
    returns whether it warned."""
    support = bf16_support()
    if support == "native":
        return False
    import torch

    isa = torch.backends.cpu.get_cpu_capability()
    if support == "emulated":
        how = ("oneDNN emulates it with float32 arithmetic, which is likely slower than float32 itself")
    else:
        how = ("oneDNN has no bfloat16 kernels for it, so PyTorch runs bfloat16 convolutions on its slow "
               "fallback, tens of times slower than float32 (about 40x for this network on a 2-core AVX2 "
               "AMD EPYC)")
    warnings.warn(f"{what}: this CPU ({isa}) has no hardware bfloat16 (AVX512-BF16 or AMX); {how}; "
                  "run without bf16", RuntimeWarning, stacklevel=2)
    return True

"""What this CPU runs natively: the facts behind the ``--bf16`` option.

bfloat16 autocast is fast on a CPU whose oneDNN has bfloat16 kernels (AVX512-BF16 or AMX: on an
AMX Xeon the network runs 1.5x faster than in float32). Elsewhere oneDNN has no optimised bfloat16
convolution and runs a reference one: on a 2-core AMD EPYC (Zen 3, AVX2) a 544 x 960 pass took
about 40 s under bf16 autocast against 0.9 s in float32. The commands that take ``--bf16`` warn
before they start on such a CPU, since what a user asked for is speed.
"""

from __future__ import annotations

import warnings

__all__ = ["native_bf16", "warn_if_bf16_emulated"]


def native_bf16() -> bool:
    """True when oneDNN has optimised bfloat16 kernels on this CPU (AVX512-BF16 or AMX)."""
    import torch

    probe = getattr(torch.ops.mkldnn, "_is_mkldnn_bf16_supported", None)
    if probe is not None:
        try:
            return bool(probe())
        except RuntimeError:  # a build without oneDNN
            return False
    cpu = getattr(torch, "cpu", None)
    return bool(cpu is not None and (cpu._is_avx512_bf16_supported() or cpu._is_amx_tile_supported()))


def warn_if_bf16_emulated(what: str = "bf16 autocast") -> bool:
    """Warn (``RuntimeWarning``) when ``what`` would run on a CPU without native bfloat16; returns
    whether it warned."""
    if native_bf16():
        return False
    import torch

    warnings.warn(f"{what}: this CPU has no native bfloat16 (oneDNN reports none; it needs AVX512-BF16 or "
                  f"AMX, this one has {torch.backends.cpu.get_cpu_capability()}), so bfloat16 convolutions run "
                  "oneDNN's reference code, tens of times slower than float32 (about 40x for this network on "
                  "an AVX2 CPU); run without bf16", RuntimeWarning, stacklevel=2)
    return True

"""What this CPU runs natively: the facts behind the ``--bf16`` option.

bfloat16 autocast speeds up inference only where the CPU computes in bfloat16 (AVX512-BF16 or
AMX on x86); training is slower under it even there. Without them there are two cases on x86:

- ``"emulated"``: oneDNN still has bfloat16 kernels (any AVX-512 CPU), which convert to float32
  and back: expect no gain.
- ``"fallback"``: oneDNN has no bfloat16 support (an AVX2 CPU such as AMD Zen 3), so PyTorch sends
  bfloat16 convolutions to its own slow path (``slow_conv2d`` / ``slow_conv3d``: im2col and an
  unvectorised bfloat16 matrix product), tens of times slower than float32.

Elsewhere (e.g. aarch64) oneDNN's own check is what tells hardware bf16 apart, so it decides
between ``"native"`` and ``"fallback"``. The commands that take ``--bf16`` warn when they start
the network on a CPU without hardware bf16, since what a user asks for with it is speed.
"""

from __future__ import annotations

import platform
import warnings

__all__ = ["cpu_name", "bf16_support", "native_bf16", "warn_if_no_native_bf16"]

_X86 = ("x86_64", "amd64", "i386", "i686")


def cpu_name() -> str:
    """The CPU's model name (``/proc/cpuinfo``), for the records that timings are written beside."""
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def _probe(fn) -> bool:
    try:
        return bool(fn())
    except (AttributeError, RuntimeError):  # a torch without the probe, or a build without oneDNN
        return False


def bf16_support() -> str:
    """``"native"`` (hardware bf16: AVX512-BF16 or AMX on x86), ``"emulated"`` (oneDNN's bf16
    kernels without hardware bf16, AVX-512) or ``"fallback"`` (no oneDNN bf16: PyTorch's slow
    convolutions)."""
    import torch

    onednn = _probe(lambda: torch.ops.mkldnn._is_mkldnn_bf16_supported())
    if platform.machine().lower() not in _X86:
        return "native" if onednn else "fallback"
    if _probe(lambda: torch.cpu._is_avx512_bf16_supported()) or _probe(lambda: torch.cpu._is_amx_tile_supported()):
        return "native"
    return "emulated" if onednn else "fallback"


def native_bf16() -> bool:
    """True when the CPU computes in bfloat16."""
    return bf16_support() == "native"


def warn_if_no_native_bf16(what: str = "bf16 autocast", advice: str = "run without bf16") -> bool:
    """Warn (``RuntimeWarning``) when ``what`` would run bfloat16 on a CPU without hardware bf16;
    returns whether it warned."""
    support = bf16_support()
    if support == "native":
        return False
    import torch

    isa = torch.backends.cpu.get_cpu_capability()
    if support == "emulated":
        how = "oneDNN emulates it with float32 arithmetic, which is likely no faster than float32 itself"
    else:
        how = (
            "oneDNN has no bfloat16 kernels for it, so PyTorch runs bfloat16 convolutions on its slow "
            "fallback, tens of times slower than float32 (about 40x for this network on a 2-core AVX2 "
            "AMD EPYC)"
        )
    warnings.warn(f"{what}: this CPU ({isa}) has no hardware bfloat16; {how}; {advice}", RuntimeWarning, stacklevel=2)
    return True

"""Keep freed memory in the process: the C library's allocator setting behind the CPU timings.

PyTorch's CPU tensors come from ``malloc``. glibc serves blocks above its mmap threshold (128 KiB
to 32 MiB, adapting) with a fresh ``mmap`` and unmaps them on free, and it trims the top of its
heap back to the kernel. An inference pass allocates and frees the same few dozen multi-MB
activations every time, so every one of them is a fresh mapping whose first write takes a page
fault per 4 KiB, a large share of a pass's latency (docs/BENCHMARKS.md has the measurements).

:func:`reuse_freed_memory` asks glibc (``mallopt``) to take every block from its heap and to
never give freed memory back, so the second and later passes reuse pages that are already
mapped. The arithmetic, and so every result, is unchanged; the process keeps its high-water mark
of memory (a caching allocator's trade), which the inference pass already reaches on its first
run; its resident size plateaus a little above the default's peak, since glibc's aligned blocks
cannot always refill the holes that others left. Training steps gain nothing from it.

It is a process-wide switch, so the library never flips it on import. Every ``ghoststereo`` command
except ``train`` calls it at start, and so do the timed benchmark suites, unless
``GHOSTSTEREO_MALLOC=default``. A program that embeds the package calls it itself. Elsewhere than
glibc (musl, macOS, Windows) it does nothing and says so.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import os
from typing import Dict, Optional

__all__ = ["reuse_freed_memory", "state", "apply_from_env", "ENV_VAR"]

ENV_VAR = "GHOSTSTEREO_MALLOC"
_CHOICES = ("reuse", "default")

# glibc's <malloc.h> parameter numbers
_M_TRIM_THRESHOLD = -1
_M_MMAP_MAX = -4
_GLIBC_DEFAULT_MMAP_MAX = 65536

_state: Dict[str, object] = {"malloc": "default", "applied": False, "reason": "not requested"}


def _glibc() -> Optional[ctypes.CDLL]:
    try:
        libc = ctypes.CDLL("libc.so.6")
    except OSError:
        try:
            libc = ctypes.CDLL(ctypes.util.find_library("c") or "")
        except OSError:
            return None
    # gnu_get_libc_version exists only in glibc: mallopt's numbering below is glibc's.
    if not hasattr(libc, "gnu_get_libc_version") or not hasattr(libc, "mallopt"):
        return None
    return libc


def _malloc_interposed(libc: ctypes.CDLL) -> bool:
    """Whether the process's ``malloc`` is not glibc's (jemalloc / tcmalloc via LD_PRELOAD): then
    glibc's ``mallopt`` would succeed and change nothing that PyTorch allocates from."""
    try:
        used = ctypes.cast(ctypes.CDLL(None).malloc, ctypes.c_void_p).value
    except (OSError, AttributeError):
        return False
    return used != ctypes.cast(libc.malloc, ctypes.c_void_p).value


def reuse_freed_memory() -> bool:
    """Make glibc keep and reuse freed memory (no per-block mmap, no trimming). True if applied.

    Idempotent. Returns False, changing nothing, where the C library is not glibc or another
    allocator has replaced ``malloc``.
    """
    if _state["applied"]:
        return True
    libc = _glibc()
    if libc is None:
        _state.update(malloc="default", applied=False, reason="not glibc: setting unavailable")
        return False
    if _malloc_interposed(libc):
        _state.update(
            malloc="default", applied=False, reason="malloc is not glibc's (preloaded allocator): not applied"
        )
        return False
    libc.mallopt.argtypes = [ctypes.c_int, ctypes.c_int]
    libc.mallopt.restype = ctypes.c_int
    # mmap off: every block, whatever its size, comes from the heap and goes back to its free lists
    # (in the main thread's arena; other threads' arenas still map blocks over 64 MiB).
    if libc.mallopt(_M_MMAP_MAX, 0) != 1:
        _state.update(malloc="default", applied=False, reason="mallopt refused M_MMAP_MAX")
        return False
    # the largest threshold: the heap's top is never returned to the kernel.
    if libc.mallopt(_M_TRIM_THRESHOLD, 2**31 - 1) != 1:
        libc.mallopt(_M_MMAP_MAX, _GLIBC_DEFAULT_MMAP_MAX)  # back to glibc's default: all or nothing
        _state.update(malloc="default", applied=False, reason="mallopt refused M_TRIM_THRESHOLD")
        return False
    _state.update(malloc="reuse", applied=True, reason="mallopt(M_MMAP_MAX=0, M_TRIM_THRESHOLD=2^31-1)")
    return True


def state() -> Dict[str, object]:
    """What this process runs with: ``{"malloc": "reuse" | "default", "applied": bool, "reason": str}``."""
    return dict(_state)


def apply_from_env(default: str = "reuse") -> Dict[str, object]:
    """Apply ``GHOSTSTEREO_MALLOC`` (``reuse`` or ``default``); when it is unset, apply ``default``."""
    if default not in _CHOICES:
        raise ValueError(f"default: expected one of {', '.join(_CHOICES)}, got {default!r}")
    raw = os.environ.get(ENV_VAR, "").strip().lower()
    if raw and raw not in _CHOICES:
        raise ValueError(f"{ENV_VAR}: expected one of {', '.join(_CHOICES)}, got {raw!r}")
    choice = raw or default
    if choice == "reuse":
        reuse_freed_memory()
    elif not _state["applied"]:
        _state.update(reason=f"{ENV_VAR}=default" if raw else "left at glibc's default (not requested)")
    return state()

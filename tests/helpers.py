"""Helpers shared by the tests: the repository's tools loaded by path, and op inputs of awkward layouts."""

from __future__ import annotations

import importlib.util
import pathlib
import sys

import torch

REPO = pathlib.Path(__file__).resolve().parents[1]


def load_tool(name: str):
    """``tools/NAME.py`` as a module (tools/ is release tooling, not an installed package)."""
    key = f"_ghoststereo_tools_{name}"
    if key not in sys.modules:
        spec = importlib.util.spec_from_file_location(key, REPO / "tools" / f"{name}.py")
        module = importlib.util.module_from_spec(spec)
        sys.modules[key] = module
        spec.loader.exec_module(module)
    return sys.modules[key]


_CHANNELS_LAST = {4: torch.channels_last, 5: torch.channels_last_3d}


def layout(x: torch.Tensor, name: str) -> torch.Tensor:
    """``x`` as contiguous, channels-last (3-D for a 5-D tensor), channels-last one element into its
    storage (``channels_last_offset``: no vector alignment for a kernel that reads it in place) or
    a strided view whose skipped elements are NaN (any read of them would poison the result)."""
    if name == "contiguous":
        return x
    if name == "channels_last":
        fmt = _CHANNELS_LAST.get(x.dim())
        return x.contiguous(memory_format=fmt) if fmt is not None else x
    if name == "channels_last_offset":
        cl = layout(x, "channels_last")
        storage = torch.full((cl.numel() + 1,), float("nan"), dtype=x.dtype)
        view = storage[1:].as_strided(cl.shape, cl.stride())
        view.copy_(cl)
        assert view.storage_offset() == 1 and view.is_contiguous(memory_format=_CHANNELS_LAST[x.dim()])
        return view
    if name == "strided":  # every other element of the last dim of a twice-as-wide tensor
        wide = torch.repeat_interleave(x, 2, dim=x.dim() - 1).clone()
        if wide.is_floating_point():
            wide[..., 1::2] = float("nan")
        view = wide[..., ::2]
        assert not view.is_contiguous() or x.shape[-1] <= 1
        return view
    raise AssertionError(name)


def tied_free_cost(b, d, h, w, dtype, gen):
    """A random permutation of distinct values per pixel: no ties for top-k."""
    ranks = torch.argsort(torch.rand(b, d, h, w, generator=gen), dim=1).to(dtype)
    return ranks * 0.37 + 0.01 * torch.rand(b, d, h, w, generator=gen).to(dtype)


def reset_peak_memory() -> None:
    """Start a new resident-memory high-water mark (Linux): ``ru_maxrss`` never comes down, so growth
    measured against it misses any allocation below the process's earlier peak."""
    with open("/proc/self/clear_refs", "w") as f:
        f.write("5")


def peak_memory_mib() -> float:
    """The resident-memory high-water mark since the last ``reset_peak_memory``, in MiB."""
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith("VmHWM:"):
                return int(line.split()[1]) / 1024
    raise RuntimeError("no VmHWM in /proc/self/status")


def randomize_bn(model, seed: int = 1):
    """Non-trivial BN statistics and affine terms (so folded convs get nonzero biases), in place; returns model."""
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for m in model.modules():
            if isinstance(m, torch.nn.modules.batchnorm._BatchNorm):
                n = m.num_features
                m.running_mean.copy_(torch.rand(n, generator=g) - 0.5)
                m.running_var.copy_(torch.rand(n, generator=g) * 1.5 + 0.5)
                m.weight.copy_(torch.rand(n, generator=g) + 0.5)
                m.bias.copy_((torch.rand(n, generator=g) - 0.5) * 0.4)
    return model

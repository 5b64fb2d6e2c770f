"""Saving and loading whole GhostStereo models; no code is ever executed on load.

``save_model`` writes a safetensors file whose metadata holds the config as JSON.
``load_model`` reads that file, or a torch training checkpoint ``{"model": state_dict,
"config": dict, ...}`` through ``torch.load(weights_only=True)``.
"""

from __future__ import annotations

import json
import os

import torch

from ghoststereo.models.ghost_stereo import GhostStereo, GhostStereoConfig

__all__ = ["save_model", "load_model", "CONFIG_METADATA_KEY"]

CONFIG_METADATA_KEY = "ghoststereo_config"
FORMAT_METADATA_KEY = "format"
FORMAT = "ghoststereo-v1"


def save_model(model: GhostStereo, path: str | os.PathLike) -> None:
    """Write ``model``'s state dict (and buffers) with its config to a ``.safetensors`` file."""
    from safetensors.torch import save_file

    if not isinstance(model, GhostStereo):
        raise ValueError(f"model: expected a GhostStereo, got {type(model).__name__}")
    # safetensors refuses shared or non-contiguous storage; clone to plain CPU tensors.
    state = {k: v.detach().to("cpu").contiguous().clone() for k, v in model.state_dict().items()}
    metadata = {CONFIG_METADATA_KEY: json.dumps(model.config.to_dict()), FORMAT_METADATA_KEY: FORMAT}
    save_file(state, os.fspath(path), metadata=metadata)


def _read(path: str):
    if path.endswith(".safetensors"):
        from safetensors import safe_open
        from safetensors.torch import load_file

        with safe_open(path, framework="pt") as f:
            meta = f.metadata() or {}
        if CONFIG_METADATA_KEY not in meta:
            raise ValueError(f"path: {path!r} has no {CONFIG_METADATA_KEY!r} metadata; was it written by save_model?")
        return load_file(path, device="cpu"), json.loads(meta[CONFIG_METADATA_KEY])
    obj = torch.load(path, map_location="cpu", weights_only=True)
    if not isinstance(obj, dict) or "model" not in obj or "config" not in obj:
        keys = sorted(obj) if isinstance(obj, dict) else type(obj).__name__
        raise ValueError(f"path: expected a checkpoint dict with 'model' and 'config' entries in {path!r}, got {keys}")
    return obj["model"], obj["config"]


def _first_line(exc: BaseException) -> str:
    for line in str(exc).splitlines():
        line = line.strip()
        if line and "weights_only" not in line:
            return f"{type(exc).__name__}: {line}"
    return type(exc).__name__


def load_model(path: str | os.PathLike, map_location: str | torch.device = "cpu") -> GhostStereo:
    """Rebuild a GhostStereo from ``save_model``'s file or a training checkpoint; returns it in eval mode."""
    path = os.fspath(path)
    if not os.path.isfile(path):
        raise ValueError(f"path: expected an existing model file, got {path!r}")
    try:
        state, config = _read(path)
        if isinstance(config, GhostStereoConfig):
            config = config.to_dict()
        model = GhostStereo(GhostStereoConfig.from_dict(dict(config)))
    except Exception as exc:
        # safetensors/unpickling errors are multi-line and torch's advises weights_only=False,
        # which would run code from the file: report one line of our own instead.
        raise ValueError(f"checkpoint: cannot load {path!r} as a ghoststereo model ({_first_line(exc)})") from exc
    missing, unexpected = [], []
    own = model.state_dict()
    missing = sorted(k for k in own if k not in state)
    unexpected = sorted(k for k in state if k not in own)
    if missing or unexpected:
        raise ValueError(
            f"path: state dict in {path!r} does not match the config's network: "
            f"{len(missing)} missing keys {missing[:10]}, {len(unexpected)} unexpected keys {unexpected[:10]}"
        )
    try:
        model.load_state_dict(state, strict=True)
    except RuntimeError as exc:  # tensor shapes differ from the config's network
        raise ValueError(f"checkpoint: cannot load {path!r} as a ghoststereo model ({_first_line(exc)})") from exc
    return model.to(map_location).eval()

"""Saving and loading whole GhostStereo models; no code is ever executed on load.

``save_model`` writes a safetensors file whose metadata holds the config as JSON.
``load_model`` reads that file, or a torch training checkpoint ``{"model": state_dict,
"config": dict, ...}`` through ``torch.load(weights_only=True)``, by ``models.loading``.
"""

from __future__ import annotations

import json
import os

import torch

from ghoststereo.models import loading
from ghoststereo.models.ghost_stereo import GhostStereo

__all__ = ["save_model", "load_model", "CONFIG_METADATA_KEY"]

CONFIG_METADATA_KEY = loading.CONFIG_METADATA_KEY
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


def load_model(path: str | os.PathLike, map_location: str | torch.device = "cpu") -> GhostStereo:
    """Rebuild a GhostStereo from ``save_model``'s file, ``save_pretrained``'s or a training checkpoint;
    returns it in eval mode. Every check and error is ``models.loading``'s (a ValueError naming the file)."""
    return loading.load(path, map_location)

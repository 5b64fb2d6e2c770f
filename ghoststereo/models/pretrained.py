"""The Ghost-Stereo weights that ship with the package, trained here on the synthetic scenes.

The file ``ghoststereo/weights/ghoststereo_synthetic.safetensors`` holds the parameters in float16
(half the size; the network runs in float32 after loading) and the BN statistics in float32, with
the network's config as JSON in the safetensors metadata under the same key that
``models.save_model`` uses, so ``models.load_model`` reads it too. Its provenance (training command,
data seeds, steps, hardware, validation curve, Motorcycle scores) is the JSON file beside it,
written by ``python tools/release_weights.py export RUN_DIR`` (a source checkout's release tool).

Loading never executes code (safetensors only).
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Dict, Optional

import torch

from ghoststereo.models.ghost_stereo import GhostStereo, GhostStereoConfig
from ghoststereo.models.serialization import CONFIG_METADATA_KEY, FORMAT_METADATA_KEY

__all__ = ["WEIGHTS_DIR", "SHIPPED_WEIGHTS", "SHIPPED_PROVENANCE", "shipped_checkpoint_path", "load_pretrained",
           "save_pretrained"]

WEIGHTS_DIR = Path(__file__).resolve().parent.parent / "weights"
SHIPPED_WEIGHTS = WEIGHTS_DIR / "ghoststereo_synthetic.safetensors"
SHIPPED_PROVENANCE = WEIGHTS_DIR / "ghoststereo_synthetic.json"
PRETRAINED_FORMAT = "ghoststereo-pretrained-1"
DTYPE_METADATA_KEY = "parameter_dtype"


def shipped_checkpoint_path() -> Optional[Path]:
    """Path of the shipped weights file, or ``None`` when this installation has none."""
    return SHIPPED_WEIGHTS if SHIPPED_WEIGHTS.is_file() else None


def save_pretrained(model: GhostStereo, path: str | os.PathLike, extra_metadata: Optional[Dict[str, str]] = None) -> Path:
    """Write ``model`` as a shippable file: float16 parameters, float32 buffers, config in the metadata.

    Raises ``ValueError`` if a parameter does not fit float16 (|w| > 65504), rather than writing inf.
    """
    from safetensors.torch import save_file

    if not isinstance(model, GhostStereo):
        raise ValueError(f"model: expected a GhostStereo, got {type(model).__name__}")
    params = {name for name, _ in model.named_parameters()}
    state = {}
    for name, t in model.state_dict().items():
        t = t.detach().to("cpu")
        if name in params and t.is_floating_point():
            if t.abs().max().item() > torch.finfo(torch.float16).max:
                raise ValueError(f"model: parameter {name} has values beyond the float16 range")
            t = t.to(torch.float16)
        elif t.is_floating_point():
            # BN running statistics: tiny variances would lose most of their digits in float16
            t = t.to(torch.float32)
        state[name] = t.contiguous().clone()
    metadata = {CONFIG_METADATA_KEY: json.dumps(model.config.to_dict()), FORMAT_METADATA_KEY: PRETRAINED_FORMAT,
                DTYPE_METADATA_KEY: "float16"}
    for k, v in (extra_metadata or {}).items():
        if k in metadata:
            raise ValueError(f"extra_metadata: key {k!r} is reserved")
        metadata[str(k)] = str(v)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    save_file(state, os.fspath(tmp), metadata=metadata)
    os.replace(tmp, path)
    os.chmod(path, 0o644)  # safetensors creates 0600 files; a shipped file must be world-readable
    return path


def load_pretrained(path: str | os.PathLike | None = None, map_location: str | torch.device = "cpu") -> GhostStereo:
    """The pretrained network in eval mode with float32 weights.

    ``path`` defaults to the shipped file (:func:`shipped_checkpoint_path`); any safetensors file
    written by :func:`save_pretrained` or ``models.save_model`` also loads. Raises
    ``FileNotFoundError`` when the file does not exist and ``ValueError`` when it is not a Ghost-Stereo
    safetensors file.
    """
    from safetensors import safe_open

    if path is None:
        if shipped_checkpoint_path() is None:
            raise FileNotFoundError(
                f"load_pretrained: no pretrained weights ship with this installation (expected {SHIPPED_WEIGHTS}). "
                "Train them with `ghoststereo train --config pretrain_synthetic --checkpoint-dir runs/pretrain` "
                "and export with `python tools/release_weights.py export runs/pretrain` (a source checkout), "
                "or pass path=FILE.")
        path = SHIPPED_WEIGHTS
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"load_pretrained: path: weights file not found: {path}")
    if path.suffix != ".safetensors":
        raise ValueError(f"path: expected a .safetensors file (training .pt files load with models.load_model), got {path}")
    try:
        with safe_open(os.fspath(path), framework="pt", device="cpu") as f:
            meta = f.metadata() or {}
            state = {k: f.get_tensor(k) for k in f.keys()}
    except Exception as exc:  # a truncated or foreign file: say so instead of a bare safetensors error
        raise ValueError(f"path: {path} is not a readable safetensors file: {exc}") from None
    if CONFIG_METADATA_KEY not in meta:
        raise ValueError(f"path: {path} has no {CONFIG_METADATA_KEY!r} metadata; it was not written by ghoststereo")
    try:
        config = GhostStereoConfig.from_dict(json.loads(meta[CONFIG_METADATA_KEY]))
    except (json.JSONDecodeError, TypeError, ValueError) as exc:
        raise ValueError(f"path: {path} has an unusable {CONFIG_METADATA_KEY!r} metadata entry: {exc}") from None
    model = GhostStereo(config)
    own = model.state_dict()
    missing = sorted(set(own) - set(state))
    unexpected = sorted(set(state) - set(own))
    if missing or unexpected:
        raise ValueError(f"path: {path} does not match its config's network: {len(missing)} missing keys "
                         f"{missing[:5]}, {len(unexpected)} unexpected keys {unexpected[:5]}")
    # float16 on disk, float32 in memory: the network is trained and run in float32
    state = {k: v.to(own[k].dtype) if v.is_floating_point() else v for k, v in state.items()}
    wrong = [k for k, v in state.items() if tuple(v.shape) != tuple(own[k].shape)]
    if wrong:
        k = wrong[0]
        raise ValueError(f"path: {path} does not match its config's network: {len(wrong)} tensors of another shape, "
                         f"e.g. {k} {tuple(state[k].shape)} vs {tuple(own[k].shape)}")
    model.load_state_dict(state, strict=True)
    return model.to(map_location).eval()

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
from typing import Callable, Dict, List, Optional

import torch

from ghoststereo.models import loading
from ghoststereo.models.ghost_stereo import GhostStereo
from ghoststereo.models.serialization import CONFIG_METADATA_KEY, FORMAT_METADATA_KEY

__all__ = [
    "WEIGHTS_DIR",
    "SHIPPED_WEIGHTS",
    "SHIPPED_PROVENANCE",
    "WEIGHTS",
    "shipped_checkpoint_path",
    "load_pretrained",
    "save_pretrained",
    "list_weights",
    "weights_path",
]

WEIGHTS_DIR = Path(__file__).resolve().parent.parent / "weights"
SHIPPED_WEIGHTS = WEIGHTS_DIR / "ghoststereo_synthetic.safetensors"
SHIPPED_PROVENANCE = WEIGHTS_DIR / "ghoststereo_synthetic.json"
PRETRAINED_FORMAT = "ghoststereo-pretrained-1"
DTYPE_METADATA_KEY = "parameter_dtype"


def shipped_checkpoint_path() -> Optional[Path]:
    """Path of the shipped weights file, or ``None`` when this installation has none."""
    return SHIPPED_WEIGHTS if SHIPPED_WEIGHTS.is_file() else None


def save_pretrained(
    model: GhostStereo, path: str | os.PathLike, extra_metadata: Optional[Dict[str, str]] = None
) -> Path:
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
    metadata = {
        CONFIG_METADATA_KEY: json.dumps(model.config.to_dict()),
        FORMAT_METADATA_KEY: PRETRAINED_FORMAT,
        DTYPE_METADATA_KEY: "float16",
    }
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

    ``path`` defaults to the shipped file (:func:`shipped_checkpoint_path`); a name from ``WEIGHTS``
    or any safetensors file written by :func:`save_pretrained` or ``models.save_model`` also loads,
    through ``models.loading`` (config ranges, tensor dtypes and finite values checked). Raises
    ``FileNotFoundError`` when the file does not exist (``loading.MissingCheckpointError``, also a
    ValueError) and ``ValueError`` when it is not a usable Ghost-Stereo safetensors file.
    """
    if path is None:
        if shipped_checkpoint_path() is None:
            raise FileNotFoundError(
                f"load_pretrained: no pretrained weights ship with this installation (expected {SHIPPED_WEIGHTS}). "
                "Train them with `ghoststereo train --config pretrain_synthetic --checkpoint-dir runs/pretrain` "
                "and export with `python tools/release_weights.py export runs/pretrain` (a source checkout), "
                "or pass path=FILE."
            )
        path = SHIPPED_WEIGHTS
    elif isinstance(path, str) and path in WEIGHTS:
        path = weights_path(path)
    return loading.load(path, map_location, formats=("safetensors",))


def list_weights() -> List[str]:
    """Names of the registered weights this installation has (``load_pretrained(NAME)`` loads one)."""
    return [name for name in WEIGHTS if Path(WEIGHTS[name]()).is_file()]


def weights_path(name: str) -> Path:
    """The file of a registered weights name; FileNotFoundError when this installation lacks it."""
    if name not in WEIGHTS:
        raise ValueError(f"name: unknown weights {name!r}, expected one of {sorted(WEIGHTS)}")
    path = Path(WEIGHTS[name]())
    if not path.is_file():
        raise FileNotFoundError(f"load_pretrained: weights {name!r} are not installed (expected {path})")
    return path


# Named weights, in the spirit of timm's registry: name -> where its file is (looked up at call time,
# so a test or a release tool can point the shipped name elsewhere).
WEIGHTS: Dict[str, Callable[[], Path]] = {
    "ghoststereo_synthetic": lambda: SHIPPED_WEIGHTS,
}

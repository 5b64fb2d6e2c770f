"""The one path from a file to a GhostStereo: read, validate, build, and the seeded untrained fallback.

``models.load_model``, ``load_pretrained``, ``predict.build_model`` and training's ``--resume`` and
``init_weights`` all come through here, so a bad file gets the same checks and the same one-line
error wherever it is opened. Nothing is trusted before it is checked:

- the file: safetensors, or a torch checkpoint through ``torch.load(weights_only=True)``; no code runs;
- the config: every size field within ``CONFIG_LIMITS`` before any module is built (a config is a
  few bytes, the network it describes could take the machine's memory);
- the tensors: the network's key set, a floating-point dtype where the network has one (an
  integer one elsewhere), the network's shape, and finite values (BN variances also >= 0).

Every failure is a ``CheckpointError`` (a ``data.io.FormatError``, so a ValueError) whose message
names the file and, where one is at fault, the key; a missing file is a ``MissingCheckpointError``
(also a FileNotFoundError). torch's advice to retry with ``weights_only=False`` is never repeated.
"""

from __future__ import annotations

import json
import math
import os
import random
from typing import Any, Callable, Dict, Mapping, Optional, Tuple

import numpy as np
import torch

from ghoststereo.data.io import FormatError, MissingFileError
from ghoststereo.models.ghost_stereo import GhostStereo, GhostStereoConfig

__all__ = [
    "CheckpointError",
    "MissingCheckpointError",
    "CONFIG_LIMITS",
    "CONFIG_METADATA_KEY",
    "UNTRAINED_SEED",
    "validate_config",
    "read_model_file",
    "check_state",
    "apply_state",
    "apply_rng_state",
    "load",
    "untrained_model",
    "read_training_checkpoint",
]

CONFIG_METADATA_KEY = "ghoststereo_config"
UNTRAINED_SEED = 0

# Inclusive ranges of every size field: wide around every published and shipped setting, narrow
# enough that the largest network they allow builds in well under a GiB.
CONFIG_LIMITS: Dict[str, Tuple[float, float]] = {
    "max_disp": (32, 1024),
    "groups": (1, 96),
    "k": (1, 64),
    "ghost3d_dw_size": (1, 9),
    "cva_channels": (1, 256),
    "cva_down_expansion": (0.0625, 8.0),
    "cva_up_expansion": (0.0625, 8.0),
}
_FLOAT_DTYPES = (torch.float16, torch.bfloat16, torch.float32, torch.float64)
_INT_DTYPES = (torch.uint8, torch.int8, torch.int16, torch.int32, torch.int64)


class CheckpointError(FormatError):
    """A model or training file that cannot be used; the message names the file and what was wrong."""

    def __init__(self, path, problem: str):
        super().__init__(path, problem)
        ValueError.__init__(self, f"checkpoint: cannot load {self.path!r} as a ghoststereo model ({problem})")


class MissingCheckpointError(MissingFileError):
    def __init__(self, path):
        super().__init__(path, "does not exist")
        ValueError.__init__(self, f"checkpoint: expected an existing model file, got {self.path!r}")


def _one_line(exc: BaseException) -> str:
    """One line of an exception's message, without torch's advice to turn the safety off."""
    import pickle

    lines = [l.strip() for l in str(exc).splitlines() if l.strip()]
    lines = [
        l.split("WeightsUnpickler error:", 1)[-1].strip()
        for l in lines
        if "weights_only" not in l and "arbitrary code" not in l and "Weights only load failed" not in l
    ]
    detail = lines[0].split(". ")[0].rstrip(".")[:200] if lines else ""
    if isinstance(exc, pickle.UnpicklingError) and "Weights only load failed" in str(exc):
        return f"its pickle needs code to run, refused ({detail or 'a global outside the allowed types'})"
    return f"{type(exc).__name__}: {detail}" if detail else type(exc).__name__


# ---- config -------------------------------------------------------------------------------------


def validate_config(config: Any, path: str = "<config>") -> GhostStereoConfig:
    """A GhostStereoConfig from a file's config dict, every size field checked against ``CONFIG_LIMITS`` first."""
    if isinstance(config, GhostStereoConfig):
        config = config.to_dict()
    if not isinstance(config, Mapping) or not all(isinstance(k, str) for k in config):
        raise CheckpointError(
            path, f"its config is a {type(config).__name__}, expected a dict of GhostStereoConfig fields"
        )
    config = dict(config)
    for key, (low, high) in CONFIG_LIMITS.items():
        if key not in config:
            continue
        values = config[key] if key == "cva_channels" and isinstance(config[key], (list, tuple)) else [config[key]]
        for v in values:
            whole = key not in ("cva_down_expansion", "cva_up_expansion")
            ok = (
                not isinstance(v, bool)
                and isinstance(v, (int, float))
                and math.isfinite(v)
                and (not whole or float(v).is_integer())
                and low <= v <= high
            )
            if not ok:
                raise CheckpointError(
                    path,
                    f"config {key}={config[key]!r} is outside {low:g}..{high:g}"
                    if isinstance(v, (int, float)) and not isinstance(v, bool)
                    else f"config {key}={config[key]!r}, expected numbers in {low:g}..{high:g}",
                )
    try:
        return GhostStereoConfig.from_dict(config)
    except (TypeError, ValueError) as exc:
        raise CheckpointError(path, _one_line(exc)) from None


# ---- reading ------------------------------------------------------------------------------------


def _torch_load(path: str) -> Any:
    if os.path.getsize(path) == 0:
        raise CheckpointError(path, "the file is empty")
    try:
        return torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # a foreign, truncated or code-carrying pickle: one line of our own
        raise CheckpointError(path, _one_line(exc)) from None


def read_model_file(
    path, formats: Tuple[str, ...] = ("safetensors", "pt")
) -> Tuple[Dict[str, Any], Any, Dict[str, str]]:
    """``(state, config, metadata)`` of a ``.safetensors`` model file or a torch training checkpoint."""
    path = os.fspath(path)
    if not os.path.isfile(path):
        raise MissingCheckpointError(path)
    if path.endswith(".safetensors"):
        from safetensors import safe_open

        try:
            with safe_open(path, framework="pt", device="cpu") as f:
                meta = dict(f.metadata() or {})
                state = {k: f.get_tensor(k) for k in f.keys()}
        except Exception as exc:
            raise CheckpointError(path, f"not a readable safetensors file: {_one_line(exc)}") from None
        if CONFIG_METADATA_KEY not in meta:
            raise CheckpointError(
                path,
                f"it has no {CONFIG_METADATA_KEY!r} metadata: not written by ghoststereo "
                "(save_model / save_pretrained)",
            )
        try:
            config = json.loads(meta[CONFIG_METADATA_KEY])
        except (json.JSONDecodeError, RecursionError) as exc:
            raise CheckpointError(
                path, f"it has an unusable {CONFIG_METADATA_KEY!r} metadata entry: {_one_line(exc)}"
            ) from None
        return state, config, meta
    if "pt" not in formats:
        raise CheckpointError(path, "expected a .safetensors file (training .pt files load with models.load_model)")
    obj = _torch_load(path)
    if not isinstance(obj, dict) or "model" not in obj or "config" not in obj:
        keys = sorted(map(str, obj)) if isinstance(obj, dict) else type(obj).__name__
        raise CheckpointError(path, f"expected a checkpoint dict with 'model' and 'config' entries, got {keys}")
    return obj["model"], obj["config"], {}


def check_state(state: Any, own: Mapping[str, torch.Tensor], path: str, what: str = "the config's network") -> None:
    """``state`` has ``own``'s keys, and each tensor a dtype of the same kind, the same shape and finite values."""
    if not isinstance(state, Mapping):
        raise CheckpointError(path, f"its state dict is a {type(state).__name__}, expected a dict of tensors")
    missing = sorted(k for k in own if k not in state)
    unexpected = sorted(str(k) for k in state if k not in own)
    if missing or unexpected:
        raise CheckpointError(
            path,
            f"the state dict does not match {what}: {len(missing)} missing keys "
            f"{missing[:5]}, {len(unexpected)} unexpected keys {unexpected[:5]}",
        )
    wrong = [k for k in own if isinstance(state[k], torch.Tensor) and tuple(state[k].shape) != tuple(own[k].shape)]
    if wrong:  # shapes before values: a stride-0 view can declare any size over a few bytes
        k = wrong[0]
        raise CheckpointError(
            path,
            f"the state dict does not match {what}: {len(wrong)} tensors of another shape, "
            f"e.g. {k} {tuple(state[k].shape)} vs {tuple(own[k].shape)}",
        )
    for k, ref in own.items():
        t = state[k]
        if not isinstance(t, torch.Tensor):
            raise CheckpointError(path, f"tensor {k!r} is a {type(t).__name__}, expected a tensor")
        allowed = _FLOAT_DTYPES if ref.is_floating_point() else _INT_DTYPES
        if t.dtype not in allowed:
            kind = "floating-point" if ref.is_floating_point() else "integer"
            raise CheckpointError(
                path, f"tensor {k!r} has dtype {t.dtype}, expected a {kind} dtype like the network's {ref.dtype}"
            )
        if t.is_floating_point():
            bad = int((~torch.isfinite(t)).sum())
            if bad:
                raise CheckpointError(path, f"tensor {k!r} has {bad} non-finite values (NaN or inf)")
            if k.endswith("running_var") and bool((t < 0).any()):
                raise CheckpointError(path, f"tensor {k!r} (a batch-norm variance) has negative values")


# ---- building -----------------------------------------------------------------------------------


def load(path, map_location="cpu", formats: Tuple[str, ...] = ("safetensors", "pt")) -> GhostStereo:
    """The network in eval mode, float32, from a ``save_model`` / ``save_pretrained`` file or a training checkpoint."""
    path = os.fspath(path)
    state, config, _ = read_model_file(path, formats)
    model_config = validate_config(config, path)
    model = GhostStereo(model_config)
    apply_state(model, state, path)
    return model.to(map_location).eval()


def apply_state(model: GhostStereo, state: Any, path, what: str = "the config's network") -> None:
    """Load a file's ``state`` into ``model`` after :func:`check_state` (keys, shapes, dtypes, values)."""
    own = model.state_dict()
    check_state(state, own, os.fspath(path), what)
    # float16 on disk, float32 in memory: the network is trained and run in float32
    model.load_state_dict({k: state[k].to(own[k].dtype) for k in own}, strict=True)


def untrained_model(max_disp: int = 192, use_fused_ops: bool = True, seed: int = UNTRAINED_SEED) -> GhostStereo:
    """The seeded random-init network (what predict/demo/evaluate run without weights), in eval mode;
    drawn on a private RNG stream, so the caller's RNG state is untouched."""
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed)
        return GhostStereo(GhostStereoConfig(max_disp=max_disp, use_fused_ops=use_fused_ops)).eval()


# ---- training checkpoints -----------------------------------------------------------------------

_RESUME_KEYS = {"model": Mapping, "optimizer": Mapping, "scheduler": Mapping, "step": int, "rng": Mapping}


def apply_rng_state(state: Mapping, torch_set, numpy_set, python_set) -> None:
    """Apply a checkpoint's saved RNG states (``train.state.rng_state``) through the three setters, e.g.
    ``torch.set_rng_state``, ``np.random.set_state`` and ``random.setstate`` for the global generators."""
    torch_set(state["torch"])
    n = state["numpy"]
    keys = n["keys"]
    if not isinstance(keys, torch.Tensor) or keys.dtype != torch.int64 or keys.numel() != 624:
        raise ValueError("numpy keys: expected 624 int64 values")
    numpy_set((n["kind"], keys.numpy().astype(np.uint32), n["pos"], n["has_gauss"], n["cached_gaussian"]))
    p = state["python"]
    python_set((p["version"], tuple(p["state"]), p["gauss"]))


def _check_rng(rng: Mapping, path: str) -> None:
    """Apply the saved RNG states to throwaway generators: what would fail on resume fails here, by name."""
    try:
        apply_rng_state(rng, torch.Generator().set_state, np.random.RandomState().set_state, random.Random().setstate)
    except Exception as exc:
        raise CheckpointError(path, f"its 'rng' entry cannot be restored ({_one_line(exc)})") from None


def _check_optimizer_state(saved: Mapping, optimizer: torch.optim.Optimizer, path: str) -> None:
    """Each saved per-parameter tensor (Adam's moments) has its parameter's shape and finite values."""
    params = [p for g in optimizer.param_groups for p in g["params"]]
    ids = [i for g in saved["param_groups"] for i in g["params"]]
    for idx, param in zip(ids, params):
        if isinstance(idx, bool) or not isinstance(idx, int):
            raise CheckpointError(path, f"its optimizer parameter groups name {idx!r}, expected parameter indices")
        entry = saved["state"].get(idx, {})
        if not isinstance(entry, Mapping):
            raise CheckpointError(path, f"its optimizer state for parameter {idx} is a {type(entry).__name__}")
        for name, t in entry.items():
            if not isinstance(t, torch.Tensor) or name == "step":
                continue
            if tuple(t.shape) != tuple(param.shape):
                raise CheckpointError(
                    path,
                    f"its optimizer state {name!r} of parameter {idx} has shape "
                    f"{tuple(t.shape)}, the parameter {tuple(param.shape)}",
                )
            if t.is_floating_point() and not bool(torch.isfinite(t).all()):
                raise CheckpointError(path, f"its optimizer state {name!r} of parameter {idx} has non-finite values")


def read_training_checkpoint(
    path, model: Optional[torch.nn.Module] = None, optimizer: Optional[torch.optim.Optimizer] = None
) -> Dict[str, Any]:
    """A ``train`` checkpoint (``last.pt``) read safely and checked for resuming: its entries, and with
    ``model`` / ``optimizer`` that its weights and optimizer state fit them, each failure one CheckpointError."""
    path = os.fspath(path)
    if not os.path.isfile(path):
        raise MissingCheckpointError(path)
    ckpt = _torch_load(path)
    if not isinstance(ckpt, dict) or "model" not in ckpt:
        got = sorted(map(str, ckpt)) if isinstance(ckpt, dict) else type(ckpt).__name__
        raise CheckpointError(path, f"not a ghoststereo training checkpoint (no 'model' key; got {got})")
    if model is None:
        return ckpt
    missing = [k for k in _RESUME_KEYS if k not in ckpt]
    if missing:
        raise CheckpointError(
            path,
            f"it cannot be resumed: missing {missing} (a last.pt of `ghoststereo train` "
            "has them; to start from weights only, use init_weights)",
        )
    for key, kind in _RESUME_KEYS.items():
        if isinstance(ckpt[key], bool) or not isinstance(ckpt[key], kind) or (kind is int and ckpt[key] < 0):
            raise CheckpointError(
                path,
                f"its {key!r} entry is a {type(ckpt[key]).__name__} {ckpt[key]!r:.40}, "
                f"expected a {'non-negative int' if kind is int else 'dict'}",
            )
    check_state(ckpt["model"], model.state_dict(), path, "this run's network")
    if optimizer is not None:
        groups = ckpt["optimizer"].get("param_groups")
        sizes = [len(g.get("params", ())) if isinstance(g, Mapping) else -1 for g in groups or ()]
        want = [len(g["params"]) for g in optimizer.param_groups]
        if not isinstance(ckpt["optimizer"].get("state"), Mapping) or sizes != want:
            raise CheckpointError(
                path, f"its optimizer state holds parameter groups of sizes {sizes}, this run's are {want}"
            )
        _check_optimizer_state(ckpt["optimizer"], optimizer, path)
    _check_rng(ckpt["rng"], path)
    return ckpt


def resolve_and_load(
    checkpoint: Optional[str],
    default: Callable[[], Optional[str]],
    max_disp: Optional[int],
    use_fused_ops: bool,
    warn: Callable[[str], None],
    untrained_warning: str,
    default_max_disp: int = 192,
) -> GhostStereo:
    """``checkpoint``, else ``default()``, else the untrained network (announced through ``warn``);
    ``max_disp`` narrows a checkpoint's range (never widens it) or sets the untrained one's."""
    path = checkpoint if checkpoint is not None else default()
    if path is None:
        model = untrained_model(max_disp or default_max_disp, use_fused_ops)
        warn(untrained_warning)
        return model
    model = load(path)
    model.config.use_fused_ops = use_fused_ops  # which op path runs is an inference choice, not part of the weights
    trained = model.config.max_disp
    if max_disp is not None and max_disp > trained:
        warn(
            f"warning: --max-disp {max_disp} ignored: the checkpoint searches up to {trained} px, "
            "and its range can be narrowed, not widened"
        )
    elif max_disp is not None and max_disp < trained:
        model = model.with_max_disp(max_disp)  # a clear ValueError unless a multiple of 32
        warn(
            f"note: searching disparities up to {max_disp} px instead of the checkpoint's {trained}: "
            "faster, and larger disparities cannot be found"
        )
    return model

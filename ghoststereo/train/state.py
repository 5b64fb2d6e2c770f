"""What a training checkpoint holds and restores: the network, the optimiser and its schedule, RNG states."""

from __future__ import annotations

import hashlib
import os
import random
from collections import Counter
from typing import Any, Dict, List

import numpy as np
import torch

from ghoststereo.data.io import file_sha256
from ghoststereo.train.config import TrainConfig
from ghoststereo.train.distributed import Dist

__all__ = [
    "CHECKPOINT_FORMAT",
    "build_model",
    "select_device",
    "load_init_weights",
    "load_checkpoint",
    "atomic_save",
    "state_sha256",
    "rng_state",
    "set_rng_state",
    "make_optimizer",
    "load_optimizer_state",
    "reschedule",
]

CHECKPOINT_FORMAT = "ghoststereo-train-1"


def build_model(cfg: TrainConfig):
    """``(GhostStereo, GhostStereoConfig)`` from the config's ``model`` overrides at its ``max_disp``."""
    from ghoststereo.models import GhostStereo, GhostStereoConfig

    base = GhostStereoConfig().to_dict()
    if "max_disp" in base:
        base["max_disp"] = cfg.max_disp
    unknown = sorted(set(cfg.model) - set(base))
    if unknown:
        raise ValueError(f"model: unknown GhostStereoConfig field(s) {unknown}; expected some of {sorted(base)}")
    if "max_disp" in cfg.model and cfg.model["max_disp"] != cfg.max_disp:
        # the loss masks and the cost's bins must agree on the range: one number sets both
        raise ValueError(
            f"model: max_disp={cfg.model['max_disp']!r} differs from the config's max_disp="
            f"{cfg.max_disp!r}; set the range with max_disp (--max-disp) only"
        )
    base.update(cfg.model)
    model_cfg = GhostStereoConfig.from_dict(base)
    return GhostStereo(model_cfg), model_cfg


def select_device(cfg: TrainConfig, dist: Dist) -> torch.device:
    """The config's device; under torchrun, ``cuda`` means this process's ``cuda:LOCAL_RANK``."""
    if cfg.device.startswith("cuda"):
        if not torch.cuda.is_available():
            raise ValueError(f"device: {cfg.device!r} requested but CUDA is not available")
        device = (
            torch.device(f"cuda:{dist.local_rank}")
            if dist.enabled and cfg.device == "cuda"
            else torch.device(cfg.device)
        )
        torch.cuda.set_device(device)
        return device
    return torch.device(cfg.device)


def load_init_weights(model, path: str) -> str:
    """Load ``path``'s weights into ``model``; returns the file's sha256 (checkpoints record it, so an
    export can tell which file the run started from)."""
    from ghoststereo.models import loading

    state, _, _ = loading.read_model_file(path)
    loading.apply_state(model, state, path, "this run's network")
    return file_sha256(path)


def load_checkpoint(path: str, model=None, optimizer=None) -> Dict[str, Any]:
    """Read a training checkpoint safely (``weights_only=True``: tensors and plain containers only); with
    ``model`` / ``optimizer``, also checked for resuming them (``models.loading.read_training_checkpoint``)."""
    from ghoststereo.models.loading import read_training_checkpoint

    return read_training_checkpoint(path, model, optimizer)


def atomic_save(obj, path: str) -> None:
    """``torch.save`` through a temporary file, so a reader never sees half a checkpoint."""
    tmp = path + ".tmp"
    torch.save(obj, tmp)
    os.replace(tmp, path)


def state_sha256(module: torch.nn.Module) -> str:
    """Digest of the state dict (parameters and BN buffers) in name order: equal digests = bit-identical."""
    h = hashlib.sha256()
    for name, t in sorted(module.state_dict().items()):
        h.update(name.encode())
        h.update(t.detach().cpu().contiguous().numpy().tobytes())
    return h.hexdigest()


def rng_state() -> Dict[str, Any]:
    """The torch, numpy, Python (and CUDA) global RNG states as tensors and plain containers."""
    np_state = np.random.get_state()
    py_state = random.getstate()
    state = {
        "torch": torch.get_rng_state(),
        "numpy": {
            "kind": np_state[0],
            "keys": torch.from_numpy(np_state[1].astype(np.int64)),
            "pos": int(np_state[2]),
            "has_gauss": int(np_state[3]),
            "cached_gaussian": float(np_state[4]),
        },
        "python": {
            "version": py_state[0],
            "state": list(py_state[1]),
            "gauss": None if py_state[2] is None else float(py_state[2]),
        },
    }
    if torch.cuda.is_available() and torch.cuda.is_initialized():
        state["cuda"] = torch.cuda.get_rng_state_all()
    return state


def set_rng_state(state: Dict[str, Any]) -> None:
    """Restore what ``rng_state`` saved."""
    from ghoststereo.models.loading import apply_rng_state

    apply_rng_state(state, torch.set_rng_state, np.random.set_state, random.setstate)
    if "cuda" in state and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(state["cuda"])


def make_optimizer(params, cfg: TrainConfig) -> torch.optim.Adam:
    """The recipe's Adam, in PyTorch's fused implementation where the parameters allow it (CPU or
    CUDA floating point): one kernel over all tensors instead of a loop over them. Same update rule,
    other float rounding."""
    params = list(params)
    fused = bool(params) and all(p.is_floating_point() and p.device.type in ("cpu", "cuda") for p in params)
    return torch.optim.Adam(
        params, lr=cfg.lr, betas=tuple(cfg.betas), weight_decay=cfg.weight_decay, fused=fused or None
    )


def load_optimizer_state(optimizer: torch.optim.Optimizer, state: Dict[str, Any]) -> None:
    """``optimizer.load_state_dict`` that keeps this run's ``fused`` choice: an implementation
    detail, which a checkpoint from before ``make_optimizer`` (``fused=None``) would switch off."""
    # set in the incoming groups, not after loading: load_state_dict places the step counters by
    # the saved groups' flag (fused CUDA Adam needs them on the parameters' device)
    fused = [g.get("fused") for g in optimizer.param_groups]
    groups = state.get("param_groups", [])
    if len(groups) == len(fused):
        state = {**state, "param_groups": [{**g, "fused": f} for g, f in zip(groups, fused)]}
    optimizer.load_state_dict(state)


def reschedule(optimizer, scheduler, lr: float, milestones: List[int], gamma: float, step: int) -> None:
    """Replace a resumed MultiStepLR schedule: the lr becomes lr * gamma ** (milestones passed by step)."""
    now = lr * gamma ** sum(1 for m in milestones if m <= step)
    scheduler.milestones = Counter(milestones)
    scheduler.gamma = gamma
    scheduler.base_lrs = [lr for _ in optimizer.param_groups]
    for group in optimizer.param_groups:
        group["initial_lr"] = lr
        group["lr"] = now
    scheduler._last_lr = [now for _ in optimizer.param_groups]

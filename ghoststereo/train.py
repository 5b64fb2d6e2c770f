"""Training: the paper's recipe (Adam 0.9/0.999, lr 1e-3, MultiStepLR halving, two-scale smooth-L1).

Entry points: ``train(TrainConfig) -> summary dict`` and ``main(argv)`` for ``ghoststereo train``.
Runs single-process or under ``torchrun`` (gloo on CPU, nccl on CUDA); only rank 0 writes and logs.

Determinism: the data order of epoch ``e`` is a DistributedSampler permutation seeded by
``(seed, e)`` and each sample's augmentation is seeded by ``(seed, e, index)``, so nothing about
the data depends on the process's global RNG, the worker count or where a run was resumed.
A checkpoint stores model, optimiser, scheduler, step, position in the epoch and RNG states;
resuming from it reproduces the uninterrupted run's losses exactly (same device and thread count).
"""

from __future__ import annotations

import argparse
import dataclasses
import hashlib
import json
import math
import os
import random
import sys
import time
import warnings
from dataclasses import dataclass, field
from typing import Any, Dict, List, Optional, Sequence

import numpy as np
import torch
import torch.distributed as torch_dist
from torch.utils.data import DataLoader, Dataset, Sampler
from torch.utils.data.distributed import DistributedSampler

from ghoststereo import metrics
from ghoststereo.data.io import file_sha256
from ghoststereo.data.transforms import pad_to_multiple, unpad
from ghoststereo.losses import cost_distribution_loss, disparity_mask, stereo_loss

__all__ = [
    "TrainConfig",
    "train",
    "main",
    "load_checkpoint",
    "CHECKPOINT_FORMAT",
    "config_from_args",
    "config_path",
    "packaged_configs",
    "build_train_set",
    "build_val_set",
    "val_protocol",
    "val_settings",
    "val_set_id",
    "VAL_SEED_OFFSET",
    "file_sha256",
]

CHECKPOINT_FORMAT = "ghoststereo-train-1"


def _opt(default, help: str, **argparse_kwargs):
    """A dataclass field carrying its command-line help (the CLI is generated from the fields)."""
    meta = {"help": help, "argparse": argparse_kwargs}
    if isinstance(default, (list, dict)):
        return field(default_factory=lambda d=default: json.loads(json.dumps(d)), metadata=meta)
    return field(default=default, metadata=meta)


@dataclass
class TrainConfig:
    """Everything a training run depends on. Defaults are the paper's SceneFlow recipe."""

    # data
    dataset: str = _opt("synthetic", "training set name for data.datasets.build_dataset")
    root: Optional[str] = _opt(None, "dataset root folder (unused for synthetic)")
    dataset_options: Dict[str, Any] = _opt({}, "extra build_dataset keyword arguments (KEY=VALUE, JSON values)")
    val_dataset: Optional[str] = _opt(
        None, "validation set name; default: synthetic with another seed when training on synthetic, none otherwise"
    )
    val_root: Optional[str] = _opt(None, "validation set root")
    val_options: Dict[str, Any] = _opt({}, "extra build_dataset keyword arguments for the validation set")
    val_limit: Optional[int] = _opt(None, "score at most this many validation images")
    synthetic_length: int = _opt(1000, "number of synthetic training scenes")
    synthetic_size: List[int] = _opt([320, 640], "synthetic scene size H W", nargs=2)
    val_length: int = _opt(16, "number of synthetic validation scenes")
    crop: List[int] = _opt([256, 512], "random crop H W (multiples of 32)", nargs=2)
    jitter: bool = _opt(True, "per-view photometric jitter (brightness, gamma, contrast, saturation)")
    occlusion: bool = _opt(True, "right-view occlusion patches")
    num_workers: int = _opt(0, "DataLoader worker processes")
    # schedule
    batch_size: int = _opt(4, "batch size per process")
    epochs: int = _opt(20, "number of epochs (ignored when max_steps is set)")
    max_steps: Optional[int] = _opt(None, "stop after this many optimiser steps")
    lr: float = _opt(1e-3, "Adam learning rate")
    betas: List[float] = _opt([0.9, 0.999], "Adam betas", nargs=2)
    weight_decay: float = _opt(0.0, "Adam weight decay")
    milestones: List[int] = _opt([10, 14, 16, 18], "MultiStepLR milestones", nargs="*")
    milestone_unit: str = _opt("epoch", "unit of the milestones", choices=["epoch", "step"])
    gamma: float = _opt(0.5, "lr factor at each milestone")
    # loss / model
    loss_weights: List[float] = _opt([1.0, 0.3], "loss weights: full quarter", nargs=2)
    cost_loss_weight: float = _opt(
        0.0,
        "weight of a cross-entropy on the quarter-resolution cost's softmax "
        "against a two-hot ground truth (losses.cost_distribution_loss); 0: off",
    )
    max_disp: int = _opt(192, "disparity range of the model and of the loss mask 0 < gt < max_disp")
    model: Dict[str, Any] = _opt({}, "GhostStereoConfig overrides (KEY=VALUE, JSON values)")
    init_weights: Optional[str] = _opt(
        None,
        "start from these weights (safetensors or checkpoint), "
        "fresh optimiser and schedule (e.g. the second SceneFlow run, KITTI)",
    )
    # bookkeeping
    seed: int = _opt(0, "seed for initialisation, data order and augmentation")
    val_every: int = _opt(0, "validate every N steps (0: at the end of every epoch); always at the end")
    val_at_start: bool = _opt(True, "validate the untrained network before step 1 (the baseline in the log)")
    checkpoint_dir: Optional[str] = _opt(None, "where last.pt / best.pt (and best.safetensors) go")
    checkpoint_every: int = _opt(0, "write last.pt every N steps (0: at the end of every epoch); always at the end")
    export_best: bool = _opt(
        True,
        "also export the best weights as best.safetensors (models.save_model); "
        "final.safetensors when there is no validation set",
    )
    resume: Optional[str] = _opt(None, "resume exactly from this checkpoint (last.pt)")
    reschedule: bool = _opt(
        False,
        "with resume: lr, milestones and gamma come from this config, not the "
        "checkpoint (the lr at the resumed step follows the new schedule)",
    )
    device: str = _opt("cpu", "cpu, cuda or cuda:N (under torchrun, cuda means cuda:LOCAL_RANK)")
    threads: Optional[int] = _opt(None, "torch intra-op threads per process")
    bf16: bool = _opt(False, "bfloat16 autocast for the forward pass (loss in float32)")
    progress: bool = _opt(True, "show a tqdm progress bar (rank 0)")

    @classmethod
    def from_dict(cls, d: Dict[str, Any]) -> TrainConfig:
        names = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(d) - names)
        if unknown:
            raise ValueError(f"config: unknown field(s) {unknown}; expected some of {sorted(names)}")
        cfg = cls(**d)
        cfg.validate()
        return cfg

    @classmethod
    def from_file(cls, path: str) -> TrainConfig:
        return cls.from_dict(_read_json(path))

    def to_dict(self) -> Dict[str, Any]:
        return json.loads(json.dumps(dataclasses.asdict(self)))

    def validate(self) -> None:
        def positive(name):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or v < 1:
                raise ValueError(f"{name}: expected an integer >= 1, got {v!r}")

        for name in ("batch_size", "epochs", "max_disp", "synthetic_length", "val_length"):
            positive(name)
        if self.max_steps is not None:
            positive("max_steps")
        for name in ("num_workers", "val_every", "checkpoint_every"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or v < 0:
                raise ValueError(f"{name}: expected an integer >= 0, got {v!r}")
        if len(self.crop) != 2 or any(int(c) < 32 or int(c) % 32 for c in self.crop):
            raise ValueError(f"crop: expected two multiples of 32 (H W), got {self.crop!r}")
        if len(self.synthetic_size) != 2 or any(int(s) < 1 for s in self.synthetic_size):
            raise ValueError(f"synthetic_size: expected two positive integers (H W), got {self.synthetic_size!r}")
        if len(self.betas) != 2 or not all(0 <= b < 1 for b in self.betas):
            raise ValueError(f"betas: expected two numbers in [0, 1), got {self.betas!r}")
        if len(self.loss_weights) != 2:
            raise ValueError(f"loss_weights: expected two numbers (full quarter), got {self.loss_weights!r}")
        if (
            isinstance(self.cost_loss_weight, bool)
            or not isinstance(self.cost_loss_weight, (int, float))
            or not self.cost_loss_weight >= 0
        ):
            raise ValueError(f"cost_loss_weight: expected a number >= 0, got {self.cost_loss_weight!r}")
        if not self.lr > 0:
            raise ValueError(f"lr: expected a positive number, got {self.lr!r}")
        if not self.gamma > 0:
            raise ValueError(f"gamma: expected a positive lr factor, got {self.gamma!r}")
        if not self.weight_decay >= 0:
            raise ValueError(f"weight_decay: expected a number >= 0, got {self.weight_decay!r}")
        if self.threads is not None:
            positive("threads")
        try:
            if not isinstance(self.device, str):
                raise TypeError
            torch.device(self.device)
        except (RuntimeError, TypeError, ValueError):
            raise ValueError(
                f"device: expected a torch device such as 'cpu', 'cuda' or 'cuda:1', got {self.device!r}"
            ) from None
        if self.milestone_unit not in ("epoch", "step"):
            raise ValueError(f"milestone_unit: expected 'epoch' or 'step', got {self.milestone_unit!r}")
        if any(int(m) < 1 for m in self.milestones):
            raise ValueError(f"milestones: expected positive integers, got {self.milestones!r}")
        if self.reschedule and not self.resume:
            raise ValueError("reschedule: only applies when resuming (set resume to a last.pt)")
        for name in ("dataset_options", "val_options", "model"):
            if not isinstance(getattr(self, name), dict):
                raise ValueError(f"{name}: expected a dict, got {type(getattr(self, name)).__name__}")


# --------------------------------------------------------------------------- distributed


@dataclass
class _Dist:
    rank: int = 0
    world: int = 1
    local_rank: int = 0
    owned: bool = False  # we initialised the process group, so we tear it down

    @property
    def enabled(self) -> bool:
        return self.world > 1

    @property
    def main(self) -> bool:
        return self.rank == 0


def _init_distributed(device: str) -> _Dist:
    world = int(os.environ.get("WORLD_SIZE", "1"))
    if world <= 1:
        return _Dist()
    rank = int(os.environ["RANK"])
    local_rank = int(os.environ.get("LOCAL_RANK", rank))
    owned = False
    if not torch_dist.is_initialized():
        backend = "nccl" if device.startswith("cuda") else "gloo"
        torch_dist.init_process_group(backend=backend, init_method="env://")
        owned = True
    return _Dist(rank, world, local_rank, owned)


def _all_mean(values: Sequence[float], dist: _Dist, device) -> List[float]:
    return [v / dist.world for v in _all_sum(values, dist, device)]


def _all_sum(values: Sequence[float], dist: _Dist, device) -> List[float]:
    if not dist.enabled:
        return [float(v) for v in values]
    t = torch.tensor([float(v) for v in values], dtype=torch.float64, device=device)
    torch_dist.all_reduce(t)
    return t.tolist()


# --------------------------------------------------------------------------- data


def _item_seed(seed: int, epoch: int, index: int) -> int:
    return int(np.random.SeedSequence([int(seed), int(epoch), int(index)]).generate_state(1)[0])


class _AugmentedSet(Dataset):
    """Applies a freshly seeded train transform per (epoch, index) so augmentation is reproducible."""

    def __init__(self, base, crop, seed: int, jitter: bool = True, occlusion: bool = True):
        from ghoststereo.data.transforms import train_transform

        self.base = base
        self.crop = tuple(int(c) for c in crop)
        self.seed = int(seed)
        self.options = {"jitter": bool(jitter), "occlusion": bool(occlusion)}
        self._make = train_transform

    def __len__(self) -> int:
        return len(self.base)

    def __getitem__(self, key):
        epoch, index = key
        sample = self._make(crop=self.crop, seed=_item_seed(self.seed, epoch, index), **self.options)(self.base[index])
        return {"left": sample["left"], "right": sample["right"], "disp": sample["disp"], "valid": sample["valid"]}


class _EpochSampler(Sampler):
    """DistributedSampler order for one epoch, yielding (epoch, index) and able to start mid-epoch."""

    def __init__(self, length: int, dist: _Dist, seed: int, batch_size: int):
        self.inner = DistributedSampler(
            range(length), num_replicas=dist.world, rank=dist.rank, shuffle=True, seed=seed, drop_last=True
        )
        self.batch_size = batch_size
        self.epoch = 0
        self.skip_batches = 0

    def steps_per_epoch(self) -> int:
        return len(self.inner) // self.batch_size

    def set_epoch(self, epoch: int, skip_batches: int = 0) -> None:
        self.epoch = epoch
        self.skip_batches = skip_batches
        self.inner.set_epoch(epoch)

    def __iter__(self):
        indices = list(self.inner)[: self.steps_per_epoch() * self.batch_size]
        for i in indices[self.skip_batches * self.batch_size :]:
            yield (self.epoch, i)

    def __len__(self) -> int:
        return (self.steps_per_epoch() - self.skip_batches) * self.batch_size


def _build_train_set(cfg: TrainConfig):
    from ghoststereo.data.datasets import build_dataset

    if cfg.dataset == "synthetic":
        opts = {
            "length": cfg.synthetic_length,
            "size": tuple(cfg.synthetic_size),
            "max_disp": cfg.max_disp,
            "seed": cfg.seed,
            **cfg.dataset_options,
        }
        return build_dataset("synthetic", cfg.root, **opts)
    return build_dataset(cfg.dataset, cfg.root, **cfg.dataset_options)


def _build_val_set(cfg: TrainConfig):
    from ghoststereo.data.datasets import build_dataset

    name = _val_name(cfg)
    if name is None:
        return None
    if name == "synthetic":
        # Another seed: scenes never seen in training.
        opts = {
            "length": cfg.val_length,
            "size": tuple(cfg.synthetic_size),
            "max_disp": cfg.max_disp,
            "seed": cfg.seed + VAL_SEED_OFFSET,
            **cfg.val_options,
        }
        return _require_gt(build_dataset("synthetic", cfg.val_root, **opts), name)
    return _require_gt(build_dataset(name, cfg.val_root, **cfg.val_options), name)


VAL_SEED_OFFSET = 1_000_003  # synthetic validation scenes use seed + this: not the run's own training scenes

# The fields that decide which scenes validation scores: a resumed run whose values differ has a new
# validation set, on which the checkpoint's best EPE says nothing.
_VAL_SETTINGS = (
    "dataset",
    "val_dataset",
    "val_root",
    "val_options",
    "val_length",
    "val_limit",
    "seed",
    "synthetic_size",
    "max_disp",
)


def _plain_numbers(v):
    """Ints as floats (bools kept), recursively: [0.25, 1] and [0.25, 1.0] are the same scenes."""
    if isinstance(v, dict):
        return {k: _plain_numbers(x) for k, x in v.items()}
    if isinstance(v, (list, tuple)):
        return [_plain_numbers(x) for x in v]
    return float(v) if isinstance(v, int) and not isinstance(v, bool) else v


def _val_settings(cfg_dict: Dict[str, Any]) -> Dict[str, Any]:
    keys = _VAL_SETTINGS
    if (
        cfg_dict.get("val_dataset") or ("synthetic" if cfg_dict.get("dataset") == "synthetic" else None)
    ) != "synthetic":
        keys = tuple(k for k in keys if k not in ("seed", "synthetic_size"))  # a real set ignores them
    out = {k: cfg_dict.get(k) for k in keys if k in cfg_dict}
    if "val_options" in out:
        out["val_options"] = _plain_numbers(out["val_options"])
    return out


def val_set_id(cfg_dict: Dict[str, Any]) -> str:
    """A short name for the validation scenes a config scores: log entries carry it, so a curve that
    crosses a change of validation set can be told apart."""
    blob = json.dumps(_val_settings(TrainConfig.from_dict(cfg_dict).to_dict()), sort_keys=True)
    return hashlib.sha256(blob.encode()).hexdigest()[:12]


def _require_gt(val_set, name: str):
    """Fail before training, not at the first validation, on a set that cannot be scored (e.g. a test split)."""
    if len(val_set) == 0:
        raise ValueError(f"val_dataset: {name!r} is empty")
    has_gt = getattr(val_set, "has_gt", None)
    if not isinstance(has_gt, bool):
        has_gt = "disp" in val_set[0]
    if not has_gt:
        raise ValueError(
            f"val_dataset: {name!r} has no ground-truth disparity ('disp'); validate on a split "
            "with ground truth (e.g. KITTI split='val') or set no val_dataset"
        )
    return val_set


# --------------------------------------------------------------------------- model and state


def _build_model(cfg: TrainConfig):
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


def _rng_state() -> Dict[str, Any]:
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


def _set_rng_state(state: Dict[str, Any]) -> None:
    torch.set_rng_state(state["torch"])
    n = state["numpy"]
    np.random.set_state(
        (n["kind"], n["keys"].numpy().astype(np.uint32), n["pos"], n["has_gauss"], n["cached_gaussian"])
    )
    p = state["python"]
    random.setstate((p["version"], tuple(p["state"]), p["gauss"]))
    if "cuda" in state and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(state["cuda"])


def load_checkpoint(path: str, model=None, optimizer=None) -> Dict[str, Any]:
    """Read a training checkpoint safely (``weights_only=True``: tensors and plain containers only); with
    ``model`` / ``optimizer``, also checked for resuming them (``models.loading.read_training_checkpoint``)."""
    from ghoststereo.models.loading import read_training_checkpoint

    return read_training_checkpoint(path, model, optimizer)


def _atomic_save(obj, path: str) -> None:
    tmp = path + ".tmp"
    torch.save(obj, tmp)
    os.replace(tmp, path)


def _state_sha256(module: torch.nn.Module) -> str:
    """Digest of the state dict (parameters and BN buffers) in name order: equal digests = bit-identical."""
    h = hashlib.sha256()
    for name, t in sorted(module.state_dict().items()):
        h.update(name.encode())
        h.update(t.detach().cpu().contiguous().numpy().tobytes())
    return h.hexdigest()


def _sync_buffers(module: torch.nn.Module, dist: _Dist) -> None:
    """Give every rank rank 0's BN statistics (what DDP broadcasts before each forward anyway), so that
    validation shards and the saved weights use one model."""
    if dist.enabled:
        for b in module.buffers():
            torch_dist.broadcast(b, 0)


# --------------------------------------------------------------------------- validation


def _val_name(cfg: TrainConfig) -> Optional[str]:
    return cfg.val_dataset or ("synthetic" if cfg.dataset == "synthetic" else None)


def _val_protocol(cfg: TrainConfig) -> metrics.Protocol:
    """The SceneFlow rule at the training range: 0 < gt < max_disp, all pixels, per-image mean."""
    return metrics.get_protocol(
        "sceneflow", max_disp=cfg.max_disp, metrics=("epe", "d1"), resolution="as loaded"
    ).with_(name=f"validation on {_val_name(cfg)}")


# The validation API for tools (tools/release_weights.py) that score a run's scenes as training does.
build_train_set = _build_train_set
build_val_set = _build_val_set
val_protocol = _val_protocol
val_settings = _val_settings


@torch.no_grad()
def _validate(model, val_set, cfg: TrainConfig, dist: _Dist, device) -> Dict[str, float]:
    """``_val_protocol`` EPE / D1 over the validation set, sharded over ranks (totals all-reduced)."""
    from ghoststereo.data.transforms import eval_transform

    transform = eval_transform()
    protocol = _val_protocol(cfg)
    acc = metrics.MetricAccumulator(protocol)
    n = len(val_set) if cfg.val_limit is None else min(cfg.val_limit, len(val_set))
    was_training = model.training
    model.eval()
    for i in range(dist.rank, n, dist.world):
        item = transform(val_set[i])
        left, pads = pad_to_multiple(item["left"][None].to(device), 32)
        right, _ = pad_to_multiple(item["right"][None].to(device), 32)
        with torch.autocast(device_type=device.type, dtype=torch.bfloat16, enabled=cfg.bf16):
            pred = model(left, right)
        if isinstance(pred, (tuple, list)):
            pred = pred[0]
        pred = unpad(pred.float(), pads)[0].cpu()
        acc.update(pred, item["disp"], valid=item.get("valid"), name=str(i))
    model.train(was_training)
    local = acc.totals()
    keys = sorted(local)
    total = metrics.summary_from_totals(protocol, dict(zip(keys, _all_sum([local[k] for k in keys], dist, device))))
    return {"epe": total["epe"], "d1": total["d1"], "images": total["images"]}


# --------------------------------------------------------------------------- training


def _select_device(cfg: TrainConfig, dist: _Dist) -> torch.device:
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


def _load_init_weights(model, path: str) -> str:
    """Load ``path``'s weights into ``model``; returns the file's sha256 (checkpoints record it, so an
    export can tell which file the run started from)."""
    from ghoststereo.models import loading

    state, _, _ = loading.read_model_file(path)
    loading.apply_state(model, state, path, "this run's network")
    return file_sha256(path)


def train(cfg: TrainConfig) -> Dict[str, Any]:
    """Run training; returns a summary (per-step losses, validation history, checkpoint paths, ...)."""
    if not isinstance(cfg, TrainConfig):
        raise ValueError(f"cfg: expected a TrainConfig, got {type(cfg).__name__}")
    cfg.validate()
    if cfg.threads is not None:
        torch.set_num_threads(int(cfg.threads))
    dist = _init_distributed(cfg.device)
    try:
        if cfg.bf16 and torch.device(cfg.device).type == "cpu" and dist.main:  # once, not once per rank
            from ghoststereo.cpu import warn_if_no_native_bf16

            warn_if_no_native_bf16("bf16")
        return _train(cfg, dist)
    finally:
        if dist.owned:
            torch_dist.destroy_process_group()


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


def _reschedule(optimizer, scheduler, lr: float, milestones: List[int], gamma: float, step: int) -> None:
    """Replace a resumed MultiStepLR schedule: the lr becomes lr * gamma ** (milestones passed by step)."""
    from collections import Counter

    now = lr * gamma ** sum(1 for m in milestones if m <= step)
    scheduler.milestones = Counter(milestones)
    scheduler.gamma = gamma
    scheduler.base_lrs = [lr for _ in optimizer.param_groups]
    for group in optimizer.param_groups:
        group["initial_lr"] = lr
        group["lr"] = now
    scheduler._last_lr = [now for _ in optimizer.param_groups]


def _train(cfg: TrainConfig, dist: _Dist) -> Dict[str, Any]:
    from tqdm import tqdm

    device = _select_device(cfg, dist)
    # The same seed on every rank gives identical initial weights (DDP also broadcasts rank 0's).
    torch.manual_seed(cfg.seed)
    np.random.seed(cfg.seed % 2**32)
    random.seed(cfg.seed)

    raw_model, model_cfg = _build_model(cfg)
    init_sha = None
    if cfg.init_weights and not cfg.resume:
        init_sha = _load_init_weights(raw_model, cfg.init_weights)
    raw_model.to(device).train()

    train_base = _build_train_set(cfg)
    train_set = _AugmentedSet(train_base, cfg.crop, cfg.seed, cfg.jitter, cfg.occlusion)
    val_set = _build_val_set(cfg)
    sampler = _EpochSampler(len(train_set), dist, cfg.seed, cfg.batch_size)
    steps_per_epoch = sampler.steps_per_epoch()
    if steps_per_epoch < 1:
        raise ValueError(
            f"batch_size: {cfg.batch_size} x {dist.world} process(es) is more than the "
            f"{len(train_set)} training samples"
        )
    total_steps = cfg.max_steps if cfg.max_steps is not None else cfg.epochs * steps_per_epoch
    scale = steps_per_epoch if cfg.milestone_unit == "epoch" else 1
    milestones = sorted(int(m) * scale for m in cfg.milestones)

    optimizer = make_optimizer(raw_model.parameters(), cfg)
    scheduler = torch.optim.lr_scheduler.MultiStepLR(optimizer, milestones=milestones, gamma=cfg.gamma)

    step, best_epe, best_step, history, revalidate = 0, math.inf, None, [], False
    if cfg.resume:
        ckpt = load_checkpoint(cfg.resume, raw_model, optimizer)
        init_sha = ckpt.get("init_weights_sha256")
        if ckpt.get("steps_per_epoch") not in (None, steps_per_epoch):
            warnings.warn(
                f"resume: the checkpoint had {ckpt['steps_per_epoch']} steps per epoch, this run has "
                f"{steps_per_epoch} (different data, batch size or world size): the data order will "
                "not continue exactly",
                stacklevel=2,
            )
        raw_model.load_state_dict(ckpt["model"])
        load_optimizer_state(optimizer, ckpt["optimizer"])
        scheduler.load_state_dict(ckpt["scheduler"])
        step = int(ckpt["step"])
        if cfg.reschedule:
            _reschedule(optimizer, scheduler, cfg.lr, milestones, cfg.gamma, step)
        best_epe = float(ckpt.get("best_val_epe", math.inf))
        best_step = ckpt.get("best_step")
        history = list(ckpt.get("history", []))
        before = _val_settings(ckpt.get("train_config") or {})
        now = {k: v for k, v in _val_settings(cfg.to_dict()).items() if k in before}
        if not before and val_set is not None:
            warnings.warn(
                "resume: the checkpoint records no training config, so a change of validation set "
                "cannot be seen: its best EPE is kept",
                stacklevel=2,
            )
        elif now != before:
            changed = sorted(k for k in now if now[k] != before[k])
            warnings.warn(
                f"resume: the validation settings changed ({', '.join(changed)}): best.pt starts again "
                f"from this run's scores (the checkpoint's best was {best_epe:.4f} px on other scenes)",
                stacklevel=2,
            )
            best_epe, best_step, revalidate = math.inf, None, True
        _set_rng_state(ckpt["rng"])

    model = raw_model
    if dist.enabled:
        ddp_kwargs = {"device_ids": [device.index]} if device.type == "cuda" else {}
        model = torch.nn.parallel.DistributedDataParallel(raw_model, **ddp_kwargs)

    out_dir = cfg.checkpoint_dir
    if out_dir and dist.main:
        os.makedirs(out_dir, exist_ok=True)
        with open(os.path.join(out_dir, "train_config.json"), "w") as f:
            json.dump(cfg.to_dict(), f, indent=2)
    paths = {"last": None, "best": None, "best_safetensors": None}
    val_id = val_set_id(cfg.to_dict())

    def checkpoint(name: str, epoch: int, step_in_epoch: int) -> Optional[str]:
        if not (out_dir and dist.main):
            return None
        path = os.path.join(out_dir, name)
        _atomic_save(
            {
                "format": CHECKPOINT_FORMAT,
                "model": {k: v.detach().cpu() for k, v in raw_model.state_dict().items()},
                "config": model_cfg.to_dict(),
                "optimizer": optimizer.state_dict(),
                "scheduler": scheduler.state_dict(),
                "step": step,
                "epoch": epoch,
                "step_in_epoch": step_in_epoch,
                "steps_per_epoch": steps_per_epoch,
                "rng": _rng_state(),
                "train_config": cfg.to_dict(),
                "best_val_epe": best_epe,
                "best_step": best_step,
                "history": history,
                "world_size": dist.world,
                "init_weights_sha256": init_sha,
            },
            path,
        )
        return path

    def validate(epoch: int, step_in_epoch: int) -> None:
        nonlocal best_epe, best_step
        if val_set is None:
            return
        _sync_buffers(raw_model, dist)
        res = _validate(raw_model, val_set, cfg, dist, device)
        res = {"step": step, "epoch": epoch, **res, "val_set": val_id}
        history.append(res)
        if dist.main:
            bar.write(
                f"[val] step {step}: EPE {res['epe']:.4f} px, D1 {res['d1']:.2f} % over {res['images']} "
                f"image(s) ({_val_protocol(cfg).describe()})"
            )
            if out_dir:
                with open(os.path.join(out_dir, "log.jsonl"), "a") as f:
                    f.write(json.dumps(res) + "\n")
        if res["epe"] < best_epe:
            best_epe, best_step = res["epe"], step
            paths["best"] = checkpoint("best.pt", epoch, step_in_epoch) or paths["best"]
            if cfg.export_best and out_dir and dist.main:
                from ghoststereo.models import save_model

                p = os.path.join(out_dir, "best.safetensors")
                save_model(raw_model, p)
                paths["best_safetensors"] = p

    losses: List[float] = []
    epes: List[float] = []
    started = time.perf_counter()
    bar = tqdm(
        total=total_steps,
        initial=step,
        disable=not (cfg.progress and dist.main),
        dynamic_ncols=True,
        desc="train",
        file=sys.stderr,
    )
    if val_set is not None and cfg.val_at_start and step == 0 and not history:
        validate(0, 0)  # the untrained baseline, so the log shows what training bought
    elif val_set is not None and revalidate:
        validate(*divmod(step, steps_per_epoch))  # the resumed weights' score on the new validation set

    loader_gen = torch.Generator()
    epoch, in_epoch = divmod(step, steps_per_epoch)
    while step < total_steps:
        sampler.set_epoch(epoch, in_epoch)
        # A private generator: creating the loader's iterator must not draw from the global RNG.
        loader_gen.manual_seed(cfg.seed + epoch)
        loader = DataLoader(
            train_set,
            batch_size=cfg.batch_size,
            sampler=sampler,
            num_workers=cfg.num_workers,
            drop_last=True,
            generator=loader_gen,
            pin_memory=device.type == "cuda",
        )
        for batch in loader:
            left = batch["left"].to(device, non_blocking=True)
            right = batch["right"].to(device, non_blocking=True)
            gt = batch["disp"].to(device, non_blocking=True)
            valid = batch["valid"].to(device, non_blocking=True)
            with torch.autocast(device_type=device.type, dtype=torch.bfloat16, enabled=cfg.bf16):
                if cfg.cost_loss_weight > 0:
                    full, quarter, cost = model(left, right, return_cost=True)
                else:
                    full, quarter = model(left, right)
            loss, _ = stereo_loss(full.float(), quarter.float(), gt, valid, cfg.max_disp, cfg.loss_weights)
            if cfg.cost_loss_weight > 0:
                loss = loss + cfg.cost_loss_weight * cost_distribution_loss(cost, gt, valid, cfg.max_disp)
            optimizer.zero_grad(set_to_none=True)
            loss.backward()
            optimizer.step()
            scheduler.step()
            step += 1
            in_epoch += 1
            with torch.no_grad():
                mask = disparity_mask(gt, cfg.max_disp, valid)
                n_valid = mask.sum().clamp_min(1)
                batch_epe = ((full.detach().float() - gt).abs() * mask).sum() / n_valid
            loss_v, epe_v = _all_mean([loss.item(), batch_epe.item()], dist, device)
            losses.append(loss_v)
            epes.append(epe_v)
            bar.update(1)
            bar.set_postfix(
                loss=f"{loss_v:.3f}", epe=f"{epe_v:.3f}", lr=f"{scheduler.get_last_lr()[0]:.2e}", epoch=epoch
            )
            end_of_epoch = in_epoch == steps_per_epoch
            done = step >= total_steps
            if (cfg.val_every and step % cfg.val_every == 0) or (not cfg.val_every and end_of_epoch) or done:
                validate(epoch, in_epoch)
            if (
                (cfg.checkpoint_every and step % cfg.checkpoint_every == 0)
                or (not cfg.checkpoint_every and end_of_epoch)
                or done
            ):
                paths["last"] = checkpoint("last.pt", epoch, in_epoch) or paths["last"]
            if done:
                break
        if in_epoch == steps_per_epoch:
            epoch, in_epoch = epoch + 1, 0
    bar.close()
    _sync_buffers(raw_model, dist)
    if val_set is None and cfg.export_best and out_dir and dist.main:
        # Nothing to rank by: export the final weights instead.
        from ghoststereo.models import save_model

        paths["final_safetensors"] = os.path.join(out_dir, "final.safetensors")
        save_model(raw_model, paths["final_safetensors"])

    summary = {
        "steps": step,
        "epoch": epoch,
        "steps_per_epoch": steps_per_epoch,
        "world_size": dist.world,
        "rank": dist.rank,
        "losses": losses,
        "train_epe": epes,
        "val": history,
        "best_val_epe": best_epe if best_step is not None else None,
        "best_step": best_step,
        "checkpoints": paths,
        "seconds": time.perf_counter() - started,
        "params_sha256": _state_sha256(raw_model),
        "model_config": model_cfg.to_dict(),
    }
    if dist.main and out_dir:
        with open(os.path.join(out_dir, "summary.json"), "w") as f:
            json.dump({k: v for k, v in summary.items() if k not in ("losses", "train_epe")}, f, indent=2, default=str)
    return summary


# --------------------------------------------------------------------------- command line


PACKAGED_CONFIGS = os.path.join(os.path.dirname(os.path.abspath(__file__)), "configs")


def packaged_configs() -> List[str]:
    """Names ``--config`` accepts besides a path (ghoststereo/configs/NAME.json)."""
    if not os.path.isdir(PACKAGED_CONFIGS):
        return []
    return sorted(n[:-5] for n in os.listdir(PACKAGED_CONFIGS) if n.endswith(".json"))


def config_path(name_or_path: str, base_dir: Optional[str] = None) -> str:
    """The file a config reference names: a path (relative to ``base_dir`` when given), else a packaged name."""
    text = os.fspath(name_or_path)
    candidate = text if base_dir is None or os.path.isabs(text) else os.path.join(base_dir, text)
    if os.path.isfile(candidate):
        return candidate
    stem = text[:-5] if text.endswith(".json") else text
    packaged = os.path.join(PACKAGED_CONFIGS, stem + ".json")
    if os.sep not in stem and "/" not in stem and os.path.isfile(packaged):
        return packaged
    raise ValueError(
        f"config: file not found: {candidate} (nor a packaged config; packaged: "
        f"{', '.join(packaged_configs()) or 'none'})"
    )


def _read_json(path: str, _chain: Sequence[str] = ()) -> Dict[str, Any]:
    """A config file's fields; ``"extends": REF`` first reads REF (a path relative to this file or a
    packaged name) and this file's keys replace its values."""
    path = config_path(path) if not _chain else path
    with open(path) as f:
        try:
            d = json.load(f)
        except json.JSONDecodeError as e:
            raise ValueError(f"config: {path} is not valid JSON: {e}") from None
    if not isinstance(d, dict):
        raise ValueError(f"config: {path} must hold a JSON object of TrainConfig fields")
    parent = d.pop("extends", None)
    if parent is None:
        return d
    if not isinstance(parent, str):
        raise ValueError(f"config: {path}: extends: expected a path or packaged config name, got {parent!r}")
    chain = (*_chain, os.path.realpath(path))
    parent_path = config_path(parent, base_dir=os.path.dirname(path))
    if os.path.realpath(parent_path) in chain:
        raise ValueError(f"config: {path}: extends {parent!r} forms a cycle")
    return {**_read_json(parent_path, chain), **d}


def _key_value(text: str):
    if "=" not in text:
        raise argparse.ArgumentTypeError(f"expected KEY=VALUE, got {text!r}")
    key, value = text.split("=", 1)
    try:
        return key, json.loads(value)
    except json.JSONDecodeError:
        return key, value


def _scalar_type(annotation) -> Any:
    text = str(annotation)
    if "float" in text:
        return float
    if "int" in text:
        return int
    return str


def build_parser() -> argparse.ArgumentParser:
    from ghoststereo._cli_util import OneLineParser

    p = OneLineParser(
        prog="ghoststereo train",
        description="Train Ghost-Stereo. Settings come from --config (a JSON object of the fields below) "
        "and flags; flags override the file. Run under torchrun for data-parallel training.",
    )
    p.add_argument(
        "--config",
        help="JSON file with TrainConfig fields, or a packaged config name: " + ", ".join(packaged_configs()),
    )
    p.add_argument("--print-config", action="store_true", help="print the resolved config as JSON and exit")
    for f in dataclasses.fields(TrainConfig):
        flag = "--" + f.name.replace("_", "-")
        kw = dict(f.metadata.get("argparse", {}))
        help_text = f"{f.metadata.get('help', '')} (default: {json.dumps(dataclasses.asdict(TrainConfig())[f.name])})"
        if f.type in ("bool", bool):
            p.add_argument(
                flag, dest=f.name, action=argparse.BooleanOptionalAction, default=argparse.SUPPRESS, help=help_text
            )
        elif "Dict" in str(f.type):
            p.add_argument(
                flag,
                dest=f.name,
                action="append",
                type=_key_value,
                default=argparse.SUPPRESS,
                metavar="KEY=VALUE",
                help=help_text,
            )
        elif "List" in str(f.type):
            p.add_argument(
                flag, dest=f.name, type=_scalar_type(f.type), default=argparse.SUPPRESS, help=help_text, **kw
            )
        else:
            p.add_argument(
                flag, dest=f.name, type=_scalar_type(f.type), default=argparse.SUPPRESS, help=help_text, **kw
            )
    return p


def config_from_args(argv: Optional[Sequence[str]] = None) -> TrainConfig:
    """File values first, then flags on top; KEY=VALUE dict flags merge into the file's dict."""
    args = vars(build_parser().parse_args(argv))
    args.pop("print_config", None)
    path = args.pop("config", None)
    merged = _read_json(path) if path else {}
    for key, value in args.items():
        if isinstance(value, list) and value and isinstance(value[0], tuple):
            merged[key] = {**merged.get(key, {}), **dict(value)}
        else:
            merged[key] = value
    return TrainConfig.from_dict(merged)


def main(argv: Optional[Sequence[str]] = None) -> int:
    """``ghoststereo train``. Bad input raises ValueError and bad usage ``_cli_util.UsageError``;
    ``cli.main`` turns them into one ``error:`` line with exit 1 and 2."""
    argv = list(sys.argv[1:] if argv is None else argv)
    cfg = config_from_args(argv)
    if "--print-config" in argv:
        print(json.dumps(cfg.to_dict(), indent=2))
        return 0
    if not cfg.checkpoint_dir:
        # a run of hours that keeps nothing is never what the user meant, but a quick try is fine
        print("warning: no --checkpoint-dir: this run saves no weights, checkpoints or log", file=sys.stderr)
    summary = train(cfg)
    if summary["rank"] == 0:
        best = summary["best_val_epe"]
        last_loss = summary["losses"][-1] if summary["losses"] else float("nan")
        print(
            f"trained {summary['steps']} steps in {summary['seconds']:.1f} s on {summary['world_size']} "
            f"process(es); last loss {last_loss:.4f}"
            + (f"; best validation EPE {best:.4f} px at step {summary['best_step']}" if best is not None else "")
        )
        for k, v in summary["checkpoints"].items():
            if v:
                print(f"{k}: {v}")
    return 0


if __name__ == "__main__":
    from ghoststereo._cli_util import exit_with

    exit_with(main)

"""``TrainConfig``: every setting a training run depends on, the config files that set them and the
validation settings that name a run's validation scenes."""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
from dataclasses import dataclass, field
from typing import Any, Dict, List, Optional, Sequence

import torch

__all__ = [
    "TrainConfig",
    "PACKAGED_CONFIGS",
    "packaged_configs",
    "config_path",
    "read_config",
    "VAL_SEED_OFFSET",
    "val_name",
    "val_settings",
    "val_set_id",
]

PACKAGED_CONFIGS = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "configs")
VAL_SEED_OFFSET = 1_000_003  # synthetic validation scenes use seed + this: not the run's own training scenes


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
        return cls.from_dict(read_config(path))

    def to_dict(self) -> Dict[str, Any]:
        return json.loads(json.dumps(dataclasses.asdict(self)))

    def validate(self) -> None:
        """A ValueError naming the first field that cannot run."""
        self._validate_counts()
        self._validate_numbers()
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

    def _validate_counts(self) -> None:
        def at_least(name, low, what):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or v < low:
                raise ValueError(f"{name}: expected {what}, got {v!r}")

        for name in ("batch_size", "epochs", "max_disp", "synthetic_length", "val_length"):
            at_least(name, 1, "an integer >= 1")
        if self.max_steps is not None:
            at_least("max_steps", 1, "an integer >= 1")
        for name in ("num_workers", "val_every", "checkpoint_every"):
            at_least(name, 0, "an integer >= 0")
        if len(self.crop) != 2 or any(int(c) < 32 or int(c) % 32 for c in self.crop):
            raise ValueError(f"crop: expected two multiples of 32 (H W), got {self.crop!r}")
        if len(self.synthetic_size) != 2 or any(int(s) < 1 for s in self.synthetic_size):
            raise ValueError(f"synthetic_size: expected two positive integers (H W), got {self.synthetic_size!r}")

    def _validate_numbers(self) -> None:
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
        t = self.threads
        if t is not None and (isinstance(t, bool) or not isinstance(t, int) or t < 1):
            raise ValueError(f"threads: expected an integer >= 1, got {t!r}")


# --------------------------------------------------------------------------- config files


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


def read_config(path: str, _chain: Sequence[str] = ()) -> Dict[str, Any]:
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
    return {**read_config(parent_path, chain), **d}


# --------------------------------------------------------------------------- validation settings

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


def val_name(cfg: TrainConfig) -> Optional[str]:
    """The validation set's name: ``val_dataset``, else synthetic when training on synthetic, else None."""
    return cfg.val_dataset or ("synthetic" if cfg.dataset == "synthetic" else None)


def _plain_numbers(v):
    """Ints as floats (bools kept), recursively: [0.25, 1] and [0.25, 1.0] are the same scenes."""
    if isinstance(v, dict):
        return {k: _plain_numbers(x) for k, x in v.items()}
    if isinstance(v, (list, tuple)):
        return [_plain_numbers(x) for x in v]
    return float(v) if isinstance(v, int) and not isinstance(v, bool) else v


def val_settings(cfg_dict: Dict[str, Any]) -> Dict[str, Any]:
    """The values of a config dict that decide its validation scenes (a real set ignores the synthetic ones)."""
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
    blob = json.dumps(val_settings(TrainConfig.from_dict(cfg_dict).to_dict()), sort_keys=True)
    return hashlib.sha256(blob.encode()).hexdigest()[:12]

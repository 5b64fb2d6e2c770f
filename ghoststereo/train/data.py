"""The training and validation sets of a ``TrainConfig`` and the reproducible epoch order over them."""

from __future__ import annotations

import numpy as np
from torch.utils.data import Dataset, Sampler
from torch.utils.data.distributed import DistributedSampler

from ghoststereo.train.config import VAL_SEED_OFFSET, TrainConfig, val_name
from ghoststereo.train.distributed import Dist

__all__ = ["AugmentedSet", "EpochSampler", "build_train_set", "build_val_set", "item_seed"]


def item_seed(seed: int, epoch: int, index: int) -> int:
    """The augmentation seed of sample ``index`` in ``epoch``: independent of workers and resumes."""
    return int(np.random.SeedSequence([int(seed), int(epoch), int(index)]).generate_state(1)[0])


class AugmentedSet(Dataset):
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
        sample = self._make(crop=self.crop, seed=item_seed(self.seed, epoch, index), **self.options)(self.base[index])
        return {"left": sample["left"], "right": sample["right"], "disp": sample["disp"], "valid": sample["valid"]}


class EpochSampler(Sampler):
    """DistributedSampler order for one epoch, yielding (epoch, index) and able to start mid-epoch."""

    def __init__(self, length: int, dist: Dist, seed: int, batch_size: int):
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


def build_train_set(cfg: TrainConfig):
    """The raw (unaugmented) training set."""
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


def build_val_set(cfg: TrainConfig):
    """The validation set (None when there is none), refused at once when it has no ground truth."""
    from ghoststereo.data.datasets import build_dataset

    name = val_name(cfg)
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

"""Training: the paper's recipe (Adam 0.9/0.999, lr 1e-3, MultiStepLR halving, two-scale smooth-L1).

Entry points: ``train(TrainConfig) -> summary dict``, the ``Trainer`` it runs, and ``main(argv)``
for ``ghoststereo train``. Runs single-process or under ``torchrun`` (gloo on CPU, nccl on CUDA);
only rank 0 writes and logs.

Determinism: the data order of epoch ``e`` is a DistributedSampler permutation seeded by
``(seed, e)`` and each sample's augmentation is seeded by ``(seed, e, index)``, so nothing about
the data depends on the process's global RNG, the worker count or where a run was resumed.
A checkpoint stores model, optimiser, scheduler, step, position in the epoch and RNG states;
resuming from it reproduces the uninterrupted run's losses exactly (same device and thread count).

Modules: ``config`` (TrainConfig, config files, validation settings), ``data`` (sets, sampler),
``distributed`` (ranks), ``state`` (checkpoint contents), ``validation`` (the public validation
API), ``trainer`` (Trainer, train) and ``cli`` (the command line).
"""

from ghoststereo.data.io import file_sha256
from ghoststereo.train.cli import build_parser, config_from_args, main
from ghoststereo.train.config import (
    PACKAGED_CONFIGS,
    VAL_SEED_OFFSET,
    TrainConfig,
    config_path,
    packaged_configs,
    read_config,
    val_set_id,
    val_settings,
)
from ghoststereo.train.data import build_train_set, build_val_set
from ghoststereo.train.state import (
    CHECKPOINT_FORMAT,
    build_model,
    load_checkpoint,
    load_init_weights,
    load_optimizer_state,
    make_optimizer,
    rng_state,
    state_sha256,
)
from ghoststereo.train.trainer import Trainer, train
from ghoststereo.train.validation import val_protocol, validate

__all__ = [
    "TrainConfig",
    "Trainer",
    "train",
    "main",
    "build_parser",
    "load_checkpoint",
    "CHECKPOINT_FORMAT",
    "config_from_args",
    "config_path",
    "read_config",
    "packaged_configs",
    "PACKAGED_CONFIGS",
    "build_train_set",
    "build_val_set",
    "build_model",
    "load_init_weights",
    "load_optimizer_state",
    "make_optimizer",
    "rng_state",
    "state_sha256",
    "validate",
    "val_protocol",
    "val_settings",
    "val_set_id",
    "VAL_SEED_OFFSET",
    "file_sha256",
]

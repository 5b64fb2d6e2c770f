"""``Trainer``: one training run's explicit state (network, optimiser, schedule, step, best score,
history) and its operations: resume, step, validate, save. ``train(cfg)`` runs one to the end."""

from __future__ import annotations

import json
import math
import os
import random
import sys
import time
import warnings
from typing import Any, Dict, List, Optional

import numpy as np
import torch
import torch.distributed as torch_dist
from torch.utils.data import DataLoader

from ghoststereo.losses import cost_distribution_loss, disparity_mask, stereo_loss
from ghoststereo.train import state
from ghoststereo.train.config import TrainConfig, val_set_id, val_settings
from ghoststereo.train.data import AugmentedSet, EpochSampler, build_train_set, build_val_set
from ghoststereo.train.distributed import Dist, all_mean, init_distributed, sync_buffers
from ghoststereo.train.validation import val_protocol, validate

__all__ = ["Trainer", "train"]


class Trainer:
    """A run of ``cfg`` in this process (rank ``dist.rank`` of ``dist.world``); only rank 0 writes.

    State: ``model`` (the bare network; ``net`` is it or its DDP wrapper), ``optimizer``,
    ``scheduler``, ``step``, ``epoch`` and ``in_epoch`` (batches done in it), ``best_epe`` and
    ``best_step``, ``history`` (validation results), ``losses`` / ``train_epe`` (per step) and
    ``paths`` (checkpoints written). Construction builds everything, resuming from ``cfg.resume``;
    ``run()`` trains to ``total_steps`` and returns the summary.
    """

    def __init__(self, cfg: TrainConfig, dist: Optional[Dist] = None):
        self.cfg, self.dist = cfg, dist or Dist()
        self.device = state.select_device(cfg, self.dist)
        # The same seed on every rank gives identical initial weights (DDP also broadcasts rank 0's).
        torch.manual_seed(cfg.seed)
        np.random.seed(cfg.seed % 2**32)
        random.seed(cfg.seed)
        self.model, self.model_cfg = state.build_model(cfg)
        self.init_sha: Optional[str] = None
        if cfg.init_weights and not cfg.resume:
            self.init_sha = state.load_init_weights(self.model, cfg.init_weights)
        self.model.to(self.device).train()
        self._build_data()
        self.optimizer = state.make_optimizer(self.model.parameters(), cfg)
        self.scheduler = torch.optim.lr_scheduler.MultiStepLR(
            self.optimizer, milestones=self.milestones, gamma=cfg.gamma
        )
        self.step, self.best_epe, self.best_step = 0, math.inf, None
        self.history: List[Dict[str, Any]] = []
        self.losses: List[float] = []
        self.train_epe: List[float] = []
        self.revalidate = False
        if cfg.resume:
            self.resume(cfg.resume)
        self.epoch, self.in_epoch = divmod(self.step, self.steps_per_epoch)
        self.net = self.model
        if self.dist.enabled:
            ddp_kwargs = {"device_ids": [self.device.index]} if self.device.type == "cuda" else {}
            self.net = torch.nn.parallel.DistributedDataParallel(self.model, **ddp_kwargs)
        self.out_dir = cfg.checkpoint_dir if self.dist.main else None
        if self.out_dir:
            os.makedirs(self.out_dir, exist_ok=True)
            with open(os.path.join(self.out_dir, "train_config.json"), "w") as f:
                json.dump(cfg.to_dict(), f, indent=2)
        self.paths: Dict[str, Optional[str]] = {"last": None, "best": None, "best_safetensors": None}
        self.val_id = val_set_id(cfg.to_dict())
        self.protocol = val_protocol(cfg)
        self.bar = None

    def _build_data(self) -> None:
        cfg = self.cfg
        self.train_set = AugmentedSet(build_train_set(cfg), cfg.crop, cfg.seed, cfg.jitter, cfg.occlusion)
        self.val_set = build_val_set(cfg)
        self.sampler = EpochSampler(len(self.train_set), self.dist, cfg.seed, cfg.batch_size)
        self.steps_per_epoch = self.sampler.steps_per_epoch()
        if self.steps_per_epoch < 1:
            raise ValueError(
                f"batch_size: {cfg.batch_size} x {self.dist.world} process(es) is more than the "
                f"{len(self.train_set)} training samples"
            )
        self.total_steps = cfg.max_steps if cfg.max_steps is not None else cfg.epochs * self.steps_per_epoch
        scale = self.steps_per_epoch if cfg.milestone_unit == "epoch" else 1
        self.milestones = sorted(int(m) * scale for m in cfg.milestones)

    # ------------------------------------------------------------------ resume

    def resume(self, path: str) -> None:
        """Continue exactly from ``path`` (a last.pt): weights, optimiser, schedule, step, best score,
        history and the global RNG states."""
        cfg = self.cfg
        ckpt = state.load_checkpoint(path, self.model, self.optimizer)
        self.init_sha = ckpt.get("init_weights_sha256")
        if ckpt.get("steps_per_epoch") not in (None, self.steps_per_epoch):
            warnings.warn(
                f"resume: the checkpoint had {ckpt['steps_per_epoch']} steps per epoch, this run has "
                f"{self.steps_per_epoch} (different data, batch size or world size): the data order will "
                "not continue exactly",
                stacklevel=3,
            )
        self.model.load_state_dict(ckpt["model"])
        state.load_optimizer_state(self.optimizer, ckpt["optimizer"])
        self.scheduler.load_state_dict(ckpt["scheduler"])
        self.step = int(ckpt["step"])
        if cfg.reschedule:
            state.reschedule(self.optimizer, self.scheduler, cfg.lr, self.milestones, cfg.gamma, self.step)
        self.best_epe = float(ckpt.get("best_val_epe", math.inf))
        self.best_step = ckpt.get("best_step")
        self.history = list(ckpt.get("history", []))
        self._check_validation_settings(ckpt.get("train_config") or {})
        state.set_rng_state(ckpt["rng"])

    def _check_validation_settings(self, saved_cfg: Dict[str, Any]) -> None:
        """A resumed run that validates on other scenes starts its best score again (and revalidates)."""
        before = val_settings(saved_cfg)
        now = {k: v for k, v in val_settings(self.cfg.to_dict()).items() if k in before}
        if not before and self.val_set is not None:
            warnings.warn(
                "resume: the checkpoint records no training config, so a change of validation set "
                "cannot be seen: its best EPE is kept",
                stacklevel=4,
            )
        elif now != before:
            changed = sorted(k for k in now if now[k] != before[k])
            warnings.warn(
                f"resume: the validation settings changed ({', '.join(changed)}): best.pt starts again "
                f"from this run's scores (the checkpoint's best was {self.best_epe:.4f} px on other scenes)",
                stacklevel=4,
            )
            self.best_epe, self.best_step, self.revalidate = math.inf, None, True

    # ------------------------------------------------------------------ save

    def checkpoint_state(self) -> Dict[str, Any]:
        """Everything ``resume`` restores, as tensors and plain containers (``weights_only`` loads it)."""
        return {
            "format": state.CHECKPOINT_FORMAT,
            "model": {k: v.detach().cpu() for k, v in self.model.state_dict().items()},
            "config": self.model_cfg.to_dict(),
            "optimizer": self.optimizer.state_dict(),
            "scheduler": self.scheduler.state_dict(),
            "step": self.step,
            "epoch": self.epoch,
            "step_in_epoch": self.in_epoch,
            "steps_per_epoch": self.steps_per_epoch,
            "rng": state.rng_state(),
            "train_config": self.cfg.to_dict(),
            "best_val_epe": self.best_epe,
            "best_step": self.best_step,
            "history": self.history,
            "world_size": self.dist.world,
            "init_weights_sha256": self.init_sha,
        }

    def save(self, name: str) -> Optional[str]:
        """Write ``checkpoint_state()`` to ``checkpoint_dir/name`` (rank 0 with a folder; else None)."""
        if not self.out_dir:
            return None
        path = os.path.join(self.out_dir, name)
        state.atomic_save(self.checkpoint_state(), path)
        return path

    def _export(self, key: str, name: str) -> None:
        from ghoststereo.models import save_model

        self.paths[key] = os.path.join(self.out_dir, name)
        save_model(self.model, self.paths[key])

    # ------------------------------------------------------------------ validate

    def validate(self) -> Optional[Dict[str, Any]]:
        """Score the current weights on the validation set (None without one): log it, keep it in
        ``history`` and, when it is the best so far, write best.pt (and best.safetensors)."""
        if self.val_set is None:
            return None
        sync_buffers(self.model, self.dist)
        res = validate(
            self.model,
            self.val_set,
            self.protocol,
            limit=self.cfg.val_limit,
            device=self.device,
            bf16=self.cfg.bf16,
            dist=self.dist,
        )
        res = {"step": self.step, "epoch": self.epoch, **res, "val_set": self.val_id}
        self.history.append(res)
        if self.dist.main:
            from tqdm import tqdm

            tqdm.write(
                f"[val] step {self.step}: EPE {res['epe']:.4f} px, D1 {res['d1']:.2f} % over {res['images']} "
                f"image(s) ({self.protocol.describe()})"
            )
            if self.out_dir:
                with open(os.path.join(self.out_dir, "log.jsonl"), "a") as f:
                    f.write(json.dumps(res) + "\n")
        if res["epe"] < self.best_epe:
            self.best_epe, self.best_step = res["epe"], self.step
            self.paths["best"] = self.save("best.pt") or self.paths["best"]
            if self.cfg.export_best and self.out_dir:
                self._export("best_safetensors", "best.safetensors")
        return res

    # ------------------------------------------------------------------ step

    def train_step(self, batch: Dict[str, torch.Tensor]) -> tuple:
        """One optimiser step on ``batch``; returns (loss, batch EPE), both averaged over ranks."""
        cfg, device = self.cfg, self.device
        left = batch["left"].to(device, non_blocking=True)
        right = batch["right"].to(device, non_blocking=True)
        gt = batch["disp"].to(device, non_blocking=True)
        valid = batch["valid"].to(device, non_blocking=True)
        with torch.autocast(device_type=device.type, dtype=torch.bfloat16, enabled=cfg.bf16):
            if cfg.cost_loss_weight > 0:
                full, quarter, cost = self.net(left, right, return_cost=True)
            else:
                full, quarter = self.net(left, right)
        loss, _ = stereo_loss(full.float(), quarter.float(), gt, valid, cfg.max_disp, cfg.loss_weights)
        if cfg.cost_loss_weight > 0:
            loss = loss + cfg.cost_loss_weight * cost_distribution_loss(cost, gt, valid, cfg.max_disp)
        self.optimizer.zero_grad(set_to_none=True)
        loss.backward()
        self.optimizer.step()
        self.scheduler.step()
        self.step += 1
        self.in_epoch += 1
        with torch.no_grad():
            mask = disparity_mask(gt, cfg.max_disp, valid)
            n_valid = mask.sum().clamp_min(1)
            batch_epe = ((full.detach().float() - gt).abs() * mask).sum() / n_valid
        loss_v, epe_v = all_mean([loss.item(), batch_epe.item()], self.dist, device)
        self.losses.append(loss_v)
        self.train_epe.append(epe_v)
        return loss_v, epe_v

    def _after_step(self) -> bool:
        """Validate and save where the schedule says; True once the last step is done."""
        cfg = self.cfg
        end_of_epoch = self.in_epoch == self.steps_per_epoch
        done = self.step >= self.total_steps
        if (cfg.val_every and self.step % cfg.val_every == 0) or (not cfg.val_every and end_of_epoch) or done:
            self.validate()
        every = cfg.checkpoint_every
        if (every and self.step % every == 0) or (not every and end_of_epoch) or done:
            self.paths["last"] = self.save("last.pt") or self.paths["last"]
        return done

    # ------------------------------------------------------------------ run

    def _loader(self, generator: torch.Generator) -> DataLoader:
        self.sampler.set_epoch(self.epoch, self.in_epoch)
        # A private generator: creating the loader's iterator must not draw from the global RNG.
        generator.manual_seed(self.cfg.seed + self.epoch)
        return DataLoader(
            self.train_set,
            batch_size=self.cfg.batch_size,
            sampler=self.sampler,
            num_workers=self.cfg.num_workers,
            drop_last=True,
            generator=generator,
            pin_memory=self.device.type == "cuda",
        )

    def run(self) -> Dict[str, Any]:
        """Train from ``step`` to ``total_steps``; returns the summary (summary.json on rank 0)."""
        from tqdm import tqdm

        started = time.perf_counter()
        self.bar = tqdm(
            total=self.total_steps,
            initial=self.step,
            disable=not (self.cfg.progress and self.dist.main),
            dynamic_ncols=True,
            desc="train",
            file=sys.stderr,
        )
        if self.val_set is not None and self.cfg.val_at_start and self.step == 0 and not self.history:
            self.validate()  # the untrained baseline, so the log shows what training bought
        elif self.val_set is not None and self.revalidate:
            self.validate()  # the resumed weights' score on the new validation set
        generator = torch.Generator()
        while self.step < self.total_steps:
            for batch in self._loader(generator):
                loss_v, epe_v = self.train_step(batch)
                self.bar.update(1)
                lr = self.scheduler.get_last_lr()[0]
                self.bar.set_postfix(loss=f"{loss_v:.3f}", epe=f"{epe_v:.3f}", lr=f"{lr:.2e}", epoch=self.epoch)
                if self._after_step():
                    break
            if self.in_epoch == self.steps_per_epoch:
                self.epoch, self.in_epoch = self.epoch + 1, 0
        self.bar.close()
        sync_buffers(self.model, self.dist)
        if self.val_set is None and self.cfg.export_best and self.out_dir:
            self._export("final_safetensors", "final.safetensors")  # nothing to rank by: the final weights
        return self.summary(time.perf_counter() - started)

    def summary(self, seconds: float) -> Dict[str, Any]:
        out = {
            "steps": self.step,
            "epoch": self.epoch,
            "steps_per_epoch": self.steps_per_epoch,
            "world_size": self.dist.world,
            "rank": self.dist.rank,
            "losses": self.losses,
            "train_epe": self.train_epe,
            "val": self.history,
            "best_val_epe": self.best_epe if self.best_step is not None else None,
            "best_step": self.best_step,
            "checkpoints": self.paths,
            "seconds": seconds,
            "params_sha256": state.state_sha256(self.model),
            "model_config": self.model_cfg.to_dict(),
        }
        if self.out_dir:
            with open(os.path.join(self.out_dir, "summary.json"), "w") as f:
                json.dump({k: v for k, v in out.items() if k not in ("losses", "train_epe")}, f, indent=2, default=str)
        return out


def train(cfg: TrainConfig) -> Dict[str, Any]:
    """Run training; returns a summary (per-step losses, validation history, checkpoint paths, ...)."""
    if not isinstance(cfg, TrainConfig):
        raise ValueError(f"cfg: expected a TrainConfig, got {type(cfg).__name__}")
    cfg.validate()
    if cfg.threads is not None:
        torch.set_num_threads(int(cfg.threads))
    dist = init_distributed(cfg.device)
    try:
        if cfg.bf16 and torch.device(cfg.device).type == "cpu" and dist.main:  # once, not once per rank
            from ghoststereo.cpu import warn_if_no_native_bf16

            warn_if_no_native_bf16("bf16")
        return Trainer(cfg, dist).run()
    finally:
        if dist.owned:
            torch_dist.destroy_process_group()

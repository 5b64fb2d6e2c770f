"""Validation as training does it, as a public API: the SceneFlow rule at the run's range, sharded over ranks."""

from __future__ import annotations

from typing import Any, Dict, Optional

import torch

from ghoststereo import metrics, scoring
from ghoststereo.train import distributed
from ghoststereo.train.config import TrainConfig, val_name

__all__ = ["val_protocol", "validate"]


def val_protocol(cfg: TrainConfig) -> metrics.Protocol:
    """The SceneFlow rule at the training range: 0 < gt < max_disp, all pixels, per-image mean."""
    return metrics.get_protocol(
        "sceneflow", max_disp=cfg.max_disp, metrics=("epe", "d1"), resolution="as loaded"
    ).with_(name=f"validation on {val_name(cfg)}")


@torch.no_grad()
def validate(
    model,
    val_set,
    protocol: metrics.Protocol,
    *,
    limit: Optional[int] = None,
    device="cpu",
    bf16: bool = False,
    dist: Optional[distributed.Dist] = None,
) -> Dict[str, Any]:
    """``protocol``'s metrics and the number of images scored over the first ``limit`` items of
    ``val_set`` (raw items, eval-transformed here); under ``dist``, each rank scores its shard and the
    totals are summed over ranks, so every rank returns the whole set's numbers."""
    from ghoststereo.data.transforms import eval_transform

    dist = dist or distributed.Dist()
    device = torch.device(device)
    transform = eval_transform()
    scorer = scoring.Scorer(protocol)
    n = len(val_set) if limit is None else min(limit, len(val_set))
    items = ((str(i), transform(val_set[i])) for i in range(dist.rank, n, dist.world))
    was_training = model.training
    model.eval()
    try:
        scoring.score_items(items, [(scoring.network_predict(model, device, bf16), [scorer])])
    finally:
        model.train(was_training)
    local = scorer.totals()
    keys = sorted(local)
    summed = dict(zip(keys, distributed.all_sum([local[k] for k in keys], dist, device)))
    total = metrics.summary_from_totals(protocol, summed)
    return {**{m: total[m] for m in protocol.metrics}, "images": total["images"]}

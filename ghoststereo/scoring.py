"""The one scoring loop: predictions against ground truth, accumulated under a ``metrics.Protocol``.

``evaluate``, training validation (``ghoststereo.train``), the demo and ``tools/release_weights.py``
all score through this module, so a number means the same thing wherever it is printed:

- ``Scorer``: one method's rows and summary under one protocol, optionally again over the pixels
  whose confidence is at least each of some thresholds;
- ``score_items``: the loop over ``(name, item)`` pairs, each scored by one or more methods;
- ``network_predict``: the padded forward pass of a network on a transformed (tensor) item;
- ``pair_scores``: one pair's scores in the ``*_px`` / ``*_percent`` keys of the demo's and the
  release tool's JSON, with the coverage of a method that leaves holes.

No torch import at module level: ``evaluate``'s command line must parse before torch loads.
"""

from __future__ import annotations

import math
from typing import Any, Callable, Dict, Iterable, List, Optional, Sequence, Tuple

import numpy as np

from ghoststereo import metrics

__all__ = ["Scorer", "score_items", "network_predict", "pair_scores", "score_key"]


class Scorer:
    """One method's scores under ``protocol``: per-image rows, the protocol's summary and, for each
    threshold in ``confidence``, the same summary over only the pixels at least that confident."""

    def __init__(self, protocol: metrics.Protocol, confidence: Sequence[float] = ()):
        self.protocol = protocol
        self.accumulator = metrics.MetricAccumulator(protocol)
        self.by_confidence = {float(c): metrics.MetricAccumulator(protocol) for c in confidence}

    def add(self, pred, gt, valid=None, noc=None, name: Optional[str] = None, conf=None) -> Dict[str, Any]:
        """Score one prediction and return its row; ``gt`` None (a split without ground truth) gives a
        row of NaN over 0 pixels that no summary counts."""
        if gt is None:
            return {"name": name, **{m: math.nan for m in self.protocol.metrics}, "pixels": 0}
        row = self.accumulator.update(pred, gt, valid=valid, noc=noc, name=name)
        if self.by_confidence:
            if conf is None:
                raise ValueError("conf: confidence thresholds were set, but the method gave no confidence")
            for c, acc in self.by_confidence.items():
                sure = np.asarray(conf) >= c
                acc.update(
                    pred, gt, valid=sure if valid is None else np.asarray(valid, bool) & sure, noc=noc, name=name
                )
        return row

    @property
    def rows(self) -> List[Dict[str, Any]]:
        return self.accumulator.rows

    def totals(self) -> Dict[str, float]:
        return self.accumulator.totals()

    def summary(self) -> Dict[str, Any]:
        return self.accumulator.summary()

    def confidence_summaries(self) -> List[Dict[str, Any]]:
        """Per threshold: ``min_confidence``, ``coverage`` (% of all scored pixels) and the summary."""
        scored = self.summary().get("pixels", 0)
        out = []
        for c, acc in self.by_confidence.items():
            summary = acc.summary()
            coverage = 100.0 * summary.get("pixels", 0) / scored if scored else math.nan
            out.append({"min_confidence": c, "coverage": coverage, **summary})
        return out


Predict = Callable[[Dict[str, Any]], Any]


def score_items(
    items: Iterable[Tuple[str, Dict[str, Any]]],
    methods: Sequence[Tuple[Predict, Sequence[Scorer]]],
    on_row: Optional[Callable[[str, Dict[str, Any], Any, Dict[str, Any]], None]] = None,
) -> None:
    """Score every item by every method: ``predict(item)`` gives a disparity or ``(disparity,
    confidence)``, which each of the method's scorers adds against ``item["disp"]`` (None: no ground
    truth), ``item.get("valid")`` and ``item.get("noc")``; ``on_row(name, item, pred, row)`` then sees
    the first scorer's row. Each item is produced once however many methods score it."""
    for name, item in items:
        for predict, scorers in methods:
            out = predict(item)
            pred, conf = out if isinstance(out, tuple) else (out, None)
            rows = [s.add(pred, item.get("disp"), item.get("valid"), item.get("noc"), name, conf) for s in scorers]
            if on_row is not None:
                on_row(name, item, pred, rows[0])


def network_predict(model, device="cpu", bf16: bool = False) -> Predict:
    """``predict(item)`` for a transformed item (ImageNet-normalised (3, H, W) tensors): padded to a
    multiple of 32, the network's full-resolution disparity (train mode's first output), unpadded,
    float32 on the CPU."""
    import torch

    from ghoststereo.data.transforms import pad_to_multiple, unpad

    device = torch.device(device)

    def predict(item):
        left, pads = pad_to_multiple(item["left"][None].to(device), 32)
        right, _ = pad_to_multiple(item["right"][None].to(device), 32)
        with torch.autocast(device_type=device.type, dtype=torch.bfloat16, enabled=bf16):
            pred = model(left, right)
        if isinstance(pred, (tuple, list)):
            pred = pred[0]
        return unpad(pred.float(), pads)[0].cpu()

    return predict


def score_key(metric: str, estimated: bool = False) -> str:
    """The JSON key of a protocol metric in ``pair_scores``: ``epe_px``, ``bad2.0_percent``, ..."""
    return metric + ("_estimated" if estimated else "") + ("_px" if metric == "epe" else "_percent")


def pair_scores(
    pred, gt, valid, names: Sequence[str] = ("epe", "bad2.0"), estimated: Sequence[str] = ("epe", "bad2.0")
) -> Dict[str, float]:
    """One pair scored over the ``valid`` pixels, non-finite predictions counted as errors; then
    ``estimated`` again over the valid pixels the method estimated (NaN if none) and their share,
    ``coverage_percent``. Keys: ``score_key``."""
    pred = np.asarray(pred)
    valid = np.asarray(valid, bool)
    est = valid & np.isfinite(pred)
    protocol = metrics.Protocol("pair", max_disp=None, resolution="as given", metrics=tuple(names))
    row = metrics.evaluate_image(pred, gt, protocol, valid=valid)
    out = {score_key(m): float(row[m]) for m in names}
    out["coverage_percent"] = float(100.0 * est.sum() / max(int(valid.sum()), 1))
    if estimated:
        sure = metrics.evaluate_image(pred, gt, protocol.with_(metrics=tuple(estimated)), valid=est)
        out.update({score_key(m, estimated=True): float(sure[m]) for m in estimated})
    return out

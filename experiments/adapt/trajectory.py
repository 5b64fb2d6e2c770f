"""One adaptation run with snapshots: what ``adapt`` would return for every N in ``checkpoints``.

A run of N steps follows the first N steps of a longer run exactly (same seed, same crops, the held-out
evaluations change nothing), so one run of max(N) steps gives every shorter run's result: at each N the
held-out loss is measured (as a run ending there does) and the selection rule (lowest held-out loss among
its evaluations, the start included; early stop after ``patience`` evaluations without improvement) is
applied to the evaluations such a run would have made. ``raw`` is the network at step N without selection.
Ground truth is used only here, by the evaluator, never by ``adapt``.
"""

from __future__ import annotations

import copy
import math
import time

from ghoststereo.adapt import AdaptConfig, adapt_with_report


def run(model, left, right, cfg: AdaptConfig, checkpoints, predict_fn, score_fn=None, raw=False):
    """-> (report, {N: {"selected_step", "seconds", "pred", "raw_pred"?}})."""
    checkpoints = sorted(set(int(n) for n in checkpoints))
    cfg = (
        copy.replace(cfg, steps=max(checkpoints))
        if hasattr(copy, "replace")
        else AdaptConfig(**{**cfg.to_dict(), "steps": max(checkpoints), "crop": tuple(cfg.crop)})
    )
    evals = {}  # step -> (held_out, state)
    results = {}
    t0 = time.perf_counter()
    start = {k: v.detach().clone() for k, v in model.state_dict().items()}

    def selection(n, val_n):
        # the evaluations a run of n steps makes: 0, every eval_every, and n itself
        steps = [0] + [s for s in sorted(evals) if s > 0 and (s % cfg.eval_every == 0) and s < n] + [n]
        vals = {s: (evals[s][0] if s != n else val_n) for s in steps}
        best, best_v, since = 0, vals[0], 0
        for s in steps[1:]:
            if vals[s] < best_v:
                best, best_v, since = s, vals[s], 0
            else:
                since += 1
            if cfg.patience and since >= cfg.patience:
                return best, s
        return best, n

    def callback(step, net, val, measure):
        if step == 0:
            evals[0] = (val if val is not None else math.inf, None)
            return
        if val is not None or step in checkpoints:
            v = val if val is not None else measure()
            evals[step] = (v, {k: t.detach().clone() for k, t in net.state_dict().items()})
        if step in checkpoints:
            elapsed = time.perf_counter() - t0
            sel, stop = selection(step, evals[step][0])
            chosen = copy.deepcopy(net)
            chosen.load_state_dict(start if sel == 0 else evals[sel][1])
            chosen.eval()
            entry = {"selected_step": sel, "stopped_at": stop, "seconds_adapt": elapsed}
            t1 = time.perf_counter()
            entry["pred"] = predict_fn(chosen)
            entry["seconds_predict"] = time.perf_counter() - t1
            if raw:
                cur = copy.deepcopy(net)
                cur.eval()
                entry["raw_pred"] = predict_fn(cur)
            results[step] = entry

    # the full run must not stop early, so every N gets its own selection above
    full_cfg = AdaptConfig(
        **{
            **cfg.to_dict(),
            "patience": 0,
            "crop": tuple(cfg.crop),
            "trainable": cfg.trainable if cfg.trainable == "all" else tuple(cfg.trainable),
        }
    )
    _, report = adapt_with_report(model, [(left, right)], full_cfg, callback=callback)
    return report, results

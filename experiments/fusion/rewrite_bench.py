"""The bottleneck rewrites of optimize_for_inference on and off, interleaved in one process.

    python experiments/fusion/rewrite_bench.py --size 384x1248 --threads 1 --out experiments/fusion/rewrite_384x1248_t1.json

Variants: "base" (shortcut_in_place=False, fold_se=False: the copy before this change),
"inplace", "fold_se", "both" (the default). Random weights with randomised BN statistics.
Reports medians, minima and the median of each round's ratio to the base run beside it.
"""

from __future__ import annotations

import argparse
import json
import statistics
import time

import torch

from ghoststereo import allocator, cpu
from ghoststereo.models import GhostStereo, GhostStereoConfig
from ghoststereo.models.inference import optimize_for_inference

VARIANTS = {
    "base": dict(shortcut_in_place=False, fold_se=False),
    "inplace": dict(fold_se=False),
    "fold_se": dict(shortcut_in_place=False),
    "both": dict(),
}


def main(argv=None):
    ap = argparse.ArgumentParser()
    ap.add_argument("--size", default="384x1248")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--repeat", type=int, default=7)
    ap.add_argument("--out", default=None)
    a = ap.parse_args(argv)
    h, w = (int(v) for v in a.size.split("x"))
    allocator.reuse_freed_memory()  # as the CLI and the benchmark suites run
    torch.set_num_threads(a.threads)
    torch.manual_seed(0)
    model = GhostStereo(GhostStereoConfig()).eval()
    fns = {k: optimize_for_inference(model, **kw) for k, kw in VARIANTS.items()}
    g = torch.Generator().manual_seed(0)
    left, right = torch.randn(1, 3, h, w, generator=g), torch.randn(1, 3, h, w, generator=g)
    times = {k: [] for k in fns}
    with torch.inference_mode():
        outs = {k: f(left, right) for k, f in fns.items()}
        for _ in range(a.repeat):
            for k, f in fns.items():
                t = time.perf_counter()
                f(left, right)
                times[k].append(time.perf_counter() - t)
    med = {k: statistics.median(v) for k, v in times.items()}
    paired = {k: statistics.median(t / b for t, b in zip(v, times["base"])) for k, v in times.items()}
    res = dict(
        cpu=cpu.cpu_name(),
        torch=torch.__version__,
        size=[h, w],
        threads=a.threads,
        repeat=a.repeat,
        contended=True,
        times_s=times,
        median_s=med,
        min_s={k: min(v) for k, v in times.items()},
        paired_ratio_to_base=paired,
        max_abs_diff_to_base={k: float((o - outs["base"]).abs().max()) for k, o in outs.items()},
    )
    for k in fns:
        print(
            f"{k:8s} median {med[k] * 1e3:8.0f} ms  min {min(times[k]) * 1e3:8.0f} ms  paired ratio {paired[k]:.3f}  "
            f"max|d| {res['max_abs_diff_to_base'][k]:.2e}"
        )
    if a.out:
        with open(a.out, "w") as f:
            json.dump(res, f, indent=1)


if __name__ == "__main__":
    main()

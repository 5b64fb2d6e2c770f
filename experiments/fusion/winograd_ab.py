"""Whole passes of the inference copy with and without ops.winograd_conv2d, interleaved.

    python experiments/fusion/winograd_ab.py THREADS ROUNDS [SIZE]

Random weights with random batch-norm statistics (tests/helpers.randomize_bn), batch 1, SIZE
(384x1248); a textured left view and its right view shifted 20 px. Prints the disparity's
difference between the copies, then min / median of each and two ratios: min over min, and the
median over rounds of each round's time without over its time with.
"""

import os
import statistics
import sys
import time

import torch

sys.path.insert(0, os.path.join(os.path.dirname(__file__), "..", "..", "tests"))
from ghoststereo import allocator, cpu  # noqa: E402
from ghoststereo.models import GhostStereo, GhostStereoConfig  # noqa: E402
from ghoststereo.models.inference import optimize_for_inference  # noqa: E402

from helpers import randomize_bn  # noqa: E402


def main(argv):
    threads, rounds = int(argv[1]), int(argv[2])
    h, w = (int(v) for v in (argv[3] if len(argv) > 3 else "384x1248").split("x"))
    allocator.reuse_freed_memory()
    torch.set_num_threads(threads)
    torch.manual_seed(0)
    base = randomize_bn(GhostStereo(GhostStereoConfig())).eval()
    without, with_ = optimize_for_inference(base, winograd=False), optimize_for_inference(base)
    g = torch.Generator().manual_seed(1)
    left = torch.rand(1, 3, h, w, generator=g)
    right = torch.roll(left, -20, 3)
    ta, tb = [], []
    with torch.inference_mode():
        d = (without(left, right) - with_(left, right)).abs()
        print(f"|diff| px: max {d.max():.4g}, mean {d.mean():.3g}, over 0.01 px at {(d > 0.01).float().mean():.3%}")
        for _ in range(rounds):
            t0 = time.perf_counter()
            without(left, right)
            ta.append(time.perf_counter() - t0)
            t0 = time.perf_counter()
            with_(left, right)
            tb.append(time.perf_counter() - t0)
    paired = statistics.median(a / b for a, b in zip(ta, tb))
    print(
        f"{cpu.cpu_name()} {h}x{w} threads={threads}: without min {min(ta):.3f} s median {statistics.median(ta):.3f}; "
        f"with min {min(tb):.3f} median {statistics.median(tb):.3f}; min/min {min(ta) / min(tb):.3f}, paired {paired:.3f}"
    )


if __name__ == "__main__":
    main(sys.argv)

"""torch.compile of the optimize_for_inference copy against the eager copy, interleaved in one process.

    python experiments/fusion/compile_bench.py --size 384x1248 --threads 2 --out experiments/fusion/compile_384x1248_t2.json

Inductor bakes the thread count into its kernels, so one process measures one thread count.
Variants: eager (the copy as predict runs it), inductor default, inductor + freezing,
freezing + max-autotune, freezing + cpp_wrapper. Each compiled copy is its own deepcopy.
Compile time is the first call; steady state is the median of ``--repeat`` round-robin rounds.
"""

from __future__ import annotations

import argparse
import copy
import json
import statistics
import time

import torch

from ghoststereo import allocator, cpu
from ghoststereo.models import GhostStereo, GhostStereoConfig
from ghoststereo.models.inference import optimize_for_inference

VARIANTS = {
    "inductor": dict(),
    "inductor_freezing": dict(options={"freezing": True}),
    "freezing_max_autotune": dict(options={"freezing": True, "max_autotune": True}),
    "freezing_cpp_wrapper": dict(options={"freezing": True, "cpp_wrapper": True}),
}


def main(argv=None):
    ap = argparse.ArgumentParser()
    ap.add_argument("--size", default="384x1248")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--repeat", type=int, default=5)
    ap.add_argument("--variants", default=",".join(VARIANTS))
    ap.add_argument("--out", default=None)
    a = ap.parse_args(argv)
    h, w = (int(v) for v in a.size.split("x"))
    allocator.reuse_freed_memory()  # as the CLI and the benchmark suites run
    torch.set_num_threads(a.threads)
    torch.manual_seed(0)
    fast = optimize_for_inference(GhostStereo(GhostStereoConfig()).eval())
    g = torch.Generator().manual_seed(0)
    left, right = torch.randn(1, 3, h, w, generator=g), torch.randn(1, 3, h, w, generator=g)
    fns = {"eager": fast}
    compile_s = {}
    outs = {}
    with torch.inference_mode():
        outs["eager"] = fast(left, right)
        for name in a.variants.split(","):
            m = torch.compile(copy.deepcopy(fast), **VARIANTS[name])
            t = time.perf_counter()
            outs[name] = m(left, right)
            compile_s[name] = time.perf_counter() - t
            fns[name] = m
            print(f"compiled {name} in {compile_s[name]:.1f} s", flush=True)
        times = {k: [] for k in fns}
        for _ in range(a.repeat):
            for k, f in fns.items():
                t = time.perf_counter()
                f(left, right)
                times[k].append(time.perf_counter() - t)
    med = {k: statistics.median(v) for k, v in times.items()}
    # each round's ratio to the eager run beside it: robust to the load drifting between rounds
    paired = {k: statistics.median(t / e for t, e in zip(v, times["eager"])) for k, v in times.items()}
    res = dict(
        cpu=cpu.cpu_name(),
        torch=torch.__version__,
        size=[h, w],
        threads=a.threads,
        repeat=a.repeat,
        contended=True,
        compile_s=compile_s,
        times_s=times,
        median_s=med,
        ratio_to_eager={k: med[k] / med["eager"] for k in med},
        paired_ratio_to_eager=paired,
        min_s={k: min(v) for k, v in times.items()},
        max_abs_diff={k: float((outs[k] - outs["eager"]).abs().max()) for k in outs},
    )
    for k in med:
        print(
            f"{k:24s} median {med[k] * 1e3:8.0f} ms  x{res['ratio_to_eager'][k]:.3f} of eager (paired "
            f"{paired[k]:.3f})  "
            f"max|d| {res['max_abs_diff'][k]:.2e}  compile {compile_s.get(k, 0):.0f} s"
        )
    if a.out:
        with open(a.out, "w") as f:
            json.dump(res, f, indent=1)


if __name__ == "__main__":
    main()

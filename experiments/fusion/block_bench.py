"""One Ghost bottleneck of the network at its real size, the rewrites on and off, interleaved.

    python experiments/fusion/block_bench.py --threads 1 --out experiments/fusion/block_t1.json

Blocks at 384 x 1248: encoder blocks[4] (40 -> 120 -> 40, SE, identity shortcut, batch 2 at
1/8), blocks[3] (24 -> 72 -> 40, stride 2, SE, conv shortcut, batch 2 at 1/4), and Ghost-CVA's
down1 (8 -> 16 -> 16, stride 2, SE3D, conv shortcut, the 1/4 volume) and agg1 (32 -> 32 -> 16,
SE3D, conv shortcut, 1/8 volume). Min and median of ``--repeat`` rounds per variant.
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
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--repeat", type=int, default=15)
    ap.add_argument("--out", default=None)
    a = ap.parse_args(argv)
    allocator.reuse_freed_memory()
    torch.set_num_threads(a.threads)
    torch.manual_seed(0)
    model = GhostStereo(GhostStereoConfig()).eval()
    copies = {k: optimize_for_inference(model, **kw) for k, kw in VARIANTS.items()}
    cl, cl3 = torch.channels_last, torch.channels_last_3d
    cases = {
        "encoder.blocks[4]": (
            lambda m: m.encoder.blocks[4][0],
            torch.randn(2, 40, 48, 156).contiguous(memory_format=cl),
        ),
        "encoder.blocks[3]": (
            lambda m: m.encoder.blocks[3][0],
            torch.randn(2, 24, 96, 312).contiguous(memory_format=cl),
        ),
        "cva.down1": (lambda m: m.cva.down1, torch.randn(1, 8, 48, 96, 312).contiguous(memory_format=cl3)),
        "cva.agg1": (lambda m: m.cva.agg1, torch.randn(1, 32, 24, 48, 156).contiguous(memory_format=cl3)),
    }
    res = dict(
        cpu=cpu.cpu_name(), torch=torch.__version__, threads=a.threads, repeat=a.repeat, contended=True, blocks={}
    )
    with torch.inference_mode():
        for name, (get, x) in cases.items():
            fns = {k: get(m) for k, m in copies.items()}
            for f in fns.values():
                f(x)
            times = {k: [] for k in fns}
            for _ in range(a.repeat):
                for k, f in fns.items():
                    t = time.perf_counter()
                    f(x)
                    times[k].append(time.perf_counter() - t)
            row = {k: dict(min_ms=min(v) * 1e3, median_ms=statistics.median(v) * 1e3) for k, v in times.items()}
            res["blocks"][name] = row
            print(
                name,
                "  ".join(f"{k} {r['min_ms']:.2f}/{r['median_ms']:.2f}" for k, r in row.items()),
                "(min/median ms)",
            )
    if a.out:
        with open(a.out, "w") as f:
            json.dump(res, f, indent=1)


if __name__ == "__main__":
    main()

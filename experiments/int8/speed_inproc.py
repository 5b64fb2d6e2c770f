"""int8 copy vs float32 in one process, interleaved call by call: PyTorch's quantisation route
against ops.quantize_u8, and the default kinds with and without phase2d (random weights).

    python experiments/int8/speed_inproc.py THREADS 384x1248,544x960 ROUNDS OUT.json

Variants: ``f32`` (the optimize_for_inference copy), ``int8_old_quant`` (kinds dense3d,dense2d,
Int8Conv quantising with reference.quantize_u8 = quantize_per_tensor(...).int_repr(), the route
before ops.quantize_u8), ``int8`` (the same kinds with ops.quantize_u8) and ``int8_phase2d`` (+ the
phase convs). Each round calls every variant once, the order rotated by one per round; min and
median per variant, and the median over float32's median.
"""

import json
import statistics
import sys
import time

import torch

from ghoststereo import allocator, cpu, ops, reference
from ghoststereo.models import GhostStereo, GhostStereoConfig, quantize
from ghoststereo.models.inference import optimize_for_inference
from ghoststereo.models.quantize import calibration_pairs, quantize_int8


def main(threads: int, sizes: str, rounds: int, out: str) -> None:
    allocator.reuse_freed_memory()
    torch.set_num_threads(threads)
    torch.manual_seed(0)
    fused = ops.quantize_u8
    fast = optimize_for_inference(GhostStereo(GhostStereoConfig()).eval())
    cal = calibration_pairs(2, size=(128, 256))
    q_default = quantize_int8(fast, cal, kinds=("dense3d", "dense2d"))
    q_phase = quantize_int8(fast, cal, kinds=("dense3d", "dense2d", "phase2d"))
    variants = {
        "f32": (fast, fused),
        "int8_old_quant": (q_default, reference.quantize_u8),
        "int8": (q_default, fused),
        "int8_phase2d": (q_phase, fused),
    }
    res = dict(cpu=cpu.cpu_name(), torch=torch.__version__, threads=threads, rounds=rounds)
    for size in sizes.split(","):
        h, w = (int(v) for v in size.split("x"))
        g = torch.Generator().manual_seed(0)
        left, right = torch.randn(1, 3, h, w, generator=g), torch.randn(1, 3, h, w, generator=g)
        ts = {k: [] for k in variants}
        with torch.inference_mode():
            for model, quant in variants.values():  # warm-up: oneDNN primitives, the allocator's heap
                quantize.ops.quantize_u8 = quant
                model(left, right)
                model(left, right)
            keys = list(variants)
            for rep in range(rounds):
                for k in keys[rep % len(keys) :] + keys[: rep % len(keys)]:
                    model, quant = variants[k]
                    quantize.ops.quantize_u8 = quant
                    t0 = time.perf_counter()
                    model(left, right)
                    ts[k].append(time.perf_counter() - t0)
        quantize.ops.quantize_u8 = fused
        base = statistics.median(ts["f32"])
        res[size] = {
            k: dict(min_ms=min(v) * 1e3, med_ms=statistics.median(v) * 1e3, x_f32=statistics.median(v) / base)
            for k, v in ts.items()
        }
        for k, v in res[size].items():
            print(f"{size} {threads} {k:16s} min {v['min_ms']:7.1f} med {v['med_ms']:7.1f}  x f32 {v['x_f32']:.3f}")
    with open(out, "w") as f:
        json.dump(res, f, indent=1)


if __name__ == "__main__":
    main(int(sys.argv[1]), sys.argv[2], int(sys.argv[3]), sys.argv[4])

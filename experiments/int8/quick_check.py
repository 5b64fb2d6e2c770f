"""Quick check: int8 copy vs float32 copy on one synthetic pair (disparity difference) and timing."""

import statistics
import sys
import time

import torch

from ghoststereo.models import load_pretrained, optimize_for_inference
from ghoststereo.models.quantize import calibration_pairs, count_int8, quantize_int8

kinds = tuple(sys.argv[1].split(",")) if len(sys.argv) > 1 else ("dense3d",)
torch.set_num_threads(2)
base = load_pretrained().eval()
fp = optimize_for_inference(base)
t0 = time.perf_counter()
cal = calibration_pairs(4)
t1 = time.perf_counter()
q = quantize_int8(fp, cal, kinds=kinds)
t2 = time.perf_counter()
print("kinds", kinds, "int8 convs", count_int8(q), f"calib data {t1 - t0:.1f}s quantize {t2 - t1:.1f}s")
test = calibration_pairs(2, seed=777)
with torch.no_grad():
    for left, right in test:
        a, b = fp(left, right), q(left, right)
        d = (a - b).abs()
        print(f"max |d| {d.max():.3f} mean {d.mean():.4f} >1px {(d > 1).float().mean() * 100:.2f}%")
    left, right = torch.randn(1, 3, 384, 1248), torch.randn(1, 3, 384, 1248)
    tf, tq = [], []
    for _ in range(3):
        for m, acc in ((fp, tf), (q, tq)):
            a = time.perf_counter()
            m(left, right)
            acc.append(time.perf_counter() - a)
    print(
        f"384x1248 2 threads: float {statistics.median(tf):.3f}s int8 {statistics.median(tq):.3f}s ratio {statistics.median(tf) / statistics.median(tq):.2f}"
    )

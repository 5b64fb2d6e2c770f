"""ops.ghost_cheap_cat against oneDNN's depthwise conv + torch.cat at Ghost modules of the 384 x 1248 pass,
interleaved call by call in one process (15 calls each; min and median, ms).

    python experiments/fusion/ghost_cat_one.py THREADS
"""

import json
import statistics
import sys

import torch

from ghoststereo import allocator, ops

sys.path.insert(0, __file__.rsplit("/", 1)[0])
from interleave import interleaved_times  # noqa: E402

# name -> (input shape, ghost channels C2, kernel)
CASES = {
    "blocks0": ((2, 8, 192, 624), 8, (3, 3)),
    "blocks2": ((2, 36, 96, 312), 36, (3, 3)),
    "blocks6.4": ((2, 336, 24, 78), 336, (3, 3)),
    "agg1-3d": ((1, 16, 24, 48, 156), 16, (3, 3, 3)),
}


def measure(shape, c2, kernel, gen, calls=15):
    fmt = torch.channels_last_3d if len(shape) == 5 else torch.channels_last
    x = torch.randn(shape, generator=gen).contiguous(memory_format=fmt)
    w = torch.randn(c2, 1, *kernel, generator=gen).contiguous(memory_format=fmt)
    b = torch.randn(c2, generator=gen)
    pad, ones = [k // 2 for k in kernel], [1] * len(kernel)
    conv = torch.ops.mkldnn._convolution_pointwise

    def fused():
        return ops.ghost_cheap_cat(x, w, b, "relu")

    def onednn_cat():
        return torch.cat([x, conv(x[:, :c2], w, b, pad, ones, ones, c2, "relu", [], "")], 1)

    times = interleaved_times({"fused": fused, "onednn_cat": onednn_cat}, calls)
    out = {}
    for name, ts in times.items():
        out[f"{name}_min"] = round(min(ts) * 1e3, 3)
        out[f"{name}_med"] = round(statistics.median(ts) * 1e3, 3)
    return out


def main(argv):
    allocator.reuse_freed_memory()
    torch.set_num_threads(int(argv[1]))
    gen = torch.Generator().manual_seed(0)
    with torch.inference_mode():
        print(json.dumps({name: measure(*case, gen) for name, case in CASES.items()}))


if __name__ == "__main__":
    main(sys.argv)

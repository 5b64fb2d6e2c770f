"""ops.depthwise_conv at depthwise convs of the 384 x 1248 pass (min of 21 calls, ms), to compare two
builds: run it with each build's tree on PYTHONPATH in alternating processes (docs/SPEED.md, fifth round).

    python experiments/fusion/depthwise_one.py THREADS
"""

import json
import sys
import time

import torch

from ghoststereo import allocator, ops

# name -> (input shape, kernel, stride, activation)
CASES = {
    "down1.cheap1 3D 8ch": ((1, 8, 48, 96, 312), (3, 3, 3), 1, "relu"),
    "agg1.cheap1 3D 16ch": ((1, 16, 24, 48, 156), (3, 3, 3), 1, "relu"),
    "blocks2.cheap1 2D 36ch": ((2, 36, 96, 312), (3, 3), 1, "relu"),
    "blocks6.4.cheap1 2D 336ch": ((2, 336, 24, 78), (3, 3), 1, "relu"),
    "blocks1.dw_a 2D 24ch s2": ((2, 24, 192, 624), (3, 3), 2, "none"),
}


def main(argv):
    allocator.reuse_freed_memory()
    torch.set_num_threads(int(argv[1]))
    gen = torch.Generator().manual_seed(0)
    res = {}
    with torch.inference_mode():
        for name, (shape, kernel, stride, act) in CASES.items():
            fmt = torch.channels_last_3d if len(shape) == 5 else torch.channels_last
            x = torch.randn(shape, generator=gen).contiguous(memory_format=fmt)
            w = torch.randn(shape[1], 1, *kernel, generator=gen)
            b = torch.randn(shape[1], generator=gen)
            strides, pads = [stride] * len(kernel), [k // 2 for k in kernel]
            ts = []
            for _ in range(21):
                t = time.perf_counter()
                ops.depthwise_conv(x, w, b, strides, pads, act)
                ts.append(time.perf_counter() - t)
            res[name] = round(min(ts) * 1e3, 3)
    print(json.dumps(res))


if __name__ == "__main__":
    main(sys.argv)

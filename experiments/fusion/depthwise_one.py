"""ops.depthwise_conv at depthwise convs of the 384 x 1248 pass (min of 21 calls, ms), and oneDNN's conv
with the same post-op interleaved call by call (key "onednn"). To compare two builds, run it with each
build's tree on PYTHONPATH in alternating processes (docs/SPEED.md, fifth round).

    python experiments/fusion/depthwise_one.py THREADS
"""

import json
import sys

import torch

from ghoststereo import allocator, ops

sys.path.insert(0, __file__.rsplit("/", 1)[0])
from interleave import interleaved_times  # noqa: E402

# name -> (input shape, kernel, stride, activation)
CASES = {
    "down1.cheap1 3D 8ch": ((1, 8, 48, 96, 312), (3, 3, 3), 1, "relu"),
    "agg1.cheap1 3D 16ch": ((1, 16, 24, 48, 156), (3, 3, 3), 1, "relu"),
    "blocks2.cheap1 2D 36ch": ((2, 36, 96, 312), (3, 3), 1, "relu"),
    "blocks6.4.cheap1 2D 336ch": ((2, 336, 24, 78), (3, 3), 1, "relu"),
    "blocks1.dw_a 2D 24ch s2": ((2, 24, 192, 624), (3, 3), 2, "none"),
}


def measure(shape, kernel, stride, act, gen, calls=21):
    fmt = torch.channels_last_3d if len(shape) == 5 else torch.channels_last
    x = torch.randn(shape, generator=gen).contiguous(memory_format=fmt)
    w = torch.randn(shape[1], 1, *kernel, generator=gen)
    b = torch.randn(shape[1], generator=gen)
    strides, pads = [stride] * len(kernel), [k // 2 for k in kernel]
    wcl, ones = w.contiguous(memory_format=fmt), [1] * len(kernel)
    conv = torch.ops.mkldnn._convolution_pointwise

    def ours():
        return ops.depthwise_conv(x, w, b, strides, pads, act)

    def onednn():
        return conv(x, wcl, b, pads, strides, ones, shape[1], act, [], "")

    ts = interleaved_times({"ours": ours, "onednn": onednn}, calls)
    return {k: round(min(v) * 1e3, 3) for k, v in ts.items()}


def main(argv):
    allocator.reuse_freed_memory()
    torch.set_num_threads(int(argv[1]))
    gen = torch.Generator().manual_seed(0)
    with torch.inference_mode():
        print(json.dumps({name: measure(*case, gen) for name, case in CASES.items()}))


if __name__ == "__main__":
    main(sys.argv)

"""Each Ghost bottleneck of the 384 x 1248 pass with and without ghost_cheap_cat, on the input it gets
in the pass, the two copies interleaved call by call.

    python experiments/fusion/ghost_cat_blocks.py THREADS CALLS

Two optimize_for_inference copies of one random-weight model with random batch-norm statistics
(``ghost_cheap_cat=False`` and the default). One pass records every bottleneck's input; then each
bottleneck runs CALLS times per copy. Prints one JSON line: the min per block and copy (ms) and their
sums. Blocks that do not call the op (Ghost-CVA's, the strided ones' ghost1) show the noise floor.
"""

import json
import sys
import time

import torch

from ghoststereo import allocator, cpu
from ghoststereo.models import GhostStereo, GhostStereoConfig
from ghoststereo.models.inference import InferenceGhostBottleneck, optimize_for_inference

sys.path.insert(0, __file__.rsplit("/", 1)[0])
from ghost_cat_ab import randomize_bn  # noqa: E402


def main(argv):
    threads, calls = int(argv[1]), int(argv[2])
    allocator.reuse_freed_memory()
    torch.set_num_threads(threads)
    torch.manual_seed(0)
    model = randomize_bn(GhostStereo(GhostStereoConfig()).eval())
    copies = {"off": optimize_for_inference(model, ghost_cheap_cat=False), "on": optimize_for_inference(model)}
    blocks = {
        k: {n: b for n, b in net.named_modules() if isinstance(b, InferenceGhostBottleneck)}
        for k, net in copies.items()
    }
    inputs = {}
    hooks = [
        b.register_forward_pre_hook(lambda m, i, n=n: inputs.setdefault(n, i[0])) for n, b in blocks["off"].items()
    ]
    g = torch.Generator().manual_seed(0)
    left, right = torch.randn(1, 3, 384, 1248, generator=g), torch.randn(1, 3, 384, 1248, generator=g)
    out = {}
    with torch.inference_mode():
        copies["off"](left, right)
        for h in hooks:
            h.remove()
        for n, x in inputs.items():
            times = {k: [] for k in copies}
            for k in copies:
                blocks[k][n](x)
            for c in range(calls):
                for k in ("off", "on") if c % 2 else ("on", "off"):
                    t = time.perf_counter()
                    blocks[k][n](x)
                    times[k].append(time.perf_counter() - t)
            out[n] = {k: round(min(v) * 1e3, 3) for k, v in times.items()}
    sums = {
        part: {k: round(sum(v[k] for n, v in out.items() if n.startswith(part)), 2) for k in copies}
        for part in ("encoder", "cva")
    }
    print(json.dumps({"cpu": cpu.cpu_name(), "threads": threads, "calls": calls, "sums": sums, "blocks": out}))


if __name__ == "__main__":
    main(sys.argv)

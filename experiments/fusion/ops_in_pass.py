"""Self CPU time of the gwc volume and of the head's upsampling tail inside whole passes.

    python experiments/fusion/ops_in_pass.py THREADS ROUNDS

384 x 1248, random weights, the default optimize_for_inference copy and (where the option exists)
the copy with softmax_upsample=False, alternating; torch.profiler self times, min over ROUNDS.
"head_tail" is softmax_context_upsample, or the copy of the NHWC logits + torch's softmax +
context_upsample. To compare two builds (the gwc kernel), run this with each build's tree on
PYTHONPATH in alternating processes (docs/SPEED.md, fourth round). Prints one JSON line.
"""

import inspect
import json
import sys

import torch
from torch.profiler import ProfilerActivity, profile

from ghoststereo import allocator
from ghoststereo.models import GhostStereo, GhostStereoConfig
from ghoststereo.models.inference import optimize_for_inference

HEAD = {"ghoststereo::softmax_context_upsample", "ghoststereo::context_upsample", "aten::_softmax"}


def op_times(prof) -> dict:
    gwc = head = copy = 0.0
    for e in prof.key_averages(group_by_input_shape=True):
        if e.key == "ghoststereo::gwc_volume":
            gwc += e.self_cpu_time_total
        elif e.key in HEAD:
            head += e.self_cpu_time_total
        elif e.key == "aten::copy_" and str(e.input_shapes).startswith("[[1, 9, 384, 1248]"):
            copy += e.self_cpu_time_total
    return {"gwc": gwc / 1e3, "head_tail": (head + copy) / 1e3, "copy_9ch": copy / 1e3}


def main() -> None:
    threads, rounds = int(sys.argv[1]), int(sys.argv[2])
    allocator.reuse_freed_memory()
    torch.set_num_threads(threads)
    torch.manual_seed(0)
    model = GhostStereo(GhostStereoConfig()).eval()
    variants = {"default": optimize_for_inference(model)}
    if "softmax_upsample" in inspect.signature(optimize_for_inference).parameters:
        variants["softmax_upsample_off"] = optimize_for_inference(model, softmax_upsample=False)
    g = torch.Generator().manual_seed(0)
    left, right = torch.randn(1, 3, 384, 1248, generator=g), torch.randn(1, 3, 384, 1248, generator=g)
    res = {k: [] for k in variants}
    with torch.inference_mode():
        for m in variants.values():
            m(left, right)
        for _ in range(rounds):
            for k, m in variants.items():
                with profile(activities=[ProfilerActivity.CPU], record_shapes=True) as prof:
                    m(left, right)
                res[k].append(op_times(prof))
    print(json.dumps({k: {n: round(min(r[n] for r in v), 2) for n in v[0]} for k, v in res.items()}))


if __name__ == "__main__":
    main()

"""The encoder (where the 2D Ghost modules are) and the whole pass with and without ghost_cheap_cat,
interleaved in one process.

    python experiments/fusion/ghost_cat_ab.py THREADS ROUNDS [SIZE]

Two optimize_for_inference copies of one random-weight model (random batch-norm statistics), ``ghost_cheap_cat=False`` (oneDNN's
depthwise conv + torch.cat, as before) and the default; they alternate which runs first in each
round. Forward hooks time the encoder (its calls in a pass summed); the pass is timed around the call;
then the encoder alone runs 2 x ROUNDS times on the input it got, the copies interleaved call by call.
Prints one JSON line: mins, medians and the median over rounds of the paired ratio off / on.
"""

import json
import statistics
import sys
import time
from pathlib import Path

import torch

from ghoststereo import allocator, cpu
from ghoststereo.models import GhostStereo, GhostStereoConfig
from ghoststereo.models.inference import optimize_for_inference

# random batch-norm statistics, so the folded convs have nonzero biases (a fresh model's are all zero,
# which would hide a difference in where a kernel adds its bias): the tests' helper
sys.path.insert(0, str(Path(__file__).resolve().parents[2] / "tests"))
from helpers import randomize_bn  # noqa: E402


def main(argv):
    threads, rounds = int(argv[1]), int(argv[2])
    h, w = (int(v) for v in (argv[3] if len(argv) > 3 else "384x1248").split("x"))
    allocator.reuse_freed_memory()
    torch.set_num_threads(threads)
    torch.manual_seed(0)
    model = randomize_bn(GhostStereo(GhostStereoConfig()).eval())
    copies = {"off": optimize_for_inference(model, ghost_cheap_cat=False), "on": optimize_for_inference(model)}
    enc = {k: [] for k in copies}  # per pass: the encoder's calls (one per view, or one for both) summed
    whole = {k: [] for k in copies}
    start, acc = {}, {k: 0.0 for k in copies}

    def stop(k):
        acc[k] += time.perf_counter() - start[k]

    enc_input = []

    def begin(k, inputs):
        start[k] = time.perf_counter()
        if not enc_input:
            enc_input.append(inputs[0])

    for k, net in copies.items():
        net.encoder.register_forward_pre_hook(lambda m, i, k=k: begin(k, i))
        net.encoder.register_forward_hook(lambda m, i, o, k=k: stop(k))
    g = torch.Generator().manual_seed(0)
    left, right = torch.randn(1, 3, h, w, generator=g), torch.randn(1, 3, h, w, generator=g)
    with torch.inference_mode():
        diff = (copies["off"](left, right) - copies["on"](left, right)).abs().max().item()
        for r in range(rounds):
            for k in ("off", "on") if r % 2 else ("on", "off"):
                acc[k] = 0.0
                t = time.perf_counter()
                copies[k](left, right)
                whole[k].append(time.perf_counter() - t)
                enc[k].append(acc[k])

    def summary(times):
        return {
            k: {"min_ms": round(min(v) * 1e3, 2), "median_ms": round(statistics.median(v) * 1e3, 2)}
            for k, v in times.items()
        }

    def paired(times):
        return round(statistics.median(a / b for a, b in zip(times["off"], times["on"])), 3)

    # the encoder alone on the input it got in the pass, interleaved call by call (less noise than passes)
    alone = {k: [] for k in copies}
    with torch.inference_mode():
        for r in range(2 * rounds):
            for k in ("off", "on") if r % 2 else ("on", "off"):
                t = time.perf_counter()
                copies[k].encoder(enc_input[0])
                alone[k].append(time.perf_counter() - t)
    print(
        json.dumps(
            {
                "cpu": cpu.cpu_name(),
                "threads": threads,
                "size": f"{h}x{w}",
                "rounds": rounds,
                "max_abs_diff_px": diff,
                "encoder": summary(enc),
                "encoder_paired_off_over_on": paired(enc),
                "encoder_alone": summary(alone),
                "encoder_alone_paired_off_over_on": paired(alone),
                "pass": summary(whole),
                "pass_paired_off_over_on": paired(whole),
            }
        )
    )


if __name__ == "__main__":
    main(sys.argv)

"""Profile one float32 inference pass of the optimize_for_inference copy: self CPU time by op and by part.

    python experiments/fusion/profile_pass.py --size 384x1248 --threads 2 --out experiments/fusion/profile_384x1248.json

Parts are the network's top-level modules (encoder = GhostNet features, decoder, stem, descriptor,
cve = Ghost-CVE, cva = Ghost-CVA hourglass, head = upsampling weights) plus the regression and the
context upsampling ops, timed as profiler ranges opened by forward hooks.
"""

from __future__ import annotations

import argparse
import json
import platform

import torch

from ghoststereo import allocator, cpu, ops
from ghoststereo.models import GhostStereo, GhostStereoConfig
from ghoststereo.models.inference import optimize_for_inference

PARTS = ("encoder", "decoder", "stem", "descriptor", "cve", "cva", "head")


def _wrap_parts(model):
    ranges = {}

    def pre(name):
        def hook(mod, args):
            r = torch.profiler.record_function(f"part::{name}")
            r.__enter__()
            ranges[name] = r

        return hook

    def post(name):
        def hook(mod, args, out):
            ranges.pop(name).__exit__(None, None, None)

        return hook

    for p in PARTS:
        m = getattr(model, p)
        m.register_forward_pre_hook(pre(p))
        m.register_forward_hook(post(p))


def _wrap_ops():
    """Profiler ranges around the regression and upsampling ops (patched on the ops module)."""
    for name in ("topk_regression", "context_upsample", "gwc_volume"):
        fn = getattr(ops, name)

        def wrapped(*a, _fn=fn, _name=name, **k):
            with torch.profiler.record_function(f"part::{_name}"):
                return _fn(*a, **k)

        setattr(ops, name, wrapped)


def main(argv=None):
    ap = argparse.ArgumentParser()
    ap.add_argument("--size", default="384x1248")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--weights", choices=("random", "shipped"), default="random")
    ap.add_argument("--out", default=None)
    ap.add_argument("--top", type=int, default=25)
    ap.add_argument("--no-opt", action="store_true", help="profile the eager model (no rewrites)")
    a = ap.parse_args(argv)
    h, w = (int(v) for v in a.size.split("x"))
    allocator.reuse_freed_memory()  # as the CLI and the benchmark suites run
    torch.set_num_threads(a.threads)
    torch.manual_seed(0)
    if a.weights == "shipped":
        from ghoststereo.models.pretrained import load_pretrained

        model = load_pretrained().eval()
    else:
        model = GhostStereo(GhostStereoConfig()).eval()
    fast = model if a.no_opt else optimize_for_inference(model)
    _wrap_ops()
    _wrap_parts(fast)
    g = torch.Generator().manual_seed(0)
    left, right = torch.randn(1, 3, h, w, generator=g), torch.randn(1, 3, h, w, generator=g)
    with torch.inference_mode():
        for _ in range(2):
            fast(left, right)
        with torch.profiler.profile(activities=[torch.profiler.ProfilerActivity.CPU], record_shapes=False) as prof:
            fast(left, right)
    events = prof.key_averages()
    total = sum(e.self_cpu_time_total for e in events) / 1e3
    parts = {e.key[len("part::") :]: e.cpu_time_total / 1e3 for e in events if e.key.startswith("part::")}
    by_op = sorted(
        ((e.key, e.self_cpu_time_total / 1e3, e.count) for e in events if not e.key.startswith("part::")),
        key=lambda t: -t[1],
    )
    res = dict(
        cpu=cpu.cpu_name(),
        torch=torch.__version__,
        python=platform.python_version(),
        size=[h, w],
        threads=a.threads,
        weights=a.weights,
        optimized=not a.no_opt,
        total_self_ms=total,
        parts_ms=parts,
        top_ops=[dict(op=k, self_ms=t, count=c) for k, t, c in by_op[: a.top]],
    )
    print(f"{res['cpu']}  {h}x{w}  threads={a.threads}  total self CPU {total:.1f} ms")
    for k, t in sorted(parts.items(), key=lambda kv: -kv[1]):
        print(f"  part {k:18s} {t:8.1f} ms {100 * t / total:5.1f} %")
    for k, t, c in by_op[: a.top]:
        print(f"  op   {k:42s} {t:8.1f} ms {100 * t / total:5.1f} %  x{c}")
    if a.out:
        with open(a.out, "w") as f:
            json.dump(res, f, indent=1)


if __name__ == "__main__":
    main()

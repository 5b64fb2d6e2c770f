"""Whole-model Ghost-Stereo benchmarks (pytest-benchmark), fused ops vs the reference path.

    pytest benchmarks/bench_model.py --benchmark-enable --benchmark-json=m.json   # full sizes, 2 threads
    python -m benchmarks.report m.json                                            # fused vs reference
    GHOSTSTEREO_BENCH_QUICK=1 pytest benchmarks/bench_model.py ...                 # tiny inputs, for CI

Every test runs on both paths (``path``: fused / reference), same weights and inputs, the same
rounds each. Inference (under ``torch.inference_mode``, as predict and ``ghoststereo bench``):
batch 1, float32, 544x960 and 384x1248 (quick: 64x128), timing the inference copy that predict runs
(``models.inference.optimize_for_inference``: BN folded, channels-last, exact);
``test_infer_fp32_as_trained`` times the unfolded network for comparison. ``test_infer_bf16_autocast``
times the inference copy under bfloat16 autocast (as ``ghoststereo bench --bf16`` and ``predict --bf16``)
and records the max |disparity difference| against its float32 output in ``extra_info``.
Training: one step as ``ghoststereo train`` takes it (``ghoststereo.bench.make_train_step``: train-mode
forward, ``losses.stereo_loss``, backward, Adam) at 256x512, batch 2 (quick: 64x128, batch 1).
``extra_info`` carries impl/op/mode/size/dtype, which ``benchmarks/report.py`` pairs fused with
reference by.
``extra_info["peak_rss_mb"]`` is the process's RSS high-water mark after the test (PyTorch's
CPU allocator keeps no peak statistics): it only grows, so run one test per process
(``-k``) to read one configuration's peak.
Thread count: ``GHOSTSTEREO_BENCH_THREADS`` (default 2). The machine's cores may be shared:
compare fused and reference from the same run.
"""

from __future__ import annotations

import os
import resource

import pytest
import torch

from ghoststereo import bench, cpu
from ghoststereo.bench import make_train_step
from ghoststereo.models import GhostStereo, GhostStereoConfig
from ghoststereo.models.inference import optimize_for_inference

QUICK = os.environ.get("GHOSTSTEREO_BENCH_QUICK", "") not in ("", "0")
THREADS = int(os.environ.get("GHOSTSTEREO_BENCH_THREADS", "2"))
# the shapes are ghoststereo.bench's (one definition for `ghoststereo bench` and these suites)
INFER_SIZES = [(h, w) for _, h, w, _ in (bench.QUICK_RESOLUTIONS[:1] if QUICK else bench.RESOLUTIONS)]
_h, _w, TRAIN_BATCH = bench.QUICK_TRAIN_SIZE if QUICK else bench.TRAIN_SIZE
TRAIN_SIZE = (_h, _w)
ROUNDS = 1 if QUICK else 3
PATHS = {"fused": True, "reference": False}


def _peak_rss_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def _model(use_fused_ops: bool, **kw) -> GhostStereo:
    torch.manual_seed(0)
    return GhostStereo(GhostStereoConfig(use_fused_ops=use_fused_ops, **kw))


def _pair(b, h, w):
    g = torch.Generator().manual_seed(0)
    return torch.randn(b, 3, h, w, generator=g), torch.randn(b, 3, h, w, generator=g)


def _size_id(size) -> str:
    return f"{size[0]}x{size[1]}"


def _info(benchmark, path, op, mode, size, dtype, **kw):
    # impl/op/mode/size/dtype: the keys report.py pairs fused and reference rows by
    benchmark.extra_info.update(
        impl=path, op=op, mode=mode, size=_size_id(size), dtype=dtype, rounds=ROUNDS, threads=THREADS, quick=QUICK, **kw
    )


def _time_infer(benchmark, model, size, path, op, bf16=False, **info):
    left, right = _pair(1, *size)

    def run():
        with torch.inference_mode(), torch.autocast("cpu", dtype=torch.bfloat16, enabled=bf16):
            return model(left, right)

    out = run()  # warm-up: oneDNN primitive creation
    benchmark.pedantic(run, rounds=ROUNDS, iterations=1)
    _info(
        benchmark,
        path,
        op,
        "infer",
        size,
        "bfloat16 autocast" if bf16 else "float32",
        batch=1,
        peak_rss_mb=_peak_rss_mb(),
        **info,
    )
    return out


@pytest.mark.parametrize("path", sorted(PATHS))
@pytest.mark.parametrize("size", INFER_SIZES, ids=_size_id)
def test_infer_fp32(benchmark, size, path):
    _time_infer(
        benchmark,
        optimize_for_inference(_model(PATHS[path]).eval()),
        size,
        path,
        "GhostStereo inference (rewrites)",
        inference_rewrites=True,
    )


@pytest.mark.parametrize("path", sorted(PATHS))
@pytest.mark.parametrize("size", INFER_SIZES[:1], ids=_size_id)
def test_infer_fp32_as_trained(benchmark, size, path):
    _time_infer(
        benchmark,
        _model(PATHS[path]).eval(),
        size,
        path,
        "GhostStereo inference (as trained)",
        inference_rewrites=False,
    )


@pytest.mark.parametrize("path", sorted(PATHS))
@pytest.mark.parametrize("size", INFER_SIZES[:1], ids=_size_id)
def test_infer_bf16_autocast(benchmark, size, path):
    if benchmark.enabled and cpu.bf16_support() == "fallback":  # untimed smoke runs still run it
        pytest.skip(
            "bfloat16 here runs PyTorch's slow fallback convolutions (about 40x float32 on an AVX2 "
            "CPU; see ghoststereo.cpu): minutes of timing that measure no kernel of ours"
        )
    model = optimize_for_inference(_model(PATHS[path]).eval())
    left, right = _pair(1, *size)
    with torch.inference_mode():
        want = model(left, right)
    got = _time_infer(
        benchmark, model, size, path, "GhostStereo inference (rewrites)", bf16=True, inference_rewrites=True
    )
    diff = (got.float() - want).abs()
    benchmark.extra_info.update(
        max_abs_disp_diff_vs_fp32=float(diff.max()), mean_abs_disp_diff_vs_fp32=float(diff.mean())
    )


@pytest.mark.parametrize("path", sorted(PATHS))
def test_train_step(benchmark, path):
    step = make_train_step(PATHS[path], *TRAIN_SIZE, TRAIN_BATCH)
    step()
    benchmark.pedantic(step, rounds=ROUNDS, iterations=1)
    _info(
        benchmark,
        path,
        "GhostStereo training step (Adam)",
        "train",
        TRAIN_SIZE,
        "float32",
        batch=TRAIN_BATCH,
        optimizer="Adam",
        peak_rss_mb=_peak_rss_mb(),
    )

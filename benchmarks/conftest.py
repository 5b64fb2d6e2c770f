"""pytest-benchmark set-up for the benchmark suites in this folder.

- Benchmarks are timed only with ``--benchmark-enable`` (the project's addopts disable them).
  When disabled, and GHOSTSTEREO_BENCH_QUICK is not set, the suites switch to their tiny
  quick sizes: each benchmark then runs once as a smoke test, so CI stays fast and the
  benchmarks cannot rot. ``GHOSTSTEREO_BENCH_QUICK=1`` / ``=0`` forces either way.
- Every benchmark runs with ``GHOSTSTEREO_BENCH_THREADS`` torch threads (default 2).
- Threads, torch version and THP_MEM_ALLOC_ENABLE go into the JSON's machine_info, which
  ``python -m benchmarks.report`` prints as the conditions of its table.
"""

from __future__ import annotations

import os

import pytest
import torch

THREADS = int(os.environ.get("GHOSTSTEREO_BENCH_THREADS", "2"))


def _timing_disabled(config) -> bool:
    try:
        return bool(config.getoption("benchmark_disable")) and not config.getoption("benchmark_enable")
    except ValueError:  # pytest-benchmark not installed
        return True


def pytest_configure(config):
    # Runs before the bench_*.py modules are imported, which read the variable at import time.
    if "GHOSTSTEREO_BENCH_QUICK" not in os.environ and _timing_disabled(config):
        os.environ["GHOSTSTEREO_BENCH_QUICK"] = "1"


@pytest.fixture(autouse=True)
def _bench_threads():
    before = torch.get_num_threads()
    torch.set_num_threads(THREADS)
    yield
    torch.set_num_threads(before)


def pytest_benchmark_update_machine_info(config, machine_info):
    machine_info["torch"] = torch.__version__
    machine_info["torch_threads"] = THREADS
    machine_info["thp_mem_alloc_enable"] = os.environ.get("THP_MEM_ALLOC_ENABLE", "0")
    machine_info["quick"] = os.environ.get("GHOSTSTEREO_BENCH_QUICK", "") not in ("", "0")
    try:
        from ghoststereo import ops

        machine_info["ghoststereo_fused"] = ops.has_fused()
    except Exception as exc:  # the report should still say what happened
        machine_info["ghoststereo_fused"] = f"import failed: {exc}"

"""The bfloat16 check behind --bf16's warning."""

import importlib.util
import pathlib
import types
import warnings

import numpy as np
import pytest
import torch

from ghoststereo import cpu, predict


def _fake_cpu(monkeypatch, machine="x86_64", avx512_bf16=False, amx=False, onednn=False):
    monkeypatch.setattr(cpu.platform, "machine", lambda: machine)
    monkeypatch.setattr(torch.cpu, "_is_avx512_bf16_supported", lambda: avx512_bf16)
    monkeypatch.setattr(torch.cpu, "_is_amx_tile_supported", lambda: amx)
    if onednn is None:  # a torch whose oneDNN probe raises

        def probe():
            raise RuntimeError("no mkldnn")
    else:

        def probe():
            return onednn

    monkeypatch.setattr(torch.ops.mkldnn, "_is_mkldnn_bf16_supported", probe, raising=False)


@pytest.mark.parametrize(
    "machine, avx512_bf16, amx, onednn, expected",
    [
        ("x86_64", False, True, True, "native"),  # AMX Xeon
        ("x86_64", True, False, True, "native"),  # AVX512-BF16
        ("x86_64", False, False, True, "emulated"),  # AVX-512 without BF16
        ("x86_64", False, False, False, "fallback"),  # AVX2 (Zen 3)
        ("x86_64", False, False, None, "fallback"),  # no oneDNN
        ("aarch64", False, False, True, "native"),  # oneDNN's check is the hardware's there
        ("aarch64", False, False, False, "fallback"),
    ],
)
def test_bf16_support_cases(monkeypatch, machine, avx512_bf16, amx, onednn, expected):
    _fake_cpu(monkeypatch, machine, avx512_bf16, amx, onednn)
    assert cpu.bf16_support() == expected
    assert cpu.native_bf16() is (expected == "native")


def test_bf16_support_on_this_machine_is_one_of_the_three():
    assert cpu.bf16_support() in ("native", "emulated", "fallback")


class _Net(torch.nn.Module):
    def __init__(self):
        super().__init__()
        self.w = torch.nn.Parameter(torch.zeros(1))
        self.config = types.SimpleNamespace(max_disp=64)

    def infer(self, left, right):
        return np.zeros(left.shape[:2], np.float32)


@pytest.mark.parametrize("support", ["native", "emulated", "fallback"])
def test_bf16_warns_only_where_the_cpu_lacks_hardware_bf16(monkeypatch, support):
    monkeypatch.setattr(cpu, "bf16_support", lambda: support)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        predict.ghoststereo_method(_Net(), bf16=True)
        predict.ghoststereo_method(_Net(), bf16=False)  # float32 never warns
    slow = [w for w in caught if issubclass(w.category, RuntimeWarning) and "bfloat16" in str(w.message)]
    assert len(slow) == (0 if support == "native" else 1)
    if slow:
        msg = str(slow[0].message)
        assert msg.startswith("bf16:") and msg.endswith("run without bf16")
        assert torch.backends.cpu.get_cpu_capability() in msg
        assert ("tens of times slower" in msg) is (support == "fallback")


def test_warn_if_no_native_bf16_returns_whether_it_warned(monkeypatch):
    monkeypatch.setattr(cpu, "bf16_support", lambda: "native")
    assert cpu.warn_if_no_native_bf16() is False
    monkeypatch.setattr(cpu, "bf16_support", lambda: "fallback")
    with pytest.warns(RuntimeWarning, match="^train --bf16: this CPU .* has no hardware bfloat16.*; be warned$"):
        assert cpu.warn_if_no_native_bf16("train --bf16", advice="be warned") is True


def test_the_provenance_hardware_record_names_the_bf16_case():
    from helpers import load_tool

    hardware = load_tool("release_weights").hardware

    assert hardware()["bf16_support"] == cpu.bf16_support()


def test_the_timed_bf16_benchmark_row_is_skipped_on_a_fallback_cpu(monkeypatch):
    path = pathlib.Path(__file__).resolve().parents[1] / "benchmarks" / "bench_model.py"
    spec = importlib.util.spec_from_file_location("_bench_model_for_test", path)
    bench_model = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(bench_model)
    monkeypatch.setattr(cpu, "bf16_support", lambda: "fallback")
    timed = types.SimpleNamespace(enabled=True)
    with pytest.raises(pytest.skip.Exception, match="slow fallback"):
        bench_model.test_infer_bf16_autocast(timed, bench_model.INFER_SIZES[0], sorted(bench_model.PATHS)[0])

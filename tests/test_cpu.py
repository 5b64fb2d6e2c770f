"""The native-bfloat16 check behind --bf16's warning."""

import types
import warnings

import numpy as np
import pytest
import torch

from ghoststereo import cpu, predict


def test_native_bf16_is_what_onednn_reports():
    assert cpu.native_bf16() is bool(torch.ops.mkldnn._is_mkldnn_bf16_supported())


class _Net(torch.nn.Module):
    def __init__(self):
        super().__init__()
        self.w = torch.nn.Parameter(torch.zeros(1))
        self.config = types.SimpleNamespace(max_disp=64)

    def infer(self, left, right):
        return np.zeros(left.shape[:2], np.float32)


@pytest.mark.parametrize("native", [False, True])
def test_bf16_warns_only_where_the_cpu_emulates_it(monkeypatch, native):
    monkeypatch.setattr(cpu, "native_bf16", lambda: native)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        predict.ghoststereo_method(_Net(), bf16=True)
        predict.ghoststereo_method(_Net(), bf16=False)  # float32 never warns
    slow = [w for w in caught if issubclass(w.category, RuntimeWarning) and "bfloat16" in str(w.message)]
    assert len(slow) == (0 if native else 1)
    if not native:
        msg = str(slow[0].message)
        assert msg.startswith("bf16:") and "without bf16" in msg and torch.backends.cpu.get_cpu_capability() in msg


def test_warn_if_bf16_emulated_returns_whether_it_warned(monkeypatch):
    monkeypatch.setattr(cpu, "native_bf16", lambda: True)
    assert cpu.warn_if_bf16_emulated() is False
    monkeypatch.setattr(cpu, "native_bf16", lambda: False)
    with pytest.warns(RuntimeWarning, match="^train --bf16: this CPU has no native bfloat16"):
        assert cpu.warn_if_bf16_emulated("train --bf16") is True

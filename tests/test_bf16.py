"""Under bfloat16 autocast the network's regression and upsampling run in float32: the disparity is
not quantised to bfloat16's 8 significant bits (0.25 px steps at 32-64 px)."""

import pytest
import torch

from ghoststereo.models import GhostStereo, GhostStereoConfig
from ghoststereo.models.inference import optimize_for_inference


def _bf16_representable(t: torch.Tensor) -> float:
    t = t.float()
    return float((t == t.bfloat16().float()).float().mean())


@pytest.fixture
def one_thread():
    # the model is small: one thread is faster than two on a shared CPU, and the result is the same
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


@pytest.mark.parametrize("fused,optimized", [(True, False), (True, True), (False, False)])
def test_bf16_autocast_disparity_and_confidence_are_not_quantised(fused, optimized, one_thread):
    torch.manual_seed(0)
    model = GhostStereo(GhostStereoConfig(max_disp=64, use_fused_ops=fused)).eval()
    if optimized:
        model = optimize_for_inference(model)
    left, right = torch.randn(2, 1, 3, 64, 128).unbind(0)
    with torch.inference_mode():
        want, want_conf = model(left, right, return_confidence=True)
        with torch.autocast("cpu", dtype=torch.bfloat16):
            disp, conf = model(left, right, return_confidence=True)
            plain = model(left, right)
    assert disp.dtype == plain.dtype == conf.dtype == torch.float32
    assert torch.equal(disp, plain)
    # a bfloat16 regression or upsampling leaves every pixel on bfloat16's grid (times 4: still on it);
    # float32 ones leave about 1 in 2^16 there
    assert _bf16_representable(disp) < 0.05
    assert _bf16_representable(conf) < 0.05
    assert _bf16_representable(want) < 0.05  # float32 for comparison
    # still a bf16 network: close to float32, not equal
    assert 0 < float((disp - want).abs().max()) < 0.25 * float(want.abs().max()) + 1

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


def _poison_freed_heap():
    # NaN-filled blocks, freed: an allocation after this that reads before it writes sees NaN
    junk = [torch.full((2**k,), float("nan")) for k in range(8, 20) for _ in range(2)]
    del junk


@pytest.mark.parametrize("shape,stride", [((2, 8, 8), 1), ((2, 16, 40), 1), ((3, 1, 1), 2)])
def test_bf16_depthwise_conv3d_weight_gradient_is_finite_and_close(shape, stride, one_thread):
    """PyTorch's own bfloat16 weight gradient of a channels_last_3d depthwise conv3d this shallow
    reads uninitialised memory (NaN, inf or garbage by heap state); the network's Conv3d runs
    those convs in float32 under bfloat16 autocast, so its gradient is the float32 one's."""
    from ghoststereo.models.blocks3d import Conv3d

    torch.manual_seed(0)
    conv = Conv3d(24, 24, 3, stride, 1, groups=24, bias=True)
    x = torch.randn(2, 24, *shape).contiguous(memory_format=torch.channels_last_3d)
    conv(x).sum().backward()
    want = conv.weight.grad.clone()
    for _ in range(3):
        conv.zero_grad(set_to_none=True)
        _poison_freed_heap()
        with torch.autocast("cpu", dtype=torch.bfloat16):
            y = conv(x)
        assert y.dtype == torch.bfloat16  # what autocast gives the next layer either way
        y.float().sum().backward()
        got = conv.weight.grad
        assert torch.isfinite(got).all()
        assert (got - want).abs().max() <= 0.02 * want.abs().max()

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


@pytest.mark.parametrize(
    "groups,shape,kernel,stride,channels_last",
    [
        (24, (2, 8, 8), 3, 1, True),  # depthwise, 2 deep under a 3-deep kernel
        (24, (2, 16, 40), 3, 1, True),
        (24, (3, 1, 1), 3, 2, True),  # depthwise, strided
        (1, (1, 1, 2), (1, 5, 5), 1, False),  # dense, 1 high under a 5-high kernel (CGF's convs)
    ],
)
def test_bf16_conv3d_weight_gradient_on_small_maps_is_finite_and_close(
    groups, shape, kernel, stride, channels_last, one_thread
):
    """PyTorch's own bfloat16 weight gradient of a conv3d on some maps smaller than its kernel reads
    uninitialised memory (NaN, inf or garbage by heap state); the network's Conv3d runs those
    convs in float32 under bfloat16 autocast, so its gradient is the float32 one's."""
    from ghoststereo.models.blocks3d import Conv3d

    torch.manual_seed(0)
    kernel = (kernel,) * 3 if isinstance(kernel, int) else kernel
    conv = Conv3d(24, 24, kernel, stride, [k // 2 for k in kernel], groups=groups, bias=True)
    x = torch.randn(2, 24, *shape)
    if channels_last:
        x = x.contiguous(memory_format=torch.channels_last_3d)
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

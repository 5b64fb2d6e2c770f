"""ops.batch_norm_train (C++ training-mode batch norm) and the models' BatchNorm layers built on it."""

import pytest
import torch
import torch.nn as nn

from ghoststereo import ops, reference
from ghoststereo.models import norm
from ghoststereo.models.norm import BatchNorm2d, BatchNorm3d

from helpers import layout as _layout

pytestmark = pytest.mark.skipif(not ops.has_fused(), reason="the compiled extension is not loaded")

CL = {4: torch.channels_last, 5: torch.channels_last_3d}

SHAPES = [
    (3, 5, 7, 9),  # odd everything
    (1, 8, 3, 11, 13),  # batch 1, the network's 8-channel volumes, channels-last in the network
    (2, 16, 4, 6, 10),
    (4, 48, 5, 7),  # a C the kernel has a fixed-width loop for
    (2, 3, 17),  # 3-D input (BatchNorm1d's layout)
    (6, 4),  # 2-D input: no spatial dims
]


def _inputs(shape, dtype, layout, seed=0, affine=True):
    g = torch.Generator().manual_seed(seed)
    c = shape[1]
    x = (torch.randn(shape, generator=g, dtype=torch.float64) * 3 + 5).to(dtype)  # a mean far from 0
    w = (torch.rand(c, generator=g, dtype=torch.float64) + 0.5).to(dtype) if affine else None
    b = torch.randn(c, generator=g, dtype=torch.float64).to(dtype) if affine else None
    return _layout(x, layout), w, b


@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
@pytest.mark.parametrize("shape", SHAPES)
@pytest.mark.parametrize("layout", ["contiguous", "channels_last", "strided"])
@pytest.mark.parametrize("affine", [True, False])
def test_forward_and_backward_match_the_reference_in_float64(dtype, shape, layout, affine):
    x, w, b = _inputs(shape, dtype, layout, affine=affine)
    out, mean, invstd = ops.batch_norm_train(x, w, b, 1e-5)
    # the reference in float64 is the truth for both dtypes
    x64 = x.double().requires_grad_(True)
    w64 = None if w is None else w.double().requires_grad_(True)
    b64 = None if b is None else b.double().requires_grad_(True)
    r_out, r_mean, r_invstd = reference.batch_norm_train(x64, w64, b64, 1e-5)
    tol = dict(rtol=1e-12, atol=1e-12) if dtype == torch.float64 else dict(rtol=1e-6, atol=2e-6)
    torch.testing.assert_close(out.double(), r_out.detach(), **tol)
    torch.testing.assert_close(mean.double(), r_mean.detach(), **tol)
    torch.testing.assert_close(invstd.double(), r_invstd.detach(), **tol)
    assert out.dtype == dtype and mean.shape == (shape[1],) and invstd.shape == (shape[1],)
    if layout == "channels_last" and x.dim() in CL:  # the layout follows the input's, like a conv's
        assert out.is_contiguous(memory_format=CL[x.dim()])
    elif layout == "contiguous":
        assert out.is_contiguous()

    grad = _layout(torch.randn(shape, generator=torch.Generator().manual_seed(1), dtype=torch.float64), layout)
    xi = x.detach().requires_grad_(True)
    wi = None if w is None else w.detach().requires_grad_(True)
    bi = None if b is None else b.detach().requires_grad_(True)
    o, _, _ = ops.batch_norm_train(xi, wi, bi, 1e-5)
    o.backward(grad.to(dtype))
    r_out.backward(grad)
    gtol = dict(rtol=1e-10, atol=1e-10) if dtype == torch.float64 else dict(rtol=1e-5, atol=1e-5)
    torch.testing.assert_close(xi.grad.double(), x64.grad, **gtol)
    if affine:
        torch.testing.assert_close(wi.grad.double(), w64.grad, **gtol)
        torch.testing.assert_close(bi.grad.double(), b64.grad, **gtol)


def test_mean_and_invstd_carry_no_gradient():
    x, w, b = _inputs((2, 3, 4, 5), torch.float64, "contiguous")
    x.requires_grad_(True)
    out, mean, invstd = ops.batch_norm_train(x, w, b, 1e-5)
    assert out.requires_grad and not mean.requires_grad and not invstd.requires_grad


def test_raw_op_checks_its_inputs():
    x, w, b = _inputs((2, 4, 3, 3), torch.float32, "contiguous")
    op, bop = torch.ops.ghoststereo.batch_norm_train, torch.ops.ghoststereo.batch_norm_train_backward
    with pytest.raises(ValueError, match=r"weight: expected shape \(C,\) = \[4\], got \[2\]"):
        op(x, w[:2], None, 1e-5)
    with pytest.raises(ValueError, match="input: expected float32 or float64"):
        op(x.half(), None, None, 1e-5)
    out, mean, invstd = op(x, w, b, 1e-5)
    with pytest.raises(ValueError, match="grad: expected the shape of input"):
        bop(out[:1], x, w, mean, invstd)
    with pytest.raises(ValueError, match=r"invstd: expected shape \(C,\) = \[4\], got \[3\]"):
        bop(out, x, w, mean, invstd[:3])


def test_low_precision_takes_the_reference():
    x, w, b = _inputs((2, 4, 3, 3), torch.float32, "contiguous")
    out, mean, invstd = ops.batch_norm_train(x.bfloat16(), w.bfloat16(), b.bfloat16(), 1e-5)
    ref = reference.batch_norm_train(x.bfloat16(), w.bfloat16(), b.bfloat16(), 1e-5)
    assert out.dtype == torch.bfloat16 and torch.equal(out, ref[0]) and torch.equal(mean, ref[1])


# ---------------------------------------------------------------- the layers


@pytest.mark.parametrize(
    "cls,base,shape", [(BatchNorm2d, nn.BatchNorm2d, (3, 6, 5, 7)), (BatchNorm3d, nn.BatchNorm3d, (2, 8, 3, 5, 6))]
)
@pytest.mark.parametrize("momentum", [0.1, None])
@pytest.mark.parametrize("layout", ["contiguous", "channels_last"])
def test_layer_matches_nn_batchnorm_in_training_and_eval(cls, base, shape, momentum, layout, monkeypatch):
    monkeypatch.setattr(norm, "FUSED_MIN_NUMEL", 0)  # these small maps through the fused op
    torch.manual_seed(0)
    ours, theirs = cls(shape[1], momentum=momentum), base(shape[1], momentum=momentum)
    with torch.no_grad():
        for m in (ours, theirs):
            m.weight.copy_(torch.linspace(0.5, 1.5, shape[1]))
            m.bias.copy_(torch.linspace(-1, 1, shape[1]))
    assert set(ours.state_dict()) == set(theirs.state_dict())
    for step in range(3):
        x = _layout(torch.randn(shape) * 2 + step, layout)
        xa, xb = x.clone().requires_grad_(True), x.clone().requires_grad_(True)
        ya, yb = ours(xa), theirs(xb)
        torch.testing.assert_close(ya, yb, rtol=1e-4, atol=1e-4)
        (ya * torch.arange(ya.numel()).reshape(ya.shape).cos()).sum().backward()
        (yb * torch.arange(yb.numel()).reshape(yb.shape).cos()).sum().backward()
        torch.testing.assert_close(xa.grad, xb.grad, rtol=1e-4, atol=1e-4)
    for name, t in theirs.state_dict().items():
        torch.testing.assert_close(ours.state_dict()[name], t, rtol=1e-5, atol=1e-6, msg=name)
    torch.testing.assert_close(ours.weight.grad, theirs.weight.grad, rtol=1e-4, atol=1e-4)
    torch.testing.assert_close(ours.bias.grad, theirs.bias.grad, rtol=1e-4, atol=1e-4)
    assert int(ours.num_batches_tracked) == 3
    ours.eval(), theirs.eval()
    x = torch.randn(shape)
    torch.testing.assert_close(ours(x), theirs(x), rtol=1e-5, atol=1e-5)


def test_layer_uses_the_fused_op_only_where_it_applies(monkeypatch):
    calls = []
    real = ops.batch_norm_train
    monkeypatch.setattr(ops, "batch_norm_train", lambda *a: calls.append(1) or real(*a))
    bn = BatchNorm2d(4)
    bn(torch.randn(2, 4, 3, 3))  # few values: nn.BatchNorm's kernel is faster
    assert calls == []
    bn(torch.randn(2, 4, 128, 128))
    assert len(calls) == 1
    monkeypatch.setattr(norm, "FUSED_MIN_NUMEL", 0)
    x = torch.randn(2, 4, 3, 3)
    bn(x)
    assert len(calls) == 2
    bn.eval()(x)  # eval: running statistics, nn.BatchNorm's path
    bn.train()
    with torch.autocast("cpu", dtype=torch.bfloat16):
        bn(x)  # autocast: nn.BatchNorm's path
    assert len(calls) == 2
    with pytest.raises(ValueError, match="Expected more than 1 value per channel"):
        bn(torch.randn(1, 4, 1, 1))  # nn.BatchNorm's own error


def test_running_variance_of_a_constant_channel_is_zero_not_negative(monkeypatch):
    monkeypatch.setattr(norm, "FUSED_MIN_NUMEL", 0)
    for eps in (1e-5, 3e-5, 1e-3):
        ours, theirs = BatchNorm2d(2, eps=eps, momentum=None), nn.BatchNorm2d(2, eps=eps, momentum=None)
        x = torch.randn(4, 2, 5, 5)
        x[:, 0] = 0.75  # no variance at all
        ours(x), theirs(x)
        assert ours.running_var[0].item() >= 0
        assert ours.running_var[0].item() == pytest.approx(theirs.running_var[0].item(), abs=1e-9)
        assert ours.running_var[1].item() == pytest.approx(theirs.running_var[1].item(), rel=1e-5)

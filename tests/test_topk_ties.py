"""The tie rule of topk_regression (reference.topk_regression's docstring): a larger cost ranks first,
NaN above every number, and among equal costs the lower bin index first. The reference and the fused
op (forward and backward) follow it, so the two paths agree bin for bin where costs tie exactly."""

import math

import pytest
import torch

from ghoststereo import ops, reference

fused = pytest.mark.skipif(not ops.has_fused(), reason="needs the compiled extension")


def spec_indices(cost: torch.Tensor, k: int) -> torch.Tensor:
    """The rule written out per pixel in plain Python, independent of either implementation."""
    b, d, h, w = cost.shape
    out = torch.empty((b, k, h, w), dtype=torch.long)
    c = cost.double()
    for bi in range(b):
        for y in range(h):
            for x in range(w):
                col = [float(v) for v in c[bi, :, y, x]]
                rank = sorted(
                    range(d), key=lambda i: (0 if math.isnan(col[i]) else 1, 0.0 if math.isnan(col[i]) else -col[i], i)
                )
                out[bi, :, y, x] = torch.tensor(rank[:k])
    return out


def spec_output(cost: torch.Tensor, k: int) -> torch.Tensor:
    idx = spec_indices(cost, k)
    vals = cost.double().gather(1, idx)
    return (torch.softmax(vals, 1) * idx.double()).sum(1, keepdim=True)


def tied_costs(dtype, d=12, seed=0, levels=3):
    """Costs drawn from a few integer levels: most pixels have repeated maxima and repeated k-th values."""
    g = torch.Generator().manual_seed(seed)
    return torch.randint(0, levels, (2, d, 5, 7), generator=g).to(dtype)


@pytest.mark.parametrize("k", [1, 2, 3, 7])
@pytest.mark.parametrize("value", [0.0, -0.0, 1.5, -float("inf")])
def test_constant_costs_select_the_lowest_bins(k, value):
    cost = torch.full((1, 7, 3, 4), value, dtype=torch.float64)
    got = reference.topk_regression(cost, k)
    if value == -float("inf"):  # softmax of all -inf is NaN on every path
        assert torch.isnan(got).all()
    else:
        torch.testing.assert_close(got, torch.full_like(got, (k - 1) / 2), rtol=0, atol=1e-12)  # mean of bins 0 .. k-1
    if ops.has_fused():
        out, idx = torch.ops.ghoststereo.topk_regression(cost, k)
        assert torch.equal(idx, torch.arange(k).reshape(1, k, 1, 1).expand(1, k, 3, 4))
        torch.testing.assert_close(out, got, rtol=0, atol=1e-12, equal_nan=True)


@pytest.mark.parametrize("k", [1, 2, 3, 12])
def test_repeated_maxima_follow_the_rule(k):
    cost = tied_costs(torch.float64)
    torch.testing.assert_close(reference.topk_regression(cost, k), spec_output(cost, k), rtol=0, atol=1e-12)


@fused
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64, torch.bfloat16, torch.float16])
@pytest.mark.parametrize("k", [1, 2, 3, 12])
def test_fused_and_reference_agree_on_repeated_maxima(dtype, k):
    cost = tied_costs(dtype)
    out, idx = torch.ops.ghoststereo.topk_regression(cost, k)
    assert torch.equal(idx, spec_indices(cost, k))
    tol = 1e-6 if dtype in (torch.float32, torch.float64) else 0.1  # a wrong bin moves a mean by >= 1/3
    torch.testing.assert_close(out.double(), reference.topk_regression(cost, k).double(), rtol=0, atol=tol)


@fused
def test_nan_and_signed_zero_ties():
    nan = float("nan")
    col = [0.0, -0.0, 1.0, nan, 1.0, nan, -0.0, 0.0]
    cost = torch.tensor(col, dtype=torch.float32).reshape(1, 8, 1, 1).repeat(1, 1, 2, 3)
    for k in (1, 2, 3, 4, 8):
        _, idx = torch.ops.ghoststereo.topk_regression(cost, k)
        assert idx[0, :, 0, 0].tolist() == [3, 5, 2, 4, 0, 1, 6, 7][:k]
        assert torch.equal(idx, spec_indices(cost, k))
    # the selections the two paths make agree: probe the reference through its gradient's support
    c = cost.clone().requires_grad_()
    reference.topk_regression(c, 3).sum().backward()  # NaN gradients on the selected bins, 0 elsewhere
    assert (c.grad[0, :, 0, 0] != 0).nonzero().flatten().tolist() == [2, 3, 5]
    for k in (5, 6):  # a finite-only selection beyond the NaNs still follows the rule
        finite = cost.nan_to_num(nan=-5.0)
        torch.testing.assert_close(ops.topk_regression(finite, k), reference.topk_regression(finite, k))


@fused
def test_readme_example_fused_and_reference_agree_on_every_pixel():
    # the zero band x < d of the volume makes exact ties in columns 0 .. 15 of every row
    torch.manual_seed(0)
    left, right = torch.randn(2, 1, 48, 136, 240).unbind(0)
    vol = ops.gwc_volume(left, right, max_disp=48, num_groups=8, normalize=True)
    vol_ref = reference.gwc_volume(left, right, 48, 8, normalize=True)
    got = ops.topk_regression(vol.mean(1), k=2)
    want = reference.topk_regression(vol_ref.mean(1), k=2)
    assert (vol[..., :47] == 0).any()  # the band is really there
    diff = (got - want).abs()
    assert int((diff > 1e-4).sum()) == 0, f"{int((diff > 1e-4).sum())} pixels differ, by up to {float(diff.max())}"


@fused
@pytest.mark.parametrize("k", [1, 2, 3, 12])
def test_backward_at_ties_matches_the_reference(k):
    cost = tied_costs(torch.float64, seed=1)
    grad = torch.randn(2, 1, 5, 7, dtype=torch.float64, generator=torch.Generator().manual_seed(2))
    a = cost.clone().requires_grad_()
    b = cost.clone().requires_grad_()
    ops.topk_regression(a, k).backward(grad)
    reference.topk_regression(b, k).backward(grad)
    torch.testing.assert_close(a.grad, b.grad, rtol=0, atol=1e-12)
    # the gradient's support is exactly the rule's selection
    support = torch.zeros_like(cost, dtype=torch.bool).scatter_(1, spec_indices(cost, k), True)
    assert not (a.grad[~support] != 0).any()


@fused
def test_ties_are_thread_deterministic():
    cost = tied_costs(torch.float32, d=48, levels=4).repeat(1, 1, 40, 60)
    before = torch.get_num_threads()
    try:
        torch.set_num_threads(1)
        one = torch.ops.ghoststereo.topk_regression(cost, 2)
        torch.set_num_threads(2)
        two = torch.ops.ghoststereo.topk_regression(cost, 2)
    finally:
        torch.set_num_threads(before)
    assert torch.equal(one[0], two[0]) and torch.equal(one[1], two[1])

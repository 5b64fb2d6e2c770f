"""The reference ops against hand-built cases, independent of the fused kernels.

test_ops.py checks fused == reference; these tests pin the reference itself to the conventions
of ARCHITECTURE.md, so an error shared by both paths cannot pass.
"""

import math

import pytest
import torch

from ghoststereo import ops, reference


@pytest.fixture(params=["reference", "ops"])
def impl(request):
    return reference if request.param == "reference" else ops


def test_gwc_volume_peaks_at_the_true_shift(impl):
    # right is left shifted by 3 px: the left pixel x matches right pixel x - 3.
    torch.manual_seed(0)
    right = torch.randn(1, 4, 5, 20, dtype=torch.float64)
    left = torch.zeros_like(right)
    left[..., 3:] = right[..., :-3]
    vol = impl.gwc_volume(left, right, 8, 1, normalize=True)
    best = vol[0, 0, :, :, 8:].argmax(dim=0)
    assert torch.all(best == 3)
    # Normalised self-correlation: mean_c (v_c / (|v| + eps))^2 = (|v| / (|v| + eps))^2 / C.
    norm = right[0, :, :, 5:17].norm(dim=0)  # left x = 8..19 sees right x - 3
    expected = (norm / (norm + reference.NORM_EPS)) ** 2 / 4
    assert torch.allclose(vol[0, 0, 3, :, 8:], expected, rtol=1e-12, atol=0)


def test_gwc_volume_hand_values_and_zero_region(impl):
    left = torch.arange(1.0, 7.0, dtype=torch.float64).view(1, 2, 1, 3)  # channels [1,2,3], [4,5,6]
    right = torch.tensor([[[[1.0, 10.0, 100.0]], [[2.0, 20.0, 200.0]]]], dtype=torch.float64)
    vol = impl.gwc_volume(left, right, 5, 1)
    # out[d, x] = mean_c L[c, x] * R[c, x - d]
    expected = torch.zeros(5, 3, dtype=torch.float64)
    for d in range(5):
        for x in range(d, 3):
            expected[d, x] = (left[0, 0, 0, x] * right[0, 0, 0, x - d] + left[0, 1, 0, x] * right[0, 1, 0, x - d]) / 2
    assert torch.equal(vol[0, 0, :, 0, :], expected)
    assert expected[1, 2] == (3 * 10 + 6 * 20) / 2
    assert torch.all(vol[0, 0, 3:] == 0)  # D > W: whole planes are zero


def test_gwc_volume_groups_split_channels(impl):
    left = torch.tensor([1.0, 2.0, 3.0, 4.0], dtype=torch.float64).view(1, 4, 1, 1)
    vol = impl.gwc_volume(left, left, 1, 2)
    assert vol.flatten().tolist() == [(1 + 4) / 2, (9 + 16) / 2]


def test_topk_regression_hand_values(impl):
    cost = torch.tensor([0.0, 5.0, 1.0, 4.0, -3.0], dtype=torch.float64).view(1, 5, 1, 1)
    # top-2 are bins 1 (cost 5) and 3 (cost 4): softmax weights e/(1+e), 1/(1+e).
    p1 = math.e / (1 + math.e)
    assert impl.topk_regression(cost, 2).item() == pytest.approx(p1 * 1 + (1 - p1) * 3, abs=1e-12)
    assert impl.topk_regression(cost, 1).item() == pytest.approx(1.0)
    w = torch.softmax(cost.flatten(), 0)
    assert impl.topk_regression(cost, 5).item() == pytest.approx(
        float((w * torch.arange(5.0, dtype=torch.float64)).sum()), abs=1e-12
    )


def test_context_upsample_matches_the_loop_formula(impl):
    torch.manual_seed(1)
    disp = torch.randn(1, 1, 3, 4, dtype=torch.float64)
    weights = torch.randn(1, 9, 6, 8, dtype=torch.float64)
    out = impl.context_upsample(disp, weights)
    s = 2
    for yy in range(6):
        for xx in range(8):
            total = 0.0
            for k in range(9):
                y, x = yy // s + k // 3 - 1, xx // s + k % 3 - 1
                if 0 <= y < 3 and 0 <= x < 4:
                    total += float(weights[0, k, yy, xx] * disp[0, 0, y, x])
            assert out[0, 0, yy, xx].item() == pytest.approx(total, abs=1e-12)

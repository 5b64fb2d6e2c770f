"""Hand-computed values for the two-scale smooth-L1 loss."""

import math

import pytest
import torch

from ghoststereo.losses import (
    cost_distribution_loss,
    disparity_mask,
    downsample_disparity,
    masked_smooth_l1,
    stereo_loss,
)


def test_full_term_hand_values():
    gt = torch.tensor([[[1.0, 2.0], [0.0, 200.0]]])
    pred = torch.tensor([[[1.5, 4.0], [7.0, 7.0]]])
    # valid: gt 1 (err 0.5 -> 0.5*0.25 = 0.125) and gt 2 (err 2 -> 2 - 0.5 = 1.5); gt 0 and 200 masked
    total, parts = stereo_loss(pred, None, gt, max_disp=192)
    assert total.item() == pytest.approx((0.125 + 1.5) / 2)
    assert parts["full"].item() == pytest.approx(0.8125)
    assert "quarter" not in parts


def _two_scale_case():
    gt = torch.full((1, 8, 8), 5.0)
    gt[0, 0, 0] = 10.0
    gt[0, 0, 4] = 20.0
    gt[0, 4, 0] = 0.0  # invalid at both scales
    gt[0, 4, 4] = 192.0  # invalid: the upper bound is strict
    full = gt + 3.0  # smooth-L1 of an error of 3 is 2.5
    quarter = torch.tensor([[[10.5, 23.0], [50.0, 50.0]]])
    return full, quarter, gt


def test_two_scale_hand_values():
    full, quarter, gt = _two_scale_case()
    total, parts = stereo_loss(full, quarter, gt, max_disp=192)
    # quarter gt is gt[::4, ::4] = [[10, 20], [0, 192]], NOT divided by 4: errors 0.5 and 3 on the valid two
    assert parts["full"].item() == pytest.approx(2.5)
    assert parts["quarter"].item() == pytest.approx((0.125 + 2.5) / 2)
    assert total.item() == pytest.approx(2.5 + 0.3 * 1.3125)


def test_weights_and_inclusive_bound():
    full, quarter, gt = _two_scale_case()
    total, parts = stereo_loss(full, quarter, gt, max_disp=193, weights=(2.0, 0.5))
    # gt 192 now valid: quarter error there 50 - 192 = -142 -> 141.5
    assert parts["quarter"].item() == pytest.approx((0.125 + 2.5 + 141.5) / 3)
    assert total.item() == pytest.approx(2.0 * 2.5 + 0.5 * (0.125 + 2.5 + 141.5) / 3)


def test_extra_valid_mask_applies_at_both_scales():
    full, quarter, gt = _two_scale_case()
    valid = torch.ones_like(gt, dtype=torch.bool)
    valid[0, 0, 4] = False  # removes gt 20 from the quarter term and one pixel from the full term
    total, parts = stereo_loss(full, quarter, gt, valid=valid, max_disp=192)
    assert parts["quarter"].item() == pytest.approx(0.125)
    assert parts["full"].item() == pytest.approx(2.5)


def test_gradient_and_empty_mask():
    gt = torch.zeros(1, 4, 4)
    full = torch.ones(1, 4, 4, requires_grad=True)
    quarter = torch.ones(1, 1, 1, requires_grad=True)
    total, _ = stereo_loss(full, quarter, gt)
    assert total.item() == 0.0
    total.backward()
    assert torch.count_nonzero(full.grad) == 0 and full.grad is not None

    gt = torch.full((1, 4, 4), 2.0)
    full = torch.full((1, 4, 4), 2.5, requires_grad=True)
    total, _ = stereo_loss(full, None, gt)
    total.backward()
    # d/dpred of mean 0.5 e^2 over 16 pixels is e / 16
    assert torch.allclose(full.grad, torch.full_like(full, 0.5 / 16))


def test_helpers_and_bad_input():
    gt = torch.tensor([[[0.0, 1.0, float("inf"), float("nan"), 191.9, 192.0]]])
    assert disparity_mask(gt, 192).tolist() == [[[False, True, False, False, True, False]]]
    d = torch.arange(64.0).view(1, 8, 8)
    assert torch.equal(downsample_disparity(d, (2, 2)), d[:, ::4, ::4])
    with pytest.raises(ValueError, match="weights"):
        stereo_loss(torch.ones(1, 4, 4), None, torch.ones(1, 4, 4), weights=(1.0,))
    with pytest.raises(ValueError, match="gt"):
        stereo_loss(torch.ones(1, 4, 4), None, torch.ones(1, 4, 8))
    with pytest.raises(ValueError, match="pred/gt/mask"):
        masked_smooth_l1(torch.ones(2), torch.ones(3), torch.ones(3, dtype=torch.bool))


def test_cost_distribution_hand_values():
    # 3 bins, quarter 1 x 2 from a full 4 x 8 ground truth: a bin is 4 full-resolution pixels.
    cost = torch.tensor([[[[0.0, 0.0]], [[math.log(2.0), 0.0]], [[0.0, 0.0]]]])  # (1, 3, 1, 2)
    gt = torch.zeros(1, 4, 8)
    gt[0, 0, 0] = 5.0  # bin 1.25: 3/4 on bin 1 (p 1/2), 1/4 on bin 2 (p 1/4)
    gt[0, 0, 4] = 8.0  # bin 2.0, the last bin: all on bin 2 (p 1/3)
    first = -(0.75 * math.log(0.5) + 0.25 * math.log(0.25))
    assert cost_distribution_loss(cost, gt, max_disp=12).item() == pytest.approx(
        (first - math.log(1 / 3)) / 2, rel=1e-6
    )
    # valid drops the first pixel; max_disp 8 drops the second (gt 8 is not < 8), as in the smooth-L1 terms.
    valid = torch.ones(1, 4, 8, dtype=torch.bool)
    valid[0, 0, 0] = False
    assert cost_distribution_loss(cost, gt, valid, max_disp=12).item() == pytest.approx(-math.log(1 / 3), rel=1e-6)
    assert cost_distribution_loss(cost, gt, max_disp=8).item() == pytest.approx(first, rel=1e-6)
    # past the last bin's centre (bin 2.5 of 3) the target is the last bin, the most top-2 regression reaches
    gt[0, 0, 4] = 10.0
    assert cost_distribution_loss(cost, gt, valid, max_disp=12).item() == pytest.approx(-math.log(1 / 3), rel=1e-6)


def test_cost_distribution_target_regresses_exactly_and_gradient():
    # The two-hot target is the loss's minimum, and top-2 regression of it gives the ground truth back.
    from ghoststereo.reference import topk_regression

    gt_q = torch.tensor([[[0.25, 3.5], [6.75, 2.0]]])  # in bins
    bins = 8
    target = torch.zeros(1, bins, 2, 2)
    low = gt_q.floor()
    target.scatter_(1, low.long()[:, None], (1 - (gt_q - low))[:, None])
    target.scatter_add_(1, (low.long() + 1)[:, None], (gt_q - low)[:, None])
    logits = torch.log(target.clamp_min(1e-12)).requires_grad_(True)
    gt = gt_q.repeat_interleave(4, -1).repeat_interleave(4, -2) * 4
    loss = cost_distribution_loss(logits, gt, max_disp=4 * bins)
    entropy = -(target * torch.log(target.clamp_min(1e-12))).sum(1).mean()
    assert loss.item() == pytest.approx(entropy.item(), abs=1e-5)
    loss.backward()
    assert logits.grad.abs().max().item() < 1e-6  # softmax == target: a stationary point
    assert torch.allclose(topk_regression(logits.detach(), 2)[:, 0], gt_q, atol=1e-5)

    cost = torch.randn(2, 8, 3, 5, dtype=torch.float64, requires_grad=True)
    gt = torch.rand(2, 12, 20, dtype=torch.float64) * 30
    torch.autograd.gradcheck(lambda c: cost_distribution_loss(c, gt, max_disp=32), (cost,))


def test_cost_distribution_empty_mask_and_bad_input():
    cost = torch.zeros(1, 4, 2, 2, requires_grad=True)
    loss = cost_distribution_loss(cost, torch.zeros(1, 8, 8))
    assert loss.item() == 0.0
    loss.backward()
    assert cost.grad is not None and torch.count_nonzero(cost.grad) == 0
    with pytest.raises(ValueError, match="cost"):
        cost_distribution_loss(torch.zeros(1, 1, 2, 2), torch.zeros(1, 8, 8))
    with pytest.raises(ValueError, match="gt"):
        cost_distribution_loss(torch.zeros(2, 4, 2, 2), torch.zeros(1, 8, 8))
    with pytest.raises(ValueError, match="valid"):
        cost_distribution_loss(torch.zeros(1, 4, 2, 2), torch.zeros(1, 8, 8), torch.ones(1, 8, 4, dtype=torch.bool))

"""Hand-computed values for the two-scale smooth-L1 loss."""

import pytest
import torch

from ghoststereo.losses import disparity_mask, downsample_disparity, masked_smooth_l1, stereo_loss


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
    gt[0, 4, 0] = 0.0      # invalid at both scales
    gt[0, 4, 4] = 192.0    # invalid: the upper bound is strict
    full = gt + 3.0        # smooth-L1 of an error of 3 is 2.5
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

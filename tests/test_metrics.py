import math

import numpy as np
import pytest
import torch

from ghoststereo import metrics
from ghoststereo.metrics import MetricAccumulator, Protocol, evaluate_batch, get_protocol

# 2 x 4 image, hand-computed: gt and pred chosen so each threshold splits differently.
GT = np.array([[10.0, 100.0, 50.0, 0.0], [192.0, 20.0, np.inf, 4.0]], np.float32)
PRED = np.array([[10.5, 104.0, 56.0, 7.0], [180.0, 23.5, 3.0, 4.0]], np.float32)
# errors: 0.5, 4.0, 6.0, (gt 0), 12.0, 3.5, (gt inf), 0.0


def test_valid_mask_rule():
    m = metrics.valid_mask(GT)
    np.testing.assert_array_equal(m, [[True, True, True, False], [False, True, False, True]])
    m = metrics.valid_mask(GT, inclusive=True)
    assert m[1, 0]
    m = metrics.valid_mask(GT, max_disp=None)
    assert m[1, 0] and not m[1, 2] and not m[0, 3]
    m = metrics.valid_mask(torch.from_numpy(GT), max_disp=50)
    np.testing.assert_array_equal(m, [[True, False, False, False], [False, True, False, True]])


def test_epe_bad_d1_by_hand():
    m = metrics.valid_mask(GT)  # pixels: 10, 100, 50, 20, 4 -> errors 0.5, 4, 6, 3.5, 0
    assert metrics.epe(PRED, GT, m) == pytest.approx((0.5 + 4 + 6 + 3.5 + 0) / 5)
    assert metrics.bad(PRED, GT, m, 3.0) == pytest.approx(100 * 3 / 5)
    assert metrics.bad(PRED, GT, m, 4.0) == pytest.approx(100 * 1 / 5)  # strict: 4.0 is not > 4.0
    assert metrics.bad(PRED, GT, m, 0.5) == pytest.approx(100 * 3 / 5)
    # D1: err > 3 and err > 5 % gt: 100 -> 4 < 5 (no), 50 -> 6 > 2.5 (yes), 20 -> 3.5 > 1 (yes)
    assert metrics.d1(PRED, GT, m) == pytest.approx(100 * 2 / 5)


def test_tensor_inputs_and_leading_dims():
    m = metrics.valid_mask(GT)
    a = metrics.epe(torch.from_numpy(PRED)[None], torch.from_numpy(GT)[None, None], torch.from_numpy(m))
    assert a == pytest.approx(metrics.epe(PRED, GT, m))
    half = metrics.epe(torch.from_numpy(PRED).bfloat16(), GT, m)  # autocast output
    assert half == pytest.approx(metrics.epe(PRED, GT, m), abs=0.5)


def test_non_finite_prediction_counts_as_error():
    m = metrics.valid_mask(GT)
    p = PRED.copy()
    p[1, 3] = np.nan  # was exact
    assert metrics.bad(p, GT, m, 3.0) == pytest.approx(100 * 4 / 5)
    assert metrics.d1(p, GT, m) == pytest.approx(100 * 3 / 5)
    assert metrics.epe(p, GT, m) == math.inf


def test_errors_and_empty_mask():
    m = metrics.valid_mask(GT)
    with pytest.raises(ValueError, match="shapes"):
        metrics.epe(PRED[:, :3], GT, m)
    with pytest.raises(ValueError, match="bool"):
        metrics.epe(PRED, GT, m.astype(np.uint8))
    with pytest.raises(ValueError, match="not finite"):
        metrics.epe(PRED, GT, np.ones_like(m))
    empty = np.zeros_like(m)
    assert math.isnan(metrics.epe(PRED, GT, empty)) and math.isnan(metrics.d1(PRED, GT, empty))
    with pytest.raises(ValueError, match="threshold"):
        metrics.bad(PRED, GT, m, -1)


def test_protocol_presets_and_describe():
    sf = get_protocol("sceneflow")
    assert sf.max_disp == 192 and not sf.inclusive and sf.averaging == "per_image" and sf.primary == "epe"
    k = get_protocol("kitti15")
    assert k.primary == "d1" and k.averaging == "pooled" and k.max_disp is None and k.name == "kitti15"
    mb = get_protocol("middlebury")
    assert mb.primary == "bad2.0" and mb.pixels == "noc" and "H" in mb.resolution
    e = get_protocol("eth3d")
    assert e.primary == "bad1.0" and e.pixels == "noc"
    line = sf.describe()
    assert "\n" not in line and "0 < gt < 192" in line and "per-image" in line and "pixels=all" in line
    assert "<=" in sf.with_(inclusive=True).describe()
    assert "pooled" in k.describe()
    with pytest.raises(ValueError, match="pixels"):
        Protocol(pixels="occ")
    with pytest.raises(ValueError, match="metric"):
        Protocol(metrics=("rmse",))
    with pytest.raises(ValueError, match="unknown protocol"):
        get_protocol("nope")


def test_protocol_mask_noc_and_valid():
    noc = np.array([[True, False, True, True], [True, True, True, False]])
    p = get_protocol("sceneflow", pixels="noc")
    np.testing.assert_array_equal(p.mask(GT, noc=noc), [[True, False, True, False], [False, True, False, False]])
    with pytest.raises(ValueError, match="noc"):
        p.mask(GT)
    valid = np.ones_like(noc)
    valid[0, 0] = False
    assert not get_protocol("sceneflow").mask(GT, valid=valid)[0, 0]


def test_per_image_vs_pooled_by_hand():
    # image A: 1 scored pixel, wrong; image B: 3 scored pixels, all right.
    gt_a = np.array([[10.0, 0.0], [0.0, 0.0]], np.float32)
    pr_a = np.array([[20.0, 0.0], [0.0, 0.0]], np.float32)
    gt_b = np.array([[10.0, 10.0], [10.0, 0.0]], np.float32)
    pr_b = gt_b.copy()
    gt_c = np.zeros((2, 2), np.float32)  # nothing to score
    per = Protocol(name="t", metrics=("epe", "bad3.0"), averaging="per_image")
    pooled = per.with_(averaging="pooled")
    s = evaluate_batch([pr_a, pr_b, gt_c], [gt_a, gt_b, gt_c], per, names=["a", "b", "c"])
    assert s["epe"] == pytest.approx((10.0 + 0.0) / 2) and s["bad3.0"] == pytest.approx((100 + 0) / 2)
    assert s["images"] == 2 and s["images_empty"] == 1 and s["pixels"] == 4
    assert [r["name"] for r in s["rows"]] == ["a", "b", "c"] and math.isnan(s["rows"][2]["epe"])
    s = evaluate_batch(np.stack([pr_a, pr_b]), np.stack([gt_a, gt_b]), pooled)
    assert s["epe"] == pytest.approx(10.0 / 4) and s["bad3.0"] == pytest.approx(25.0)
    assert "pooled" in s["protocol"]


def test_accumulator_batches_and_reset():
    acc = MetricAccumulator(get_protocol("sceneflow"))
    preds = torch.from_numpy(np.stack([PRED, PRED]))[:, None]
    gts = torch.from_numpy(np.stack([GT, GT]))[:, None]
    rows = acc.update_batch(preds, gts)
    assert len(rows) == 2 and len(acc) == 2 and rows[0]["pixels"] == 5
    s = acc.summary()
    assert s["epe"] == pytest.approx(2.8) and s["d1"] == pytest.approx(40.0)
    assert "_sums" not in acc.rows[0]
    acc.reset()
    assert len(acc) == 0 and math.isnan(acc.summary()["epe"])
    with pytest.raises(ValueError, match="protocol"):
        MetricAccumulator("sceneflow")


@pytest.mark.parametrize("averaging", ["per_image", "pooled"])
def test_totals_of_shards_add_up_to_the_whole_set(averaging):
    # Three images of different sizes scored by two "ranks"; their totals summed key by key give the
    # summary of one accumulator over all three (what a DDP all-reduce of the totals relies on).
    rng = np.random.default_rng(3)
    gts = [rng.uniform(1, 60, (h, w)).astype(np.float32) for h, w in ((4, 6), (5, 3), (2, 2))]
    preds = [g + rng.normal(0, 4, g.shape).astype(np.float32) for g in gts]
    gts.append(np.zeros((3, 3), np.float32))  # nothing to score
    preds.append(np.zeros((3, 3), np.float32))
    proto = Protocol(name="t", metrics=("epe", "d1", "bad2.0"), averaging=averaging)
    whole, shard_a, shard_b = MetricAccumulator(proto), MetricAccumulator(proto), MetricAccumulator(proto)
    for i, (p, g) in enumerate(zip(preds, gts)):
        whole.update(p, g)
        (shard_a if i % 2 == 0 else shard_b).update(p, g)
    ta, tb = shard_a.totals(), shard_b.totals()
    assert set(ta) == {"epe", "d1", "bad2.0", "images", "images_empty", "pixels"}
    assert (ta["images"], tb["images"], tb["images_empty"]) == (2, 1, 1)
    summed = {k: ta[k] + tb[k] for k in ta}
    got, want = metrics.summary_from_totals(proto, summed), whole.summary()
    assert got.keys() == want.keys() and got["images"] == 3 and got["images_empty"] == 1
    for n in proto.metrics:
        assert got[n] == pytest.approx(want[n], rel=1e-12)
    rows = whole.rows[:3]
    if averaging == "per_image":
        assert want["epe"] == pytest.approx(sum(r["epe"] for r in rows) / 3, rel=1e-12)
    else:
        assert want["epe"] == pytest.approx(sum(r["epe"] * r["pixels"] for r in rows) / want["pixels"], rel=1e-12)
    assert math.isnan(metrics.summary_from_totals(proto, MetricAccumulator(proto).totals())["epe"])
    with pytest.raises(ValueError, match="totals"):
        metrics.summary_from_totals(proto, {"epe": 1.0})

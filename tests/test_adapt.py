"""Self-supervised adaptation: its loss terms against hand values, the proxy filter, ``adapt`` and the CLI."""

import json
import math

import numpy as np
import pytest
import torch
from PIL import Image

from ghoststereo import adapt_losses as L
from ghoststereo import cli
from ghoststereo.adapt import (
    AdaptConfig,
    adapt,
    adapt_with_report,
    adapting_method,
    filter_ambiguous,
    filter_disagreement,
    filter_proxy,
    fuse_proxy,
    proxy_labels,
)

# ---- loss terms ----------------------------------------------------------------------------------


def test_warp_integer_shift_lands_exactly():
    torch.manual_seed(0)
    left = torch.rand(1, 3, 6, 20)
    k = 3
    right = torch.zeros_like(left)
    right[..., : 20 - k] = left[..., k:]  # right(x) = left(x + k): a surface at disparity k
    warped, inside = L.warp_right(right, torch.full((1, 6, 20), float(k)))
    assert inside[0, 0].tolist() == [x >= k for x in range(20)]
    assert torch.allclose(warped[..., k:], left[..., k:], atol=1e-6)


def test_warp_sub_pixel_shift_on_a_ramp_and_with_an_offset():
    x = torch.arange(16, dtype=torch.float32)
    left = (0.02 * x + 0.1).expand(1, 3, 4, 16).contiguous()
    right = (0.02 * (x + 2.5) + 0.1).expand(1, 3, 4, 16).contiguous()
    warped, inside = L.warp_right(right, torch.full((1, 4, 16), 2.5))
    assert inside[0, 0].tolist() == [c >= 2.5 for c in range(16)]
    assert torch.allclose(warped[..., 3:], left[..., 3:], atol=1e-6)
    # a crop of the left image starting at column 4 finds its matches in the full-width right rows
    warped, inside = L.warp_right(right, torch.full((1, 4, 8), 2.5), x_offset=4)
    assert bool(inside.all())
    assert torch.allclose(warped, left[..., 4:12], atol=1e-6)
    with pytest.raises(ValueError, match="disp"):
        L.warp_right(right, torch.zeros(1, 4, 16), x_offset=1)


def test_warp_gradient_reaches_the_disparity():
    right = torch.linspace(0, 1, 16).expand(1, 1, 2, 16).contiguous()
    d = torch.full((1, 2, 16), 1.5, requires_grad=True)
    warped, _ = L.warp_right(right, d)
    warped.sum().backward()
    # d(right(x - d))/dd = -slope of the ramp
    assert torch.allclose(d.grad[..., 4:], torch.full((1, 2, 12), -1 / 15), atol=1e-5)


def test_ssim_identical_is_one_and_constants_by_hand():
    torch.manual_seed(1)
    a = torch.rand(2, 3, 9, 11)
    assert torch.allclose(L.ssim(a, a), torch.ones_like(a), atol=1e-6)
    x, y = torch.full((1, 1, 5, 5), 0.2), torch.full((1, 1, 5, 5), 0.6)
    c1 = L.SSIM_C1
    expect = (2 * 0.2 * 0.6 + c1) / (0.2**2 + 0.6**2 + c1)  # no variance: the structure factor is 1
    assert torch.allclose(L.ssim(x, y), torch.full_like(x, expect), atol=1e-4)
    assert float(L.ssim(a, 1 - a).mean()) < 0.5


def test_photometric_error_by_hand():
    x, y = torch.full((1, 3, 5, 5), 0.2), torch.full((1, 3, 5, 5), 0.6)
    s = (2 * 0.2 * 0.6 + L.SSIM_C1) / (0.2**2 + 0.6**2 + L.SSIM_C1)
    err = L.photometric_error(x, y, alpha=0.85)
    assert err.shape == (1, 5, 5)
    assert torch.allclose(err, torch.full((1, 5, 5), 0.85 * (1 - s) / 2 + 0.15 * 0.4), atol=1e-4)
    assert torch.allclose(L.photometric_error(x, y, alpha=0.0), torch.full((1, 5, 5), 0.4), atol=1e-6)
    assert float(L.photometric_error(x, x).abs().max()) < 1e-6
    with pytest.raises(ValueError, match="alpha"):
        L.photometric_error(x, y, alpha=1.5)


def test_smoothness_constant_is_zero_and_hand_values():
    img = torch.rand(1, 3, 4, 6)
    assert float(L.smoothness(torch.full((1, 4, 6), 7.0), img)) == 0.0
    d = torch.tensor([[[1.0, 2.0, 4.0], [1.0, 2.0, 4.0]]])
    flat = torch.zeros(1, 3, 2, 3)
    assert math.isclose(float(L.smoothness(d, flat)), (1 + 2) / 2 / (7 / 3), rel_tol=1e-6)
    edge = flat.clone()
    edge[..., 2] = 0.5  # an image edge between columns 1 and 2 damps that step by exp(-10 * 0.5)
    assert math.isclose(float(L.smoothness(d, edge)), (1 + 2 * math.exp(-5)) / 2 / (7 / 3), rel_tol=1e-6)
    # a uniformly scaled map scores the same: shrinking every disparity does not lower the term
    assert math.isclose(float(L.smoothness(3 * d, edge)), float(L.smoothness(d, edge)), rel_tol=1e-6)
    mask = torch.tensor([[[True, True, False], [True, True, False]]])
    assert math.isclose(float(L.smoothness(d, flat, mask=mask)), 1 / (7 / 3), rel_tol=1e-6)


def test_occlusion_mask_by_hand():
    d = torch.ones(1, 1, 8)
    d[..., 5:7] = 4.0  # a nearer surface at x = 5, 6 lands on right columns 1, 2
    occ = L.occlusion_mask(d)
    assert occ[0, 0].tolist() == [False, False, False, True, True, False, False, False]


def test_masked_mean_empty_is_attached_zero():
    v = torch.ones(2, 3, requires_grad=True)
    out = L.masked_mean(v, torch.zeros(2, 3, dtype=torch.bool))
    assert float(out.detach()) == 0.0 and out.requires_grad
    assert float(L.masked_mean(torch.tensor([1.0, 3.0, 5.0]), torch.tensor([True, False, True]))) == 3.0


# ---- proxy filter ------------------------------------------------------------------------------


def test_filter_proxy_on_a_hand_made_sgbm_output():
    inf = np.inf
    dl = np.array([[inf, 1, 2, 2, 2, 5, 2, 0]], np.float32)
    dr = np.full((1, 8), 2.0, np.float32)
    out = filter_proxy(dl, dr, lr_tau=0.5)
    kept = np.isfinite(out[0])
    # x=0 unknown, x=1 disagrees by 1 px, x=5 disagrees by 3, x=7 has d = 0
    assert kept.tolist() == [False, False, True, True, True, False, True, False]
    assert np.all(out[0][kept] == 2)
    assert np.isfinite(filter_proxy(dl, dr, lr_tau=1.0)[0]).tolist()[1]  # within 1 px it passes
    assert not np.isfinite(filter_proxy(dl, dr, lr_tau=0.5, max_disp=2)).any()


def test_filter_disagreement_on_a_hand_made_periodic_mismatch():
    inf = np.inf
    # SGBM one period (8 px) off on x=2..3, no label on x=5, the network's own guess unknown on x=6
    proxy = np.array([[10, 10.5, 18, 18.2, 11, inf, 10]], np.float32)
    net = np.array([[10, 10, 10, 10, 10, 10, np.nan]], np.float32)
    out = filter_disagreement(proxy, net, 3.0)
    assert np.isfinite(out[0]).tolist() == [True, True, False, False, True, False, False]
    assert out[0][:2].tolist() == [10, 10.5] and out[0][4] == 11
    assert np.isfinite(filter_disagreement(proxy, net, 8.5)[0]).tolist()[2:4] == [True, True]
    with pytest.raises(ValueError, match="reference"):
        filter_disagreement(proxy, net[:, :3], 3.0)


def _views(texture: np.ndarray, d: int):
    """(left, right) (1, 3, H, W) tensors in [0, 1] of a fronto-parallel surface at disparity d."""
    left = torch.from_numpy(texture[:, :-d]).float()
    right = torch.from_numpy(texture[:, d:]).float()  # right(x) = left(x + d)
    return left.expand(1, 3, *left.shape).contiguous(), right.expand(1, 3, *right.shape).contiguous()


def test_filter_ambiguous_drops_a_wrong_period_and_keeps_a_correction():
    h, w, d, period = 24, 96, 6, 8
    # a periodic texture: one period off is as good a match as the truth, so the label is dropped
    stripes = np.tile((0.5 + 0.4 * np.sin(2 * np.pi * np.arange(w + d) / period))[None], (h, 1))
    left, right = _views(stripes, d)
    truth = np.full((h, w), float(d), np.float32)
    wrong_period = truth + period
    out = filter_ambiguous(wrong_period, truth, left, right, ratio=0.5)
    assert not np.isfinite(out[:, 30:]).any()
    # a random texture: the network 5 px off, the proxy right; the proxy explains the images far better
    noise = np.random.default_rng(0).random((h, w + d))
    left, right = _views(noise, d)
    out = filter_ambiguous(truth, truth + 5, left, right, ratio=0.5)
    assert np.isfinite(out[:, 30:-8]).all() and np.all(out[:, 30:-8] == d)
    # a wrong proxy against a right network is dropped; labels that agree within 2 px are always kept
    assert not np.isfinite(filter_ambiguous(truth + 5, truth, left, right, 0.5)[:, 30:-8]).any()
    agree = filter_ambiguous(truth + 1.5, truth, left, right, ratio=0.5)
    assert np.all(agree[:, 12:] == d + 1.5)
    with pytest.raises(ValueError, match="reference"):
        filter_ambiguous(truth, truth[:, :10], left, right, 0.5)


@pytest.mark.shipped_weights
@pytest.mark.filterwarnings("ignore:the search range")
def test_disagreement_filter_is_applied_to_the_proxy(shipped):
    left, right, _ = _shifted_pair()
    cov = [
        adapt_with_report(
            shipped,
            [(left, right)],
            AdaptConfig(steps=1, eval_every=0, crop=(64, 128), proxy_ambiguity=None, proxy_max_disagreement=t),
        )[1]["proxy"][0]["coverage"]
        for t in (None, 1e-3)
    ]
    assert cov[0] > 0.3 and cov[1] < 0.05


def test_config_rejects_bad_fields():
    for kw, name in (
        (dict(steps=0), "steps"),
        (dict(lr=0), "lr"),
        (dict(trainable=("head", "x")), "trainable"),
        (dict(photometric_weight=0, proxy_weight=0), "photometric_weight"),
        (dict(crop=(16, 64)), "crop"),
        (dict(proxy="x"), "proxy"),
        (dict(holdout_fraction=0.9), "holdout_fraction"),
        (dict(proxy_max_disagreement=0), "proxy_max_disagreement"),
        (dict(proxy_ambiguity=0), "proxy_ambiguity"),
        (dict(proxy_ambiguity=1.5), "proxy_ambiguity"),
        (dict(anchor_weight=-0.1), "anchor_weight"),
    ):
        with pytest.raises(ValueError, match=name):
            AdaptConfig(**kw)


def test_sgbm_proxy_labels_cover_the_left_border():
    pytest.importorskip("cv2")
    from ghoststereo import classical

    rng = np.random.default_rng(5)
    right = (rng.random((40, 200)) * 255).astype(np.uint8)
    left = np.ascontiguousarray(np.roll(right, 7, axis=1))  # every left pixel x >= 7 matches right x - 7
    raw = classical.sgbm(left, right, max_disp=32, block_size=5, mode="3way")
    assert not np.isfinite(raw[:, :20]).any()  # OpenCV leaves its first numDisparities columns empty
    labels = proxy_labels(left, right, AdaptConfig(proxy_block=5), 32)
    strip = labels[5:-5, 8:32]
    assert np.isfinite(strip).mean() > 0.9 and np.all(np.abs(strip[np.isfinite(strip)] - 7) <= 1)
    assert not np.isfinite(labels[:, :5]).any()  # their match lies outside the right view: the check drops them


def test_fuse_proxy_takes_the_finite_labels_and_the_network_elsewhere():
    disp = np.arange(12, dtype=np.float32).reshape(3, 4)
    labels = np.full((3, 4), np.inf, np.float32)
    labels[0, 1], labels[2, 3] = 7.25, 0.5
    got = fuse_proxy(disp, labels, holes="network")
    want = disp.copy()
    want[0, 1], want[2, 3] = 7.25, 0.5
    np.testing.assert_array_equal(got, want)
    assert got.dtype == np.float32 and np.all(disp == np.arange(12).reshape(3, 4))  # the input is not written
    np.testing.assert_array_equal(fuse_proxy(disp, None), disp)  # no proxy: the network's disparity
    with pytest.raises(ValueError, match="labels"):
        fuse_proxy(disp, labels[:, :3])


def test_fuse_proxy_blends_the_network_with_the_background_fill_in_the_holes():
    # background at 2 px, a nearer bar (6 px) at columns 8-10 landing on right columns 2-4. SGBM left columns
    # 4-6 without a label and the network pulled them towards the bar (3 px): columns 5 and 6 then land on
    # right columns 2 and 3 under the bar, so they are occluded and take the farther of the network and the
    # background fill (2 px, the run's farther neighbouring label); column 4 lands on column 1, where nothing
    # nearer lands, and takes the mean of the two.
    labels = np.full((2, 14), 2.0, np.float32)
    labels[:, 8:11] = 6.0
    labels[:, 4:7] = np.inf
    net = labels.copy()
    net[:, 4:7] = 3.0
    net[1, 5] = 1.5  # an occluded pixel where the network is already farther than the background fill
    got = fuse_proxy(net, labels)
    want = labels.copy()
    want[:, 4] = 2.5
    want[:, 5:7] = 2.0
    want[1, 5] = 1.5
    np.testing.assert_array_equal(got, want)
    np.testing.assert_array_equal(fuse_proxy(net, labels, holes="network")[:, 4:7], net[:, 4:7])
    # a run of holes longer than max_run (here 3 > 2) keeps the network: a row's fill reaches too far there
    np.testing.assert_array_equal(fuse_proxy(net, labels, max_run=2)[:, 4:7], net[:, 4:7])
    with pytest.raises(ValueError, match="max_run"):
        fuse_proxy(net, labels, max_run=-1)
    np.testing.assert_array_equal(fuse_proxy(net, np.full_like(labels, np.inf)), net)  # no label: the network
    with pytest.raises(ValueError, match="holes"):
        fuse_proxy(net, labels, holes="background")


@pytest.mark.shipped_weights
@pytest.mark.filterwarnings("ignore:the search range")
def test_predict_adapt_fused_output_is_the_kept_labels_and_the_adapted_network_elsewhere(shipped):
    from ghoststereo import geometry
    from ghoststereo.adapt import BLEND_MAX_RUN, _hole_run_length

    left, right, _ = _shifted_pair()
    cfg = AdaptConfig(steps=2, crop=(64, 128), eval_every=0)
    net, report = adapt_with_report(shipped, [(left, right)], cfg)  # the same seeded run the method makes
    labels, kept, checked = (report[k][0] for k in ("output_labels", "proxy_labels", "checked_labels"))
    assert labels.shape == left.shape[:2] and 0.1 < np.isfinite(labels).mean() < 1.0
    # the left-right-checked labels, minus what the ambiguity filter dropped: more of them at the output's
    # milder ratio (0.8) than at the training's (0.5)
    assert np.all(np.isfinite(checked)[np.isfinite(labels)]) and np.all(np.isfinite(labels)[np.isfinite(kept)])
    assert np.isfinite(kept).sum() < np.isfinite(labels).sum() <= np.isfinite(checked).sum()
    alone = adapting_method(shipped, cfg, progress=False, fuse=False).fn(left, right)
    fused = adapting_method(shipped, cfg, progress=False, fuse=True)
    assert "fused proxy" in fused.name
    got = fused.fn(left, right)
    have = np.isfinite(labels)
    np.testing.assert_array_equal(got[have], labels[have])
    np.testing.assert_array_equal(got, fuse_proxy(alone, labels))  # the blend of the network alone
    hidden = geometry.occluded(np.where(have, labels, alone)) & ~have
    assert np.all(got[hidden] <= alone[hidden])  # occlusions only move towards the background
    far = ~have & (_hole_run_length(have) > BLEND_MAX_RUN)  # long runs without a label keep the network
    np.testing.assert_array_equal(got[far], alone[far])
    assert np.abs(got - alone)[have].max() > 0.1  # the labels change something, or this test shows nothing
    # without a proxy there is nothing to fuse: the network's disparity
    none = AdaptConfig(steps=2, crop=(64, 128), eval_every=0, proxy="none")
    np.testing.assert_array_equal(
        adapting_method(shipped, none, progress=False, fuse=True).fn(left, right),
        adapting_method(shipped, none, progress=False, fuse=False).fn(left, right),
    )


@pytest.mark.shipped_weights
@pytest.mark.filterwarnings("ignore:the search range")
def test_predict_adapt_with_the_lr_check_adapts_once_per_pair(shipped, monkeypatch):
    from ghoststereo import adapt as A
    from ghoststereo import geometry, predict

    left, right, _ = _shifted_pair()
    cfg = AdaptConfig(steps=2, crop=(64, 128), eval_every=0)
    calls = []
    real = A.adapt_with_report
    monkeypatch.setattr(A, "adapt_with_report", lambda *a, **k: calls.append(1) or real(*a, **k))
    method = adapting_method(shipped, cfg, progress=False, fuse=True)
    got = predict.lr_checked_method(method, 1.0).fn(left, right)
    assert len(calls) == 1  # not a second adaptation on the mirrored pair
    net, report = real(shipped, [(left, right)], cfg)
    plain = predict.ghoststereo_method(net)
    fused = fuse_proxy(plain.fn(left, right), report["output_labels"][0])
    ok = geometry.left_right_consistent(fused, geometry.right_view_disparity(plain.fn, left, right, 0), 1.0)
    np.testing.assert_array_equal(got, np.where(ok, fused, np.inf))
    assert 0 < np.isinf(got).mean() < 0.5
    method.fn(left, right)  # the same pair again: the same adaptation, not a new one
    assert len(calls) == 1
    method.fn(left[:, ::-1].copy(), right[:, ::-1].copy())  # another pair: adapted from the start weights
    assert len(calls) == 2


@pytest.mark.shipped_weights
@pytest.mark.filterwarnings("ignore:the search range")
def test_anchor_keeps_the_unsupervised_pixels_near_the_unadapted_disparity(shipped):
    left, right, _ = _shifted_pair()
    ref = shipped.infer(left, right)
    drift = {}
    for w in (0.0, 10.0):
        cfg = AdaptConfig(
            steps=8, crop=(64, 128), eval_every=0, lr=1e-3, proxy="none", trainable="all", anchor_weight=w
        )
        net, report = adapt_with_report(shipped, [(left, right)], cfg)
        drift[w] = float(np.abs(net.infer(left, right) - ref).mean())
        anchor_terms = [h["anchor"] for h in report["losses"]]
        assert all(a == 0 for a in anchor_terms) if w == 0 else anchor_terms[-1] > 0
    assert drift[10.0] < 0.5 * drift[0.0], drift


@pytest.mark.shipped_weights
@pytest.mark.filterwarnings("ignore:the search range")
def test_anchor_source_fill_pulls_the_unlabelled_pixels_towards_the_labels_background_fill(shipped):
    from ghoststereo.adapt import _prepare
    from ghoststereo.classical import fill_holes

    left, right, _ = _shifted_pair()
    h, w = left.shape[:2]
    pairs = {}
    for source in ("network", "fill"):
        cfg = AdaptConfig(anchor_source=source)
        pairs[source] = _prepare(shipped, left, right, cfg, np.random.default_rng(0), torch.device("cpu"), 0)
    kept = pairs["fill"].labels.kept
    assert 0.1 < np.isfinite(kept).mean() < 1.0
    np.testing.assert_array_equal(pairs["fill"].anchor[0, :h, :w].numpy(), fill_holes(kept))
    np.testing.assert_array_equal(pairs["network"].anchor[0, :h, :w].numpy(), shipped.infer(left, right))
    # without a proxy there is nothing to fill from: the network's disparity
    cfg = AdaptConfig(anchor_source="fill", proxy="none")
    none = _prepare(shipped, left, right, cfg, np.random.default_rng(0), torch.device("cpu"), 0)
    np.testing.assert_array_equal(none.anchor[0, :h, :w].numpy(), shipped.infer(left, right))


# ---- adapt ---------------------------------------------------------------------------------------


def _shifted_pair(seed=1):
    from PIL import ImageFilter

    from ghoststereo.data.synthetic import SyntheticStereo

    s = SyntheticStereo(1, size=(64, 128), max_disp=24, seed=seed, photometric=False, num_layers=(2, 4))[0]
    rng = np.random.default_rng(seed)

    def camera(img, gain):
        # a domain shift the generator does not make: lens blur, a darker right exposure, sensor noise
        a = np.asarray(Image.fromarray(img).filter(ImageFilter.GaussianBlur(1.0)), np.float32)
        return np.clip(a * gain + rng.normal(0, 4, a.shape[:2] + (1,)), 0, 255).astype(np.uint8)

    return camera(s["left"], 1.0), camera(s["right"], 0.7), s["disp"]


@pytest.fixture
def shipped():
    from ghoststereo.models import load_pretrained

    return load_pretrained()


@pytest.mark.slow
@pytest.mark.shipped_weights
@pytest.mark.filterwarnings("ignore:the search range")
def test_adapt_lowers_the_error_and_leaves_the_model_untouched(shipped):
    left, right, gt = _shifted_pair()
    before = {k: v.clone() for k, v in shipped.state_dict().items()}
    epe0 = float(np.abs(shipped.infer(left, right) - gt).mean())
    # lr 3e-4: the default 1e-3 (tuned on real pairs of 450 x 375) overshoots on this 64 x 128 pair within
    # 12 steps, and the held-out selection then returns the start weights (that path has its own test).
    # 20 steps, the issue's own example: since the labels cover SGBM's left border (a 32 px strip of this
    # 128 px wide pair, less exact here than the network), 12 steps reach 1.33 -> 1.30 px only.
    cfg = AdaptConfig(steps=20, crop=(64, 128), eval_every=4, patience=0, seed=0, lr=3e-4)
    net, report = adapt_with_report(shipped, [(left, right)], cfg)
    epe1 = float(np.abs(net.infer(left, right) - gt).mean())
    assert epe1 < epe0 - 0.15, (epe0, epe1, report["validation"])
    assert not net.training and net is not shipped
    after = shipped.state_dict()
    assert all(torch.equal(before[k], after[k]) for k in before)
    assert report["steps_run"] == 20 and len(report["losses"]) == 20


@pytest.mark.shipped_weights
@pytest.mark.filterwarnings("ignore:the search range")
def test_adapt_grey_pair_and_model_selection_keeps_the_start_when_nothing_helps(shipped):
    left, right, _ = _shifted_pair()
    grey_l, grey_r = left.mean(2).astype(np.uint8), right.mean(2).astype(np.uint8)
    # a learning rate far too high: the held-out loss rises, so the start weights come back
    net, report = adapt_with_report(
        shipped, [(grey_l, grey_r)], AdaptConfig(steps=2, lr=1.0, crop=(64, 128), eval_every=1, max_grad_norm=0)
    )
    # the returned step is the first with the lowest held-out loss, the start (step 0) included
    best = min(report["validation"], key=lambda v: v["held_out"])
    assert report["selected_step"] == best["step"] and report["held_out_best"] == best["held_out"]
    if report["selected_step"] == 0:
        assert all(torch.equal(a, b) for a, b in zip(net.state_dict().values(), shipped.state_dict().values()))
    assert net.infer(grey_l, grey_r).shape == grey_l.shape
    with pytest.raises(ValueError, match="pairs"):
        adapt(shipped, [])
    with pytest.raises(ValueError, match="right"):
        adapt(shipped, [(left, right[:, :-1])], AdaptConfig(steps=1))


# ---- CLI -----------------------------------------------------------------------------------------


def _write_pair(folder, name, left, right, mode=None):
    folder.mkdir(parents=True, exist_ok=True)
    lp, rp = folder / f"{name}_l.png", folder / f"{name}_r.png"
    Image.fromarray(left, mode).save(lp)
    Image.fromarray(right, mode).save(rp)
    return lp, rp


def _run(argv, capsys):
    rc = cli.main([str(a) for a in argv])
    out, err = capsys.readouterr()
    return rc, out, err


@pytest.mark.shipped_weights
def test_predict_adapt_on_pairs_of_different_sizes_and_a_grey_pair(tmp_path, capsys, monkeypatch):
    import ghoststereo.adapt as adapt_mod

    calls = []
    real_adapt = adapt_mod.adapt_with_report
    monkeypatch.setattr(adapt_mod, "adapt_with_report", lambda *a, **k: calls.append(a[1]) or real_adapt(*a, **k))
    left, right, _ = _shifted_pair()
    lst = tmp_path / "pairs.txt"
    rows = []
    for name, (h, w), grey in (("a", (64, 128), False), ("b", (50, 90), False), ("g", (45, 70), True)):
        l, r = left[:h, :w], right[:h, :w]
        if grey:
            l, r = l.mean(2).astype(np.uint8), r.mean(2).astype(np.uint8)
        lp, rp = _write_pair(tmp_path / "in", name, l, r)
        rows.append(f"{lp.name} {rp.name}")
    lst.write_text("\n".join(rows))
    (tmp_path / "in" / "pairs.txt").write_text("\n".join(rows))
    rc, _, err = _run(
        [
            "predict",
            "--list",
            tmp_path / "in" / "pairs.txt",
            "-o",
            tmp_path / "out",
            "--format",
            "npy,conf.npy",
            "--no-progress",
            "--adapt",
            2,
        ],
        capsys,
    )
    assert rc == 0, err
    for name, shape in (("a_l", (64, 128)), ("b_l", (50, 90)), ("g_l", (45, 70))):
        d = np.load(tmp_path / "out" / f"{name}.npy")
        assert d.shape == shape and np.isfinite(d).all()
        c = np.load(tmp_path / "out" / f"{name}_conf.npy")  # the adapted network's confidence
        assert c.shape == shape and (c >= 0).all() and (c <= 1).all()
    assert "adapt: 2 self-supervised steps" in err
    # each pair was adapted once, on its own images (nothing carried from one pair to the next)
    assert [len(p) for p in calls] == [1, 1, 1] and [p[0][0].shape[:2] for p in calls] == [
        (64, 128),
        (50, 90),
        (45, 70),
    ]


@pytest.mark.parametrize(
    "extra, code",
    [
        (["--adapt", "0"], 2),
        (["--adapt", "-3"], 2),
        (["--method", "sgbm", "--adapt", "2"], 2),
        (["--adapt-fuse"], 2),
        (["--no-adapt-fuse"], 2),
    ],
)
def test_predict_adapt_error_paths(tmp_path, capsys, extra, code):
    left, right, _ = _shifted_pair()
    lp, rp = _write_pair(tmp_path, "p", left, right)
    rc, out, err = _run(["predict", lp, rp, "-o", tmp_path / "out", *extra], capsys)
    lines = [l for l in err.splitlines() if l.strip()]
    assert rc == code and len(lines) == 1 and lines[0].startswith("error:") and "adapt" in lines[0], err
    assert not (tmp_path / "out").exists()


@pytest.mark.shipped_weights
@pytest.mark.filterwarnings("ignore:the search range")
def test_adapt_command_writes_loadable_weights_and_provenance(tmp_path, capsys, shipped):
    from ghoststereo.models import load_model
    from ghoststereo.models.pretrained import SHIPPED_WEIGHTS

    left, right, _ = _shifted_pair()
    lp, rp = _write_pair(tmp_path / "in", "scene", left, right)
    out = tmp_path / "w" / "adapted.safetensors"
    argv = ["adapt", lp, rp, "-o", out, "--steps", 2, "--crop", "64x128", "--proxy-ambiguity", 0.5, "--no-progress"]
    rc, _, err = _run(argv, capsys)
    assert rc == 0, err
    net = load_model(out)
    assert net.infer(left, right).shape == left.shape[:2]
    prov = json.loads(out.with_suffix(".json").read_text())
    assert prov["pairs"][0]["left"] == str(lp) and prov["pairs"][0]["right"] == str(rp)
    import hashlib

    assert prov["pairs"][0]["left_sha256"] == hashlib.sha256(lp.read_bytes()).hexdigest()
    assert prov["start_weights"]["sha256"] == hashlib.sha256(SHIPPED_WEIGHTS.read_bytes()).hexdigest()
    assert prov["steps"] == 2 and len(prov["losses"]) == prov["steps_run"] and prov["settings"]["crop"] == [64, 128]
    assert prov["settings"]["proxy_ambiguity"] == 0.5
    assert prov["wall_seconds"] > 0 and prov["hardware"]["torch_threads"] >= 1
    # and predict takes it
    rc, _, err = _run(["predict", lp, rp, "-o", tmp_path / "o", "--checkpoint", out, "--format", "npy"], capsys)
    assert rc == 0, err
    for argv in (
        ["adapt", lp, rp, "-o", tmp_path / "x.pt", "--steps", 1],
        ["adapt", lp, rp, "-o", out, "--steps", 0],
        ["adapt", lp, rp, "-o", out, "--trainable", "head,nope", "--steps", 1],
        ["adapt", lp, rp, "-o", out, "--proxy-ambiguity", 1.5, "--steps", 1],
    ):
        rc, _, err = _run(argv, capsys)
        lines = [l for l in err.splitlines() if l.strip()]
        assert rc in (1, 2) and len(lines) == 1 and lines[0].startswith("error:"), err

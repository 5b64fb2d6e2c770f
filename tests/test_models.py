"""Ghost-Stereo network: shapes, GhostNet key layout and weight loading, variants, parity, infer."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from ghoststereo import ops, reference
from ghoststereo.data.transforms import normalize
from ghoststereo.models import GhostStereo, GhostStereoConfig
from ghoststereo.models.blocks3d import CGF, Conv3d, Ghost3DBottleneck
from ghoststereo.models.ghost_stereo import GhostCVA, GhostCVE, PlainHourglass, VolumeStem, _same_device
from ghoststereo.models.ghostnet import GhostNetEncoder

H, W = 64, 128


def _pair(b=1, h=H, w=W, seed=0):
    g = torch.Generator().manual_seed(seed)
    return torch.randn(b, 3, h, w, generator=g), torch.randn(b, 3, h, w, generator=g)


def _randomize_bn(model, seed=0):
    """Non-trivial BN statistics and affine parameters, so that eval-mode tests exercise them and
    training-mode SE gates do not sit on ReLU kinks (a squeeze right after a train-mode BN with
    batch 1 returns exactly the BN bias, which is 0 at init)."""
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for m in model.modules():
            if isinstance(m, (torch.nn.BatchNorm2d, torch.nn.BatchNorm3d)):
                m.running_mean.copy_(torch.randn(m.running_mean.shape, generator=g) * 0.1)
                m.running_var.copy_(torch.rand(m.running_var.shape, generator=g) + 0.5)
                m.weight.copy_(torch.rand(m.weight.shape, generator=g) + 0.5)
                m.bias.copy_(torch.randn(m.bias.shape, generator=g) * 0.1)
    return model


@pytest.fixture(scope="module")
def full_model():
    torch.manual_seed(0)
    return _randomize_bn(GhostStereo(GhostStereoConfig())).eval()


# ----------------------------------------------------------------------------------------------
# timm ghostnet_100 layout, written out independently of ghostnet.py from timm's table:
# (kernel, mid, out, se, stride) per bottleneck; SE reduce width = make_divisible(mid/4, 4).
_TIMM_CFG = [
    [(3, 16, 16, 0, 1)],
    [(3, 48, 24, 0, 2)],
    [(3, 72, 24, 0, 1)],
    [(5, 72, 40, 1, 2)],
    [(5, 120, 40, 1, 1)],
    [(3, 240, 80, 0, 2)],
    [(3, 200, 80, 0, 1), (3, 184, 80, 0, 1), (3, 184, 80, 0, 1), (3, 480, 112, 1, 1), (3, 672, 112, 1, 1)],
    [(5, 672, 160, 1, 2)],
    [(5, 960, 160, 0, 1), (5, 960, 160, 1, 1), (5, 960, 160, 0, 1), (5, 960, 160, 1, 1)],
]
_SE_RD = {72: 20, 120: 32, 480: 120, 672: 168, 960: 240}


def _bn(prefix, c):
    return {
        f"{prefix}.weight": (c,),
        f"{prefix}.bias": (c,),
        f"{prefix}.running_mean": (c,),
        f"{prefix}.running_var": (c,),
        f"{prefix}.num_batches_tracked": (),
    }


def _ghost(prefix, cin, cout):
    init = math.ceil(cout / 2)
    keys = {f"{prefix}.primary_conv.0.weight": (init, cin, 1, 1)}
    keys.update(_bn(f"{prefix}.primary_conv.1", init))
    keys[f"{prefix}.cheap_operation.0.weight"] = (init, 1, 3, 3)
    keys.update(_bn(f"{prefix}.cheap_operation.1", init))
    return keys


def expected_encoder_keys(last_block=8):
    keys = {"conv_stem.weight": (16, 3, 3, 3)}
    keys.update(_bn("bn1", 16))
    cin = 16
    for i, stage in enumerate(_TIMM_CFG[: last_block + 1]):
        for j, (k, mid, out, se, s) in enumerate(stage):
            p = f"blocks.{i}.{j}"
            keys.update(_ghost(f"{p}.ghost1", cin, mid))
            if s == 2:
                keys[f"{p}.conv_dw.weight"] = (mid, 1, k, k)
                keys.update(_bn(f"{p}.bn_dw", mid))
            if se:
                rd = _SE_RD[mid]
                keys.update(
                    {
                        f"{p}.se.conv_reduce.weight": (rd, mid, 1, 1),
                        f"{p}.se.conv_reduce.bias": (rd,),
                        f"{p}.se.conv_expand.weight": (mid, rd, 1, 1),
                        f"{p}.se.conv_expand.bias": (mid,),
                    }
                )
            keys.update(_ghost(f"{p}.ghost2", mid, out))
            if s == 2 or cin != out:
                keys[f"{p}.shortcut.0.weight"] = (cin, 1, k, k)
                keys.update(_bn(f"{p}.shortcut.1", cin))
                keys[f"{p}.shortcut.2.weight"] = (out, cin, 1, 1)
                keys.update(_bn(f"{p}.shortcut.3", out))
            cin = out
    return keys


def timm_checkpoint(seed=0):
    """A stand-in for timm's ghostnet_100 ImageNet state dict: every key, with random values."""
    keys = expected_encoder_keys()
    keys.update({"blocks.9.0.conv.weight": (960, 160, 1, 1)})
    keys.update(_bn("blocks.9.0.bn1", 960))
    keys.update(
        {
            "conv_head.weight": (1280, 960, 1, 1),
            "conv_head.bias": (1280,),
            "classifier.weight": (1000, 1280),
            "classifier.bias": (1000,),
        }
    )
    g = torch.Generator().manual_seed(seed)
    return {
        k: (torch.randint(0, 100, (), generator=g) if not s else torch.randn(s, generator=g)) for k, s in keys.items()
    }


def test_encoder_key_names_and_shapes_match_timm_ghostnet_100():
    enc = GhostNetEncoder()
    got = {k: tuple(v.shape) for k, v in enc.state_dict().items()}
    want = expected_encoder_keys()
    assert sorted(got) == sorted(want)
    assert got == want
    # 16 bottlenecks x 24 ghost keys + 4 stride-2 depthwise (6) + 7 SE (4) + 5 conv shortcuts (12)
    # + conv_stem + bn1 (6)
    assert len(want) == 16 * 24 + 4 * 6 + 7 * 4 + 5 * 12 + 6 == 502
    assert sum(p.numel() for p in enc.parameters()) == pytest.approx(2.52e6, rel=0.01)


def test_encoder_timm_taps_drop_last_stage_and_change_widths():
    enc = GhostNetEncoder(taps=(1, 3, 5, 7))
    assert enc.out_channels == (24, 40, 80, 160)
    assert {k: tuple(v.shape) for k, v in enc.state_dict().items()} == expected_encoder_keys(last_block=7)
    assert GhostNetEncoder().out_channels == (24, 40, 112, 160)


@pytest.mark.parametrize("fmt", ["pt", "safetensors"])
def test_load_backbone_weights_from_local_file(tmp_path, fmt):
    state = timm_checkpoint()
    path = tmp_path / f"ghostnet_100.{fmt}"
    if fmt == "pt":
        torch.save(state, path)
    else:
        from safetensors.torch import save_file

        save_file(state, str(path))
    model = GhostStereo(GhostStereoConfig())
    report = model.load_backbone_weights(path)
    own = model.encoder.state_dict()
    for k, v in own.items():
        assert torch.equal(v, state[k]), k
    assert sorted(report["ignored"]) == sorted(
        k for k in state if k.startswith(("blocks.9.", "conv_head.", "classifier."))
    )
    assert len(report["loaded"]) == len(own)


def test_load_backbone_weights_reports_missing_unexpected_and_shape(tmp_path):
    enc = GhostNetEncoder()
    state = timm_checkpoint()
    del state["blocks.3.0.se.conv_reduce.bias"]
    state["blocks.2.0.extra.weight"] = torch.zeros(3)
    path = tmp_path / "bad.pt"
    torch.save(state, path)
    before = {k: v.clone() for k, v in enc.state_dict().items()}
    with pytest.raises(ValueError) as err:
        enc.load_backbone_weights(path)
    msg = str(err.value)
    assert "1 missing keys: blocks.3.0.se.conv_reduce.bias" in msg
    assert "1 unexpected keys: blocks.2.0.extra.weight" in msg
    assert all(torch.equal(before[k], v) for k, v in enc.state_dict().items())  # nothing half-loaded

    state = timm_checkpoint()
    state["conv_stem.weight"] = torch.zeros(16, 3, 5, 5)
    torch.save(state, path)
    with pytest.raises(ValueError, match=r"conv_stem.weight: file \(16, 3, 5, 5\) vs model \(16, 3, 3, 3\)"):
        enc.load_backbone_weights(path)
    with pytest.raises(ValueError, match="path"):
        enc.load_backbone_weights(tmp_path / "nope.pt")


# ----------------------------------------------------------------------------------------------
def test_shapes_at_every_stage(full_model):
    m = full_model
    left, right = _pair()
    b, h4, w4, d = 1, H // 4, W // 4, 48
    with torch.no_grad():
        feats = m.encoder(torch.cat([left, right]))
        assert [tuple(f.shape) for f in feats] == [
            (2, 24, h4, w4),
            (2, 40, h4 // 2, w4 // 2),
            (2, 112, h4 // 4, w4 // 4),
            (2, 160, h4 // 8, w4 // 8),
        ]
        dec = m.decoder(feats)
        assert [tuple(f.shape) for f in dec] == [
            (2, 48, h4, w4),
            (2, 80, h4 // 2, w4 // 2),
            (2, 224, h4 // 4, w4 // 4),
            (2, 160, h4 // 8, w4 // 8),
        ]
        s2, s4 = m.stem(torch.cat([left, right]))
        assert tuple(s2.shape) == (2, 32, H // 2, W // 2) and tuple(s4.shape) == (2, 48, h4, w4)
        fused = torch.cat([dec[0], s4], 1)
        match = m.descriptor(fused)
        assert tuple(match.shape) == (2, 48, h4, w4)
        vol = ops.gwc_volume(match[:1], match[1:], d, 8, normalize=True)
        assert tuple(vol.shape) == (b, 8, d, h4, w4)
        vol = m.cve(vol, fused[:1])
        assert tuple(vol.shape) == (b, 8, d, h4, w4)
        cva = m.cva
        d1 = cva.down1(vol)
        d2 = cva.down2(d1)
        d3 = cva.down3(d2)
        assert tuple(d1.shape) == (b, 16, d // 2, h4 // 2, w4 // 2)
        assert tuple(d2.shape) == (b, 32, d // 4, h4 // 4, w4 // 4)
        assert tuple(d3.shape) == (b, 48, d // 8, h4 // 8, w4 // 8)
        cost = cva(vol, [x[:1] for x in dec])
        assert tuple(cost.shape) == (b, 1, d, h4, w4)
        w9 = torch.softmax(m.head(fused[:1], s2[:1]), 1)  # the head gives the upsampling weights' logits
        assert tuple(w9.shape) == (b, 9, H, W)
        torch.testing.assert_close(w9.sum(1), torch.ones(b, H, W))
        out = m(left, right)
    assert tuple(out.shape) == (b, H, W)
    assert torch.isfinite(out).all()
    # top-2 regression over bin indices, times 4: within [0, 4 * (D - 1)]
    assert out.min() >= 0 and out.max() <= 4 * (d - 1) + 1e-4


def test_train_mode_returns_full_and_quarter_in_full_res_pixels():
    torch.manual_seed(1)
    m = GhostStereo(GhostStereoConfig()).train()
    left, right = _pair(b=2)
    full, quarter = m(left, right)
    assert tuple(full.shape) == (2, H, W) and tuple(quarter.shape) == (2, H // 4, W // 4)
    # the quarter map is 4 x disp4 and the full map upsamples it with convex weights, so the
    # full map lies within the range of the quarter map (plus zero from the border padding)
    assert quarter.max() <= 4 * 47 + 1e-4
    assert full.max() <= quarter.max() + 1e-4 and full.min() >= -1e-6
    (full.mean() + quarter.mean()).backward()
    grads = [p.grad for p in m.parameters() if p.requires_grad]
    assert all(g is not None for g in grads)
    assert m.encoder.conv_stem.weight.grad.abs().sum() > 0
    # every top-level part gets a non-zero gradient somewhere: none is cut off from the loss
    for name, part in m.named_children():
        params = [p for p in part.parameters() if p.requires_grad]
        if params:
            assert sum(float(p.grad.abs().sum()) for p in params) > 0, name


def test_train_mode_returns_the_cost_on_request():
    torch.manual_seed(1)
    m = GhostStereo(GhostStereoConfig()).train()
    left, right = _pair(b=2)
    torch.manual_seed(2)
    full, quarter, cost = m(left, right, return_cost=True)
    assert tuple(cost.shape) == (2, 48, H // 4, W // 4)
    # the cost is what the regression read: regressing it again gives the quarter map
    assert torch.allclose(reference.topk_regression(cost.detach(), 2)[:, 0] * 4, quarter.detach(), atol=1e-4)
    cost.sum().backward()
    assert m.encoder.conv_stem.weight.grad.abs().sum() > 0
    assert tuple(m.eval()(left, right, return_cost=True).shape) == (2, H, W)  # eval ignores it


def test_eval_confidence_is_the_regressed_bins_softmax_mass_upsampled():
    torch.manual_seed(3)
    fused = GhostStereo(GhostStereoConfig()).eval()
    ref = GhostStereo(GhostStereoConfig(use_fused_ops=False)).eval()
    ref.load_state_dict(fused.state_dict())
    left, right = _pair(b=2)
    with torch.no_grad():
        disp, conf = fused(left, right, return_confidence=True)
        disp_r, conf_r = ref(left, right, return_confidence=True)
        plain = fused(left, right)
        # the quarter-resolution mass by hand, to bound the upsampled map: convex weights keep it
        # within the 3 x 3 neighbourhood's range, so within the map's range
        feats = {}
        hooks = [
            fused.cva.register_forward_hook(lambda m, i, o: feats.setdefault("cost", o.squeeze(1))),
            fused.head.register_forward_hook(lambda m, i, o: feats.setdefault("weights", torch.softmax(o, 1))),
        ]
        fused(left, right)
        for h in hooks:
            h.remove()
    assert torch.equal(disp, plain)  # asking for the confidence changes nothing else
    assert tuple(conf.shape) == (2, H, W) and conf.dtype == torch.float32
    mass = torch.softmax(feats["cost"], 1).topk(2, dim=1).values.sum(1)
    inner = conf[:, 4:-4, 4:-4]  # pixels whose 3 x 3 quarter-resolution taps all lie inside the map
    assert inner.min() >= mass.min() - 1e-5 and inner.max() <= mass.max() + 1e-5
    # a tap outside the map counts as zero, as it does for the disparity: less confidence there
    assert conf.max() <= mass.max() + 1e-5 and conf[:, 0].mean() < inner.mean()
    assert 2 / 48 - 1e-6 <= float(mass.min()) and float(mass.max()) <= 1 + 1e-6  # two of 48 bins: 2/48 at least
    # by hand: the softmax at the regression's own top-k indices, summed, through the reference upsampling
    p = torch.softmax(feats["cost"], 1)
    picked = p.gather(1, feats["cost"].topk(2, dim=1).indices).sum(1, keepdim=True)
    torch.testing.assert_close(
        conf, reference.context_upsample(picked, feats["weights"]).squeeze(1), rtol=1e-5, atol=1e-6
    )
    torch.testing.assert_close(conf, conf_r, rtol=1e-4, atol=1e-5)
    torch.testing.assert_close(disp, disp_r, rtol=1e-4, atol=1e-3)
    with pytest.raises(ValueError, match="return_confidence: eval mode only"):
        fused.train()(left, right, return_confidence=True)


def test_infer_returns_confidence_cropped_like_the_disparity(full_model):
    rng = np.random.default_rng(4)
    left = rng.integers(0, 256, (37, 70, 3), dtype=np.uint8)
    right = np.roll(left, -3, axis=1)
    disp = full_model.infer(left, right)
    d2, conf = full_model.infer(left, right, return_confidence=True)
    assert conf.shape == disp.shape == (37, 70) and conf.dtype == np.float32
    np.testing.assert_array_equal(d2, disp)
    assert 0 <= conf.min() and conf.max() <= 1


# ----------------------------------------------------------------------------------------------
def _n(module):
    return sum(p.numel() for p in module.parameters())


def test_variants_build_run_and_parameter_counts_differ_as_expected():
    counts, models = {}, {}
    left, right = _pair()
    for v in ("baseline", "cve", "cva", "full"):
        torch.manual_seed(0)
        m = GhostStereo(GhostStereoConfig(variant=v)).eval()
        with torch.no_grad():
            out = m(left, right)
        assert tuple(out.shape) == (1, H, W) and torch.isfinite(out).all()
        counts[v], models[v] = _n(m), m
    assert isinstance(models["baseline"].cve, VolumeStem) and isinstance(models["baseline"].cva, PlainHourglass)
    assert isinstance(models["cve"].cve, GhostCVE) and isinstance(models["cve"].cva, PlainHourglass)
    assert isinstance(models["cva"].cve, VolumeStem) and isinstance(models["cva"].cva, GhostCVA)
    assert isinstance(models["full"].cve, GhostCVE) and isinstance(models["full"].cva, GhostCVA)
    # CGF and Ghost3D-Bottlenecks only where Ghost-CVA is on
    for v, m in models.items():
        n_cgf = sum(isinstance(x, CGF) for x in m.modules())
        n_g3b = sum(isinstance(x, Ghost3DBottleneck) for x in m.modules())
        assert (n_cgf, n_g3b) == ((3, 5) if v in ("cva", "full") else (0, 0)), v
    # Ghost-CVE adds F2D (BasicConv 96->32 3x3 + 1x1 32->8) and the (1,5,5) 8->8 aggregation
    cve_extra = (96 * 32 * 9 + 2 * 32 + 32 * 8) + (8 * 8 * 25 + 2 * 8)
    assert counts["cve"] - counts["baseline"] == cve_extra
    assert counts["full"] - counts["cva"] == cve_extra
    # Ghost-CVA (with CGF) vs the plain hourglass: ~0.40 M vs ~0.36 M
    assert _n(models["full"].cva) == pytest.approx(0.40e6, rel=0.02)
    assert _n(models["baseline"].cva) == pytest.approx(0.36e6, rel=0.02)
    assert counts["cva"] - counts["baseline"] == _n(models["full"].cva) - _n(models["baseline"].cva) > 0
    assert counts["baseline"] < counts["cve"] < counts["cva"] < counts["full"]


def test_full_variant_parameter_count_matches_architecture():
    m = GhostStereo(GhostStereoConfig())
    assert _n(m) == pytest.approx(4.14e6, rel=0.02)
    # ARCHITECTURE.md: 2.58 M if the 1/32 stage keeps one block (blocks.8 dropped)
    assert _n(m) - _n(m.encoder.blocks[8]) == pytest.approx(2.58e6, rel=0.02)


@pytest.mark.slow
def test_config_choices_change_the_network():
    left, right = _pair()
    for kw in (
        dict(feature_taps="timm"),
        dict(correlate="fused"),
        dict(cve_order="product_first"),
        dict(se3d=False),
        dict(cva_channels=(8, 16, 24)),
        dict(cva_down_expansion=1.0),
        dict(ghost3d_dw_size=5),
        dict(groups=4, k=3),
        dict(max_disp=96),
    ):
        m = GhostStereo(GhostStereoConfig(**kw)).eval()
        with torch.no_grad():
            out = m(left, right)
        assert tuple(out.shape) == (1, H, W) and torch.isfinite(out).all(), kw
    assert _n(GhostStereo(GhostStereoConfig(se3d=False))) < _n(GhostStereo(GhostStereoConfig()))
    enc = GhostStereo(GhostStereoConfig(feature_taps="timm"))
    assert len(enc.encoder.blocks) == 8 and enc.decoder.out_channels == (48, 80, 160, 160)


def test_config_round_trip_and_validation():
    cfg = GhostStereoConfig(variant="cva", max_disp=128, cva_channels=(8, 16, 24), use_fused_ops=False)
    d = cfg.to_dict()
    import json

    assert GhostStereoConfig.from_dict(json.loads(json.dumps(d))) == cfg
    with pytest.raises(ValueError, match="unknown GhostStereoConfig keys.*'bogus'"):
        GhostStereoConfig.from_dict({**d, "bogus": 1})
    with pytest.raises(ValueError, match="max_disp: expected a multiple of 32"):
        GhostStereoConfig(max_disp=100)
    with pytest.raises(ValueError, match="variant"):
        GhostStereoConfig(variant="tiny")
    with pytest.raises(ValueError, match="groups"):
        GhostStereoConfig(groups=7)
    with pytest.raises(ValueError, match="k: expected at most"):
        GhostStereoConfig(max_disp=32, k=9)
    with pytest.raises(ValueError, match="cve_order"):
        GhostStereoConfig(cve_order="sideways")
    for bad, message in (
        ({"cva_channels": 16}, "cva_channels: expected 3"),
        ({"variant": ["full"]}, "variant: expected a string"),
        ({"feature_taps": ["timm"]}, "feature_taps: expected a string"),
        ({"cva_up_expansion": float("nan")}, "cva_up_expansion: expected a positive finite"),
        ({"cva_down_expansion": float("inf")}, "cva_down_expansion: expected a positive finite"),
    ):
        with pytest.raises(ValueError, match=message):
            GhostStereoConfig(**bad)


def test_forward_rejects_bad_sizes(full_model):
    left, right = _pair()
    with pytest.raises(ValueError, match="right: expected the same shape"):
        full_model(left, right[..., :96])
    with pytest.raises(ValueError, match="multiples of 32"):
        full_model(left[..., :60, :], right[..., :60, :])
    with pytest.raises(ValueError, match="positive multiples of 32"):
        full_model(left[..., :0, :], right[..., :0, :])
    with pytest.raises(ValueError, match="right: expected left's dtype"):
        full_model(left, right.double())
    with pytest.raises(ValueError, match="left: expected a tensor on the model's device"):
        full_model(left.to("meta"), right.to("meta"))


# ----------------------------------------------------------------------------------------------
def _twin(cfg_kw, **override):
    torch.manual_seed(0)
    a = _randomize_bn(GhostStereo(GhostStereoConfig(**cfg_kw)))
    b = GhostStereo(GhostStereoConfig(**{**cfg_kw, **override}))
    b.load_state_dict(a.state_dict())
    return a, b


def _capture_cost(model):
    store = {}
    model.cva.register_forward_hook(lambda mod, inp, out: store.__setitem__("cost", out.squeeze(1)))
    return store


def test_fused_and_reference_paths_agree_in_eval():
    # Top-2 selection is discontinuous: where the 2nd and 3rd costs are within rounding of each
    # other the two paths may pick different bins. So: the cost volumes must agree everywhere,
    # the disparities wherever the top-2 choice is stable (margin > 1e-4, ten times the cost tolerance, over the 3x3 neighbourhood
    # that the upsampling reads), and everywhere with k = D (the continuous soft-argmax).
    fused, ref = _twin({}, use_fused_ops=False)
    assert fused._ops is ops and ref._ops is reference
    ca, cb = _capture_cost(fused), _capture_cost(ref)
    left, right = _pair(seed=3)
    with torch.no_grad():
        a = fused.eval()(left, right)
        b = ref.eval()(left, right)
    torch.testing.assert_close(ca["cost"], cb["cost"], rtol=1e-5, atol=1e-5)
    top3 = cb["cost"].topk(3, dim=1).values
    unstable = (top3[:, 1] - top3[:, 2] < 1e-4).float()[:, None]
    unstable = torch.nn.functional.max_pool2d(unstable, 3, 1, 1)
    stable = unstable.repeat_interleave(4, 2).repeat_interleave(4, 3)[:, 0] == 0
    assert stable.float().mean() > 0.5
    torch.testing.assert_close(a[stable], b[stable], rtol=1e-5, atol=1e-5)

    fused, ref = _twin({"k": 48}, use_fused_ops=False)
    with torch.no_grad():
        torch.testing.assert_close(fused.eval()(left, right), ref.eval()(left, right), rtol=1e-5, atol=1e-5)


def _grads(model, left, right):
    model.train()
    full, quarter = model(left, right)
    (
        torch.nn.functional.smooth_l1_loss(full, torch.full_like(full, 20.0))
        + 0.3 * torch.nn.functional.smooth_l1_loss(quarter, torch.full_like(quarter, 20.0))
    ).backward()
    return full.detach(), {k: p.grad.clone() for k, p in model.named_parameters()}


@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
def test_fused_and_reference_paths_agree_in_training_gradients(dtype):
    # k = D keeps the regression continuous, so gradients are comparable everywhere (see above);
    # float64 makes the comparison tight (both paths support it), float32 is what training uses
    fused, ref = _twin({"k": 48}, use_fused_ops=False)
    fused.to(dtype), ref.to(dtype)
    left, right = (t.to(dtype) for t in _pair(b=1, w=64, seed=4))
    out_a, ga = _grads(fused, left, right)
    out_b, gb = _grads(ref, left, right)
    tol = dict(rtol=1e-9, atol=1e-10) if dtype == torch.float64 else dict(rtol=1e-3, atol=1e-4)
    torch.testing.assert_close(out_a, out_b, **tol)
    assert sum(g.abs().sum() for g in ga.values()) > 0
    for k in ga:
        torch.testing.assert_close(ga[k], gb[k], **tol, msg=k)


@pytest.mark.parametrize(
    "fast_kw",
    [
        dict(conv3d_onednn=True, channels_last_3d=True),
        dict(conv3d_onednn=True, channels_last_3d=False),
        dict(conv3d_onednn=False, channels_last_3d=True),
    ],
)
def test_onednn_and_channels_last_3d_match_plain_dispatch_in_eval(fast_kw):
    assert GhostStereoConfig().conv3d_onednn and GhostStereoConfig().channels_last_3d  # the defaults
    fast, slow = _twin(fast_kw, conv3d_onednn=False, channels_last_3d=False)
    assert all(m.force_onednn == fast_kw["conv3d_onednn"] for m in fast.modules() if isinstance(m, Conv3d))
    assert not any(m.force_onednn for m in slow.modules() if isinstance(m, Conv3d))
    left, right = _pair(w=64, seed=5)
    with torch.no_grad():
        torch.testing.assert_close(fast.eval()(left, right), slow.eval()(left, right), rtol=1e-4, atol=1e-4)


@pytest.mark.parametrize("layout", [torch.contiguous_format, torch.channels_last_3d])
@pytest.mark.parametrize(
    "shape,kernel,stride,padding,groups",
    [
        ((1, 32, 6, 10, 12), 3, 1, 1, 1),  # small dense volume: PyTorch would pick slow_conv3d
        ((1, 16, 8, 12, 16), 3, 2, 1, 16),  # depthwise stride 2
        ((1, 8, 8, 12, 16), 1, 1, 0, 1),  # Ghost3D primary 1x1x1
        ((1, 8, 8, 12, 16), (1, 5, 5), 1, (0, 2, 2), 1),
        ((2, 12, 5, 7, 9), 3, 1, 1, 12),  # Ghost3D cheap op: depthwise 3x3x3, own backward
        ((2, 7, 5, 7, 9), (1, 5, 5), 1, (0, 2, 2), 7),  # depthwise, anisotropic kernel, odd C
        ((2, 6, 5, 7, 9), 1, 1, 0, 1),  # 1x1x1 at batch 2, own backward
        ((2, 6, 5, 7, 9), 3, 2, 1, 6),  # depthwise stride 2 on odd sizes, own backward
        ((1, 4, 5, 8, 9), (1, 5, 5), (1, 2, 2), (0, 2, 2), 4),  # per-axis strides
        ((2, 1, 5, 7, 9), 3, 1, 1, 1),  # one channel: groups == 1, but the depthwise formulas
        ((2, 1, 5, 7, 9), 3, 2, 1, 1),
    ],
)
def test_conv3d_onednn_route_forward_and_backward(layout, shape, kernel, stride, padding, groups):
    torch.manual_seed(0)
    conv = Conv3d(shape[1], shape[1], kernel, stride, padding, groups=groups, bias=True)
    x = torch.randn(shape).contiguous(memory_format=layout)
    outs = []
    for forced in (True, False):
        conv.force_onednn = forced
        xi = x.clone().requires_grad_(True)
        y = conv(xi)
        (y * torch.linspace(-1, 1, y.numel()).reshape(y.shape)).sum().backward()
        outs.append((y.detach(), xi.grad, conv.weight.grad.clone(), conv.bias.grad.clone()))
        conv.zero_grad()
    for a, b in zip(*outs):
        torch.testing.assert_close(a, b, rtol=1e-4, atol=1e-4)


def test_conv3d_own_backward_selection_and_gradcheck():
    from ghoststereo.models.blocks3d import _OneDNNConv3d

    own = lambda *a, **k: Conv3d(*a, **k)._own_backward()
    assert own(8, 8, 3, 1, 1, groups=8) and own(8, 8, (1, 5, 5), 1, (0, 2, 2), groups=8) and own(4, 6, 1)
    assert own(8, 8, 3, 2, 1, groups=8) and own(8, 8, (1, 5, 5), (1, 2, 2), (0, 2, 2), groups=8)
    assert not own(4, 6, 1, 2)  # strided 1x1x1: not in the network, oneDNN's backward
    assert not own(8, 8, 3, 1, 0, groups=8)  # not "same" padding
    assert not own(8, 8, 3, 1, 1)  # dense 3x3x3: oneDNN's own backward is as fast
    assert not own(8, 8, 3, 1, 1, groups=8, dilation=2)
    torch.manual_seed(0)
    x = torch.randn(2, 3, 2, 3, 4, dtype=torch.float64, requires_grad=True)
    for w, b, pad, groups in [
        (torch.randn(3, 1, 3, 3, 3), torch.randn(3), (1, 1, 1), 3),
        (torch.randn(3, 1, 1, 3, 5), None, (0, 1, 2), 3),
        (torch.randn(5, 3, 1, 1, 1), torch.randn(5), (0, 0, 0), 1),
    ]:
        inputs = (x, w.double().requires_grad_()) + (() if b is None else (b.double().requires_grad_(),))
        fn = lambda x, w, *bb, pad=pad, groups=groups: _OneDNNConv3d.apply(x, w, bb[0] if bb else None, pad, groups)
        assert torch.autograd.gradcheck(fn, inputs, fast_mode=True)
    # strided depthwise, odd sizes (the last output reads the zero padding), bias included
    x = torch.randn(2, 3, 5, 4, 7, dtype=torch.float64, requires_grad=True)
    for stride, k, pad in [((2, 2, 2), 3, (1, 1, 1)), ((1, 2, 3), (3, 1, 5), (1, 0, 2))]:
        w = torch.randn(3, 1, *((k,) * 3 if isinstance(k, int) else k), dtype=torch.float64, requires_grad=True)
        b = torch.randn(3, dtype=torch.float64, requires_grad=True)
        fn = lambda x, w, b, pad=pad, stride=stride: _OneDNNConv3d.apply(x, w, b, pad, 3, stride)
        assert torch.autograd.gradcheck(fn, (x, w, b))


@pytest.mark.slow
def test_channels_last_3d_training_gradients_match_in_float64():
    # float64 takes PyTorch's native kernels in both layouts, so the only difference is the layout
    fast, slow = _twin({"conv3d_onednn": False, "channels_last_3d": True, "k": 48}, channels_last_3d=False)
    fast.double(), slow.double()
    left, right = (t.double() for t in _pair(b=1, w=64, seed=6))
    oa, ga = _grads(fast, left, right)
    ob, gb = _grads(slow, left, right)
    torch.testing.assert_close(oa, ob, rtol=1e-9, atol=1e-9)
    for k in ga:
        torch.testing.assert_close(ga[k], gb[k], rtol=1e-7, atol=1e-9, msg=k)


# ----------------------------------------------------------------------------------------------
def _images(h, w, seed=0):
    rng = np.random.default_rng(seed)
    left = rng.integers(0, 256, (h, w, 3), dtype=np.uint8)
    right = np.roll(left, -3, axis=1)
    return left, right


def test_infer_pad_zero_equals_forward(full_model):
    left, right = _images(64, 96)
    disp = full_model.infer(left, right)
    assert disp.dtype == np.float32 and disp.shape == (64, 96)
    to_t = lambda a: normalize(torch.from_numpy(a).permute(2, 0, 1).float() / 255)[None]
    with torch.no_grad():
        want = full_model(to_t(left), to_t(right))[0].numpy()
    np.testing.assert_allclose(disp, want, rtol=1e-6, atol=1e-6)


def test_infer_odd_size_pads_crops_and_accepts_grey_and_float():
    torch.manual_seed(0)
    m = GhostStereo(GhostStereoConfig(max_disp=32)).eval()
    left, right = _images(33, 65)
    disp = m.infer(left, right)
    assert disp.shape == (33, 65) and np.isfinite(disp).all()
    # the same crop of the padded forward: padding at the top and on the right (replicate)
    lt = torch.from_numpy(left).permute(2, 0, 1).float() / 255
    rt = torch.from_numpy(right).permute(2, 0, 1).float() / 255
    pad = lambda t: torch.nn.functional.pad(normalize(t)[None], (0, 96 - 65, 64 - 33, 0), mode="replicate")
    with torch.no_grad():
        want = m(pad(lt), pad(rt))[0, 64 - 33 :, :65].numpy()
    np.testing.assert_allclose(disp, want, rtol=1e-6, atol=1e-6)
    np.testing.assert_allclose(m.infer(lt, rt), disp, rtol=1e-6, atol=1e-6)
    grey = m.infer(left[..., 0], right[..., 0])
    assert grey.shape == (33, 65)
    m.train()
    m.infer(left, right)
    assert m.training  # infer restores the mode


def test_infer_rejects_mismatched_sizes(full_model):
    left, _ = _images(40, 60)
    _, right = _images(40, 61)
    with pytest.raises(ValueError, match="right_img: expected the same size"):
        full_model.infer(left, right)


@pytest.mark.parametrize(
    "requested, actual, same",
    [
        ("cuda", "cuda:0", True),  # torch.device("cuda") != torch.device("cuda:0"), yet model.cuda() gives cuda:0
        ("cuda", "cuda:1", True),
        ("cuda:0", "cuda:0", True),
        ("cuda:1", "cuda:0", False),
        ("cpu", "cuda:0", False),
        ("cuda", "cpu", False),
        ("cpu", "cpu", True),
        ("cpu:0", "cpu", True),
    ],
)
def test_infer_device_comparison(requested, actual, same):
    assert _same_device(torch.device(requested), torch.device(actual)) is same


def test_infer_accepts_an_equivalent_device_name_and_rejects_another():
    torch.manual_seed(0)
    m = GhostStereo(GhostStereoConfig(max_disp=32)).eval()
    left, right = _images(32, 64)
    want = m.infer(left, right)
    np.testing.assert_array_equal(m.infer(left, right, device="cpu:0"), want)
    np.testing.assert_array_equal(m.infer(left, right, device=torch.device("cpu")), want)
    with pytest.raises(ValueError, match="device: expected the model's device"):
        m.infer(left, right, device="cuda")


@pytest.mark.parametrize("size", [(544, 960), (500, 741)])
def test_infer_paper_sizes(full_model, size):
    disp = full_model.infer(*_images(*size))
    assert disp.shape == size and disp.dtype == np.float32 and np.isfinite(disp).all()


@pytest.mark.slow
@pytest.mark.parametrize("size", [(512, 960), (375, 1242)])
def test_infer_large_sizes(full_model, size):
    disp = full_model.infer(*_images(*size))
    assert disp.shape == size and disp.dtype == np.float32 and np.isfinite(disp).all()


@pytest.mark.slow
def test_torch_compile_eval_runs_and_matches(full_model):
    compiled = torch.compile(full_model)
    left, right = _pair()
    with torch.no_grad():
        out = compiled(left, right)
        want = full_model(left, right)
    torch.testing.assert_close(out, want, rtol=1e-4, atol=1e-3)


def test_with_max_disp_is_an_independent_narrower_copy():
    torch.manual_seed(0)
    wide = _randomize_bn(GhostStereo(GhostStereoConfig(max_disp=64))).eval()
    narrow = wide.with_max_disp(32)
    assert narrow.config.max_disp == 32 and wide.config.max_disp == 64
    # the same as a network built at 32 with the same weights: nothing else changed
    built = GhostStereo(GhostStereoConfig(max_disp=32)).eval()
    built.load_state_dict(wide.state_dict())
    left, right = _pair()
    seen = []
    hook = narrow.cva.register_forward_hook(lambda m, args, out: seen.append(tuple(args[0].shape)))
    with torch.no_grad():
        got, want, ref = narrow(left, right), built(left, right), wide(left, right)
    hook.remove()
    assert seen == [(1, 8, 8, H // 4, W // 4)]  # D = 32 / 4 bins
    torch.testing.assert_close(got, want, rtol=0, atol=0)
    # a convex combination of bin centres: never beyond the top bin, 4 * (D - 1) px
    assert got.max().item() <= 28 + 1e-4 and got.shape == ref.shape
    # an independent copy: changing it leaves the original alone
    with torch.no_grad():
        next(narrow.parameters()).add_(1.0)
    torch.testing.assert_close(wide(left, right), ref, rtol=0, atol=0)


def test_with_max_disp_rejects_wider_and_odd_ranges():
    m = GhostStereo(GhostStereoConfig(max_disp=64))
    with pytest.raises(ValueError, match="max_disp: expected at most this network's range 64 .*not widened"):
        m.with_max_disp(96)
    with pytest.raises(ValueError, match="max_disp: expected a multiple of 32"):
        m.with_max_disp(48)
    for bad in (True, 32.0, "32"):
        with pytest.raises(ValueError, match="max_disp: expected an integer"):
            m.with_max_disp(bad)
    assert m.with_max_disp(64).config.max_disp == 64

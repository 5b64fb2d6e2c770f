"""BatchNorm folding and the other inference-only rewrites: same outputs, original model untouched."""

import numpy as np
import pytest
import torch
import torch.nn as nn

from ghoststereo import ops
from ghoststereo.models import VARIANTS, GhostStereo, GhostStereoConfig
from ghoststereo.models.blocks3d import Ghost3DBottleneck
from ghoststereo.models.ghostnet import GhostBottleneck, SqueezeExcite
from ghoststereo.models.inference import (
    FOLDED_ATTR,
    ConvAct,
    ConvTransposeX2,
    InferenceGhostBottleneck,
    OneDNNConv2d,
    PhaseConvTranspose,
    count_batchnorm,
    fold_batchnorm,
    optimize_for_inference,
)

from helpers import randomize_bn as _randomize_bn

H, W = 64, 128


def _model(variant="full", fused=True) -> GhostStereo:
    torch.manual_seed(0)
    return _randomize_bn(GhostStereo(GhostStereoConfig(variant=variant, use_fused_ops=fused))).eval()


def _pair(h=H, w=W):
    g = torch.Generator().manual_seed(0)
    return torch.randn(1, 3, h, w, generator=g), torch.randn(1, 3, h, w, generator=g)


def _run_with_cost(model, left, right, seen=None):
    """Disparity and the aggregated cost (B, D, h, w) that its top-k regression read; ``seen`` also
    gets the upsampling weights of the head."""
    seen = {} if seen is None else seen
    handles = [
        model.cva.register_forward_hook(lambda mod, inp, out: seen.update(cost=out.squeeze(1))),
        # the head returns the logits; the weights are their softmax over the 9
        model.head.register_forward_hook(lambda mod, inp, out: seen.update(weights=torch.softmax(out, 1))),
    ]
    try:
        with torch.no_grad():
            disp = model(left, right)
    finally:
        for h in handles:
            h.remove()
    return disp, seen["cost"]


def _assert_same_prediction(model, fast, left, right):
    seen_want, seen_got = {}, {}
    want, cost_want = _run_with_cost(model, left, right, seen_want)
    got, cost_got = _run_with_cost(fast, left, right, seen_got)
    assert got.shape == want.shape == (1, H, W)
    torch.testing.assert_close(cost_got, cost_want, rtol=1e-4, atol=1e-4 * float(cost_want.abs().max()))
    # softmax weights in [0, 1]: the head's rewritten convs must not move them
    torch.testing.assert_close(seen_got["weights"], seen_want["weights"], rtol=0, atol=1e-5)
    # Top-k regression is discontinuous where the k-th and (k+1)-th costs tie: float rounding of
    # the rewritten convs may pick the other bin there (random weights make near-ties common).
    # Compare the disparity, to ~1e-4 px, wherever both runs selected the same bins at every
    # quarter-resolution pixel that the 3x3 context upsampling reads.
    k = model.config.k
    same = (
        cost_got.topk(k, dim=1).indices.sort(dim=1).values == cost_want.topk(k, dim=1).indices.sort(dim=1).values
    ).all(dim=1, keepdim=True)
    differ = torch.nn.functional.max_pool2d((~same).float(), 3, 1, 1)
    mask = torch.nn.functional.interpolate(differ, scale_factor=4, mode="nearest")[:, 0] == 0
    assert mask.float().mean() > 0.9, "the rewrite changed the top-k choice at many pixels"
    torch.testing.assert_close(got[mask], want[mask], rtol=1e-5, atol=1e-4)


@pytest.mark.parametrize("fused", [True, False], ids=["fused", "reference"])
@pytest.mark.parametrize("variant", sorted(VARIANTS))
@pytest.mark.parametrize("rewrite", [fold_batchnorm, optimize_for_inference], ids=["fold", "optimize"])
def test_rewrite_keeps_the_output(variant, fused, rewrite):
    model = _model(variant, fused)
    fast = rewrite(model)
    assert count_batchnorm(model) > 0 and count_batchnorm(fast) == 0
    _assert_same_prediction(model, fast, *_pair())


def test_the_bn_statistics_matter():
    # the parity tests would be vacuous if the randomised statistics changed nothing
    left, right = _pair()
    torch.manual_seed(0)
    plain = GhostStereo(GhostStereoConfig()).eval()
    with torch.no_grad():
        assert (plain(left, right) - _model()(left, right)).abs().max() > 1e-2


def test_original_model_and_state_dict_untouched():
    model = _model()
    before = {k: v.clone() for k, v in model.state_dict().items()}
    n_bn = count_batchnorm(model)
    fast = optimize_for_inference(model)
    after = model.state_dict()
    assert list(after) == list(before)
    for k, v in before.items():
        assert torch.equal(after[k], v), k
        assert after[k].stride() == v.stride(), k  # no layout change leaked into the original
    assert count_batchnorm(model) == n_bn and not model.training
    assert all(p.requires_grad for p in model.parameters())
    assert not getattr(model, FOLDED_ATTR, False) and getattr(fast, FOLDED_ATTR) is True
    assert not fast.training and not any(p.requires_grad for p in fast.parameters())
    # the trained layout still loads into a fresh network (what a resumed training run does)
    fresh = GhostStereo(GhostStereoConfig())
    fresh.load_state_dict(model.state_dict(), strict=True)


def test_training_mode_is_refused():
    model = _model().train()
    with pytest.raises(ValueError, match="model: expected a model in eval mode"):
        fold_batchnorm(model)
    with pytest.raises(ValueError, match="model: expected a model in eval mode"):
        optimize_for_inference(model)
    assert model.training  # the refusal did not flip the flag


def test_non_module_is_refused():
    with pytest.raises(ValueError, match="model: expected an nn.Module"):
        fold_batchnorm({"conv.weight": torch.zeros(1)})


def test_folded_copy_infers_any_size():
    model = _model()
    fast = optimize_for_inference(model)
    g = torch.Generator().manual_seed(3)
    left = (torch.rand(45, 70, 3, generator=g) * 255).to(torch.uint8).numpy()
    right = (torch.rand(45, 70, 3, generator=g) * 255).to(torch.uint8).numpy()
    got = fast.infer(left, right)
    assert got.shape == (45, 70) and got.dtype == np.float32 and np.isfinite(got).all()
    _assert_same_prediction(model, fast, *_pair())  # infer pads and normalises, then calls forward


@pytest.mark.parametrize("dims", [2, 3])
@pytest.mark.parametrize("groups", [1, 2])
def test_transposed_conv_folds_along_its_output_axis(dims, groups):
    # ConvTranspose weights are (in, out / groups, *k): the BN scale goes on axis 1, per group
    deconv = (nn.ConvTranspose2d if dims == 2 else nn.ConvTranspose3d)(4, 6, 4, 2, 1, groups=groups, bias=True)
    bn = (nn.BatchNorm2d if dims == 2 else nn.BatchNorm3d)(6)
    seq = _randomize_bn(nn.Sequential(deconv, bn, nn.ReLU())).eval()
    folded = fold_batchnorm(seq)
    assert isinstance(folded[1], nn.Identity) and isinstance(seq[1], type(bn))
    x = torch.randn(2, 4, *([5] * dims))
    with torch.no_grad():
        torch.testing.assert_close(folded(x), seq(x), rtol=1e-5, atol=1e-5)


def test_bn_without_running_stats_is_left_alone():
    seq = nn.Sequential(nn.Conv2d(3, 4, 3), nn.BatchNorm2d(4, track_running_stats=False)).eval()
    folded = fold_batchnorm(seq)
    assert isinstance(folded[1], nn.BatchNorm2d)
    x = torch.randn(2, 3, 8, 8)
    with torch.no_grad():
        torch.testing.assert_close(folded(x), seq(x))


@pytest.mark.parametrize("stride", [1, 2])
@pytest.mark.parametrize("mid", [12, 13])  # 13: odd, the Ghost module drops its last ghost map
@pytest.mark.parametrize("dims", [2, 3])
def test_bottleneck_rewrite_is_exact(dims, mid, stride):
    torch.manual_seed(0)
    if dims == 2:
        block = GhostBottleneck(8, mid, 10, 3, stride, se_ratio=0.25)
        x = torch.randn(2, 8, 12, 16)
    else:
        block = Ghost3DBottleneck(8, mid, 10, stride, se=True)
        x = torch.randn(1, 8, 6, 8, 10)
    block = _randomize_bn(block).eval()
    folded = fold_batchnorm(block)
    fast = InferenceGhostBottleneck(folded)
    assert (fast.dw_a is not None) == (stride == 2)
    with torch.no_grad():
        want = block(x)
        torch.testing.assert_close(fast(x), folded(x), rtol=0, atol=0)  # same ops, other copy order
        torch.testing.assert_close(fast(x), want, rtol=1e-5, atol=1e-5)


def test_bottleneck_rewrite_needs_a_folded_block():
    block = Ghost3DBottleneck(8, 12, 10, 2).eval()
    with pytest.raises(ValueError, match="block: expected a BN-folded bottleneck"):
        InferenceGhostBottleneck(block)


@pytest.fixture
def one_thread():
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


def _deconv(dims, cin, cout, k, s, p, bias=True):
    torch.manual_seed(0)
    return (nn.ConvTranspose2d if dims == 2 else nn.ConvTranspose3d)(cin, cout, k, s, p, bias=bias).eval()


@pytest.mark.parametrize("bias", [True, False])
@pytest.mark.parametrize(
    "geometry",
    [(4, 2, 1), (2, 2, 0), (6, 2, 2), (5, 3, 1), (3, 3, 0)],
    ids=["k4s2p1", "k2s2", "k6s2p2", "k5s3p1", "k3s3"],
)
@pytest.mark.parametrize("cout", [1, 3])
@pytest.mark.parametrize("dims", [2, 3])
def test_phase_deconv_is_exact(dims, cout, geometry, bias):
    deconv = _deconv(dims, 5, cout, *geometry, bias=bias)
    fmt = torch.channels_last if dims == 2 else torch.channels_last_3d
    deconv.weight.data = deconv.weight.data.contiguous(memory_format=fmt)
    phase = PhaseConvTranspose(deconv)
    x = torch.randn(2, 5, *((4, 6) if dims == 2 else (3, 4, 6))).contiguous(memory_format=fmt)
    with torch.no_grad():
        want = deconv(x)
        got = phase(x)
        # float64 takes the F.conv branch (oneDNN is float32 only): it must agree too
        plain = PhaseConvTranspose(_deconv(dims, 5, cout, *geometry, bias=bias).double())(x.double())
    assert got.shape == want.shape
    torch.testing.assert_close(got, want, rtol=1e-5, atol=1e-5)
    torch.testing.assert_close(plain, want.double(), rtol=1e-5, atol=1e-5)


@pytest.mark.parametrize(
    "kwargs",
    [dict(k=4, s=2, p=0), dict(k=3, s=2, p=1), dict(k=4, s=2, p=1, groups=2)],
    ids=["k-2p!=s", "asymmetric", "groups"],
)
def test_phase_deconv_refuses_other_geometries(kwargs):
    groups = kwargs.pop("groups", 1)
    deconv = nn.ConvTranspose2d(4, 2, kwargs["k"], kwargs["s"], kwargs["p"], groups=groups)
    with pytest.raises(ValueError, match="deconv: expected a groups=1 transposed conv"):
        PhaseConvTranspose(deconv)


def test_onednn_conv2d_matches_and_keeps_the_guards(one_thread):
    torch.manual_seed(0)
    conv = nn.Conv2d(16, 8, 1).eval()
    fast = optimize_for_inference(nn.Sequential(conv).eval())[0]
    assert type(fast) is OneDNNConv2d and fast.weight is not conv.weight
    x = torch.randn(2, 16, 20, 24)
    with torch.no_grad():
        torch.testing.assert_close(fast(x), conv(x), rtol=1e-5, atol=1e-5)
        with torch.autocast("cpu", dtype=torch.bfloat16):
            assert fast(x).dtype == torch.bfloat16  # autocast takes the ordinary path, which casts
        assert fast.double()(x.double()).dtype == torch.float64


def test_optimized_model_routes_2d_convs_to_onednn_and_has_one_phase_deconv(one_thread):
    fast = optimize_for_inference(_model())
    in_se = {id(c) for se in fast.modules() if isinstance(se, SqueezeExcite) for c in se.modules()}
    convs = [m for m in fast.modules() if isinstance(m, nn.Conv2d)]
    # OneDNNConv2d or its depthwise subclass (the C++ kernel where it wins, oneDNN elsewhere)
    assert len(in_se) > 10 and all(isinstance(m, OneDNNConv2d) == (id(m) not in in_se) for m in convs)
    # the 16 -> 1 deconv: the phase conv, or ops.conv_transpose_x2 where built; wider ones stay
    # (unless winograd runs their phase conv: tests/test_inference_fusion.py)
    phased = optimize_for_inference(_model(), conv_transpose_x2=False, winograd=False)
    phases = [m for m in phased.modules() if isinstance(m, PhaseConvTranspose)]
    assert len(phases) == 1 and phased.cva.up1.conv is phases[0]
    ctx2 = [m for m in fast.modules() if isinstance(m, ConvTransposeX2)]
    assert ctx2 == ([fast.cva.up1.conv] if ops.has_fused() else [])
    with (
        torch.no_grad(),
        torch.profiler.profile(activities=[torch.profiler.ProfilerActivity.CPU], record_shapes=True) as prof,
    ):
        fast(*_pair())
    slow = [
        e.input_shapes[0] for e in prof.key_averages(group_by_input_shape=True) if e.key == "aten::_slow_conv2d_forward"
    ]
    assert slow and all(s[2:] == [1, 1] for s in slow), slow  # only the SE convs, on pooled maps


def _conv_of(kind: str, cin: int = 6, cout: int = 8) -> nn.Module:
    torch.manual_seed(0)
    return {
        "conv2d": lambda: nn.Conv2d(cin, cout, 3, 1, 1),
        "conv2d_s2": lambda: nn.Conv2d(cin, cout, 3, 2, 1, bias=False),
        "conv3d": lambda: nn.Conv3d(cin, cout, 3, 1, 1),
        "depthwise3d": lambda: nn.Conv3d(cin, cin, 3, 1, 1, groups=cin),
        "conv3d_1x5x5": lambda: nn.Conv3d(cin, cout, (1, 5, 5), 1, (0, 2, 2)),
        "deconv2d": lambda: nn.ConvTranspose2d(cin, cout, 4, 2, 1, bias=False),
        "deconv3d": lambda: nn.ConvTranspose3d(cin, cout, 4, 2, 1),
    }[kind]().eval()


@pytest.mark.parametrize("layout", ["contiguous", "channels_last"])
@pytest.mark.parametrize(
    "act",
    [nn.ReLU(inplace=True), nn.LeakyReLU(0.01, inplace=True), nn.LeakyReLU(0.2)],
    ids=["relu", "leaky0.01", "leaky0.2"],
)
@pytest.mark.parametrize(
    "kind", ["conv2d", "conv2d_s2", "conv3d", "depthwise3d", "conv3d_1x5x5", "deconv2d", "deconv3d"]
)
def test_conv_act_is_bitwise_act_of_conv(kind, act, layout):
    conv = _conv_of(kind)
    dims = conv.weight.dim() - 2
    x = torch.randn(2, 6, *((7, 9) if dims == 2 else (5, 7, 9)))
    if layout == "channels_last":
        fmt = torch.channels_last if dims == 2 else torch.channels_last_3d
        x = x.contiguous(memory_format=fmt)
        conv.weight.data = conv.weight.data.contiguous(memory_format=fmt)
    fused = ConvAct(conv, act)
    with torch.no_grad():
        want = act(conv(x.clone()))
        got = fused(x)
        assert torch.equal(got, want)
        # float64 is outside oneDNN's guards: act(conv(x)) computed by PyTorch
        torch.testing.assert_close(fused.double()(x.double()), want.double(), rtol=1e-5, atol=1e-5)
    # with grad enabled (training, gradcheck) it is the ordinary, differentiable pair
    conv.float()
    xg = x.clone().requires_grad_(True)
    y = ConvAct(conv, act)(xg)
    assert y.requires_grad
    y.sum().backward()
    assert xg.grad is not None and torch.isfinite(xg.grad).all()


def test_conv_act_refuses_other_activations():
    with pytest.raises(ValueError, match="conv, act: expected a zero-padded conv and a ReLU or LeakyReLU"):
        ConvAct(nn.Conv2d(3, 4, 3), nn.Sigmoid())
    with pytest.raises(ValueError, match="conv, act"):
        ConvAct(nn.Conv2d(3, 4, 3, padding=1, padding_mode="reflect"), nn.ReLU())


def test_optimized_model_fuses_the_activations_bitwise():
    model = _model()
    left, right = _pair()
    plain = optimize_for_inference(model, fuse_activations=False)
    fast = optimize_for_inference(model)
    fused = [m for m in fast.modules() if isinstance(m, ConvAct)]
    # the encoder stem, every Ghost module's two convs, the 2D/3D BasicConvs and deconvs
    assert len(fused) >= 60 and not any(isinstance(m, ConvAct) for m in plain.modules())
    assert {m.attr for m in fused} == {"relu", "leaky_relu"}
    assert any(m.transposed for m in fused) and any(m.conv.weight.dim() == 5 for m in fused)
    with torch.no_grad():
        assert torch.equal(fast(left, right), plain(left, right))


@pytest.mark.parametrize("cl3d", [True, False])
def test_the_volume_layout_follows_the_config_in_the_optimized_copy(cl3d):
    """NHWC features make the fused gwc volume channels_last_3d; ``channels_last_3d=False`` still
    hands Ghost-CVE a contiguous volume."""
    torch.manual_seed(0)
    model = GhostStereo(GhostStereoConfig(channels_last_3d=cl3d)).eval()
    fast = optimize_for_inference(model)
    seen = {}
    handle = fast.cve.register_forward_pre_hook(lambda mod, args: seen.update(volume=args[0]))
    try:
        with torch.no_grad():
            fast(*_pair())
    finally:
        handle.remove()
    fmt = torch.channels_last_3d if cl3d else torch.contiguous_format
    assert seen["volume"].is_contiguous(memory_format=fmt)

"""The data-movement rewrites of the Ghost bottlenecks (in-place shortcut, SE gate folded into the
1x1 conv) and the optimised copy against the eager float32 model at a size that needs padding."""

import numpy as np
import pytest
import torch
import torch.nn as nn

from ghoststereo import ops
from ghoststereo.models import GhostStereo, GhostStereoConfig
from ghoststereo.models.blocks3d import Ghost3DBottleneck
from ghoststereo.models.ghostnet import GhostBottleneck
from ghoststereo.models.inference import (
    InferenceGhostBottleneck,
    SoftmaxUpsampleHead,
    compile_for_inference,
    fold_batchnorm,
    optimize_for_inference,
)
from ghoststereo.models.pretrained import load_pretrained, shipped_checkpoint_path

from helpers import randomize_bn as _randomize_bn


def _block(dims, stride, mid, se, cin=8, cout=10):
    torch.manual_seed(0)
    if dims == 2:
        block = GhostBottleneck(cin, mid, cout, 3, stride, se_ratio=0.25 if se else 0.0)
        x = torch.randn(2, cin, 12, 16).contiguous(memory_format=torch.channels_last)
    else:
        block = Ghost3DBottleneck(cin, mid, cout, stride, se=se)
        x = torch.randn(2, cin, 6, 8, 10).contiguous(memory_format=torch.channels_last_3d)
    # different samples in the batch: a gate taken from the wrong sample must show
    x[1] = x[1] * 3 - 1
    block = _randomize_bn(block).eval()
    fmt = torch.channels_last if dims == 2 else torch.channels_last_3d
    folded = fold_batchnorm(block)
    for m in folded.modules():
        if isinstance(m, (torch.nn.Conv2d, torch.nn.Conv3d)) and m.weight.dim() == x.dim():
            m.weight.data = m.weight.data.contiguous(memory_format=fmt)
    return block, folded, x


@pytest.mark.parametrize("cout", [10, 9])  # 9: an odd width, ghost2's cheap half is cut by one
@pytest.mark.parametrize("stride", [1, 2])
@pytest.mark.parametrize("dims", [2, 3])
def test_shortcut_in_place_is_exact(dims, stride, cout):
    block, folded, x = _block(dims, stride, 12, se=False, cout=cout)
    plain = InferenceGhostBottleneck(folded)
    fast = InferenceGhostBottleneck(folded, shortcut_in_place=True)
    assert fast.shortcut_in_place  # 8 -> cout channels: a conv shortcut
    before = x.clone()
    with torch.no_grad():
        want = plain(x)
        got = fast(x)
    assert torch.equal(x, before)  # the caller's tensor is never written
    # the sum is written into the shortcut conv's output, so it has that layout: channels-last
    # wherever the convs answer in it (at 1 thread PyTorch's own 3D conv answers in NCDHW)
    fmt = torch.channels_last if dims == 2 else torch.channels_last_3d
    with torch.no_grad():
        shortcut_layout = fast.shortcut(x).is_contiguous(memory_format=fmt)
    assert got.shape == want.shape and got.is_contiguous(memory_format=fmt) == shortcut_layout
    assert torch.equal(got, want)
    torch.testing.assert_close(got, block(x), rtol=1e-5, atol=1e-5)


def test_identity_shortcut_is_not_written():
    block, folded, x = _block(2, 1, 12, se=True, cin=10, cout=10)
    fast = InferenceGhostBottleneck(folded, shortcut_in_place=True, fold_se=True)
    assert not fast.shortcut_in_place and fast.fold_se
    before = x.clone()
    with torch.no_grad():
        got = fast(x)
    assert torch.equal(x, before)
    torch.testing.assert_close(got, block(x), rtol=1e-5, atol=1e-5)


@pytest.mark.parametrize("stride", [1, 2])
@pytest.mark.parametrize("dims", [2, 3])
def test_folded_se_gate_matches(dims, stride):
    block, folded, x = _block(dims, stride, 12, se=True)
    plain = InferenceGhostBottleneck(folded)
    fast = InferenceGhostBottleneck(folded, shortcut_in_place=True, fold_se=True)
    assert fast.fold_se and not plain.fold_se
    with torch.no_grad():
        want = plain(x)
        got = fast(x)
        # the gate matters: without it the output moves far more than the tolerance
        ungated = InferenceGhostBottleneck(folded)
        ungated.se = None
        assert (ungated(x) - want).abs().max() > 1e-2
    torch.testing.assert_close(got, want, rtol=1e-5, atol=1e-5)
    # one sample alone gives its own rows of the batched result (the gate is per sample)
    with torch.no_grad():
        torch.testing.assert_close(fast(x[1:2]), got[1:2], rtol=1e-5, atol=1e-5)


def test_rewrites_fall_back_with_grad_and_in_float64():
    block, folded, x = _block(3, 2, 12, se=True)
    fast = InferenceGhostBottleneck(folded, shortcut_in_place=True, fold_se=True)
    with torch.no_grad():
        want = InferenceGhostBottleneck(folded)(x)
    got = fast(x)  # grad enabled: the original order
    torch.testing.assert_close(got, want, rtol=1e-5, atol=1e-5)
    with torch.no_grad():
        torch.testing.assert_close(fast.double()(x.double()), want.double(), rtol=1e-5, atol=1e-5)


def _pair_images(h, w, seed=0):
    g = torch.Generator().manual_seed(seed)
    left = (torch.rand(h, w, 3, generator=g) * 255).to(torch.uint8).numpy()
    shift = np.roll(left, -7, axis=1)  # a plausible pair: the right view is the left one shifted
    return left, shift


def _compare_infer(model, fast, h, w, tol_px):
    left, right = _pair_images(h, w)
    want = model.infer(left, right)
    got = fast.infer(left, right)
    assert got.shape == want.shape == (h, w)
    diff = np.abs(got - want)
    # top-k regression may flip a near-tied bin at a few pixels; elsewhere the disparity agrees
    assert (diff <= tol_px).mean() > 0.99, float(diff.max())
    assert float(np.median(diff)) <= tol_px / 10


def test_optimized_copy_matches_eager_random_weights_odd_size():
    torch.manual_seed(0)
    model = _randomize_bn(GhostStereo(GhostStereoConfig())).eval()
    fast = optimize_for_inference(model)
    assert any(m.fold_se for m in fast.modules() if isinstance(m, InferenceGhostBottleneck))
    assert any(m.shortcut_in_place for m in fast.modules() if isinstance(m, InferenceGhostBottleneck))
    _compare_infer(model, fast, 70, 198, tol_px=1e-3)


@pytest.mark.shipped_weights
@pytest.mark.skipif(shipped_checkpoint_path() is None, reason="no shipped weights in this installation")
def test_optimized_copy_matches_eager_shipped_weights_odd_size():
    model = load_pretrained()
    fast = optimize_for_inference(model)
    _compare_infer(model, fast, 70, 198, tol_px=1e-3)


def test_compile_for_inference_refuses_unknown_mode_and_training_mode():
    model = _randomize_bn(GhostStereo(GhostStereoConfig())).eval()
    with pytest.raises(ValueError, match="mode: expected one of"):
        compile_for_inference(model, mode="fast")
    with pytest.raises(ValueError, match="model: expected a model in eval mode"):
        compile_for_inference(model.train())


@pytest.mark.slow
def test_compile_for_inference_matches_the_eager_copy():
    # one Ghost3D bottleneck (compiling the whole network takes minutes on a 2-core CI machine)
    block, folded, x = _block(3, 2, 12, se=True)
    compiled = compile_for_inference(torch.nn.Sequential(block).eval())
    with torch.inference_mode():
        want = optimize_for_inference(torch.nn.Sequential(block).eval())(x)
        got = compiled(x)
        again = compiled(x)
    torch.testing.assert_close(got, want, rtol=1e-4, atol=1e-4)
    assert torch.equal(got, again)


# ---- narrow 3D convs in C++ -------------------------------------------------------------------

_NARROW_ROUTED = {
    "cve.corr_stem.conv",  # 3x3x3, 8 -> 8, LeakyReLU
    "cve.agg.conv",  # 1x5x5, 8 -> 8, LeakyReLU
    "cva.down1.primary1.0",  # 1x1x1 8 -> 8, ReLU
    "cva.down1.primary2.0",  # 1x1x1 16 -> 8, linear
    "cva.agg1.primary2.0",  # 1x1x1 32 -> 8, linear, SE folded into it
}
# with conv_transpose_x2=False the last upsampling is a phase conv, 16 -> 8 phases, routed too
_NARROW_ROUTED_PHASE = _NARROW_ROUTED | {"cva.up1.conv"}


def _narrow_routed(model):
    from ghoststereo.models.inference import ConvAct, NarrowConv3d, PhaseConvTranspose

    return {
        n
        for n, m in model.named_modules()
        if isinstance(m, NarrowConv3d) or (isinstance(m, (ConvAct, PhaseConvTranspose)) and m.narrow)
    }


def _check_route(monkeypatch, option, routed, expected, op_name):
    """``option`` routes exactly ``expected`` (by ``routed(model)``), the copy's output matches the
    copy without it, and ops.``op_name`` runs (counted) only in no-grad float32 inference; returns
    the weight shapes of the calls."""
    torch.manual_seed(0)
    model = _randomize_bn(GhostStereo(GhostStereoConfig(max_disp=96))).eval()
    fast = optimize_for_inference(model)
    plain = optimize_for_inference(model, **{option: False})
    assert routed(fast) == expected
    assert routed(plain) == set()
    calls = []
    real = getattr(ops, op_name)
    monkeypatch.setattr(ops, op_name, lambda *a, **k: calls.append(a[1].shape) or real(*a, **k))
    g = torch.Generator().manual_seed(3)
    left, right = torch.randn(1, 3, 64, 192, generator=g), torch.randn(1, 3, 64, 192, generator=g)
    with torch.inference_mode():
        got, want = fast(left, right), plain(left, right)
    shapes = list(calls)
    d = (got - want).abs()
    assert d.max() < 1e-3, d.max()
    calls.clear()
    with torch.no_grad():
        fast.double()(left.double(), right.double())  # float64: oneDNN's guards, the ordinary path
    assert calls == []
    return shapes


@pytest.mark.skipif(not ops.has_fused(), reason="ghoststereo._C is not built")
def test_narrow_conv3d_routing_and_tolerance(monkeypatch):
    """The stride-1 3D convs to 8 channels, and only they, take ops.narrow_conv3d."""
    calls = _check_route(monkeypatch, "narrow_conv3d", _narrow_routed, _NARROW_ROUTED, "narrow_conv3d")
    assert len(calls) == len(_NARROW_ROUTED) and all(s[0] == 8 for s in calls)
    model = GhostStereo(GhostStereoConfig(max_disp=96)).eval()
    assert _narrow_routed(optimize_for_inference(model, conv_transpose_x2=False)) == _NARROW_ROUTED_PHASE


# ---- depthwise convs in C++ -------------------------------------------------------------------

_DEPTHWISE_ROUTED = {
    "encoder.blocks.1.0.shortcut.0",  # 2D 3x3 stride 2, 16 channels
    "encoder.blocks.1.0.dw_a",  # 2D 3x3 stride 2, 24 channels (ghost1's primary half)
    "encoder.blocks.1.0.dw_b",  # ... and its cheap half
    "encoder.blocks.3.0.shortcut.0",  # 2D 5x5 stride 2, 24 channels
    "encoder.blocks.3.0.dw_a",  # 2D 5x5 stride 2, 36 channels
    "encoder.blocks.3.0.dw_b",
    "cva.down1.shortcut.0",  # 3D 3x3x3 stride 2, 8 channels
    "cva.down1.cheap1.0",  # 3D 3x3x3, 8 channels, ReLU
    "cva.down1.dw_a",  # 3D 3x3x3 stride 2, 8 channels
    "cva.down1.dw_b",
    "cva.down1.cheap2.0",  # 3D 3x3x3, 8 channels: added in place by oneDNN, so never called
    "cva.agg1.cheap2.0",  # the same
}
_DEPTHWISE_CALLED = len(_DEPTHWISE_ROUTED) - 2


def _depthwise_routed(model):
    from ghoststereo.models.inference import ConvAct, DepthwiseConv2d, DepthwiseConv3d

    return {
        n
        for n, m in model.named_modules()
        if isinstance(m, (DepthwiseConv2d, DepthwiseConv3d)) or (isinstance(m, ConvAct) and m.depthwise)
    }


@pytest.mark.skipif(not ops.has_fused(), reason="ghoststereo._C is not built")
def test_depthwise_conv_routing_and_tolerance(monkeypatch):
    """The 3D depthwise convs to 8 channels and the strided 2D ones to 36, and only they, take
    ops.depthwise_conv."""
    calls = _check_route(monkeypatch, "depthwise_conv", _depthwise_routed, _DEPTHWISE_ROUTED, "depthwise_conv")
    assert len(calls) == _DEPTHWISE_CALLED
    assert all(s[1] == 1 and (len(s) == 5 and s[0] == 8 or len(s) == 4 and s[0] <= 36) for s in calls)


# ---- a Ghost module's cheap operation and concatenation in one pass -----------------------------

# GhostNet-1.0x's bottlenecks (blocks.i.j); the strided ones take the split depthwise path after
# ghost1 (no stride-1 cat there), those with a conv shortcut add ghost2's halves into it in place
_GHOST_BLOCKS = ("0.0", "1.0", "2.0", "3.0", "4.0", "5.0", "6.0", "6.1", "6.2", "6.3", "6.4", "7.0", "8.0", "8.1")
_GHOST_BLOCKS += ("8.2", "8.3")
_GHOST_STRIDED = {"1.0", "3.0", "5.0", "7.0"}
_GHOST_CONV_SHORTCUT = _GHOST_STRIDED | {"6.3"}
_GHOST_CAT_ROUTED = {f"encoder.blocks.{b}.cheap1" for b in _GHOST_BLOCKS if b not in _GHOST_STRIDED} | {
    f"encoder.blocks.{b}.cheap2" for b in _GHOST_BLOCKS
}


def _ghost_cat_routed(model):
    from ghoststereo.models.inference import InferenceGhostBottleneck

    out = set()
    for n, m in model.named_modules():
        if isinstance(m, InferenceGhostBottleneck):
            out |= {f"{n}.{which}" for which in ("cheap1", "cheap2") if getattr(m, f"cheap_cat{which[-1]}") is not None}
    return out


@pytest.mark.skipif(not ops.has_fused(), reason="ghoststereo._C is not built")
def test_ghost_cheap_cat_routing_and_tolerance(monkeypatch):
    """The encoder's 2D Ghost modules with a stride-1 cat, and no 3D one, take ops.ghost_cheap_cat;
    the calls are those not added into a conv shortcut in place."""
    calls = _check_route(monkeypatch, "ghost_cheap_cat", _ghost_cat_routed, _GHOST_CAT_ROUTED, "ghost_cheap_cat")
    assert len(calls) == len(_GHOST_CAT_ROUTED) - len(_GHOST_CONV_SHORTCUT)
    assert all(len(s) == 4 and s[1] == 1 for s in calls)


# ---- dense 3x3 convs by Winograd's F(4x4, 3x3) ---------------------------------------------------

# every dense 3x3 stride-1 conv2d of the network: the decoder's, the stem's stride-1 ones, the
# descriptor's, Ghost-CVE's semantic conv and the upsampling head's three
_WINOGRAD_ROUTED = {
    "decoder.up32_16.conv.conv",  # 224 -> 224 at 1/16
    "decoder.up16_8.conv.conv",
    "decoder.up8_4.conv.conv",
    "decoder.conv4.conv",
    "stem.stem2.1.conv",  # 32 -> 32 at 1/2
    "stem.stem4.1.conv",
    "descriptor.conv.conv",  # 96 -> 48 at 1/4
    "cve.semantic.0.conv",
    "head.spx4.0.conv",
    "head.spx4.1.conv",
    "head.spx2.conv.conv",  # 64 -> 64 at 1/2
    # the 2x transposed convs to at most 24 channels, as their phase conv + pixel shuffle
    "decoder.up8_4.up.conv",  # 80 -> 24 at 1/8 -> 1/4, LeakyReLU
    "head.spx",  # 64 -> 9 at 1/2 -> 1/1
    # the hourglass's 1x5x5 conv3ds of 16-48 channels, a 5x5 conv2d of each depth slice (F(2x2, 5x5))
    *(f"cva.cgf{s}.{m}.conv" for s in (8, 16, 32) for m in ("att.0", "agg")),
}


def _winograd_routed(model):
    from ghoststereo.models.inference import ConvAct, WinogradConv2d, WinogradConv3d, WinogradDeconv2d

    return {
        n
        for n, m in model.named_modules()
        if isinstance(m, (WinogradConv2d, WinogradConv3d, WinogradDeconv2d)) or (isinstance(m, ConvAct) and m.winograd)
    }


@pytest.mark.skipif(not ops.has_fused(), reason="ghoststereo._C is not built")
def test_winograd_routing_and_tolerance(monkeypatch):
    """The dense 3x3 stride-1 conv2ds and the 2x transposed conv2ds to at most 24 channels (as their
    phase conv: 4 x C_out phases), and only they, take ops.winograd_conv2d."""
    calls = _check_route(monkeypatch, "winograd", _winograd_routed, _WINOGRAD_ROUTED, "winograd_conv2d")
    assert len(calls) == len(_WINOGRAD_ROUTED)
    assert all(tuple(s[2:]) in ((3, 3), (5, 5)) and s[1] >= 16 for s in calls)
    assert sorted(s[0] for s in calls if s[0] in (36, 96)) == [36, 96]  # the head's 9 and the decoder's 24
    assert sum(tuple(s[2:]) == (5, 5) for s in calls) == 6  # the depth slices' 5x5 kernels


def _count_winograd(monkeypatch):
    calls = []
    real = ops.winograd_conv2d
    monkeypatch.setattr(ops, "winograd_conv2d", lambda *a, **k: calls.append(tuple(a[1].shape)) or real(*a, **k))
    return calls


def _as_onednn(conv):
    from ghoststereo.models.inference import OneDNNConv2d, _as_class

    return _as_class(conv, OneDNNConv2d)


@pytest.mark.skipif(not ops.has_fused(), reason="ghoststereo._C is not built")
@pytest.mark.parametrize("dims", [2, 3])
def test_winograd_modules_call_the_kernel_only_in_float32_inference(monkeypatch, dims):
    """A bare WinogradConv2d (3x3) / WinogradConv3d (1x5x5, per depth slice) calls the C++ kernel in
    no-grad float32 inference, within the float32 tolerance of the conv and in the channels-last
    layout; with a gradient or in float64 it is the ordinary conv."""
    from ghoststereo.models.inference import WinogradConv2d, WinogradConv3d, _route_winograd

    torch.manual_seed(0)
    if dims == 2:
        conv = torch.nn.Conv2d(24, 40, 3, padding=1).eval()
        x = torch.randn(2, 24, 13, 30).contiguous(memory_format=torch.channels_last)
        fmt, f, cls = torch.channels_last, torch.nn.functional.conv2d, WinogradConv2d
        holder = torch.nn.Sequential(_as_onednn(conv))
    else:
        conv = torch.nn.Conv3d(16, 24, (1, 5, 5), padding=(0, 2, 2)).eval()
        x = torch.randn(2, 16, 3, 7, 13).contiguous(memory_format=torch.channels_last_3d)
        fmt, f, cls = torch.channels_last_3d, torch.nn.functional.conv3d, WinogradConv3d
        holder = torch.nn.Sequential(conv)
    assert _route_winograd(holder) == 1 and isinstance(holder[0], cls)
    want = f(x.double(), conv.weight.double(), conv.bias.double(), 1, conv.padding)
    calls = _count_winograd(monkeypatch)
    with torch.no_grad():
        got = holder(x)
    assert len(calls) == 1 and got.is_contiguous(memory_format=fmt)
    torch.testing.assert_close(got.double(), want, rtol=1e-5, atol=1e-5 * float(want.abs().max()))
    calls.clear()
    with torch.no_grad():
        torch.testing.assert_close(holder.double()(x.double()), want, rtol=1e-10, atol=1e-10)
    y = holder.float()(x.requires_grad_())
    assert calls == [] and y.grad_fn is not None
    y.sum().backward()
    assert x.grad is not None and holder[0].weight.grad is not None


@pytest.mark.skipif(not ops.has_fused(), reason="ghoststereo._C is not built")
def test_winograd_depth_slices_match_the_conv3d(monkeypatch):
    """A 1x5x5 conv3d (with its activation, in a ConvAct) as ops.winograd_conv2d over the depth
    slices: the conv3d's values within the float32 tolerance, channels_last_3d out; batch 2, odd sizes."""
    from ghoststereo.models.inference import ConvAct, _route_winograd

    torch.manual_seed(0)
    conv = torch.nn.Conv3d(16, 24, (1, 5, 5), padding=(0, 2, 2)).eval()
    holder = torch.nn.Sequential(ConvAct(conv, torch.nn.ReLU()))
    assert _route_winograd(holder) == 1 and holder[0].winograd
    x = torch.randn(2, 16, 3, 7, 13).contiguous(memory_format=torch.channels_last_3d)
    want = torch.relu(torch.nn.functional.conv3d(x.double(), conv.weight.double(), conv.bias.double(), 1, (0, 2, 2)))
    calls = _count_winograd(monkeypatch)
    with torch.no_grad():
        got = holder(x)
    assert calls == [(24, 16, 5, 5)] and got.is_contiguous(memory_format=torch.channels_last_3d)
    torch.testing.assert_close(got.double(), want, rtol=1e-5, atol=1e-5 * float(want.abs().max()))


@pytest.mark.skipif(not ops.has_fused(), reason="ghoststereo._C is not built")
@pytest.mark.parametrize("act", [None, torch.nn.LeakyReLU(0.1)], ids=["bare", "leaky_relu"])
def test_winograd_phase_deconv_matches_the_deconv(monkeypatch, act):
    """A 2x transposed conv2d as its phase conv on ops.winograd_conv2d + pixel shuffle: bare (a
    WinogradDeconv2d) or with its activation (a ConvAct); odd sizes, batch 2. The state-dict keys stay
    the deconv's, and in float64 it is the deconvolution itself."""
    from ghoststereo.models.inference import ConvAct, WinogradDeconv2d, _route_winograd

    torch.manual_seed(0)
    deconv = torch.nn.ConvTranspose2d(16, 9, 4, 2, 1).eval()
    holder = torch.nn.Sequential(deconv if act is None else ConvAct(deconv, act))
    keys = set(holder.state_dict())
    assert _route_winograd(holder) == 1
    routed = holder[0]
    assert isinstance(routed, WinogradDeconv2d) if act is None else (isinstance(routed, ConvAct) and routed.winograd)
    assert set(holder.state_dict()) == keys
    x = torch.randn(2, 16, 7, 11).contiguous(memory_format=torch.channels_last)
    want = torch.nn.functional.conv_transpose2d(x.double(), deconv.weight.double(), deconv.bias.double(), 2, 1)
    if act is not None:
        want = act(want)
    calls = _count_winograd(monkeypatch)
    with torch.no_grad():
        got = routed(x)
    assert calls == [(36, 16, 3, 3)] and got.shape == (2, 9, 14, 22)
    torch.testing.assert_close(got.double(), want, rtol=1e-5, atol=1e-5 * float(want.abs().max()))
    calls.clear()
    with torch.no_grad():
        torch.testing.assert_close(routed.double()(x.double()), want, rtol=1e-10, atol=1e-10)
    assert calls == []


# ---- the single-channel 2x transposed conv in C++ ---------------------------------------------


def _conv_transpose_x2_routed(model):
    from ghoststereo.models.inference import ConvTransposeX2

    return {n for n, m in model.named_modules() if isinstance(m, ConvTransposeX2)}


@pytest.mark.skipif(not ops.has_fused(), reason="ghoststereo._C is not built")
def test_conv_transpose_x2_routing_and_tolerance(monkeypatch):
    """Ghost-CVA's last upsampling (16 -> 1, kernel 4, stride 2), and only it, takes ops.conv_transpose_x2;
    without the option it is the phase conv."""
    from ghoststereo.models.inference import PhaseConvTranspose

    calls = _check_route(
        monkeypatch, "conv_transpose_x2", _conv_transpose_x2_routed, {"cva.up1.conv"}, "conv_transpose_x2"
    )
    assert calls == [torch.Size([16, 1, 4, 4, 4])]
    plain = optimize_for_inference(GhostStereo(GhostStereoConfig(max_disp=96)).eval(), conv_transpose_x2=False)
    assert isinstance(plain.cva.up1.conv, PhaseConvTranspose)


@pytest.mark.skipif(not ops.has_fused(), reason="ghoststereo._C is not built")
@pytest.mark.parametrize("bias", [True, False])
@pytest.mark.parametrize("dims", [2, 3])
def test_conv_transpose_x2_module_matches_its_deconv(monkeypatch, dims, bias):
    """ConvTransposeX2 computes its deconv on the C++ path (float32 no-grad, where ops.conv_transpose_x2
    runs), and through autograd (gradients equal the deconv's) and in float64 on the ordinary one."""
    from ghoststereo.models.inference import ConvTransposeX2

    calls = []
    real = ops.conv_transpose_x2
    monkeypatch.setattr(ops, "conv_transpose_x2", lambda *a, **k: calls.append(a[0].dtype) or real(*a, **k))
    torch.manual_seed(0)
    deconv = (nn.ConvTranspose2d if dims == 2 else nn.ConvTranspose3d)(6, 1, 4, 2, 1, bias=bias)
    fast = ConvTransposeX2(deconv)
    x = torch.randn(2, 6, *(3, 5, 7)[3 - dims :])
    with torch.no_grad():
        torch.testing.assert_close(fast(x), deconv(x), rtol=1e-5, atol=1e-5)
        assert calls == [torch.float32]
        torch.testing.assert_close(fast.double()(x.double()), deconv.double()(x.double()), rtol=1e-12, atol=1e-12)
    xg = x.double().requires_grad_()
    fast(xg).square().sum().backward()
    want = torch.autograd.grad(deconv(xg).square().sum(), xg)[0]
    torch.testing.assert_close(xg.grad, want)
    assert calls == [torch.float32]  # float64 and the gradient took conv_transpose{2,3}d
    with pytest.raises(ValueError, match="deconv: expected a groups=1 transposed conv with kernel 4"):
        ConvTransposeX2(nn.ConvTranspose3d(6, 1, 3, 2, 1))


@pytest.mark.skipif(not ops.has_fused(), reason="ghoststereo._C is not built")
@pytest.mark.parametrize(
    "name", ["narrow_conv3d", "depthwise_conv", "ghost_cheap_cat", "conv_transpose_x2", "winograd_conv2d"]
)
def test_inference_kernel_faces_are_differentiable_through_the_reference(name):
    g = torch.Generator().manual_seed(0)
    x = torch.randn(1, 5, 3, 4, 6, generator=g, dtype=torch.float64, requires_grad=True)
    if name == "winograd_conv2d":
        x = torch.randn(1, 5, 4, 6, generator=g, dtype=torch.float64, requires_grad=True)
        w = torch.randn(3, 5, 3, 3, generator=g, dtype=torch.float64, requires_grad=True)
        b = torch.randn(3, generator=g, dtype=torch.float64, requires_grad=True)
        args = ("leaky_relu", 0.2)
    elif name == "narrow_conv3d":
        w = torch.randn(8, 5, 3, 3, 3, generator=g, dtype=torch.float64, requires_grad=True)
        b = torch.randn(8, generator=g, dtype=torch.float64, requires_grad=True)
        args = ([1, 1, 1], "leaky_relu", 0.2)
    elif name == "conv_transpose_x2":
        w = torch.randn(5, 3, 4, 4, 4, generator=g, dtype=torch.float64, requires_grad=True)
        b = torch.randn(3, generator=g, dtype=torch.float64, requires_grad=True)
        args = ("leaky_relu", 0.2, False)
    elif name == "ghost_cheap_cat":
        w = torch.randn(4, 1, 3, 3, 3, generator=g, dtype=torch.float64, requires_grad=True)
        b = torch.randn(4, generator=g, dtype=torch.float64, requires_grad=True)
        args = ("leaky_relu", 0.2)
    else:
        w = torch.randn(5, 1, 3, 3, 3, generator=g, dtype=torch.float64, requires_grad=True)
        b = torch.randn(5, generator=g, dtype=torch.float64, requires_grad=True)
        args = ([2, 1, 2], [1, 1, 1], "leaky_relu", 0.2)
    f = lambda x, w, b: getattr(ops, name)(x, w, b, *args)  # noqa: E731
    assert torch.autograd.gradcheck(f, (x, w, b))
    y = f(x, w, b)
    assert y.grad_fn is not None
    # the raw op is the inference kernel: its backward says so instead of returning a wrong gradient
    raw = getattr(torch.ops.ghoststereo, name)(x, w, b, *args)
    torch.testing.assert_close(raw, y.detach(), rtol=1e-12, atol=1e-12)
    with pytest.raises(RuntimeError, match="inference kernel without a backward"):
        raw.sum().backward()


# ---- the upsampling weights' softmax inside the upsampling -------------------------------------


def test_softmax_upsample_head(monkeypatch):
    """softmax_upsample=True (the default) swaps the head for SoftmaxUpsampleHead (the same children and
    state-dict keys), whose upsamplings are ops.softmax_context_upsample calls (the disparity's and the
    confidence's); both agree with the copy without it, which softmaxes once with torch as the model does."""
    torch.manual_seed(0)
    model = _randomize_bn(GhostStereo(GhostStereoConfig(max_disp=96))).eval()
    fast, plain = optimize_for_inference(model), optimize_for_inference(model, softmax_upsample=False)
    assert type(fast.head) is SoftmaxUpsampleHead and type(plain.head) is type(model.head)
    assert fast.state_dict().keys() == plain.state_dict().keys()
    calls = []
    real = ops.softmax_context_upsample
    monkeypatch.setattr(ops, "softmax_context_upsample", lambda *a: calls.append(a[1].shape) or real(*a))
    g = torch.Generator().manual_seed(3)
    left, right = torch.randn(1, 3, 64, 192, generator=g), torch.randn(1, 3, 64, 192, generator=g)
    with torch.inference_mode():
        got, got_conf = fast(left, right, return_confidence=True)
        want, want_conf = plain(left, right, return_confidence=True)
    assert calls == [(1, 9, 64, 192)] * 2
    assert (got - want).abs().max() < 1e-3
    assert (got_conf - want_conf).abs().max() < 1e-5

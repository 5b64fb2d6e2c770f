"""Fused CPU ops against their reference definitions: values, gradients, registration, errors."""

from __future__ import annotations

import os
import subprocess
import sys
import textwrap
import zlib

import pytest
import torch

from ghoststereo import ops, reference

from helpers import layout as _layout
from helpers import tied_free_cost as _tied_free_cost

pytestmark = pytest.mark.skipif(not ops.has_fused(), reason="ghoststereo._C is not built")

TOL = {torch.float64: dict(rtol=1e-12, atol=1e-12), torch.float32: dict(rtol=1e-5, atol=1e-6)}


def _seed(*params) -> int:
    # not hash(): string hashes change with every process, and a failure could not be reproduced
    return zlib.crc32(repr(params).encode())


# ---------------------------------------------------------------------------- gwc_volume

GWC_CASES = [
    # (B, C, H, W, G, D)
    (1, 8, 5, 7, 2, 4),
    (2, 6, 3, 5, 6, 9),  # G = C, W < D
    (1, 4, 4, 3, 1, 6),  # G = 1, W < D
    (2, 12, 7, 9, 3, 12),
    (1, 14, 3, 8, 2, 5),  # C/G = 7: the generic (not unrolled) channel loop
    # the unrolled channel counts per group (6 is the network's 48 / 8), and a row wide enough for
    # full 16-lane float32 passes plus a tail
    (1, 48, 3, 13, 8, 16),
    (2, 16, 3, 9, 2, 12),  # C/G = 8, W < D
    (1, 48, 2, 7, 4, 5),  # C/G = 12
    (1, 32, 2, 6, 2, 9),  # C/G = 16, W < D
    (2, 48, 3, 77, 8, 24),
    # channels-last with G a multiple of 8: the pixel-major loop, two vectors of groups per pixel,
    # a row longer than its pixel block (32) with a tail, and d >= W
    (2, 32, 2, 41, 16, 7),
    (1, 16, 2, 5, 8, 9),
]


@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
@pytest.mark.parametrize("case", GWC_CASES)
@pytest.mark.parametrize("normalize", [False, True])
@pytest.mark.parametrize("layout", ["contiguous", "channels_last", "strided"])
def test_gwc_volume_matches_reference(dtype, case, normalize, layout):
    b, c, h, w, g, d = case
    gen = torch.Generator().manual_seed(_seed(case, normalize, layout))
    left = torch.randn(b, c, h, w, generator=gen, dtype=dtype)
    right = torch.randn(b, c, h, w, generator=gen, dtype=dtype)
    expected = reference.gwc_volume(left, right, d, g, normalize)
    got = ops.gwc_volume(_layout(left, layout), _layout(right, layout), d, g, normalize)
    assert got.shape == (b, g, d, h, w) and got.dtype == dtype
    # channels_last features give a channels_last_3d volume, everything else the plain layout
    cl = layout == "channels_last"
    assert ops.volume_channels_last(_layout(left, layout)) == cl
    assert got.is_contiguous(memory_format=torch.channels_last_3d if cl else torch.contiguous_format)
    torch.testing.assert_close(got, expected, **TOL[dtype])
    # the layout changes where the values go, not one bit of them
    assert torch.equal(got, ops.gwc_volume(left, right, d, g, normalize))
    for disp in range(d):  # x < d is exactly zero, also for d >= W
        assert torch.all(got[:, :, disp, :, : min(disp, w)] == 0)


@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
@pytest.mark.parametrize("normalize", [False, True])
@pytest.mark.parametrize("layout", ["contiguous", "channels_last", "strided"])
@pytest.mark.parametrize("case", [(2, 12, 5, 11, 4, 8), (2, 6, 3, 5, 2, 9), (1, 48, 2, 37, 8, 12)])
def test_gwc_volume_backward_matches_reference(dtype, normalize, layout, case):
    gen = torch.Generator().manual_seed(3)
    b, c, h, w, g, d = case
    left = torch.randn(b, c, h, w, generator=gen, dtype=dtype)
    right = torch.randn(b, c, h, w, generator=gen, dtype=dtype)
    grad = torch.randn(b, g, d, h, w, generator=gen, dtype=dtype)

    def grads(fn, l0, r0):
        l1 = _layout(l0, layout).detach().requires_grad_()
        r1 = _layout(r0, layout).detach().requires_grad_()
        fn(l1, r1, d, g, normalize).backward(grad)
        return l1.grad, r1.grad

    for got, exp in zip(grads(ops.gwc_volume, left, right), grads(reference.gwc_volume, left, right)):
        torch.testing.assert_close(got, exp, **TOL[dtype])


def test_gwc_volume_layout_rule():
    x = torch.randn(2, 8, 4, 6)
    assert not ops.volume_channels_last(x)
    cl = x.contiguous(memory_format=torch.channels_last)
    assert ops.volume_channels_last(cl) and ops.volume_channels_last(cl[1:])  # a batch slice stays NHWC
    # 1 x 1 images are both layouts at once: the plain one wins, as for every ambiguous stride
    one = torch.randn(2, 8, 1, 1).contiguous(memory_format=torch.channels_last)
    assert not ops.volume_channels_last(one) and ops.gwc_volume(one, one, 3, 2).is_contiguous()
    # mixed layouts: left decides, the values do not care
    got = ops.gwc_volume(cl, x, 5, 4, True)
    assert got.is_contiguous(memory_format=torch.channels_last_3d)
    assert torch.equal(got, ops.gwc_volume(x, x, 5, 4, True))
    assert ops.gwc_volume(x, cl, 5, 4, True).is_contiguous()
    # the same with 8 groups (the pixel-major loop), right read through its plain strides
    x8, y8 = torch.randn(2, 2, 16, 3, 35).unbind(0)
    got = ops.gwc_volume(x8.contiguous(memory_format=torch.channels_last), y8, 6, 8, True)
    assert got.is_contiguous(memory_format=torch.channels_last_3d)
    assert torch.equal(got, ops.gwc_volume(x8, y8, 6, 8, True))
    torch.testing.assert_close(got, reference.gwc_volume(x8, y8, 6, 8, True), rtol=1e-5, atol=1e-6)


def test_gwc_volume_layout_rule_holds_on_the_reference_fallback():
    # meta tensors take the reference path inside ops: the layout promise is the same there
    cl = torch.randn(1, 8, 4, 6, device="meta").contiguous(memory_format=torch.channels_last)
    got = ops.gwc_volume(cl, cl, 5, 4, True)
    assert got.device.type == "meta" and got.is_contiguous(memory_format=torch.channels_last_3d)
    assert ops.gwc_volume(cl.contiguous(), cl.contiguous(), 5, 4, True).is_contiguous()


def test_gwc_volume_only_one_input_requires_grad():
    gen = torch.Generator().manual_seed(4)
    left = torch.randn(1, 4, 3, 6, generator=gen, dtype=torch.float64, requires_grad=True)
    right = torch.randn(1, 4, 3, 6, generator=gen, dtype=torch.float64)
    ops.gwc_volume(left, right, 4, 2, True).sum().backward()
    ref_left = left.detach().clone().requires_grad_()
    reference.gwc_volume(ref_left, right, 4, 2, True).sum().backward()
    torch.testing.assert_close(left.grad, ref_left.grad, **TOL[torch.float64])
    only_right = right.clone().requires_grad_()
    ops.gwc_volume(left.detach(), only_right, 4, 2, False).sum().backward()
    ref_right = right.clone().requires_grad_()
    reference.gwc_volume(left.detach(), ref_right, 4, 2, False).sum().backward()
    torch.testing.assert_close(only_right.grad, ref_right.grad, **TOL[torch.float64])


def test_gwc_volume_zero_vectors_give_zero_not_nan():
    gen = torch.Generator().manual_seed(5)
    left = torch.randn(1, 8, 3, 6, generator=gen, dtype=torch.float64)
    right = torch.randn(1, 8, 3, 6, generator=gen, dtype=torch.float64)
    left[:, :4, 1, :] = 0  # group 0 of row 1 is an all-zero vector in the left view
    right[:, 4:, :, 2] = 0  # group 1 of column 2 in the right view
    right[:, :, 0, :] = 0  # row 0: every group of the right view
    lf, rf = left.clone().requires_grad_(), right.clone().requires_grad_()
    out = ops.gwc_volume(lf, rf, 5, 2, normalize=True)
    assert torch.isfinite(out).all()
    assert torch.all(out[:, 0, :, 1, :] == 0) and torch.all(out[:, :, :, 0, :] == 0)
    lr, rr = left.clone().requires_grad_(), right.clone().requires_grad_()
    torch.testing.assert_close(out, reference.gwc_volume(lr, rr, 5, 2, normalize=True), **TOL[torch.float64])
    grad = torch.randn(out.shape, generator=gen, dtype=torch.float64)
    out.backward(grad)
    reference.gwc_volume(lr, rr, 5, 2, normalize=True).backward(grad)
    assert torch.isfinite(lf.grad).all() and torch.isfinite(rf.grad).all()
    torch.testing.assert_close(lf.grad, lr.grad, **TOL[torch.float64])
    torch.testing.assert_close(rf.grad, rr.grad, **TOL[torch.float64])


# ------------------------------------------------------------------------ topk_regression

# the network's 48 bins (3 row blocks in the backward, a full 256-pixel chunk plus a tail), and a
# row longer than one chunk
TOPK_CASES = [(1, 7, 5, 9), (2, 12, 3, 4), (3, 5, 1, 1), (2, 48, 9, 31), (1, 17, 1, 257)]


@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
@pytest.mark.parametrize("case", TOPK_CASES)
@pytest.mark.parametrize("k", ["1", "2", "3", "D-1", "D"])
@pytest.mark.parametrize("layout", ["contiguous", "channels_last", "strided"])
def test_topk_regression_matches_reference(dtype, case, k, layout):
    b, d, h, w = case
    kk = {"D": d, "D-1": d - 1}.get(k) or int(k)
    gen = torch.Generator().manual_seed(_seed(case, k, layout))
    cost = _tied_free_cost(b, d, h, w, dtype, gen)
    expected = reference.topk_regression(cost, kk)
    got = ops.topk_regression(_layout(cost, layout), kk)
    assert got.shape == (b, 1, h, w) and got.dtype == dtype
    torch.testing.assert_close(got, expected, **TOL[dtype])

    c_ops = _layout(cost, layout).detach().requires_grad_()
    c_ref = cost.detach().clone().requires_grad_()
    grad = torch.randn(b, 1, h, w, generator=gen, dtype=dtype)
    ops.topk_regression(c_ops, kk).backward(grad)
    reference.topk_regression(c_ref, kk).backward(grad)
    # the gradient holds (bin - output) differences of numbers up to D: float rounding of that size
    atol = max(TOL[dtype]["atol"], torch.finfo(dtype).eps * d)
    torch.testing.assert_close(c_ops.grad, c_ref.grad, rtol=TOL[dtype]["rtol"], atol=atol)
    # Gradient only into the k selected costs.
    assert int((c_ops.grad != 0).sum(dim=1).max()) <= kk


def test_topk_regression_ties_lower_index_wins():
    cost = torch.zeros(1, 6, 2, 3)
    cost[:, 4] = 1.0  # a unique maximum at index 4, then a five-way tie at 0
    assert torch.all(ops.topk_regression(cost, 1) == 4)
    # k = 2: {4, 0} with softmax weights (e / (e + 1), 1 / (e + 1)).
    e = torch.exp(torch.tensor(1.0))
    torch.testing.assert_close(ops.topk_regression(cost, 2), torch.full((1, 1, 2, 3), 4 * e / (e + 1)))
    flat = torch.zeros(1, 5, 1, 2)
    torch.testing.assert_close(ops.topk_regression(flat, 2), torch.full((1, 1, 1, 2), 0.5))
    torch.testing.assert_close(ops.topk_regression(flat, 5), torch.full((1, 1, 1, 2), 2.0))
    # k = 3 on ties: the lowest indices win, {0, 1, 2} -> 1.0; with the maximum at 4: {4, 0, 1}
    torch.testing.assert_close(ops.topk_regression(flat, 3), torch.full((1, 1, 1, 2), 1.0))
    torch.testing.assert_close(ops.topk_regression(cost, 3), torch.full((1, 1, 2, 3), (4 * e + 1) / (e + 2)))


def test_topk_regression_nan_is_selected_and_propagates_like_the_reference():
    gen = torch.Generator().manual_seed(22)
    cost = _tied_free_cost(1, 8, 2, 3, torch.float32, gen)
    cost[0, 3, 1, 2] = float("nan")
    for k in (1, 2, 8):
        got, want = ops.topk_regression(cost, k), reference.topk_regression(cost, k)
        assert torch.isnan(got[0, 0, 1, 2]) and torch.isnan(want[0, 0, 1, 2])
        finite = ~torch.isnan(want)
        assert int(finite.sum()) == 5
        torch.testing.assert_close(got[finite], want[finite])


# ----------------------------------------------------------------------- context_upsample

UP_CASES = [(1, 3, 5, 1), (2, 4, 3, 2), (1, 5, 2, 4), (2, 1, 1, 3), (2, 3, 37, 4)]  # (B, h, w, s); the last: wide rows


@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
@pytest.mark.parametrize("case", UP_CASES)
@pytest.mark.parametrize("layout", ["contiguous", "channels_last", "strided"])
def test_context_upsample_matches_reference(dtype, case, layout):
    b, h, w, s = case
    gen = torch.Generator().manual_seed(_seed(case, layout))
    disp = torch.randn(b, 1, h, w, generator=gen, dtype=dtype)
    weights = torch.randn(b, 9, s * h, s * w, generator=gen, dtype=dtype)
    expected = reference.context_upsample(disp, weights)
    d_ops = _layout(disp, layout).detach().requires_grad_()
    w_ops = _layout(weights, layout).detach().requires_grad_()
    got = ops.context_upsample(d_ops, w_ops)
    assert got.shape == (b, 1, s * h, s * w) and got.dtype == dtype
    torch.testing.assert_close(got, expected, **TOL[dtype])
    # weights are read in place with their strides: the same bits as from a contiguous copy
    with torch.no_grad():
        assert torch.equal(got, ops.context_upsample(disp, weights))

    d_ref = disp.detach().clone().requires_grad_()
    w_ref = weights.detach().clone().requires_grad_()
    grad = torch.randn(b, 1, s * h, s * w, generator=gen, dtype=dtype)
    got.backward(grad)
    reference.context_upsample(d_ref, w_ref).backward(grad)
    torch.testing.assert_close(d_ops.grad, d_ref.grad, **TOL[dtype])
    torch.testing.assert_close(w_ops.grad, w_ref.grad, **TOL[dtype])


@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
@pytest.mark.parametrize("case", UP_CASES)
@pytest.mark.parametrize("layout", ["contiguous", "channels_last", "strided"])
def test_softmax_context_upsample_matches_softmax_then_upsample(dtype, case, layout):
    b, h, w, s = case
    gen = torch.Generator().manual_seed(_seed(case, layout, "softmax"))
    disp = torch.randn(b, 1, h, w, generator=gen, dtype=dtype)
    logits = 4 * torch.randn(b, 9, s * h, s * w, generator=gen, dtype=dtype)
    with torch.no_grad():
        got = ops.softmax_context_upsample(disp, _layout(logits, layout))
        assert got.shape == (b, 1, s * h, s * w) and got.dtype == dtype and got.is_contiguous()
        torch.testing.assert_close(got, reference.softmax_context_upsample(disp, logits), **TOL[dtype])
        # the logits' layout changes where they are read from, not one bit of the result
        if layout != "contiguous":
            assert torch.equal(got, ops.softmax_context_upsample(disp, logits))


def test_softmax_context_upsample_extreme_logits():
    """Logits far apart (exp underflows), -inf (a tap ruled out) and NaN (propagates, never hidden)."""
    gen = torch.Generator().manual_seed(5)
    disp = 50 * torch.rand(1, 1, 3, 4, generator=gen)
    logits = torch.randn(1, 9, 6, 8, generator=gen)
    logits[:, 0] += 300.0
    logits[:, 3] = float("-inf")
    logits[:, 5] -= 1e4
    with torch.no_grad():
        got = ops.softmax_context_upsample(disp, logits)
        torch.testing.assert_close(got, reference.softmax_context_upsample(disp, logits), rtol=1e-6, atol=1e-5)
        logits[0, 2, 1, 1] = float("nan")
        got = ops.softmax_context_upsample(disp, logits)
    assert torch.isnan(got[0, 0, 1, 1]) and torch.isfinite(got).sum() == got.numel() - 1


@pytest.mark.parametrize("dtype", [torch.bfloat16, torch.float16])
def test_softmax_context_upsample_low_precision(dtype):
    gen = torch.Generator().manual_seed(6)
    disp = torch.randn(1, 1, 4, 5, generator=gen).to(dtype)
    logits = torch.randn(1, 9, 8, 10, generator=gen).to(dtype)
    with torch.no_grad():
        got = ops.softmax_context_upsample(disp, logits)
    assert got.dtype == dtype
    want = reference.softmax_context_upsample(disp.float(), logits.float())
    torch.testing.assert_close(got.float(), want, rtol=2**-7, atol=1e-3)
    # the backward in the same precision scheme: 16-bit weights and products, float32 sums
    d16, l16 = disp.clone().requires_grad_(), logits.clone().requires_grad_()
    d32, l32 = disp.float().requires_grad_(), logits.float().requires_grad_()
    cot = torch.randn(got.shape, generator=gen)
    ops.softmax_context_upsample(d16, l16).backward(cot.to(dtype))
    reference.softmax_context_upsample(d32, l32).backward(cot)
    assert d16.grad.dtype == l16.grad.dtype == dtype
    torch.testing.assert_close(d16.grad.float(), d32.grad, rtol=2**-6, atol=1e-2)
    torch.testing.assert_close(l16.grad.float(), l32.grad, rtol=2**-6, atol=1e-2)


def test_softmax_context_upsample_same_bits_with_and_without_a_gradient():
    """The forward is the same kernel whether autograd records it or not (a face that sent calls with a
    gradient to torch.softmax + context_upsample would differ in the last bits); the gradients match
    softmax + context_upsample."""
    gen = torch.Generator().manual_seed(7)
    disp = torch.randn(2, 1, 3, 5, generator=gen)
    logits = 3 * torch.randn(2, 9, 12, 20, generator=gen)
    with torch.no_grad():
        plain = ops.softmax_context_upsample(disp, logits)
    d, lg = disp.clone().requires_grad_(), logits.clone().requires_grad_()
    got = ops.softmax_context_upsample(d, lg)
    assert got.grad_fn is not None and torch.equal(got.detach(), plain)
    cot = torch.randn(got.shape, generator=gen)
    got.backward(cot)
    d_ref, l_ref = disp.clone().requires_grad_(), logits.clone().requires_grad_()
    reference.softmax_context_upsample(d_ref, l_ref).backward(cot)
    torch.testing.assert_close(d.grad, d_ref.grad, rtol=1e-5, atol=1e-6)
    torch.testing.assert_close(lg.grad, l_ref.grad, rtol=1e-5, atol=1e-6)


# ------------------------------------------------------------------- double backward


def test_double_backward_through_the_reference():
    # create_graph=True: the VJP goes through the reference, so second derivatives exist and agree
    # with finite differences; its first derivatives equal the C++ backward's.
    from torch.autograd import gradgradcheck

    gen = torch.Generator().manual_seed(21)
    left = torch.randn(1, 4, 2, 5, generator=gen, dtype=torch.float64, requires_grad=True)
    right = torch.randn(1, 4, 2, 5, generator=gen, dtype=torch.float64, requires_grad=True)
    for normalize in (False, True):
        assert gradgradcheck(lambda a, b, n=normalize: ops.gwc_volume(a, b, 3, 2, n), (left, right))
    assert gradgradcheck(lambda b: ops.gwc_volume(left.detach(), b, 3, 2, True), (right,))
    cost = _tied_free_cost(1, 6, 2, 3, torch.float64, gen).requires_grad_()
    assert gradgradcheck(lambda c: ops.topk_regression(c, 2), (cost,))
    disp = torch.randn(1, 1, 2, 3, generator=gen, dtype=torch.float64, requires_grad=True)
    weights = torch.randn(1, 9, 4, 6, generator=gen, dtype=torch.float64, requires_grad=True)
    assert gradgradcheck(ops.context_upsample, (disp, weights))
    out = ops.gwc_volume(left, right, 3, 2, True)
    g = torch.randn(out.shape, generator=gen, dtype=torch.float64)
    plain = torch.autograd.grad(out, (left, right), g, retain_graph=True)
    graphed = torch.autograd.grad(out, (left, right), g, create_graph=True)
    assert all(t.requires_grad for t in graphed) and not any(t.requires_grad for t in plain)
    for a, b in zip(plain, graphed):
        torch.testing.assert_close(a, b)


# ------------------------------------------------------------------------ torch.compile


def test_torch_compile_fullgraph():
    def pipeline(left, right, weights):
        volume = ops.gwc_volume(left, right, 6, 2, normalize=True)
        disp = ops.topk_regression(volume.mean(dim=1), 2)
        return ops.context_upsample(disp, weights)

    gen = torch.Generator().manual_seed(10)
    left = torch.randn(1, 4, 4, 6, generator=gen, requires_grad=True)
    right = torch.randn(1, 4, 4, 6, generator=gen)
    weights = torch.randn(1, 9, 8, 12, generator=gen).softmax(dim=1)
    compiled = torch.compile(pipeline, fullgraph=True, backend="aot_eager")
    got = compiled(left, right, weights)
    expected = pipeline(left, right, weights)
    torch.testing.assert_close(got, expected)
    got.sum().backward()
    grad_compiled = left.grad.clone()
    left.grad = None
    expected.sum().backward()
    torch.testing.assert_close(grad_compiled, left.grad)


@pytest.mark.slow
def test_torch_compile_fullgraph_inductor():
    """The default backend too: the ops stay opaque calls inside Inductor's generated code."""

    def pipeline(left, right, weights):
        volume = ops.gwc_volume(left, right, 6, 2, normalize=True)
        disp = ops.topk_regression(volume.mean(dim=1) * 2.0, 2)
        return ops.context_upsample(disp, weights)

    gen = torch.Generator().manual_seed(13)
    left = torch.randn(1, 4, 4, 6, generator=gen)
    right = torch.randn(1, 4, 4, 6, generator=gen)
    weights = torch.randn(1, 9, 8, 12, generator=gen).softmax(dim=1)
    torch._dynamo.reset()
    compiled = torch.compile(pipeline, fullgraph=True)
    torch.testing.assert_close(compiled(left, right, weights), pipeline(left, right, weights))


# -------------------------------------------------------------------- reduced precision


@pytest.mark.parametrize("dtype", [torch.bfloat16, torch.float16])
def test_low_precision_inputs_accumulate_in_float32(dtype):
    gen = torch.Generator().manual_seed(12)
    left = torch.randn(1, 48, 5, 17, generator=gen).to(dtype)
    right = torch.randn(1, 48, 5, 17, generator=gen).to(dtype)
    # One rounding of the float32 result to the output dtype: within half an ulp (2^-8 bf16).
    rtol = 2**-8 if dtype == torch.bfloat16 else 2**-11
    for normalize in (False, True):
        got = ops.gwc_volume(left, right, 9, 8, normalize)
        assert got.dtype == dtype
        expected = reference.gwc_volume(left.float(), right.float(), 9, 8, normalize)
        torch.testing.assert_close(got.float(), expected, rtol=rtol, atol=1e-5)
        got_cl = ops.gwc_volume(
            left.contiguous(memory_format=torch.channels_last),
            right.contiguous(memory_format=torch.channels_last),
            9,
            8,
            normalize,
        )
        assert got_cl.dtype == dtype and torch.equal(got_cl, got)
    up_d = torch.randn(1, 1, 4, 5, generator=gen).to(dtype)
    up_w = torch.randn(1, 9, 8, 10, generator=gen).to(dtype)
    assert torch.equal(
        ops.context_upsample(up_d, up_w.contiguous(memory_format=torch.channels_last)), ops.context_upsample(up_d, up_w)
    )
    odd_l = torch.randn(1, 10, 3, 8, generator=gen).to(dtype)  # C/G = 5: generic channel loop
    odd_r = torch.randn(1, 10, 3, 8, generator=gen).to(dtype)
    torch.testing.assert_close(
        ops.gwc_volume(odd_l, odd_r, 4, 2).float(),
        reference.gwc_volume(odd_l.float(), odd_r.float(), 4, 2),
        rtol=rtol,
        atol=1e-5,
    )
    cost = _tied_free_cost(1, 12, 4, 9, torch.float32, gen).to(dtype)
    torch.testing.assert_close(
        ops.topk_regression(cost, 2).float(), reference.topk_regression(cost.float(), 2), rtol=rtol, atol=1e-5
    )
    disp = torch.randn(1, 1, 4, 5, generator=gen).to(dtype)
    weights = torch.randn(1, 9, 8, 10, generator=gen).to(dtype)
    torch.testing.assert_close(
        ops.context_upsample(disp, weights).float(),
        reference.context_upsample(disp.float(), weights.float()),
        rtol=rtol,
        atol=1e-4,
    )
    # Backward runs in the same precision scheme.
    lg = left.clone().requires_grad_()
    ops.gwc_volume(lg, right, 9, 8, True).sum().backward()
    lf = left.float().requires_grad_()
    reference.gwc_volume(lf, right.float(), 9, 8, True).sum().backward()
    assert lg.grad.dtype == dtype
    torch.testing.assert_close(lg.grad.float(), lf.grad, rtol=rtol, atol=1e-3)


# ----------------------------------------------------------------- other devices, fallback


def test_meta_device_runs_reference_path():
    left = torch.empty(2, 8, 5, 7, device="meta")
    assert ops.gwc_volume(left, left, 4, 2, True).shape == (2, 2, 4, 5, 7)
    assert ops.topk_regression(torch.empty(2, 6, 5, 7, device="meta"), 2).shape == (2, 1, 5, 7)
    out = ops.context_upsample(torch.empty(2, 1, 5, 7, device="meta"), torch.empty(2, 9, 10, 14, device="meta"))
    assert out.shape == (2, 1, 10, 14) and out.device.type == "meta"


def test_fallback_when_extension_fails_to_import():
    script = textwrap.dedent(
        """
        import sys, warnings
        sys.modules["ghoststereo._C"] = None  # makes `from ghoststereo import _C` raise ImportError
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            from ghoststereo import ops
            import ghoststereo.ops  # a second import must not warn again
        import torch
        from ghoststereo import reference
        msgs = [str(w.message) for w in caught if issubclass(w.category, RuntimeWarning)]
        assert len(msgs) == 1 and "falls back" in msgs[0], msgs
        assert ops.has_fused() is False
        x = torch.randn(1, 4, 3, 5)
        assert torch.equal(ops.gwc_volume(x, x, 3, 2, True), reference.gwc_volume(x, x, 3, 2, True))
        c = torch.randn(1, 5, 3, 4)
        assert torch.equal(ops.topk_regression(c, 2), reference.topk_regression(c, 2))
        print("FALLBACK_OK")
        """
    )
    env = dict(os.environ)
    res = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, env=env, timeout=120)
    assert res.returncode == 0, res.stderr
    assert "FALLBACK_OK" in res.stdout


# ------------------------------------------------- bad input (the rest: tests/op_specs.py)


def test_backward_ops_check_their_inputs():
    x = torch.randn(1, 4, 3, 5)
    with pytest.raises(ValueError, match="grad"):
        torch.ops.ghoststereo.gwc_volume_backward(torch.randn(1, 2, 3, 3, 4), x, x, 3, 2, False)
    c = torch.randn(1, 5, 3, 4)
    out, idx = torch.ops.ghoststereo.topk_regression(c, 2)
    with pytest.raises(ValueError, match="indices"):
        torch.ops.ghoststereo.topk_regression_backward(torch.randn(1, 1, 3, 4), c, out, idx + 5)
    with pytest.raises(ValueError, match="grad"):
        torch.ops.ghoststereo.context_upsample_backward(
            torch.randn(1, 1, 3, 3), torch.randn(1, 1, 2, 2), torch.randn(1, 9, 4, 4)
        )


# ------------------------------------------------------------------- depthwise conv3d weight gradient


@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
@pytest.mark.parametrize(
    "shape,kernel",
    [
        ((2, 8, 5, 7, 9), (3, 3, 3)),  # a compile-time channel count
        ((1, 7, 4, 3, 5), (3, 3, 3)),  # odd C, W and H smaller than usual
        ((3, 16, 2, 6, 4), (1, 5, 5)),  # kernel wider than the map (W = 4 < 5)
        ((2, 5, 3, 4, 6), (1, 1, 1)),
        ((1, 32, 3, 3, 2), (3, 1, 3)),
        # the other compile-time channel counts
        ((1, 24, 3, 4, 5), (3, 3, 3)),
        ((2, 48, 2, 3, 4), (3, 3, 3)),
        ((1, 64, 2, 3, 3), (3, 3, 3)),
    ],
)
@pytest.mark.parametrize("layout", ["contiguous", "channels_last_3d", "strided"])
def test_depthwise_conv3d_weight_grad_matches_reference(dtype, shape, kernel, layout):
    gen = torch.Generator().manual_seed(11)
    grad = torch.randn(shape, generator=gen, dtype=dtype)
    x = torch.randn(shape, generator=gen, dtype=dtype)
    if layout == "channels_last_3d":
        x = x.contiguous(memory_format=torch.channels_last_3d)
        grad = grad.contiguous(memory_format=torch.channels_last_3d)
    elif layout == "strided":
        x = torch.repeat_interleave(x, 2, dim=4)[..., ::2]
        grad = torch.repeat_interleave(grad, 2, dim=3)[..., ::2, :]
        assert not x.is_contiguous() and not grad.is_contiguous()
    padding = [k // 2 for k in kernel]
    got = ops.depthwise_conv3d_weight_grad(grad, x, kernel, padding)
    want = reference.depthwise_conv3d_weight_grad(grad.double(), x.double(), kernel, padding)
    assert got.shape == (shape[1], 1, *kernel) and got.dtype == dtype
    # Each output is a sum over N*D*H*W products: in float32 the absolute error scales with the
    # size of the sums (oneDNN's own float32 result is further off than ours at these sizes).
    tol = TOL[dtype] if dtype == torch.float64 else dict(rtol=1e-5, atol=1e-5 * want.abs().max().item())
    torch.testing.assert_close(got.double(), want, **tol)


def test_depthwise_conv3d_weight_grad_reference_by_hand():
    # One channel, one tap off the centre: the sum of grad times the input shifted by that tap.
    grad = torch.randn(1, 1, 2, 3, 4, dtype=torch.float64)
    x = torch.randn(1, 1, 2, 3, 4, dtype=torch.float64)
    w = reference.depthwise_conv3d_weight_grad(grad, x, (3, 3, 3), (1, 1, 1))
    # tap (i, j, k) = (1, 1, 2): input at x + 1
    assert w[0, 0, 1, 1, 2].item() == pytest.approx((grad[..., :-1] * x[..., 1:]).sum().item())
    assert w[0, 0, 0, 0, 0].item() == pytest.approx((grad[:, :, 1:, 1:, 1:] * x[:, :, :-1, :-1, :-1]).sum().item())


# ------------------------------------------------- the depthwise kernel's paths agree bit for bit

_CL = {4: torch.channels_last, 5: torch.channels_last_3d}


@pytest.mark.skipif(not ops.has_fused(), reason="ghoststereo._C is not built")
@pytest.mark.parametrize("channels", [24, 27])  # 16- and 8-wide blocks; then 8 + 4 + 3 single channels
@pytest.mark.parametrize("kernel,stride", [((3, 3), 1), ((5, 5), 1), ((3, 3), 2), ((3, 3, 3), 1), ((1, 5, 5), 1)])
def test_depthwise_interior_and_edge_paths_sum_in_one_order(channels, kernel, stride):
    """An interior output column (computed in register blocks) equals the same column computed alone
    from a crop of its input taps (the edge path, one voxel at a time): the same bits, so the kernel
    sums every output in one order whichever path computes it."""
    gen = torch.Generator().manual_seed(7)
    sp = len(kernel)
    shape = (1, channels, *([4] * (sp - 2)), 5, 37)
    x = torch.randn(shape, generator=gen).contiguous(memory_format=_CL[len(shape)])
    w = torch.randn(channels, 1, *kernel, generator=gen)
    b = torch.randn(channels, generator=gen)
    pad = [k // 2 for k in kernel]
    strides = [1] * (sp - 1) + [stride]
    compared = 0
    with torch.no_grad():
        full = ops.depthwise_conv(x, w, b, strides, pad, "leaky_relu", 0.1)
        p = pad[-1]
        for j in range(1, full.shape[-1] - 1):
            lo = j * stride - p
            if lo < 0 or lo + kernel[-1] > shape[-1]:
                continue
            crop = x[..., lo : lo + kernel[-1]].contiguous(memory_format=_CL[len(shape)])
            one = ops.depthwise_conv(crop, w, b, strides, pad[:-1] + [0], "leaky_relu", 0.1)
            assert one.shape[-1] == 1
            assert torch.equal(one[..., 0], full[..., j]), j
            compared += 1
    assert compared >= full.shape[-1] // 2  # most columns, the block paths' among them


@pytest.mark.skipif(not ops.has_fused(), reason="ghoststereo._C is not built")
@pytest.mark.skipif(
    torch.backends.cpu.get_cpu_capability() != "AVX512", reason="no AVX-512 here: only the 8-lane blocks run"
)
def test_vector_widths_give_the_same_bits(tmp_path):
    """The depthwise kernels' and winograd_conv2d's 16-lane channel blocks (where the AVX-512 clone
    runs) and their 8-lane ones (GHOSTSTEREO_NO_AVX512=1, as on an AVX2 CPU), and narrow_conv3d's
    blocks of 16 and of 8 output voxels, sum in the same order: the same bits."""
    script = textwrap.dedent(
        """
        import sys, torch
        from ghoststereo import ops
        g = torch.Generator().manual_seed(3)
        outs = []
        for shape, k in (((2, 40, 9, 47), (3, 3)), ((1, 16, 4, 6, 29), (3, 3, 3)), ((1, 36, 7, 30), (5, 5))):
            cl = torch.channels_last_3d if len(shape) == 5 else torch.channels_last
            x = torch.randn(shape, generator=g).contiguous(memory_format=cl)
            w = torch.randn(shape[1], 1, *k, generator=g)
            b = torch.randn(shape[1], generator=g)
            pad = [n // 2 for n in k]
            with torch.no_grad():
                outs.append(ops.depthwise_conv(x, w, b, [1] * len(k), pad, "relu"))
                outs.append(ops.ghost_cheap_cat(x, w[: shape[1] - 1], b[: shape[1] - 1], "none"))
        # input and output channel counts with tails at both widths, and a product remainder
        for n, c, k, h, w, r in ((2, 19, 33, 13, 22, 3), (1, 40, 48, 9, 47, 3), (1, 17, 24, 11, 14, 5)):
            x = torch.randn(n, c, h, w, generator=g).contiguous(memory_format=torch.channels_last)
            wt = torch.randn(k, c, r, r, generator=g)
            with torch.no_grad():
                outs.append(ops.winograd_conv2d(x, wt, torch.randn(k, generator=g), "leaky_relu", 0.1))
        # interiors of 46 voxels: blocks of 16, 16, 8, 4 and 2 (8 x 5 + 4 + 2 at the narrow width),
        # then single edge voxels; 8, 16 and 12 input channels (unrolled for 8 and 16, generic for 12)
        for cin, k, w in ((8, (3, 3, 3), 48), (8, (1, 5, 5), 50), (16, (3, 3, 3), 48), (12, (1, 5, 5), 50)):
            x = torch.randn(1, cin, 3, 4, w, generator=g).contiguous(memory_format=torch.channels_last_3d)
            wt = torch.randn(8, cin, *k, generator=g)
            with torch.no_grad():
                outs.append(ops.narrow_conv3d(x, wt, torch.randn(8, generator=g), [n // 2 for n in k], "relu"))
        torch.save(outs, sys.argv[1])
        """
    )
    runs = []
    for flag in ("0", "1"):  # "0" leaves the 16-lane blocks on
        env = dict(os.environ, GHOSTSTEREO_NO_AVX512=flag)
        path = tmp_path / f"widths_{flag}.pt"
        res = subprocess.run(
            [sys.executable, "-c", script, str(path)], capture_output=True, text=True, env=env, timeout=120
        )
        assert res.returncode == 0, res.stderr
        runs.append(torch.load(path, weights_only=True))
    assert len(runs[0]) == len(runs[1]) == 13
    for a, b in zip(*runs):
        assert torch.equal(a, b)

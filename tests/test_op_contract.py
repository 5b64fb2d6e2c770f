"""Every fused op against its contract (tests/op_specs.py): reference parity forward and backward,
float64 gradcheck and gradgradcheck, opcheck of the op and its backward, bad inputs refused by all
three faces with the same message, and the same bits for any thread count."""

from __future__ import annotations

import zlib

import pytest
import torch

from ghoststereo import ops, reference

from op_specs import SPECS

pytestmark = pytest.mark.skipif(not ops.has_fused(), reason="ghoststereo._C is not built")

TOL = {torch.float64: dict(rtol=1e-10, atol=1e-10), torch.float32: dict(rtol=1e-5, atol=1e-5)}


def _gen(*key) -> torch.Generator:
    # crc32, not hash(): string hashes change with every process, and a failure could not be reproduced
    return torch.Generator().manual_seed(zlib.crc32(repr(key).encode()))


def _params(what):
    out = []
    for spec in SPECS:
        for item in what(spec):
            out.append(pytest.param(spec, item, id=f"{spec.name}-{item.id}"))
    return out


SAMPLES = _params(lambda s: s.samples)
SAMPLES_BY_DTYPE = [
    pytest.param(spec, sample, dtype, id=f"{spec.name}-{sample.id}-{str(dtype).removeprefix('torch.')}")
    for spec in SPECS
    for sample in spec.samples
    for dtype in spec.dtypes
]
DIFF_SAMPLES = _params(lambda s: s.samples if s.gradcheck else ())
BAD = _params(lambda s: s.bad)


def _with_grad(args, positions):
    return tuple(
        a.detach().clone().requires_grad_(True) if i in positions and isinstance(a, torch.Tensor) else a
        for i, a in enumerate(args)
    )


def _grad_leaves(args, positions):
    return [a for i, a in enumerate(args) if i in positions and isinstance(a, torch.Tensor)]


def _as_float64(args):
    return tuple(a.double() if isinstance(a, torch.Tensor) else a for a in args)


def _close(got, want, dtype, what):
    tol = dict(TOL[dtype])
    tol["atol"] *= max(1.0, want.abs().max().item() if want.numel() else 1.0)  # sums grow with their size
    torch.testing.assert_close(got.double(), want.double(), **tol, msg=lambda m: f"{what}: {m}")


def test_every_registered_op_has_a_spec():
    registered = {
        n.split("::")[1].split(".")[0] for n in torch._C._dispatch_get_all_op_names() if n.startswith("ghoststereo::")
    }
    forward = {n for n in registered if not n.endswith("_backward")}
    assert forward == {s.name for s in SPECS}
    for spec in SPECS:
        assert (spec.name + "_backward" in registered) == (spec.backward_args is not None), spec.name
        assert hasattr(ops, spec.name) and hasattr(reference, spec.name)


@pytest.mark.parametrize("spec,sample,dtype", SAMPLES_BY_DTYPE)
def test_reference_parity(spec, sample, dtype):
    """ops.NAME against reference.NAME in float64 (the truth for both dtypes), forward and backward;
    an op that takes float32 only against its reference in float32, bit for bit."""
    gen = _gen(spec.name, sample.id, str(dtype))
    args = _with_grad(sample.make(dtype, gen), spec.differentiable)
    exact = torch.float64 not in spec.dtypes
    ref_args = args if exact else _with_grad(_as_float64(args), spec.differentiable)
    got, want = spec.outputs(getattr(ops, spec.name)(*args)), spec.outputs(getattr(reference, spec.name)(*ref_args))
    assert len(got) == len(want)
    for i, (g, w) in enumerate(zip(got, want)):
        assert g.dtype == (spec.out_dtype or dtype) and g.shape == w.shape
        if exact:
            assert torch.equal(g, w), f"output {i}: {int((g != w).sum())} of {g.numel()} elements differ"
        else:
            _close(g, w.detach(), dtype, f"output {i}")
    if not spec.differentiable:
        return
    cot = torch.randn(want[0].shape, generator=gen, dtype=torch.float64)
    got[0].backward(cot.to(dtype))
    want[0].backward(cot)
    for i, (a, r) in enumerate(
        zip(_grad_leaves(args, spec.differentiable), _grad_leaves(ref_args, spec.differentiable))
    ):
        assert a.grad is not None and a.grad.dtype == dtype, f"argument {i} got no gradient"
        _close(a.grad, r.grad, dtype, f"gradient of differentiable argument {i}")


def _differentiable_fn(spec, args):
    """(fn, inputs): the op's first output as a function of its differentiable tensor arguments."""
    leaves = [i for i in spec.differentiable if isinstance(args[i], torch.Tensor)]

    def fn(*xs):
        full = list(args)
        for i, x in zip(leaves, xs):
            full[i] = x
        return spec.outputs(getattr(ops, spec.name)(*full))[0]

    return fn, tuple(args[i] for i in leaves)


@pytest.mark.parametrize("spec,sample", DIFF_SAMPLES)
def test_gradcheck_float64(spec, sample):
    args = _with_grad(sample.make(torch.float64, _gen(spec.name, sample.id)), spec.differentiable)
    assert torch.autograd.gradcheck(*_differentiable_fn(spec, args))


@pytest.mark.parametrize(
    "spec,sample",
    _params(lambda s: [x for i, x in enumerate(s.samples) if s.gradcheck and (i == 0 or "channels_last" in x.id)]),
)
def test_gradgradcheck_float64(spec, sample):
    """Double backward goes through the reference (create_graph=True), and agrees with finite differences."""
    args = _with_grad(sample.make(torch.float64, _gen(spec.name, sample.id, "gradgrad")), spec.differentiable)
    assert torch.autograd.gradgradcheck(*_differentiable_fn(spec, args))


@pytest.mark.parametrize("spec,sample", SAMPLES)
def test_opcheck(spec, sample):
    gen = _gen(spec.name, sample.id, "opcheck")
    args = _with_grad(sample.make(torch.float32, gen), spec.differentiable)
    op = getattr(torch.ops.ghoststereo, spec.name)
    torch.library.opcheck(op.default, args)
    if spec.backward_args is not None:
        raw = op(*(a.detach() if isinstance(a, torch.Tensor) else a for a in args))
        torch.library.opcheck(
            getattr(torch.ops.ghoststereo, spec.name + "_backward").default, spec.backward_args(args, raw, gen)
        )


@pytest.mark.parametrize("spec,bad", BAD)
def test_bad_input_is_a_value_error_naming_the_argument(spec, bad):
    faces = [getattr(ops, spec.name), getattr(reference, spec.name)]
    if bad.raw:
        faces.append(getattr(torch.ops.ghoststereo, spec.name))
    for fn in faces:
        with pytest.raises(ValueError, match=bad.match):
            fn(*bad.make())


@pytest.mark.parametrize("spec,bad", _params(lambda s: [b for b in s.bad if b.raw]))
def test_the_three_faces_give_the_same_message(spec, bad):
    messages = []
    for fn in (getattr(ops, spec.name), getattr(reference, spec.name), getattr(torch.ops.ghoststereo, spec.name)):
        with pytest.raises(ValueError) as info:
            fn(*bad.make())
        messages.append(str(info.value).splitlines()[0])
    assert messages[0] == messages[1] == messages[2], messages


@pytest.mark.parametrize("spec,sample", SAMPLES + _params(lambda s: s.large))
def test_same_bits_for_any_thread_count(spec, sample, same_bits_across_thread_counts):
    base = sample.make(torch.float32, _gen(spec.name, sample.id, "threads"))

    def run():
        args = _with_grad(base, spec.differentiable)
        outs = list(spec.outputs(getattr(ops, spec.name)(*args)))
        if spec.differentiable:
            outs[0].backward(torch.cos(outs[0].detach()))
            outs += [a.grad for a in _grad_leaves(args, spec.differentiable)]
        return [t.detach() for t in outs]

    same_bits_across_thread_counts(run)

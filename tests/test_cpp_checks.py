"""The C++ kernels' own argument checks (csrc/cpu/checks.h), reached by raw torch.ops calls: each
message names the wrong argument, what it was compared with and what it got."""

import re
import warnings

import pytest
import torch

from ghoststereo import _checks, ops, reference

pytestmark = pytest.mark.skipif(not ops.has_fused(), reason="needs the compiled extension")
G = torch.ops.ghoststereo


def raises(message, fn, *args):
    with pytest.raises(ValueError, match=re.escape(message)):
        fn(*args)


def test_topk_regression_backward_names_the_tensor_whose_dtype_is_wrong():
    cost = torch.randn(1, 5, 3, 4)
    out, idx = G.topk_regression(cost, 2)
    grad = torch.randn(1, 1, 3, 4)
    # a float64 out used to be reported as "grad: expected the dtype of cost (Float), got Float"
    raises(
        "out: expected the dtype of cost (Float), got Double", G.topk_regression_backward, grad, cost, out.double(), idx
    )
    raises(
        "grad: expected the dtype of cost (Float), got Double",
        G.topk_regression_backward,
        grad.double(),
        cost,
        out,
        idx,
    )
    raises(
        "grad: expected shape (B, 1, H, W) = [1, 1, 3, 4], got [1, 2, 3, 4]",
        G.topk_regression_backward,
        torch.randn(1, 2, 3, 4),
        cost,
        out,
        idx,
    )
    raises("cost: expected a 4-D tensor (B, D, H, W), got shape [5, 3, 4]", G.topk_regression, cost[0], 2)


def test_the_other_kernels_use_the_same_wording():
    x = torch.randn(1, 4, 3, 5)
    raises("right: expected the dtype of left (Float), got Double", G.gwc_volume, x, x.double(), 2, 2)
    raises(
        "right: expected the shape of left [1, 4, 3, 5], got [1, 4, 3, 6]",
        G.gwc_volume,
        x,
        torch.randn(1, 4, 3, 6),
        2,
        2,
    )
    raises(
        "grad: expected the dtype of left (Float), got Double",
        G.gwc_volume_backward,
        torch.randn(1, 2, 3, 3, 5, dtype=torch.float64),
        x,
        x,
        3,
        2,
        False,
    )
    raises(
        "grad: expected shape (B, G, D, H, W) = [1, 2, 3, 3, 5], got [1, 2, 3, 3, 4]",
        G.gwc_volume_backward,
        torch.randn(1, 2, 3, 3, 4),
        x,
        x,
        3,
        2,
        False,
    )
    d, w = torch.randn(1, 1, 2, 2), torch.randn(1, 9, 4, 4)
    raises("weights: expected the dtype of disp (Float), got Double", G.context_upsample, d, w.double())
    raises(
        "grad: expected the dtype of disp (Float), got Double",
        G.context_upsample_backward,
        torch.randn(1, 1, 4, 4, dtype=torch.float64),
        d,
        w,
    )
    v = torch.randn(1, 2, 3, 4, 5)
    raises(
        "grad: expected the dtype of input (Float), got Double",
        G.depthwise_conv3d_weight_grad,
        v.double(),
        v,
        [3, 3, 3],
        [1, 1, 1],
    )
    raises(
        "grad: expected the shape of input [1, 2, 3, 4, 5], got [1, 2, 3, 4, 4]",
        G.depthwise_conv3d_weight_grad,
        torch.randn(1, 2, 3, 4, 4),
        v,
        [3, 3, 3],
        [1, 1, 1],
    )
    raises(
        "input: expected a 5-D tensor (N, C, D, H, W), got shape [2, 3, 4, 5]",
        G.depthwise_conv3d_weight_grad,
        v[0],
        v[0],
        [3, 3, 3],
        [1, 1, 1],
    )
    t = torch.randn(2, 3, 4, 4)
    raises(
        "weight: expected the dtype of input (Float), got Double",
        G.batch_norm_train,
        t,
        torch.ones(3, dtype=torch.float64),
        None,
        1e-5,
    )


def _every_plain_dtype():
    for d in sorted({v for v in vars(torch).values() if isinstance(v, torch.dtype)}, key=str):
        try:
            with warnings.catch_warnings():  # complex32 and the quantized dtypes warn on creation
                warnings.simplefilter("ignore")
                t = torch.empty(1, 1, 1, 1, dtype=d)
        except (RuntimeError, TypeError):  # dtypes that have no CPU storage
            continue
        if not t.is_quantized and d != torch.float32:
            yield d, t


def test_python_checks_name_every_dtype_as_the_cpp_checks_do():
    """ghoststereo._checks prints c10's names, so the Python faces repeat the kernels' messages word for word."""
    x = torch.zeros(1, 1, 1, 1)
    names = 0
    for d, t in _every_plain_dtype():
        with pytest.raises(ValueError) as info:
            G.gwc_volume(x, t, 1, 1)
        got = str(info.value).splitlines()[0].rsplit("got ", 1)[1]
        assert got == _checks.dtype_str(d), d
        names += 1
    assert names > 20


@pytest.mark.parametrize("eps", [-1.0, -1e-5, -0.5, -123456789.0, -(2.0**-40), float("-inf"), -3])
def test_python_checks_print_numbers_as_the_cpp_checks_do(eps):
    t = torch.randn(2, 3, 4)
    with pytest.raises(ValueError) as cpp:
        G.batch_norm_train(t, None, None, float(eps))
    with pytest.raises(ValueError) as py:
        reference.batch_norm_train(t, None, None, eps)
    assert str(py.value) == str(cpp.value).splitlines()[0]


@pytest.mark.parametrize("shape", [(72,), (), (1, 0, 3), (2, 3, 4, 5, 6)])
def test_python_checks_print_shapes_as_the_cpp_checks_do(shape):
    t = torch.zeros(shape)
    with pytest.raises(ValueError) as cpp:
        G.topk_regression(t, 1)
    with pytest.raises(ValueError) as py:
        reference.topk_regression(t, 1)
    assert str(py.value) == str(cpp.value).splitlines()[0]
    assert _checks.shape_str(shape) in str(py.value)

"""Argument checks of the ops, in the words of the C++ kernels' checks (csrc/cpu/checks.h).

``ghoststereo.ops.X``, ``ghoststereo.reference.X`` and ``torch.ops.ghoststereo.X`` refuse bad input
with the same text, so these helpers print what c10 prints: shapes as ``[1, 2]``, dtypes by their
c10 names (``Float``, ``Double``), numbers as a C++ stream does. Every message has one form:
"<argument>: expected <what>, got <what it was>".
"""

from __future__ import annotations

import math

import torch

__all__ = [
    "shape_str",
    "dtype_str",
    "number_str",
    "fail",
    "check_tensor",
    "check_float",
    "check_float32_or_64",
    "check_dims",
    "check_shape",
    "check_same_dtype",
    "check_same_device",
    "check_same_shape",
    "FLOAT_DTYPES",
]

FLOAT_DTYPES = (torch.float32, torch.float64, torch.bfloat16, torch.float16)

# c10 names that do not follow from the Python name by capitalising it
_C10_NAMES = {
    torch.float16: "Half",
    torch.float32: "Float",
    torch.float64: "Double",
    torch.bfloat16: "BFloat16",
    torch.int8: "Char",
    torch.int16: "Short",
    torch.int32: "Int",
    torch.int64: "Long",
    torch.uint8: "Byte",
    torch.bool: "Bool",
    torch.complex32: "ComplexHalf",
    torch.complex64: "ComplexFloat",
    torch.complex128: "ComplexDouble",
    torch.qint8: "QInt8",
    torch.quint8: "QUInt8",
    torch.qint32: "QInt32",
    torch.quint4x2: "QUInt4x2",
    torch.quint2x4: "QUInt2x4",
}


def shape_str(shape) -> str:
    """A shape as c10 prints an IntArrayRef: ``[1, 8, 4, 6]``."""
    return "[" + ", ".join(str(int(s)) for s in shape) + "]"


def dtype_str(dtype: torch.dtype) -> str:
    """A dtype by its c10 ScalarType name: torch.float32 -> ``Float``, torch.uint16 -> ``UInt16``."""
    name = _C10_NAMES.get(dtype)
    if name is None:
        name = str(dtype).removeprefix("torch.")
        name = "UInt" + name[4:] if name.startswith("uint") else name[:1].upper() + name[1:]
    return name


def number_str(x) -> str:
    """A number as a C++ ostream prints a double (six significant digits): -1.0 -> ``-1``, 1e-5 -> ``1e-05``."""
    if isinstance(x, float) and math.isnan(x) and math.copysign(1.0, x) < 0:
        return "-nan"  # glibc's printf shows the sign of a NaN (x86's inf - inf is negative)
    return f"{x:g}" if isinstance(x, (int, float)) and not isinstance(x, bool) else repr(x)


def fail(message: str) -> None:
    raise ValueError(message)


def check_tensor(name: str, t) -> None:
    if t is None:
        fail(f"{name}: expected a tensor, got None")
    if not isinstance(t, torch.Tensor):
        fail(f"{name}: expected a torch.Tensor, got {type(t).__name__}")


def check_float(name: str, t) -> None:
    check_tensor(name, t)
    if t.dtype not in FLOAT_DTYPES:  # is_floating_point() also admits the float8 types, which no op handles
        fail(
            f"{name}: expected a floating-point tensor (float32, float64, bfloat16 or float16), got "
            f"{dtype_str(t.dtype)}"
        )


def check_float32_or_64(name: str, t: torch.Tensor) -> None:
    if t.dtype not in (torch.float32, torch.float64):
        fail(f"{name}: expected float32 or float64, got {dtype_str(t.dtype)}")


def check_dims(name: str, t: torch.Tensor, dims: int, layout: str) -> None:
    if t.dim() != dims:
        fail(f"{name}: expected a {dims}-D tensor {layout}, got shape {shape_str(t.shape)}")


def check_same_dtype(name: str, t: torch.Tensor, ref_name: str, ref: torch.Tensor) -> None:
    if t.dtype != ref.dtype:
        fail(f"{name}: expected the dtype of {ref_name} ({dtype_str(ref.dtype)}), got {dtype_str(t.dtype)}")


def check_same_device(name: str, t: torch.Tensor, ref_name: str, ref: torch.Tensor) -> None:
    if t.device != ref.device:
        fail(f"{name}: expected the device of {ref_name} ({ref.device}), got {t.device}")


def check_same_shape(name: str, t: torch.Tensor, ref_name: str, ref: torch.Tensor) -> None:
    if t.shape != ref.shape:
        fail(f"{name}: expected the shape of {ref_name} {shape_str(ref.shape)}, got {shape_str(t.shape)}")


def check_shape(name: str, t: torch.Tensor, expected, layout: str) -> None:
    """layout names the dimensions, e.g. "(B, 1, H, W)", of the sizes in expected."""
    if tuple(t.shape) != tuple(expected):
        fail(f"{name}: expected shape {layout} = {shape_str(expected)}, got {shape_str(t.shape)}")

"""Imports of optional dependencies, with an error that names the extra to install.

``require("cv2", "the SGBM baseline")`` returns the module, or raises
:class:`MissingDependency` (an ImportError): ``the SGBM baseline: needs opencv-python-headless,
which is not installed (pip install 'ghoststereo[demo]')``. The command line prints it as one
``error:`` line, exit status 1. ONNX export's packages are in no user-facing extra (only [test]), so
their message names the package itself.
"""

from __future__ import annotations

import importlib
from types import ModuleType

__all__ = ["MissingDependency", "require", "EXTRAS"]

# module -> (distribution on PyPI, the extra of this package that installs it; None: no extra but [test])
EXTRAS = {
    "cv2": ("opencv-python-headless", "demo"),
    "skimage": ("scikit-image", "demo"),
    "onnx": ("onnx", None),
    "onnxruntime": ("onnxruntime", None),
    "openvino": ("openvino", "openvino"),
}


class MissingDependency(ImportError):
    """An optional dependency is not installed; the message names the pip command that adds it."""

    def __init__(self, module: str, what: str, cause: ImportError):
        dist, extra = EXTRAS[module]
        # an installed package that fails to import (a missing system library) is not "not installed"
        state = (
            "which is not installed"
            if isinstance(cause, ModuleNotFoundError) and cause.name == module
            else f"which failed to import ({cause})"
        )
        command = f"pip install 'ghoststereo[{extra}]'" if extra else f"pip install {dist}"
        super().__init__(f"{what}: needs {dist}, {state} ({command})", name=module)
        self.module = module
        self.extra = extra


def require(module: str, what: str) -> ModuleType:
    """``module`` imported, or :class:`MissingDependency` naming ``what`` needs it and the extra."""
    if module not in EXTRAS:
        raise ValueError(f"module: expected one of {', '.join(sorted(EXTRAS))}, got {module!r}")
    try:
        return importlib.import_module(module)
    except ImportError as exc:
        raise MissingDependency(module, what, exc) from exc

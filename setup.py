"""Builds the fused CPU ops as the extension module ``ghoststereo._C``.

Package metadata lives in pyproject.toml; this file only adds the C++ extension.
Install with ``pip install --no-build-isolation -e .`` (or without ``-e``).
"""

import glob
import os

from setuptools import setup
from torch.utils.cpp_extension import BuildExtension, CppExtension

# torch.utils.cpp_extension does not add OpenMP: without -fopenmp on both the compile and
# the link line at::parallel_for runs on one thread.
_CXX_FLAGS = ["-O3", "-fopenmp", "-fno-math-errno", "-DGHOSTSTEREO_PYTHON_MODULE"]
_LINK_FLAGS = ["-fopenmp"]

if os.environ.get("GHOSTSTEREO_NATIVE") == "1":
    # Opt-in: tune the whole extension for this machine (the build then needs this CPU).
    _CXX_FLAGS.append("-march=native")

setup(
    ext_modules=[
        CppExtension(
            name="ghoststereo._C",
            sources=["csrc/ghoststereo.cpp"] + sorted(glob.glob("csrc/cpu/*.cpp")),
            include_dirs=[os.path.join(os.path.dirname(os.path.abspath(__file__)), "csrc")],
            extra_compile_args={"cxx": _CXX_FLAGS},
            extra_link_args=_LINK_FLAGS,
        )
    ],
    cmdclass={"build_ext": BuildExtension},
)

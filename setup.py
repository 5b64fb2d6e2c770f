"""Builds the fused CPU ops as the extension module ``ghoststereo._C``.

Package metadata lives in pyproject.toml; this file adds the C++ extension and the one
dependency that depends on the build: ``torch==<the release this binary was compiled against>``.
Install with ``pip install --no-build-isolation -e .`` (or without ``-e``); see docs/INSTALL.md.

Environment switches: ``GHOSTSTEREO_DEBUG_BUILD=1`` keeps debug info (``-g``, no strip);
``GHOSTSTEREO_NATIVE=1`` tunes the whole extension for the building CPU (``-march=native``);
``GHOSTSTEREO_REUSE_EXT=1`` lets an editable install reuse an up-to-date in-place extension.
"""

import glob
import os
import shutil

import torch
from setuptools import setup
from torch.utils.cpp_extension import BuildExtension, CppExtension

_HERE = os.path.dirname(os.path.abspath(__file__))

# torch.utils.cpp_extension does not add OpenMP: without -fopenmp on both the compile and
# the link line at::parallel_for runs on one thread.
_CXX_FLAGS = ["-O3", "-fopenmp", "-fno-math-errno", "-DGHOSTSTEREO_PYTHON_MODULE"]
_LINK_FLAGS = ["-fopenmp"]

if os.environ.get("GHOSTSTEREO_DEBUG_BUILD") == "1":
    _CXX_FLAGS.append("-g")
else:
    # Python's own CFLAGS carry -g, which makes the library 17x larger; -g0 comes later and wins.
    _CXX_FLAGS.append("-g0")
    _LINK_FLAGS.append("-Wl,--strip-all")

if os.environ.get("GHOSTSTEREO_NATIVE") == "1":
    # Opt-in: tune the whole extension for this machine (the build then needs this CPU).
    _CXX_FLAGS.append("-march=native")

# The binary uses libtorch's C++ ABI, which changes between releases: pin the one it was built
# against, without the local label (+cpu, +cu126), whose builds share that ABI.
_TORCH_PIN = "torch==" + torch.__version__.split("+")[0]


class _BuildExt(BuildExtension):
    """With ``GHOSTSTEREO_REUSE_EXT=1`` an editable install reuses an in-place extension that is newer
    than every C++ file and this script instead of compiling it again (CI: the wheel built minutes
    earlier from the same tree). Opt-in, because the file's age says nothing about the torch it needs."""

    def build_extension(self, ext):
        if getattr(self, "editable_mode", False) and os.environ.get("GHOSTSTEREO_REUSE_EXT") == "1":
            inplace = os.path.join(_HERE, *ext.name.split(".")[:-1], os.path.basename(self.get_ext_filename(ext.name)))
            inputs = glob.glob(os.path.join(_HERE, "csrc", "**", "*"), recursive=True) + [os.path.abspath(__file__)]
            if os.path.isfile(inplace) and os.path.getmtime(inplace) > max(os.path.getmtime(f) for f in inputs):
                print(f"reusing {inplace} (newer than csrc/ and setup.py)")
                os.makedirs(os.path.dirname(self.get_ext_fullpath(ext.name)), exist_ok=True)
                shutil.copyfile(inplace, self.get_ext_fullpath(ext.name))
                return
        super().build_extension(ext)


setup(
    install_requires=[_TORCH_PIN, "numpy", "pillow", "safetensors", "tqdm"],
    ext_modules=[
        CppExtension(
            name="ghoststereo._C",
            # relative paths: setuptools refuses absolute ones in an sdist build
            sources=["csrc/ghoststereo.cpp"] + sorted(glob.glob("csrc/cpu/*.cpp", root_dir=_HERE)),
            include_dirs=[os.path.join(_HERE, "csrc")],
            extra_compile_args={"cxx": _CXX_FLAGS},
            extra_link_args=_LINK_FLAGS,
        )
    ],
    cmdclass={"build_ext": _BuildExt},
)

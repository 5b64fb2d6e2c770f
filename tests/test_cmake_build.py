"""The top-level CMakeLists.txt builds csrc/ into a library that torch.ops.load_library accepts."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def cmake_lib(tmp_path_factory):
    """The CMake-built library, compiled once for this module's tests."""
    import torch.utils

    if shutil.which("cmake") is None:
        pytest.skip("cmake is not installed")
    build = tmp_path_factory.mktemp("cmake") / "build"
    env = dict(os.environ)
    subprocess.run(
        [
            "cmake",
            "-S",
            str(ROOT),
            "-B",
            str(build),
            "-DCMAKE_BUILD_TYPE=Release",
            f"-DCMAKE_PREFIX_PATH={torch.utils.cmake_prefix_path}",
        ],
        check=True,
        capture_output=True,
        text=True,
        env=env,
        timeout=300,
    )
    subprocess.run(
        ["cmake", "--build", str(build), "-j", "2"], check=True, capture_output=True, text=True, env=env, timeout=900
    )
    libs = sorted(build.glob("libghoststereo_ops*.so"))
    assert libs, list(build.iterdir())
    return libs[0]


@pytest.mark.slow
def test_cmake_build_loads_and_matches_reference(cmake_lib):
    # A fresh process: next to ghoststereo._C this library would register nothing (see below).
    script = textwrap.dedent(
        f"""
        import torch
        torch.ops.load_library({str(cmake_lib)!r})
        from ghoststereo import reference
        g = torch.Generator().manual_seed(0)
        left = torch.randn(2, 8, 5, 9, generator=g, dtype=torch.float64)
        right = torch.randn(2, 8, 5, 9, generator=g, dtype=torch.float64)
        got = torch.ops.ghoststereo.gwc_volume(left, right, 6, 4, True)
        torch.testing.assert_close(got, reference.gwc_volume(left, right, 6, 4, True), rtol=1e-12, atol=1e-12)
        cost = torch.randn(2, 6, 5, 9, generator=g, dtype=torch.float64)
        out, idx = torch.ops.ghoststereo.topk_regression(cost, 2)
        torch.testing.assert_close(out, reference.topk_regression(cost, 2), rtol=1e-12, atol=1e-12)
        print("CMAKE_LIB_OK")
        """
    )
    res = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, cwd=ROOT, timeout=120)
    assert res.returncode == 0, res.stderr
    assert "CMAKE_LIB_OK" in res.stdout


def _run(script: str):
    return subprocess.run(
        [sys.executable, "-c", textwrap.dedent(script)], capture_output=True, text=True, cwd=ROOT, timeout=120
    )


@pytest.mark.slow
def test_cmake_library_after_the_extension_registers_nothing_and_says_so(cmake_lib):
    # this order aborted the process (a second TORCH_LIBRARY for the namespace)
    res = _run(f"""
        import torch
        import ghoststereo.ops as ops
        torch.ops.load_library({str(cmake_lib)!r})
        x = torch.randn(1, 4, 3, 8, dtype=torch.float64, requires_grad=True)
        y = torch.randn(1, 4, 3, 8, dtype=torch.float64)
        ops.gwc_volume(x, y, 4, 2).sum().backward()  # ghoststereo._C's ops, autograd included
        assert ops.has_fused() and x.grad is not None
        print("STILL_OK")
        """)
    assert res.returncode == 0, res.stderr[-3000:]
    assert "STILL_OK" in res.stdout
    lines = [line for line in res.stderr.splitlines() if "libghoststereo_ops registered no ops" in line]
    assert len(lines) == 1, res.stderr
    assert "registered at ghoststereo._C" in lines[0] and "load one build per process" in lines[0], lines[0]


@pytest.mark.slow
def test_extension_after_the_cmake_library_raises_instead_of_aborting(cmake_lib):
    res = _run(f"""
        import torch
        torch.ops.load_library({str(cmake_lib)!r})
        try:
            import ghoststereo.ops
        except RuntimeError as exc:
            print("REFUSED", exc)
        """)
    assert res.returncode == 0, res.stderr[-3000:]
    assert "REFUSED ghoststereo: ghoststereo._C registered no ops" in res.stdout, res.stdout + res.stderr
    assert "registered at libghoststereo_ops" in res.stdout

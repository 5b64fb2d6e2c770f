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


@pytest.mark.slow
@pytest.mark.skipif(shutil.which("cmake") is None, reason="cmake is not installed")
def test_cmake_build_loads_and_matches_reference(tmp_path):
    import torch.utils

    build = tmp_path / "build"
    env = dict(os.environ)
    subprocess.run(
        ["cmake", "-S", str(ROOT), "-B", str(build), "-DCMAKE_BUILD_TYPE=Release",
         f"-DCMAKE_PREFIX_PATH={torch.utils.cmake_prefix_path}"],
        check=True, capture_output=True, text=True, env=env, timeout=300,
    )
    subprocess.run(["cmake", "--build", str(build), "-j", "2"], check=True, capture_output=True, text=True,
                   env=env, timeout=900)
    libs = sorted(build.glob("libghoststereo_ops*.so"))
    assert libs, list(build.iterdir())
    # A fresh process: loading this library next to ghoststereo._C would register the
    # namespace twice and abort.
    script = textwrap.dedent(
        f"""
        import torch
        torch.ops.load_library({str(libs[0])!r})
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

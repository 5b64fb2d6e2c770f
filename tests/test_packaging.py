"""Packaging: what the sdist and the wheel carry, what a missing optional dependency says, and the
refusal to load two builds of the ops into one process.

The wheel checks need a built wheel: ``.ci/run`` builds one from the unpacked sdist and runs them
with ``GHOSTSTEREO_WHEEL=<path>``; without it they are skipped (building one takes minutes).
"""

from __future__ import annotations

import os
import re
import shutil
import struct
import subprocess
import sys
import tarfile
import textwrap
import zipfile
from pathlib import Path

import numpy as np
import pytest
import torch

ROOT = Path(__file__).resolve().parents[1]
TORCH_RELEASE = torch.__version__.split("+")[0]
WHEEL_LIMIT_BYTES = 10 * 1024 * 1024


def _source_files(pattern: str):
    return sorted(
        p.relative_to(ROOT).as_posix() for p in ROOT.glob(pattern) if p.is_file() and "__pycache__" not in p.parts
    )


def _package_files():
    """Files the installed package needs: its modules, the shipped weights and the packaged configs."""
    return (
        _source_files("ghoststereo/**/*.py")
        + _source_files("ghoststereo/weights/*")
        + _source_files("ghoststereo/configs/*.json")
    )


@pytest.fixture(scope="module")
def sdist(tmp_path_factory):
    """(member names relative to the top folder, PKG-INFO text) of an sdist built from this tree."""
    out = tmp_path_factory.mktemp("sdist")
    # what `python -m build --sdist --no-isolation` runs, without needing the build package
    res = subprocess.run(
        [sys.executable, "-c", "import sys, setuptools.build_meta as b; print(b.build_sdist(sys.argv[1]))", str(out)],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert res.returncode == 0, res.stderr[-3000:]
    path = out / res.stdout.strip().splitlines()[-1]
    with tarfile.open(path) as tar:
        members = [m for m in tar.getmembers() if m.isfile()]
        top = members[0].name.split("/")[0]
        names = {m.name.split("/", 1)[1]: m for m in members}
        pkg_info = tar.extractfile(f"{top}/PKG-INFO").read().decode()
        sources = {n: tar.extractfile(m).read().decode() for n, m in names.items() if n.startswith("csrc/")}
    return sorted(names), pkg_info, sources


def test_sdist_has_everything_a_build_needs(sdist):
    names, _, _ = sdist
    needed = ["LICENSE", "README.md", "CMakeLists.txt", "setup.py", "pyproject.toml"]
    needed += _source_files("csrc/**/*.h") + _source_files("csrc/**/*.cpp") + _package_files()
    missing = sorted(set(needed) - set(names))
    assert not missing, f"the sdist lacks {missing}"


def test_sdist_includes_resolve_inside_the_sdist(sdist):
    # the first failure of the issue: csrc/cpu/*.cpp include "../ghoststereo.h", which the sdist lacked
    names, _, sources = sdist
    include_dirs = ["csrc"]
    unresolved = []
    for name, text in sources.items():
        for inc in re.findall(r'^\s*#\s*include\s+"([^"]+)"', text, flags=re.M):
            candidates = [os.path.normpath(os.path.join(os.path.dirname(name), inc))]
            candidates += [os.path.normpath(os.path.join(d, inc)) for d in include_dirs]
            if not any(c in names for c in candidates):
                unresolved.append(f"{name}: {inc}")
    assert sources and not unresolved, unresolved


def test_sdist_has_nothing_a_build_does_not(sdist):
    names, _, _ = sdist
    top_level = {n.split("/")[0] for n in names}
    allowed = {
        "LICENSE",
        "README.md",
        "CMakeLists.txt",
        "setup.py",
        "setup.cfg",
        "pyproject.toml",
        "MANIFEST.in",
        "PKG-INFO",
        "csrc",
        "ghoststereo",
        "ghoststereo.egg-info",
    }
    assert top_level <= allowed, f"unexpected in the sdist: {sorted(top_level - allowed)}"
    junk = [n for n in names if n.endswith((".so", ".o", ".pyc")) or "__pycache__" in n]
    assert not junk, junk


def test_sdist_metadata_pins_the_build_torch_and_names_the_license(sdist):
    _, pkg_info, _ = sdist
    torch_reqs = re.findall(r"^Requires-Dist: (torch\b[^;\n]*)$", pkg_info, flags=re.M)
    assert torch_reqs == [f"torch=={TORCH_RELEASE}"], torch_reqs
    assert re.search(r"^License-Expression: MIT$", pkg_info, flags=re.M)
    assert re.search(r"^License-File: LICENSE$", pkg_info, flags=re.M)
    assert re.search(r"^Provides-Extra: demo$", pkg_info, flags=re.M)


# --- the wheel (built by .ci/run) -------------------------------------------------------------------------------


def _wheel() -> Path:
    path = os.environ.get("GHOSTSTEREO_WHEEL")
    if not path:
        pytest.skip("needs a built wheel: GHOSTSTEREO_WHEEL=<path> (.ci/run sets it)")
    return Path(path)


def _elf_section_names(data: bytes):
    """Section names of an ELF64 little-endian file (enough to see whether debug info is in it)."""
    assert data[:4] == b"\x7fELF" and data[4] == 2 and data[5] == 1, "not an ELF64 little-endian file"
    (shoff,) = struct.unpack_from("<Q", data, 0x28)
    shentsize, shnum, shstrndx = struct.unpack_from("<HHH", data, 0x3A)
    headers = [struct.unpack_from("<IIQQQQ", data, shoff + i * shentsize) for i in range(shnum)]
    str_off, str_size = headers[shstrndx][4], headers[shstrndx][5]
    table = data[str_off : str_off + str_size]
    return [table[h[0] : table.index(b"\0", h[0])].decode() for h in headers]


def test_wheel_is_small_and_carries_the_license_weights_and_configs():
    path = _wheel()
    assert path.stat().st_size < WHEEL_LIMIT_BYTES, f"{path.name}: {path.stat().st_size} bytes"
    with zipfile.ZipFile(path) as zf:
        names = set(zf.namelist())
    missing = sorted(set(_package_files()) - names)
    assert not missing, f"the wheel lacks {missing}"
    assert any(re.fullmatch(r"ghoststereo-[^/]+\.dist-info/licenses/LICENSE", n) for n in names), sorted(names)
    assert not [n for n in names if n.startswith(("csrc/", "tests/")) or n.endswith((".cpp", ".h"))]


def test_wheel_pins_the_torch_it_was_built_against():
    with zipfile.ZipFile(_wheel()) as zf:
        meta = zf.read(next(n for n in zf.namelist() if n.endswith(".dist-info/METADATA"))).decode()
    torch_reqs = re.findall(r"^Requires-Dist: (torch\b[^;\n]*)$", meta, flags=re.M)
    assert torch_reqs == [f"torch=={TORCH_RELEASE}"], torch_reqs


def test_wheel_extension_has_no_debug_info():
    with zipfile.ZipFile(_wheel()) as zf:
        ext = [n for n in zf.namelist() if re.fullmatch(r"ghoststereo/_C\..*\.so", n)]
        assert len(ext) == 1, zf.namelist()
        sections = _elf_section_names(zf.read(ext[0]))
    assert ".dynsym" in sections and ".text" in sections, sections
    debug = [s for s in sections if s.startswith((".debug", ".zdebug")) or s == ".symtab"]
    assert not debug, f"{ext[0]} carries {debug} (built without GHOSTSTEREO_DEBUG_BUILD=1, it should not)"


# --- optional dependencies ---------------------------------------------------------------------------------------


def _pair(tmp_path):
    from PIL import Image

    g = np.random.default_rng(0)
    paths = []
    for side in ("left", "right"):
        p = tmp_path / f"{side}.png"
        Image.fromarray(g.integers(0, 256, (48, 96, 3), dtype=np.uint8)).save(p)
        paths.append(str(p))
    return paths


@pytest.mark.parametrize(
    "command, blocked, package",
    [
        ("demo", "skimage", "scikit-image"),
        ("demo", "cv2", "opencv-python-headless"),
        ("evaluate_motorcycle", "skimage", "scikit-image"),
        ("predict_sgbm", "cv2", "opencv-python-headless"),
    ],
)
def test_missing_optional_dependency_is_one_error_line_naming_the_extra(
    command, blocked, package, tmp_path, monkeypatch, capsys
):
    from ghoststereo.cli import main

    argv = {
        "demo": ["demo", "-o", str(tmp_path / "demo")],
        "evaluate_motorcycle": ["evaluate", "--dataset", "motorcycle"],
        "predict_sgbm": ["predict", "--method", "sgbm", *_pair(tmp_path), "-o", str(tmp_path / "out")],
    }[command]
    monkeypatch.setitem(sys.modules, blocked, None)  # makes `import <blocked>` raise ModuleNotFoundError
    rc = main(argv)
    err = capsys.readouterr().err
    errors = [line for line in err.splitlines() if line.startswith("error:")]
    assert rc == 1, err
    assert len(errors) == 1, err
    assert "internal error" not in err and "Traceback" not in err, err
    assert f"needs {package}, which is not installed (pip install 'ghoststereo[demo]')" in errors[0], errors[0]


def test_missing_onnx_names_the_package(tmp_path, monkeypatch, capsys):
    from ghoststereo.cli import main

    monkeypatch.setitem(sys.modules, "onnx", None)
    rc = main(["export", "--onnx", str(tmp_path / "m.onnx")])
    err = capsys.readouterr().err
    assert rc == 1 and err.count("error:") == 1, err
    assert "export: needs onnx, which is not installed (pip install onnx)" in err, err


def test_require_says_when_an_installed_package_fails_to_import(monkeypatch):
    from ghoststereo import _optional

    def broken(name):
        raise ImportError("libGL.so.1: cannot open shared object file")

    monkeypatch.setattr(_optional.importlib, "import_module", broken)
    with pytest.raises(
        _optional.MissingDependency,
        match=r"the SGBM baseline: needs opencv-python-headless, "
        r"which failed to import \(libGL\.so\.1.*ghoststereo\[demo\]",
    ):
        _optional.require("cv2", "the SGBM baseline")
    with pytest.raises(ValueError, match="module: expected one of"):
        _optional.require("scipy", "anything")


# --- one build of the ops per process ----------------------------------------------------------------------------


def _run(script: str, tmp_path):
    return subprocess.run(
        [sys.executable, "-c", textwrap.dedent(script)],
        capture_output=True,
        text=True,
        cwd=tmp_path,
        timeout=120,
        env=dict(os.environ, PYTHONPATH=str(ROOT)),
    )


@pytest.fixture
def second_copy(tmp_path):
    """A second copy of the compiled extension, which registers the namespace again when loaded."""
    import ghoststereo.ops as ops

    if not ops.has_fused():
        pytest.skip("the compiled extension is not built")
    from ghoststereo import _C

    copy = tmp_path / "copy" / "libghoststereo_copy.so"
    copy.parent.mkdir()
    shutil.copy(_C.__file__, copy)
    return copy


def test_extension_after_another_build_refuses_with_an_error_not_an_abort(second_copy, tmp_path):
    res = _run(
        f"""
        import torch
        torch.ops.load_library({str(second_copy)!r})
        try:
            import ghoststereo.ops
        except RuntimeError as exc:
            print("REFUSED", exc)
        """,
        tmp_path,
    )
    assert res.returncode == 0, res.stderr[-3000:]
    assert "REFUSED ghoststereo: ghoststereo._C registered no ops" in res.stdout, res.stdout + res.stderr
    assert "load one build per process" in res.stdout


def test_another_build_after_the_extension_stays_inert(second_copy, tmp_path):
    res = _run(
        f"""
        import torch
        import ghoststereo.ops as ops
        torch.ops.load_library({str(second_copy)!r})
        x = torch.randn(1, 4, 3, 8, dtype=torch.float64, requires_grad=True)
        y = torch.randn(1, 4, 3, 8, dtype=torch.float64)
        ops.gwc_volume(x, y, 4, 2).sum().backward()  # still ghoststereo._C's ops, autograd included
        assert ops.has_fused() and x.grad is not None
        print("INERT_OK")
        """,
        tmp_path,
    )
    assert res.returncode == 0, res.stderr[-3000:]
    assert "INERT_OK" in res.stdout

"""predict --backend openvino: the ONNX export compiled by OpenVINO, against the torch path."""

import numpy as np
import pytest
from PIL import Image

from ghoststereo import cli

pytest.importorskip("openvino")
pytest.importorskip("onnx")


def _cli(argv, capsys):
    rc = cli.main([str(a) for a in argv])
    out, err = capsys.readouterr()
    return rc, out, err


@pytest.fixture(scope="module")
def pair(tmp_path_factory):
    from ghoststereo.data.synthetic import SyntheticStereo

    s = SyntheticStereo(1, size=(100, 203), max_disp=40, seed=3)[0]  # odd width: padding on both paths
    folder = tmp_path_factory.mktemp("pair")
    lp, rp = folder / "l.png", folder / "r.png"
    Image.fromarray(s["left"]).save(lp)
    Image.fromarray(s["right"]).save(rp)
    return lp, rp


@pytest.mark.shipped_weights
def test_openvino_backend_matches_the_torch_path(pair, tmp_path, capsys):
    lp, rp = pair
    maps = {}
    for backend in ("torch", "openvino"):
        rc, _, err = _cli(
            ["predict", lp, rp, "-o", tmp_path / backend, "--format", "npy", "--backend", backend], capsys
        )
        assert rc == 0, err
        maps[backend] = np.load(tmp_path / backend / "l.npy")
    assert "backend: OpenVINO on the ONNX export (float32" in err
    diff = np.abs(maps["openvino"] - maps["torch"])
    assert maps["openvino"].shape == (100, 203)
    # the same float32 network; only top-k near-ties may pick another bin
    assert float(np.mean(diff < 0.01)) > 0.99 and float(diff.mean()) < 0.05
    rc, _, err = _cli(
        ["predict", lp, rp, "-o", tmp_path / "b", "--format", "npy", "--backend", "openvino", "--bf16"], capsys
    )
    assert rc == 0 and "(bf16," in err, err
    assert float(np.median(np.abs(np.load(tmp_path / "b" / "l.npy") - maps["torch"]))) < 0.5


@pytest.mark.parametrize(
    "extra",
    [["--int8"], ["--min-confidence", "0.5"], ["--method", "sgbm"], ["--device", "cuda"]],
)
def test_openvino_backend_refuses_what_it_cannot_run(extra, capsys):
    rc, _, err = _cli(["predict", "l.png", "r.png", "--backend", "openvino", *extra], capsys)
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert rc == 2 and len(lines) == 1 and lines[0].startswith("error:") and "backend" in lines[0], err


def test_openvino_backend_refuses_adapt(pair, tmp_path, capsys):
    lp, rp = pair
    rc, _, err = _cli(["predict", lp, rp, "-o", tmp_path / "o", "--backend", "openvino", "--adapt", "2"], capsys)
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert rc in (1, 2) and len(lines) == 1 and "--adapt" in lines[0], err


def test_missing_openvino_names_the_extra(monkeypatch):
    import sys

    from ghoststereo._optional import MissingDependency
    from ghoststereo.openvino_backend import OpenVINONetwork

    monkeypatch.setitem(sys.modules, "openvino", None)
    with pytest.raises(MissingDependency, match=r"ghoststereo\[openvino\]"):
        OpenVINONetwork()

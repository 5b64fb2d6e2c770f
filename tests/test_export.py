"""``ghoststereo export --onnx``: a plain-tensor graph that onnxruntime runs like PyTorch does."""

import numpy as np
import pytest
import torch

from ghoststereo import cli, export, predict

H, W, MAX_DISP = 64, 96, 32


def test_export_model_uses_the_reference_path_and_same_weights():
    m = export.export_model(None, MAX_DISP)
    assert m.config.use_fused_ops is False and m.config.conv3d_onednn is False and not m.training
    assert getattr(m.config, "channels_last_3d", False) is False
    src = predict.build_model(None, MAX_DISP, "cpu", warn=lambda s: None)
    for (k, a), (_, b) in zip(m.state_dict().items(), src.state_dict().items()):
        assert torch.equal(a, b), k


def test_export_argument_errors(tmp_path, capsys):
    rc = cli.main(["export", "--onnx", str(tmp_path / "m.onnx"), "--height", "50"])
    assert rc == cli.EXIT_INPUT and "height: expected a positive multiple of 32" in capsys.readouterr().err
    rc = cli.main(["export", "--onnx", str(tmp_path / "m.bin")])
    assert rc == cli.EXIT_INPUT and "ending in .onnx" in capsys.readouterr().err
    rc = cli.main(["export", "--onnx", str(tmp_path / "no" / "m.onnx")])
    assert rc == cli.EXIT_INPUT and "does not exist" in capsys.readouterr().err
    assert list(tmp_path.iterdir()) == []


@pytest.mark.slow
def test_onnx_export_matches_pytorch(tmp_path, capsys):
    onnx = pytest.importorskip("onnx", reason="the ONNX exporter needs the 'onnx' package (not a ghoststereo dependency)")
    ort = pytest.importorskip("onnxruntime", reason="the parity check needs 'onnxruntime' (not a ghoststereo dependency)")
    path = tmp_path / "m.onnx"
    rc = cli.main(["export", "--onnx", str(path), "--height", str(H), "--width", str(W), "--max-disp", str(MAX_DISP)])
    assert rc == 0, capsys.readouterr().err
    onnx.checker.check_model(str(path))
    ops = export.onnx_op_types(path)
    assert "GridSample" not in ops and not any(o.startswith("ghoststereo") for o in ops)
    assert [i.name for i in onnx.load(str(path)).graph.input] == ["left", "right"]
    rng = np.random.default_rng(0)
    left = rng.standard_normal((1, 3, H, W)).astype(np.float32)
    right = np.roll(left, -4, axis=3)
    sess = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    got = sess.run(["disparity"], {"left": left, "right": right})[0]
    model = export.export_model(None, MAX_DISP)
    with torch.inference_mode():
        want = model(torch.from_numpy(left), torch.from_numpy(right)).numpy()
        fused = predict.build_model(None, MAX_DISP, "cpu", warn=lambda s: None)(torch.from_numpy(left), torch.from_numpy(right)).numpy()
    assert got.shape == (1, H, W)
    diff = float(np.abs(got - want).max())
    print(f"onnxruntime vs PyTorch max abs difference: {diff:.2e} px")
    assert diff < 1e-3
    assert float(np.abs(fused - want).max()) < 1e-3  # the default (fused) path gives the same disparity

"""``ghoststereo export --onnx``: a lean plain-tensor graph of any size that onnxruntime runs like PyTorch does."""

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
def test_onnx_export_is_lean_dynamic_and_self_describing(tmp_path, capsys):
    onnx = pytest.importorskip(
        "onnx", reason="the ONNX exporter needs the 'onnx' package (not a ghoststereo dependency)"
    )
    ort = pytest.importorskip(
        "onnxruntime", reason="the parity check needs 'onnxruntime' (not a ghoststereo dependency)"
    )
    import hashlib
    from pathlib import Path

    weights = Path(export.__file__).parent / "weights" / "ghoststereo_synthetic.safetensors"
    path = tmp_path / "m.onnx"
    before = torch.get_num_threads()
    torch.set_num_threads(1)  # a small graph: one thread is quicker than two on a shared CPU
    try:
        rc = cli.main(
            [
                "export",
                "--onnx",
                str(path),
                "--height",
                str(H),
                "--width",
                str(W),
                "--max-disp",
                str(2 * MAX_DISP),
                "--checkpoint",
                str(weights),
            ]
        )
        assert rc == 0, capsys.readouterr().err
        onnx.checker.check_model(str(path))
        graph = onnx.load(str(path)).graph
        model = export.export_model(str(weights), 2 * MAX_DISP)
        # no constant beyond what the weights need: the file within 1.2x of the float32 weights,
        # and no single tensor larger than the largest weight (the traced cost volume's zeros were 46 MB)
        weight_bytes = sum(t.numel() * 4 for t in model.state_dict().values() if t.is_floating_point())
        assert path.stat().st_size < 1.2 * weight_bytes
        largest = max(t.numel() * 4 for t in model.state_dict().values())
        sizes = [onnx.numpy_helper.to_array(t).nbytes for t in graph.initializer]
        sizes += [a.t.ByteSize() for n in graph.node if n.op_type == "Constant" for a in n.attribute]
        assert max(sizes) <= 1.5 * largest
        ops = export.onnx_op_types(path)
        assert "GridSample" not in ops and not any(o.startswith("ghoststereo") for o in ops)
        assert [i.name for i in graph.input] == ["left", "right"]
        # dynamic height and width
        dims = [[d.dim_param or d.dim_value for d in i.type.tensor_type.shape.dim] for i in graph.input]
        assert dims == [[1, 3, "height", "width"]] * 2
        meta = export.onnx_metadata(path)
        assert set(export.METADATA_KEYS) <= set(meta)
        assert meta["mean"] == "0.485,0.456,0.406" and meta["std"] == "0.229,0.224,0.225"
        assert meta["pad_multiple"] == "32" and meta["max_disp"] == str(2 * MAX_DISP)
        assert meta["weights_sha256"] == hashlib.sha256(weights.read_bytes()).hexdigest()
        sess = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
        # the traced size, a larger one, and one narrower than the search range (W/4 < D bins)
        for h, w in ((H, W), (96, 160), (32, 32)):
            rng = np.random.default_rng(h * w)
            left = rng.standard_normal((1, 3, h, w)).astype(np.float32)
            right = np.roll(left, -4, axis=3)
            got = sess.run(["disparity"], {"left": left, "right": right})[0]
            with torch.inference_mode():
                want = model(torch.from_numpy(left), torch.from_numpy(right)).numpy()
            assert got.shape == (1, h, w)
            diff = float(np.abs(got - want).max())
            print(f"{h} x {w}: onnxruntime vs PyTorch max abs difference {diff:.2e} px")
            assert diff < 1e-3
        fused = predict.build_model(str(weights), 2 * MAX_DISP, "cpu", warn=lambda s: None)
        with torch.inference_mode():  # the default (fused) path gives the same disparity
            assert (
                float((fused(torch.from_numpy(left), torch.from_numpy(right)) - torch.from_numpy(want)).abs().max())
                < 1e-3
            )
    finally:
        torch.set_num_threads(before)

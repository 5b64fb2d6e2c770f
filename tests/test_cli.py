"""End-to-end tests of ``ghoststereo predict`` and the CLI's error contract (one 'error:' line, exit code)."""

import subprocess
import sys
import types
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from ghoststereo import cli, predict
from ghoststereo import visualize as vis
from ghoststereo.data import io

MAX_DISP = 32  # smallest the network accepts (multiple of 32): these tests are about I/O


def _pair(tmp_path, h=40, w=70, shift=5, mode="RGB"):
    rng = np.random.default_rng(0)
    right = rng.integers(0, 256, (h, w + shift, 3), dtype=np.uint8)
    left = right[:, :w].copy()  # left pixel x matches right x - shift (after the crop)
    right = right[:, shift : shift + w].copy()
    lp, rp = tmp_path / "scene_left.png", tmp_path / "scene_right.png"
    if mode == "L":
        Image.fromarray(left[:, :, 0]).save(lp)
        Image.fromarray(right[:, :, 0]).save(rp)
    else:
        Image.fromarray(left).save(lp)
        Image.fromarray(right).save(rp)
    return lp, rp


def _run(argv, capsys):
    rc = cli.main([str(a) for a in argv])
    out, err = capsys.readouterr()
    return rc, out, err


def _error_line(err):
    lines = [l for l in err.splitlines() if l.strip()]
    assert lines, "expected an error line on stderr"
    assert lines[-1].startswith("error:"), err
    assert "Traceback" not in err
    return lines[-1]


def test_predict_writes_all_formats_that_agree_with_model_infer(tmp_path, capsys, monkeypatch):
    from ghoststereo.models import pretrained

    # the untrained path is what is tested, whether or not this installation ships weights
    monkeypatch.setattr(pretrained, "SHIPPED_WEIGHTS", tmp_path / "no_shipped.safetensors")
    lp, rp = _pair(tmp_path)
    out = tmp_path / "out"
    rc, _, err = _run(["predict", lp, rp, "-o", out, "--max-disp", MAX_DISP, "--format", "pfm,png16,npy,color"], capsys)
    assert rc == 0, err
    assert "UNTRAINED" in err
    names = sorted(p.name for p in out.iterdir())
    assert names == ["scene_left.npy", "scene_left.pfm", "scene_left.png", "scene_left_color.png"]

    npy = np.load(out / "scene_left.npy")
    assert npy.dtype == np.float32 and npy.shape == (40, 70)
    pfm = io.read_pfm(out / "scene_left.pfm")
    np.testing.assert_array_equal(pfm, npy)
    kitti, valid = io.read_kitti_disparity(out / "scene_left.png")
    assert valid.all() == bool((npy > 0).all())
    np.testing.assert_allclose(kitti[valid], npy[valid], atol=0.5 / 256 + 1e-6)
    with Image.open(out / "scene_left_color.png") as im:
        assert im.size == (70, 40) and im.mode == "RGB"
        # the range is the map's own 1st-99th percentile, written into the PNG with its unit
        lo, hi = np.percentile(npy[np.isfinite(npy)], [1, 99])
        assert float(im.text["disparity_vmin"]) == pytest.approx(lo, rel=1e-5)
        assert float(im.text["disparity_vmax"]) == pytest.approx(hi, rel=1e-5)
        assert im.text["disparity_unit"] == "px" and "percentile" in im.text["disparity_range"]
        np.testing.assert_array_equal(np.asarray(im), vis.colorize_disparity(npy, *vis.robust_range(npy)))

    model = predict.build_model(None, MAX_DISP, "cpu", warn=lambda m: None)
    expected = model.infer(io.read_image(lp), io.read_image(rp))
    np.testing.assert_allclose(npy, expected, rtol=1e-5, atol=1e-5)


def test_predict_is_reproducible_and_grey_input_works(tmp_path, capsys):
    lp, rp = _pair(tmp_path, mode="L")
    for name in ("a", "b"):
        rc, _, err = _run(["predict", lp, rp, "-o", tmp_path / name, "--max-disp", MAX_DISP, "--format", "npy"], capsys)
        assert rc == 0, err
    np.testing.assert_array_equal(
        np.load(tmp_path / "a" / "scene_left.npy"), np.load(tmp_path / "b" / "scene_left.npy")
    )


def test_predict_sgbm_finds_the_shift(tmp_path, capsys):
    lp, rp = _pair(tmp_path, h=60, w=120, shift=7)
    rc, _, err = _run(
        ["predict", lp, rp, "-o", tmp_path / "o", "--method", "sgbm", "--max-disp", 32, "--format", "npy,png16"], capsys
    )
    assert rc == 0, err
    d = np.load(tmp_path / "o" / "scene_left.npy")
    est = np.isfinite(d)
    assert est[:, 40:].mean() > 0.8
    assert np.median(d[est]) == pytest.approx(7.0, abs=0.25)
    _, valid = io.read_kitti_disparity(tmp_path / "o" / "scene_left.png")
    np.testing.assert_array_equal(valid, est & (d > 0))


def test_predict_scale_runs_on_the_resized_pair_and_returns_full_size_disparity(tmp_path, capsys):
    # a 14 px shift is 7 px at half size: SGBM (range 32) finds 7, and the output says 14 at full size
    lp, rp = _pair(tmp_path, h=80, w=240, shift=14)
    rc, _, err = _run(
        [
            "predict",
            lp,
            rp,
            "-o",
            tmp_path / "o",
            "--method",
            "sgbm",
            "--max-disp",
            32,
            "--scale",
            0.5,
            "--format",
            "npy,color",
            "--color-range",
            0,
            64,
        ],
        capsys,
    )
    assert rc == 0, err
    assert "scale 0.5" in err and "search range about 64 px" in err
    d = np.load(tmp_path / "o" / "scene_left.npy")
    assert d.shape == (80, 240)
    est = np.isfinite(d)
    assert est[:, 100:].mean() > 0.8
    assert np.median(d[est]) == pytest.approx(14.0, abs=0.5)
    with Image.open(tmp_path / "o" / "scene_left_color.png") as im:
        assert im.size == (240, 80) and im.text["disparity_vmax"] == "64" and "fixed" in im.text["disparity_range"]
    # with a left-right check as well: the check runs on the resized pair, unknown pixels stay unknown
    rc, _, err = _run(
        [
            "predict",
            lp,
            rp,
            "-o",
            tmp_path / "lr",
            "--method",
            "sgbm",
            "--max-disp",
            32,
            "--scale",
            0.5,
            "--lr-check",
            2,
            "--format",
            "npy",
        ],
        capsys,
    )
    assert rc == 0, err
    d2 = np.load(tmp_path / "lr" / "scene_left.npy")
    assert d2.shape == (80, 240) and not np.isfinite(d2[:, :14]).any()
    assert np.isfinite(d2[:, 100:160]).mean() > 0.8 and np.median(d2[np.isfinite(d2)]) == pytest.approx(14.0, abs=0.5)
    for bad in ("0", "1.5", "-0.5", "nan"):
        rc, _, err = _run(["predict", lp, rp, "-o", tmp_path / "x", "--method", "sgbm", "--scale", bad], capsys)
        assert rc == cli.EXIT_USAGE and "--scale: expected a number in (0, 1]" in _error_line(err)
    _assert_nothing_written(tmp_path / "x")


def test_predict_lr_check_marks_the_unmatched_border_unknown(tmp_path, capsys):
    lp, rp = _pair(tmp_path, h=60, w=120, shift=7)
    rc, _, err = _run(
        [
            "predict",
            lp,
            rp,
            "-o",
            tmp_path / "o",
            "--method",
            "sgbm",
            "--max-disp",
            32,
            "--lr-check",
            1,
            "--format",
            "npy",
        ],
        capsys,
    )
    assert rc == 0, err
    assert "left-right check" in err
    d = np.load(tmp_path / "o" / "scene_left.npy")
    est = np.isfinite(d)
    assert not est[:, :7].any()  # their matches leave the right image
    # SGBM leaves its left border unsearched; the mirrored run gets replicated columns for it, so the
    # right view's last columns, where the image's right edge matches, are estimated too
    assert est[:, 40:].mean() > 0.8 and est[:, 100:].mean() > 0.8
    assert np.median(d[est]) == pytest.approx(7.0, abs=0.25)
    rc, _, err = _run(["predict", lp, rp, "-o", tmp_path / "x", "--method", "sgbm", "--lr-check", "-1"], capsys)
    assert rc == cli.EXIT_USAGE and "--lr-check: expected a finite number >= 0" in _error_line(err)


def test_predict_min_confidence_is_the_networks_option(tmp_path, capsys, monkeypatch):
    from ghoststereo.models import pretrained

    monkeypatch.setattr(pretrained, "SHIPPED_WEIGHTS", tmp_path / "no_shipped.safetensors")
    lp, rp = _pair(tmp_path)
    model = predict.build_model(None, MAX_DISP, "cpu", warn=lambda m: None)
    disp, conf = model.infer(io.read_image(lp), io.read_image(rp), return_confidence=True)
    cut = round(float(np.quantile(conf, 0.3)), 4)
    rc, _, err = _run(
        ["predict", lp, rp, "-o", tmp_path / "o", "--max-disp", MAX_DISP, "--format", "npy", "--min-confidence", cut],
        capsys,
    )
    assert rc == 0, err
    assert f"confidence: pixels under {cut:g} are unknown" in err
    d = np.load(tmp_path / "o" / "scene_left.npy")
    # the CLI runs the inference copy: the same mask up to float rounding at the cut
    assert (np.isinf(d) != (conf < cut)).mean() < 0.01 and 0.2 < np.isinf(d).mean() < 0.4
    rc, _, err = _run(["predict", lp, rp, "-o", tmp_path / "x", "--method", "sgbm", "--min-confidence", 0.5], capsys)
    assert rc == cli.EXIT_USAGE and "min_confidence: --method sgbm has no confidence" in _error_line(err)
    rc, _, err = _run(["predict", lp, rp, "-o", tmp_path / "x", "--min-confidence", 1.5], capsys)
    assert rc == cli.EXIT_USAGE and "--min-confidence: expected a number in [0, 1]" in _error_line(err)
    _assert_nothing_written(tmp_path / "x")


def test_predict_lr_check_tau_is_in_input_pixels_at_any_scale(tmp_path, capsys, monkeypatch):
    # a fake method whose two views differ by 0.75 px of the pair it sees: at scale 0.5 that is
    # 1.5 px of the input, so --lr-check 1 drops every pixel and --lr-check 2 keeps them
    def fake_sgbm(max_disp=None, log=None, *settings):
        n = []

        def fn(left, right):
            n.append(1)
            return np.full(left.shape[:2], 4.0 if len(n) % 2 else 4.75, np.float32)

        return predict.Method("fake", fn, 32)

    monkeypatch.setattr(predict, "sgbm_method", fake_sgbm)
    lp, rp = _pair(tmp_path, h=40, w=80)
    for tau, known in ((1, False), (2, True)):
        rc, _, err = _run(
            [
                "predict",
                lp,
                rp,
                "-o",
                tmp_path / str(tau),
                "--method",
                "sgbm",
                "--scale",
                0.5,
                "--lr-check",
                tau,
                "--format",
                "npy",
            ],
            capsys,
        )
        assert rc == 0, err
        d = np.load(tmp_path / str(tau) / "scene_left.npy")
        fin = np.isfinite(d[:, 20:])
        assert fin.all() if known else not fin.any()
        assert "px of the input" in err


def test_rgba_and_16_bit_inputs(tmp_path, capsys):
    rng = np.random.default_rng(1)
    base = rng.integers(0, 256, (48, 100), dtype=np.uint16) * 257
    Image.fromarray(base[:, 4:]).save(tmp_path / "g16_l.png")
    Image.fromarray(base[:, :-4]).save(tmp_path / "g16_r.png")
    rgba = np.dstack([np.repeat((base >> 8).astype(np.uint8)[:, :, None], 3, 2), np.full(base.shape, 255, np.uint8)])
    Image.fromarray(rgba[:, 4:]).save(tmp_path / "rgba_l.png")
    Image.fromarray(rgba[:, :-4]).save(tmp_path / "rgba_r.png")
    for kind in ("g16", "rgba"):
        rc, _, err = _run(
            [
                "predict",
                tmp_path / f"{kind}_l.png",
                tmp_path / f"{kind}_r.png",
                "-o",
                tmp_path / "o",
                "--method",
                "sgbm",
                "--max-disp",
                16,
                "--format",
                "npy",
            ],
            capsys,
        )
        assert rc == 0, err
    a, b = np.load(tmp_path / "o" / "g16_l.npy"), np.load(tmp_path / "o" / "rgba_l.npy")
    np.testing.assert_array_equal(a, b)  # 16-bit grey is scaled to the same 8-bit image as the RGBA copy
    assert np.median(a[np.isfinite(a)]) == pytest.approx(4.0, abs=0.25)


def test_predict_with_checkpoint_file(tmp_path, capsys):
    from ghoststereo.models import save_model

    model = predict.build_model(None, MAX_DISP, "cpu", warn=lambda m: None)
    for p in model.parameters():  # weights different from the untrained default
        p.data.mul_(0.5)
    ckpt = tmp_path / "w.safetensors"
    save_model(model, ckpt)
    lp, rp = _pair(tmp_path)
    rc, _, err = _run(["predict", lp, rp, "-o", tmp_path / "o", "--checkpoint", ckpt, "--format", "npy"], capsys)
    assert rc == 0, err
    assert "UNTRAINED" not in err
    np.testing.assert_allclose(
        np.load(tmp_path / "o" / "scene_left.npy"),
        model.infer(io.read_image(lp), io.read_image(rp)),
        rtol=1e-5,
        atol=1e-5,
    )


def _assert_nothing_written(out):
    assert not out.exists() or not any(out.iterdir())


def test_size_mismatch(tmp_path, capsys):
    lp, _ = _pair(tmp_path)
    rp = tmp_path / "small.png"
    Image.fromarray(np.zeros((40, 60, 3), np.uint8)).save(rp)
    rc, _, err = _run(["predict", lp, rp, "-o", tmp_path / "o", "--max-disp", MAX_DISP], capsys)
    assert rc == cli.EXIT_INPUT
    line = _error_line(err)
    assert "60x40" in line and "70x40" in line and "equal sizes" in line
    _assert_nothing_written(tmp_path / "o")


def test_unreadable_and_missing_images(tmp_path, capsys):
    lp, _ = _pair(tmp_path)
    bad = tmp_path / "broken.png"
    bad.write_bytes(b"\x89PNG\r\n\x1a\nnot really a png")
    rc, _, err = _run(["predict", lp, bad, "-o", tmp_path / "o", "--max-disp", MAX_DISP], capsys)
    assert rc == cli.EXIT_INPUT
    assert "right: cannot read image" in _error_line(err) and "broken.png" in err
    rc, _, err = _run(["predict", tmp_path / "nope.png", lp, "-o", tmp_path / "o"], capsys)
    assert rc == cli.EXIT_INPUT
    assert _error_line(err) == f"error: left: file not found: {tmp_path / 'nope.png'}"
    _assert_nothing_written(tmp_path / "o")


def test_missing_and_corrupt_checkpoint(tmp_path, capsys):
    lp, rp = _pair(tmp_path)
    rc, _, err = _run(["predict", lp, rp, "-o", tmp_path / "o", "--checkpoint", tmp_path / "none.pt"], capsys)
    assert rc == cli.EXIT_INPUT
    assert _error_line(err) == f"error: checkpoint: file not found: {tmp_path / 'none.pt'}"
    junk = tmp_path / "junk.pt"
    junk.write_bytes(b"garbage")
    rc, _, err = _run(["predict", lp, rp, "-o", tmp_path / "o", "--checkpoint", junk], capsys)
    assert rc == cli.EXIT_INPUT
    assert _error_line(err).startswith(f"error: checkpoint: cannot load '{junk}' as a ghoststereo model (")
    _assert_nothing_written(tmp_path / "o")


def test_bad_format_name_and_usage_errors(tmp_path, capsys):
    lp, rp = _pair(tmp_path)
    rc, _, err = _run(["predict", lp, rp, "-o", tmp_path / "o", "--format", "pfm,jpeg"], capsys)
    assert rc == cli.EXIT_USAGE
    line = _error_line(err)
    assert "unknown format 'jpeg'" in line and "pfm,png16,npy,color" in line
    assert len([l for l in err.splitlines() if l.strip()]) == 1
    rc, _, err = _run(["predict", lp, rp, "--no-such-flag"], capsys)
    assert rc == cli.EXIT_USAGE and "unrecognized arguments" in _error_line(err)
    rc, _, err = _run([], capsys)
    assert rc == cli.EXIT_USAGE and "expected a command" in _error_line(err)
    (tmp_path / "afile").write_text("x")
    rc, _, err = _run(["predict", lp, rp, "-o", tmp_path / "afile", "--method", "sgbm"], capsys)
    assert rc == cli.EXIT_INPUT and "exists and is not a folder" in _error_line(err)
    _assert_nothing_written(tmp_path / "o")


def test_usage_errors_exit_2_before_the_model_loads(tmp_path, capsys, monkeypatch):
    lp, rp = _pair(tmp_path)
    monkeypatch.chdir(tmp_path / "work" if (tmp_path / "work").mkdir() is None else tmp_path)
    monkeypatch.setattr(predict, "build_model", lambda *a, **k: pytest.fail("no model may load for a usage error"))
    cases = [
        (["predict", lp], "right: expected LEFT and RIGHT"),
        (["predict"], "left: expected LEFT and RIGHT"),
        (["predict", lp, rp, "--list", tmp_path / "l.txt"], "list: give either LEFT RIGHT or --list FILE"),
        (["predict", lp, rp, "--max-disp", 100], "max_disp: the network searches a multiple of 32 px, got 100"),
        (["predict", lp, rp, "--method", "sgbm", "--checkpoint", tmp_path / "w.pt"], "checkpoint: --method sgbm"),
        (["predict", lp, rp, "--method", "sgbm", "--format", "npy,conf"], "format: conf is the network's"),
        (["predict", lp, rp, "--sgbm-block", 7], "sgbm_block: --sgbm-block is an SGBM setting"),
        (["predict", lp, rp, "--method", "sgbm", "--sgbm-block", 4], "sgbm_block: expected an odd block size"),
        (["predict", lp, rp, "--method", "sgbm", "--sgbm-p1", 900, "--sgbm-p2", 800], "sgbm_p2: expected more than P1"),
        (["predict", lp, rp, "--format", "depth"], "format: depth needs a calibration"),
        (["predict", lp, rp, "--ply"], "ply: a point cloud needs a calibration"),
        (["predict", lp, rp, "--focal", 500], "calib: --focal and --baseline go together"),
        (["predict", lp, rp, "--color-range", 5, 5], "color_range: expected finite MIN < MAX"),
        (["predict", lp, rp, "--format", "npy", "--color-bar"], "color_bar: --color-bar applies to the colour PNG"),
        (["evaluate", "--dataset", "synthetic", "--method", "sgbm", "--confidence", 0.5], "confidence: --method sgbm"),
        (["evaluate", "--dataset", "synthetic", "--search-max-disp", 48], "search_max_disp: the network searches a"),
        (["demo", "--sgbm-mode", "3way", "--sgbm-p1", 10, "--sgbm-p2", 5], "sgbm_p2: expected more than P1"),
        (["bench", "--max-disp", 100], "max_disp: the network searches a multiple of 32 px, got 100"),
        (["export", "--onnx", tmp_path / "m.onnx", "--max-disp", 100], "max_disp: the network searches a multiple"),
    ]
    for argv, message in cases:
        rc, _, err = _run(argv, capsys)
        assert rc == cli.EXIT_USAGE, (argv, err)
        line = _error_line(err)
        assert message in line, (argv, line)
        assert len([l for l in err.splitlines() if l.strip()]) == 1, err
    assert not any(Path().iterdir())  # nothing written to the default ./out


def test_usage_errors_are_found_before_torch_is_imported(tmp_path):
    code = (
        "import sys; from ghoststereo import cli; "
        "codes = [cli.main(a) for a in (['predict', 'x.png'], ['predict', 'x.png', 'y.png', '--max-disp', '100'], "
        "['evaluate', '--dataset', 'synthetic', '--method', 'sgbm', '--bf16'])]; "
        "print(codes, 'torch' in sys.modules)"
    )
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=tmp_path, timeout=120)
    assert res.returncode == 0, res.stderr
    assert res.stdout.split() == ["[2,", "2,", "2]", "False"], (res.stdout, res.stderr)
    assert res.stderr.count("error: ") == 3


def test_ply_needs_calibration_and_cuda_must_exist(tmp_path, capsys, monkeypatch):
    lp, rp = _pair(tmp_path)
    rc, _, err = _run(["predict", lp, rp, "-o", tmp_path / "o", "--ply"], capsys)
    assert rc == cli.EXIT_USAGE and "needs a calibration" in _error_line(err)
    for flags, message in (
        (["--focal", "nan", "--baseline", "0.2"], "--focal and --baseline must be positive"),
        (["--focal", "500", "--baseline", "0.2", "--cx", "inf"], "--cx must be a finite"),
    ):
        rc, _, err = _run(["predict", lp, rp, "-o", tmp_path / "o", "--ply", *flags], capsys)
        assert rc == cli.EXIT_USAGE and message in _error_line(err)
    import torch

    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)
    rc, _, err = _run(["predict", lp, rp, "-o", tmp_path / "o", "--device", "cuda"], capsys)
    assert rc == cli.EXIT_INPUT and "'cuda' requested" in _error_line(err)
    _assert_nothing_written(tmp_path / "o")


def test_failure_while_writing_leaves_no_partial_files(tmp_path, capsys, monkeypatch):
    lp, rp = _pair(tmp_path)
    out = tmp_path / "o"
    out.mkdir()
    (out / "scene_left.npy").write_bytes(b"old")  # an earlier result must survive a failed run

    def boom(*a, **k):
        raise OSError("disk full")

    monkeypatch.setattr(predict.visualize, "colorize_disparity", boom)
    rc, _, err = _run(["predict", lp, rp, "-o", out, "--method", "sgbm"], capsys)
    assert rc == cli.EXIT_INPUT and _error_line(err) == "error: disk full"
    assert sorted(p.name for p in out.iterdir()) == ["scene_left.npy"]
    assert (out / "scene_left.npy").read_bytes() == b"old"


def test_commands_are_registered_modules_with_add_arguments_and_run(monkeypatch):
    # cli only registers: a command is its module's flags and its run's exit code
    seen = {}
    for name, module, _ in cli.COMMANDS:
        if name not in ("train", "evaluate"):
            continue
        mod = types.ModuleType(module)
        mod.add_arguments = lambda p: p.add_argument("--epochs", type=int) and p.add_argument("--root")
        mod.run = lambda args, name=name: seen.setdefault(name, (args.command, args.epochs, args.root)) and 3
        monkeypatch.setitem(sys.modules, module, mod)
    assert cli.main(["train", "--epochs", "2"]) == 3
    assert cli.main(["evaluate", "--root", "x"]) == 3
    assert seen == {"train": ("train", 2, None), "evaluate": ("evaluate", None, "x")}
    assert [c[0] for c in cli.COMMANDS] == ["predict", "demo", "bench", "export", "adapt", "train", "evaluate"]
    import importlib

    for name, module, _ in cli.COMMANDS:
        if name not in ("train", "evaluate"):
            mod = importlib.import_module(module)
            assert callable(mod.add_arguments) and callable(mod.run), module


def test_python_dash_m_entry_point():
    res = subprocess.run(
        [sys.executable, "-m", "ghoststereo", "predict", "--help"],
        capture_output=True,
        text=True,
        cwd=Path(__file__).resolve().parents[1],
        timeout=120,
    )
    assert res.returncode == 0, res.stderr
    assert "--format" in res.stdout and "--method" in res.stdout


@pytest.mark.parametrize(
    "suffix, payload",
    [
        (".safetensors", b"\x10\x00\x00\x00\x00\x00\x00\x00not json at all!"),
        (".pt", b"PK\x03\x04 this is not a torch zip archive"),
    ],
)
def test_evaluate_corrupt_checkpoint_is_one_error_line(tmp_path, capsys, suffix, payload):
    bad = tmp_path / f"bad{suffix}"
    bad.write_bytes(payload)
    rc, _, err = _run(
        [
            "evaluate",
            "--dataset",
            "synthetic",
            "--limit",
            "1",
            "--size",
            "32",
            "64",
            "--synthetic-max-disp",
            "16",
            "--checkpoint",
            bad,
            "--no-progress",
        ],
        capsys,
    )
    line = _error_line(err)
    assert rc == cli.EXIT_INPUT
    assert line.startswith("error: checkpoint: cannot load") and str(bad) in line
    assert "internal error" not in err and "weights_only=False" not in err


def test_predict_corrupt_checkpoint_names_it(tmp_path, capsys):
    lp, rp = _pair(tmp_path)
    bad = tmp_path / "bad.pt"
    bad.write_bytes(b"garbage, not a checkpoint")
    rc, _, err = _run(["predict", lp, rp, "-o", tmp_path / "o", "--checkpoint", bad], capsys)
    assert rc == cli.EXIT_INPUT and str(bad) in _error_line(err) and "weights_only=False" not in err


@pytest.mark.parametrize(
    "argv",
    [
        ["train", "--no-such-flag"],
        ["evaluate", "--dataset", "no-such-set"],
        ["evaluate"],
        ["evaluate", "--dataset", "synthetic", "--limit", "0"],
        ["evaluate", "--dataset", "synthetic", "--warmup", "-1"],
        ["evaluate", "--dataset", "synthetic", "--threads", "0"],
        ["evaluate", "--dataset", "synthetic", "--confidence", "1.5"],
        ["bench", "--warmup", "-1"],
    ],
)
def test_train_evaluate_usage_errors_are_one_line_exit_2(capsys, argv):
    rc, _, err = _run(argv, capsys)
    assert rc == cli.EXIT_USAGE
    assert len([l for l in err.splitlines() if l.strip()]) == 1 and err.startswith("error: ghoststereo ")
    assert "usage:" not in err


def test_train_evaluate_bad_input_exit_1(tmp_path, capsys):
    rc, _, err = _run(["evaluate", "--dataset", "kitti15", "--root", tmp_path / "missing", "--no-progress"], capsys)
    assert rc == cli.EXIT_INPUT and _error_line(err).startswith("error: ") and "missing" in err
    assert "ghoststereo evaluate: error" not in err
    rc, _, err = _run(
        [
            "evaluate",
            "--dataset",
            "synthetic",
            "--device",
            "cuda",
            "--limit",
            "1",
            "--size",
            "32",
            "64",
            "--synthetic-max-disp",
            "16",
            "--no-progress",
        ],
        capsys,
    )
    import torch

    if not torch.cuda.is_available():
        assert rc == cli.EXIT_INPUT and _error_line(err).startswith("error: device:")
    rc, _, err = _run(["train", "--config", tmp_path / "nothing.json"], capsys)
    assert rc == cli.EXIT_INPUT and _error_line(err).startswith("error: ") and "nothing.json" in err
    assert "ghoststereo train: error" not in err


def test_ghoststereo_method_bf16_runs_the_network_under_autocast():
    import torch

    seen = []

    class Recorder(torch.nn.Module):
        def __init__(self):
            super().__init__()
            self.w = torch.nn.Parameter(torch.zeros(1))
            self.config = types.SimpleNamespace(max_disp=MAX_DISP)

        def infer(self, left, right):
            seen.append((torch.is_autocast_enabled("cpu"), torch.get_autocast_dtype("cpu")))
            return np.zeros(left.shape[:2], np.float64)  # what infer returns is cast to float32

    img = np.zeros((8, 12, 3), np.uint8)
    for bf16 in (False, True):
        method = predict.ghoststereo_method(Recorder(), bf16=bf16)
        out = method.fn(img, img)
        assert out.dtype == np.float32 and out.shape == (8, 12)  # float32 out whatever ran inside
        assert seen[-1][0] is bf16 and (not bf16 or seen[-1][1] == torch.bfloat16)
        assert ("bf16" in method.name) is bf16


def test_predict_bf16_is_close_to_float32(tmp_path, capsys, monkeypatch):
    from ghoststereo.models import pretrained

    # seeded random weights whether or not this installation ships some: the same network each run
    monkeypatch.setattr(pretrained, "SHIPPED_WEIGHTS", tmp_path / "no_shipped.safetensors")
    lp, rp = _pair(tmp_path, h=64, w=96)
    outs = {}
    for name, extra in (("fp32", []), ("bf16", ["--bf16"])):
        rc, _, err = _run(
            ["predict", lp, rp, "-o", tmp_path / name, "--max-disp", MAX_DISP, "--format", "npy"] + extra, capsys
        )
        assert rc == 0, err
        outs[name] = np.load(tmp_path / name / "scene_left.npy")
    assert outs["bf16"].dtype == np.float32 and np.isfinite(outs["bf16"]).all()
    diff = np.abs(outs["bf16"] - outs["fp32"])
    # bfloat16 keeps 8 mantissa bits: a different result (measured: median ~0.02 px, <2 % of pixels
    # over 1 px on random weights), but not another map
    assert diff.max() > 0 and np.median(diff) < 0.1 and (diff > 1).mean() < 0.05, (diff.max(), np.median(diff))
    rc, _, err = _run(["predict", lp, rp, "-o", tmp_path / "s", "--method", "sgbm", "--bf16"], capsys)
    assert rc != 0 and "bf16" in _error_line(err)
    rc, _, err = _run(["bench", "--no-model", "--bf16", "--quick"], capsys)
    assert rc != 0 and "bf16" in _error_line(err)

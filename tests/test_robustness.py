"""Issue 23's cases: tiny files that would cost gigabytes, checkpoints that would build what they like,
errors that name the file. Each test here failed before the fix (see docs/ROBUSTNESS.md)."""

from __future__ import annotations

import json
import os
import struct
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import torch
from PIL import Image

from ghoststereo import cli, geometry, predict
from ghoststereo.data import io
from ghoststereo.models import GhostStereo, GhostStereoConfig, load_model, loading, save_model
from ghoststereo.models.pretrained import load_pretrained

from helpers import peak_memory_mib, reset_peak_memory


def _peak_mib() -> float:
    return peak_memory_mib()


def tiff_bytes(width, height, rows_per_strip=None, strip_bytes=48, bits=32, sample_format=3, spp=1):
    """An uncompressed little-endian TIFF with one strip of ``strip_bytes`` zero bytes."""
    rows = height if rows_per_strip is None else rows_per_strip
    entries = [
        (256, 4, width),
        (257, 4, height),
        (258, 3, bits),
        (259, 3, 1),
        (262, 3, 1),
        (273, 4, 0),
        (277, 3, spp),
        (278, 4, rows),
        (279, 4, strip_bytes),
        (339, 3, sample_format),
    ]
    data_offset = 8 + 2 + 12 * len(entries) + 4
    out = b"II*\x00" + struct.pack("<I", 8) + struct.pack("<H", len(entries))
    for tag, typ, value in entries:
        value = data_offset if tag == 273 else value
        out += struct.pack("<HHIHH", tag, typ, 1, value, 0) if typ == 3 else struct.pack("<HHII", tag, typ, 1, value)
    return out + struct.pack("<I", 0) + bytes(strip_bytes)


def _run(argv, capsys):
    rc = cli.main([str(a) for a in argv])
    out, err = capsys.readouterr()
    return rc, out, err


def _error_lines(err):
    return [line for line in err.splitlines() if line.startswith("error:")]


@pytest.fixture
def pair(tmp_path):
    rng = np.random.default_rng(0)
    img = rng.integers(0, 255, (64, 96, 3), dtype=np.uint8)
    lp, rp = tmp_path / "l.png", tmp_path / "r.png"
    Image.fromarray(img).save(lp)
    Image.fromarray(np.roll(img, -3, axis=1)).save(rp)
    return lp, rp


# ---- images ---------------------------------------------------------------------------------------


@pytest.mark.parametrize("name", ["tall.tif", "tall.png"])
def test_tiny_tiff_declaring_33_mpx_is_refused_fast(tmp_path, name):
    p = tmp_path / name
    p.write_bytes(tiff_bytes(4, 8_388_611, rows_per_strip=3))
    assert p.stat().st_size == 182
    reset_peak_memory()
    before, t0 = _peak_mib(), time.perf_counter()
    with pytest.raises(io.FormatError, match=f"{name}.*declares 4x8388611 pixels but its data covers only 12"):
        io.read_image(p)
    assert time.perf_counter() - t0 < 2.0
    assert _peak_mib() - before < 50


def test_predict_refuses_the_tiny_tiff_before_any_work(tmp_path, capsys):
    p = tmp_path / "tall.tif"
    p.write_bytes(tiff_bytes(4, 8_388_611, rows_per_strip=3))
    rc, _, err = _run(["predict", p, p, "-o", tmp_path / "o", "--method", "sgbm"], capsys)
    assert rc == cli.EXIT_INPUT
    lines = _error_lines(err)
    assert len(lines) == 1 and "tall.tif" in lines[0] and "covers only 12" in lines[0]
    assert not (tmp_path / "o").exists()


def test_header_claiming_more_than_any_compression_is_refused(tmp_path):
    p = tmp_path / "big.tif"  # one full-height strip, but 48 bytes for 128 MiB of float pixels
    p.write_bytes(tiff_bytes(4, 8_388_608, strip_bytes=48))
    with pytest.raises(io.FormatError, match="big.tif.*4096:1"):
        io.read_image(p)


def test_pixel_limit_from_the_header(tmp_path):
    p = tmp_path / "wide.png"
    Image.new("L", (3000, 2000)).save(p)
    with pytest.raises(io.FormatError, match=r"wide.png.*3000x2000 = 6.0 Mpx, more than the limit of 1.0 Mpx"):
        io.read_image(p, max_pixels=1_000_000)
    assert io.read_image(p).shape == (2000, 3000, 3)
    assert io.image_size(p) == (3000, 2000)


def _png_header_only(width, height):
    """A PNG whose IHDR declares ``width`` x ``height`` and whose data is a few bytes."""
    import zlib

    def chunk(kind, data):
        return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data))

    ihdr = struct.pack(">IIBBBBB", width, height, 8, 0, 0, 0, 0)
    return b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", ihdr) + chunk(b"IDAT", zlib.compress(b"\0" * 64)) + chunk(b"IEND", b"")


@pytest.mark.parametrize("side", [10_000, 20_000])  # Pillow's warning, then its DecompressionBombError
def test_pillow_bomb_warning_and_error_become_our_error(tmp_path, side):
    p = tmp_path / "bomb.png"
    p.write_bytes(_png_header_only(side, side))
    import warnings

    with warnings.catch_warnings():
        warnings.simplefilter("error")  # no DecompressionBombWarning escapes either
        with pytest.raises(io.FormatError, match="bomb.png.*too many pixels"):
            io.read_image(p)


def test_truncated_image_error_names_the_file(tmp_path):
    p = tmp_path / "cut.png"
    Image.fromarray(np.random.default_rng(1).integers(0, 255, (64, 64, 3), dtype=np.uint8)).save(p)
    p.write_bytes(p.read_bytes()[:300])
    with pytest.raises(io.FormatError, match="cut.png.*truncated"):
        io.read_image(p)


@pytest.mark.parametrize(
    "payload",
    [
        b"P6\n2 2\n-5\n" + bytes(12),
        b"P6\nx y\n255\n",
        b"BM" + bytes(60),
        b"GIF89a" + bytes(20),
        b"\x89PNG\r\n\x1a\n" + bytes(30),
    ],
)
def test_malformed_headers_end_in_our_error(tmp_path, payload):
    p = tmp_path / "bad.img"
    p.write_bytes(payload)
    with pytest.raises(io.FormatError) as info:
        io.read_image(p)
    assert "bad.img" in str(info.value) and "\n" not in str(info.value)


def test_a_folder_or_unreadable_path_is_our_error(tmp_path):
    with pytest.raises(io.MissingFileError, match="is not a file"):
        io.read_image(tmp_path)
    with pytest.raises(FileNotFoundError):
        io.read_pfm(tmp_path / "none.pfm")


# ---- .npy -----------------------------------------------------------------------------------------


def _npy_header(shape, descr="<f8"):
    header = repr({"descr": descr, "fortran_order": False, "shape": shape}).encode()
    header = header.ljust(117) + b"\n"
    return b"\x93NUMPY\x01\x00" + struct.pack("<H", len(header)) + header


def test_npy_declaring_37_gib_is_refused_before_allocation(tmp_path):
    p = tmp_path / "huge.npy"
    p.write_bytes(_npy_header((100_000, 50_000)))
    assert p.stat().st_size == 128
    reset_peak_memory()
    before = _peak_mib()
    with pytest.raises(io.FormatError, match=r"huge.npy.*\(100000, 50000\) float64 \(40000000000 bytes\) but 0"):
        io.read_disparity(p)
    assert _peak_mib() - before < 50


def test_npy_object_arrays_and_npz_are_refused_by_name(tmp_path):
    p = tmp_path / "obj.npy"
    np.save(p, np.array([{"a": 1}], dtype=object), allow_pickle=True)
    with pytest.raises(io.FormatError, match="obj.npy.*pickled objects are never loaded"):
        io.read_npy(p)
    a = np.arange(12, dtype=np.float32).reshape(3, 4)
    np.save(tmp_path / "f.npy", np.asfortranarray(a))
    np.testing.assert_array_equal(io.read_npy(tmp_path / "f.npy"), a)


# ---- calibration ----------------------------------------------------------------------------------

CALIB = (
    "cam0=[1000 0 300; 0 1000 200; 0 0 1]\ncam1=[1000 0 310; 0 1000 200; 0 0 1]\n"
    "doffs=10\nbaseline=100\nwidth=640\nheight=480\nndisp=64\n"
)


@pytest.mark.parametrize("encoding", ["utf-8-sig", "utf-16", "utf-16-le-bom", "utf-32"])
def test_calib_with_a_byte_order_mark_is_read(tmp_path, encoding):
    p = tmp_path / "calib.txt"
    if encoding == "utf-16-le-bom":
        p.write_bytes(b"\xff\xfe" + CALIB.encode("utf-16-le"))
    else:
        p.write_bytes(CALIB.encode(encoding))
    assert io.read_calib(p)["baseline"] == 100.0
    c = geometry.load_calibration(p)
    assert (c.fx, c.cx, c.doffs, c.baseline) == (1000.0, 300.0, 10.0, 100.0)


def test_calib_encodings_refused_by_name(tmp_path):
    p = tmp_path / "calib.txt"
    p.write_bytes(CALIB.encode("utf-16-le"))  # no byte-order mark
    with pytest.raises(io.FormatError, match="calib.txt.*NUL bytes: UTF-16/UTF-32 text without a byte-order mark"):
        io.read_calib(p)
    p.write_bytes(CALIB.replace("ndisp=64", "comment=\xe9t\xe9").encode("latin-1"))
    with pytest.raises(ValueError, match=r"calib.txt.*is not UTF-8 text \(byte b'\\xe9' at offset"):
        geometry.load_calibration(p)


def test_calibration_errors_name_the_file(tmp_path):
    p = tmp_path / "rig.txt"
    p.write_text(CALIB.replace("baseline=100\n", ""))
    with pytest.raises(ValueError, match="rig.txt.*baseline"):
        geometry.load_calibration(p)
    p.write_text(CALIB.replace("cam0=[1000", "cam0=[0"))
    with pytest.raises(ValueError, match="rig.txt.*fx: expected a positive focal length"):
        geometry.load_calibration(p)
    p.write_text(CALIB.replace("cam1=[1000 0 310; 0 1000 200; 0 0 1]", "cam1=[1 2; 3 4]"))
    with pytest.raises(ValueError, match="rig.txt.*cam1"):
        geometry.load_calibration(p)


# ---- checkpoints ----------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def small_model():
    torch.manual_seed(0)
    return GhostStereo(GhostStereoConfig(max_disp=64)).eval()


def _safetensors_parts(path):
    raw = Path(path).read_bytes()
    n = struct.unpack("<Q", raw[:8])[0]
    return json.loads(raw[8 : 8 + n]), raw[8 + n :]


def _safetensors_write(path, header, body):
    text = json.dumps(header).encode()
    Path(path).write_bytes(struct.pack("<Q", len(text)) + text + body)


@pytest.mark.parametrize(
    "field, value",
    [
        ("cva_channels", [4096] * 3),
        ("max_disp", 2**20),
        ("groups", 10**6),
        ("ghost3d_dw_size", 1001),
        ("cva_down_expansion", 1e6),
        ("k", 10**5),
    ],
)
def test_config_sizes_are_checked_before_anything_is_built(tmp_path, small_model, field, value):
    p = tmp_path / "m.safetensors"
    save_model(small_model, p)
    header, body = _safetensors_parts(p)
    cfg = json.loads(header["__metadata__"][loading.CONFIG_METADATA_KEY])
    cfg[field] = value
    header["__metadata__"][loading.CONFIG_METADATA_KEY] = json.dumps(cfg)
    _safetensors_write(p, header, body)
    reset_peak_memory()
    before, t0 = _peak_mib(), time.perf_counter()
    with pytest.raises(loading.CheckpointError, match=rf"m.safetensors.*config {field}=.* is outside"):
        load_model(p)
    assert time.perf_counter() - t0 < 5.0 and _peak_mib() - before < 200


def test_tensor_redeclared_from_f16_to_i16_is_refused(tmp_path, small_model):
    from ghoststereo.models.pretrained import save_pretrained

    p = save_pretrained(small_model, tmp_path / "w.safetensors")
    header, body = _safetensors_parts(p)
    key = next(k for k, v in header.items() if k != "__metadata__" and v["dtype"] == "F16")
    header[key]["dtype"] = "I16"  # the same bytes, read as integers
    _safetensors_write(p, header, body)
    for loader in (load_model, load_pretrained):
        with pytest.raises(loading.CheckpointError, match=rf"w.safetensors.*tensor '{key}' has dtype torch.int16"):
            loader(p)


@pytest.mark.parametrize("kind", ["int32", "nan", "inf", "negative_var"])
def test_weights_must_be_float_and_finite(tmp_path, small_model, kind):
    state = {k: v.clone() for k, v in small_model.state_dict().items()}
    key = next(k for k, v in state.items() if v.dim() == 4)
    if kind == "int32":
        state[key] = state[key].to(torch.int32)
    elif kind == "nan":
        state = {k: torch.full_like(v, float("nan")) if v.is_floating_point() else v for k, v in state.items()}
    elif kind == "inf":
        state[key][0, 0, 0, 0] = float("inf")
    else:
        key = next(k for k in state if k.endswith("running_var"))
        state[key][0] = -1.0
    p = tmp_path / "w.pt"
    torch.save({"model": state, "config": small_model.config.to_dict()}, p)
    with pytest.raises(
        loading.CheckpointError,
        match=r"w.pt.*tensor '.*' (has dtype torch.int32|has \d+ non-finite|"
        r"\(a batch-norm variance\) has negative)",
    ):
        load_model(p)


def test_predict_with_nan_weights_exits_1_and_writes_nothing(tmp_path, capsys, pair, small_model):
    state = {
        k: torch.full_like(v, float("nan")) if v.is_floating_point() else v for k, v in small_model.state_dict().items()
    }
    p = tmp_path / "nan.pt"
    torch.save({"model": state, "config": small_model.config.to_dict()}, p)
    rc, _, err = _run(["predict", *pair, "-o", tmp_path / "o", "--checkpoint", p], capsys)
    assert rc == cli.EXIT_INPUT and len(_error_lines(err)) == 1 and "non-finite" in err
    assert not (tmp_path / "o").exists()


def test_missing_file_is_one_error_type_for_every_loader(tmp_path):
    missing = tmp_path / "none.safetensors"
    errors = []
    for loader in (load_model, load_pretrained, loading.load, loading.read_training_checkpoint):
        with pytest.raises(loading.MissingCheckpointError) as info:
            loader(missing)
        errors.append(str(info.value))
    assert len(set(errors)) == 1 and "none.safetensors" in errors[0]
    assert isinstance(info.value, FileNotFoundError) and isinstance(info.value, ValueError)


def test_named_weights_registry(tmp_path, monkeypatch, small_model):
    from ghoststereo.models import pretrained

    path = pretrained.save_pretrained(small_model, tmp_path / "named.safetensors")
    monkeypatch.setattr(pretrained, "SHIPPED_WEIGHTS", path)
    assert "ghoststereo_synthetic" in pretrained.list_weights()
    m = load_pretrained("ghoststereo_synthetic")
    assert m.config.max_disp == 64
    with pytest.raises(ValueError, match="unknown weights 'nope'"):
        pretrained.weights_path("nope")


# ---- train --resume -------------------------------------------------------------------------------

TRAIN = dict(
    dataset="synthetic",
    synthetic_length=1,
    synthetic_size=[64, 96],
    crop=[64, 96],
    batch_size=1,
    max_disp=32,
    val_length=1,
    seed=0,
    progress=False,
    threads=1,
    val_at_start=False,
    max_steps=1,
)


@pytest.fixture(scope="module")
def resume_files(tmp_path_factory):
    from ghoststereo.train import TrainConfig, build_model, make_optimizer, rng_state

    root = tmp_path_factory.mktemp("resume")
    cfg = TrainConfig.from_dict(TRAIN)
    model, model_cfg = build_model(cfg)
    opt = make_optimizer(model.parameters(), cfg)
    sched = torch.optim.lr_scheduler.MultiStepLR(opt, milestones=[10], gamma=0.5)
    good = {
        "format": "ghoststereo-train-1",
        "model": model.state_dict(),
        "config": model_cfg.to_dict(),
        "optimizer": opt.state_dict(),
        "scheduler": sched.state_dict(),
        "step": 0,
        "epoch": 0,
        "rng": rng_state(),
    }

    class Evil:
        def __reduce__(self):
            return (os.system, ("echo PWNED",))

    files = {}

    def save(name, obj):
        files[name] = root / f"{name}.pt"
        torch.save(obj, files[name])

    save("good", good)
    save("malicious", {**good, "model": Evil()})
    raw = files["good"].read_bytes()
    files["truncated"] = root / "truncated.pt"
    files["truncated"].write_bytes(raw[: len(raw) // 2])
    save("missing_keys", {k: v for k, v in good.items() if k not in ("optimizer", "rng")})
    save("bad_rng", {**good, "rng": {**good["rng"], "torch": torch.zeros(3, dtype=torch.uint8)}})
    state = dict(good["model"])
    key = next(k for k, v in state.items() if v.dim() == 4)
    state[key] = torch.zeros(1, *state[key].shape[1:])
    save("mis_shaped", {**good, "model": state})
    files["empty"] = root / "empty.pt"
    files["empty"].write_bytes(b"")
    (root / "cfg.json").write_text(json.dumps(TRAIN))
    return root, files


RESUME_CASES = {
    "malicious": "its pickle needs code to run, refused",
    "truncated": "PytorchStreamReader failed",
    "missing_keys": "it cannot be resumed: missing ['optimizer', 'rng']",
    "bad_rng": "its 'rng' entry cannot be restored",
    "mis_shaped": "1 tensors of another shape",
    "empty": "the file is empty",
}


@pytest.mark.parametrize("kind", sorted(RESUME_CASES))
def test_resume_gives_one_error_line_per_failure_kind(resume_files, kind):
    from ghoststereo.train import TrainConfig, build_model, load_checkpoint, make_optimizer

    _, files = resume_files
    cfg = TrainConfig.from_dict(TRAIN)
    model, _ = build_model(cfg)
    with pytest.raises(loading.CheckpointError) as info:
        load_checkpoint(str(files[kind]), model, make_optimizer(model.parameters(), cfg))
    msg = str(info.value)
    assert RESUME_CASES[kind] in msg and f"{kind}.pt" in msg
    assert "\n" not in msg and "weights_only" not in msg and "will likely succeed" not in msg
    load_checkpoint(str(files["good"]), model, make_optimizer(model.parameters(), cfg))


@pytest.mark.parametrize("kind", ["malicious", "empty"])
def test_train_resume_on_the_command_line(resume_files, capsys, tmp_path, kind):
    root, files = resume_files
    rc, _, err = _run(["train", "--config", root / "cfg.json", "--resume", files[kind]], capsys)
    assert rc == cli.EXIT_INPUT
    assert _error_lines(err) == [line for line in err.splitlines() if line.strip()][-1:]
    assert RESUME_CASES[kind] in err and "internal error" not in err and "weights_only" not in err
    assert "PWNED" not in err


def test_python_m_train_behaves_like_the_cli(resume_files):
    root, files = resume_files
    env = {**os.environ, "PYTHONPATH": str(Path(__file__).resolve().parent.parent)}
    res = subprocess.run(
        [
            sys.executable,
            "-m",
            "ghoststereo.train",
            "--config",
            str(root / "cfg.json"),
            "--resume",
            str(files["truncated"]),
        ],
        capture_output=True,
        text=True,
        env=env,
        timeout=300,
    )
    assert res.returncode == 1, res.stderr
    assert "Traceback" not in res.stderr
    assert res.stderr.strip().splitlines()[-1].startswith("error: checkpoint: cannot load")
    res = subprocess.run(
        [sys.executable, "-m", "ghoststereo.train", "--no-such-flag"],
        capture_output=True,
        text=True,
        env=env,
        timeout=300,
    )
    assert res.returncode == 2 and res.stderr.startswith("error:") and "Traceback" not in res.stderr


# ---- predict --------------------------------------------------------------------------------------


def test_nan_prediction_is_written_as_unknown(tmp_path, pair):
    def fn(left, right):
        d = np.full(left.shape[:2], 5.0, np.float32)
        d[0, :3] = (np.nan, -np.inf, np.inf)
        return d

    method = predict.Method("nan-maker", fn, 64.0)
    written = predict.run(
        [pair], tmp_path / "o", method, ("pfm", "png16", "npy", "color"), progress=False, log=lambda m: None
    )[0]
    for key in ("pfm", "npy"):
        got = io.read_pfm(written[key]) if key == "pfm" else np.load(written[key])
        assert not np.isnan(got).any()
        assert np.isposinf(got[0, :3]).all() and (got[1:] == 5.0).all()
    disp, valid = io.read_kitti_disparity(written["png16"])
    assert not valid[0, :3].any() and valid[1:].all()


def test_scale_below_the_network_minimum_is_refused_before_work(tmp_path, capsys, pair):
    t0 = time.perf_counter()
    rc, _, err = _run(["predict", *pair, "-o", tmp_path / "o", "--scale", "0.001"], capsys)
    assert rc == cli.EXIT_INPUT
    lines = _error_lines(err)
    assert len(lines) == 1 and "96x64 pair to 1x1" in lines[0] and "minimum input of 16" in lines[0]
    assert "--scale 0.25 or more" in lines[0]
    assert time.perf_counter() - t0 < 10 and not (tmp_path / "o").exists()


def test_orphan_temp_files_are_removed_by_the_next_run(tmp_path, pair):
    out = tmp_path / "o"
    out.mkdir()
    dead = subprocess.Popen([sys.executable, "-c", "pass"])
    dead.wait()
    orphan = out / f".l.pfm.{dead.pid}.0123abcd.tmp"
    orphan.write_bytes(b"half")
    alive = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(60)"])
    try:
        busy = out / f".l.npy.{alive.pid}.89abcdef.tmp"
        busy.write_bytes(b"in flight")
        other = out / ".notes.tmp"  # not one of ours
        other.write_bytes(b"x")
        notes = []
        method = predict.Method("const", lambda l, r: np.ones(l.shape[:2], np.float32), 64.0)
        predict.run([pair], out, method, ("pfm",), progress=False, log=notes.append)
        assert not orphan.exists() and busy.exists() and other.exists()
        assert any("removed 1 temporary file" in n for n in notes)
        assert any("belong to a running process" in n for n in notes)
    finally:
        alive.kill()
        alive.wait()


def test_memory_budget_refuses_with_size_and_estimate(tmp_path, capsys, pair):
    rc, _, err = _run(["predict", *pair, "-o", tmp_path / "o", "--max-memory", "64M", "--method", "sgbm"], capsys)
    assert rc == cli.EXIT_INPUT
    (line,) = _error_lines(err)
    assert "the 96x64 pair (0.0 Mpx) needs about" in line and "more than the limit of 64.0 MiB (--max-memory)" in line
    assert not (tmp_path / "o").exists()
    rc, _, err = _run(["predict", *pair, "-o", tmp_path / "o", "--max-memory", "lots"], capsys)
    assert rc == cli.EXIT_USAGE and "--max-memory" in err


def test_memory_estimate_of_a_100_mpx_pair_exceeds_this_machine():
    from ghoststereo import memory

    small, big = memory.estimate_pair(544, 960), memory.estimate_pair(10_000, 10_000)
    assert big.parts["network"] > 150 * small.parts["network"]
    assert memory.estimate_pair(10_000, 10_000, scale=0.25).parts["network"] < big.parts["network"] / 10
    with pytest.raises(
        memory.MemoryBudgetError,
        match=r"10000x10000 pair \(100.0 Mpx\) needs about .* GiB .*"
        r"--scale 0\.\d+ would fit",
    ):
        memory.check_budget(big, limit=16 << 30)
    assert memory.parse_size("8G") == 8 << 30 and memory.parse_size("1.5GiB") == 3 << 29
    assert memory.default_limit() > memory.current_rss()


def test_evaluate_refuses_an_image_over_the_memory_budget(capsys):
    rc, _, err = _run(
        [
            "evaluate",
            "--dataset",
            "synthetic",
            "--limit",
            "1",
            "--size",
            "64",
            "96",
            "--synthetic-max-disp",
            "32",
            "--max-memory",
            "64M",
            "--no-progress",
        ],
        capsys,
    )
    assert rc == cli.EXIT_INPUT
    (line,) = _error_lines(err)
    assert "memory: the 96x64 image '" in line and "more than the limit of 64.0 MiB (--max-memory)" in line


def test_demo_refuses_over_the_memory_budget(tmp_path, capsys):
    pytest.importorskip("skimage")
    rc, _, err = _run(["demo", "-o", tmp_path / "d", "--max-memory", "16M"], capsys)
    assert rc == cli.EXIT_INPUT
    (line,) = _error_lines(err)
    assert "Motorcycle pair" in line and "more than the limit of 16.0 MiB (--max-memory)" in line


def test_dataset_masks_are_read_with_the_header_checks(tmp_path):
    # a mask whose header declares more pixels than the limit is refused before decoding, naming the file
    from PIL import Image

    from ghoststereo.data import io
    from ghoststereo.data.datasets import _read_mask

    path = tmp_path / "mask0nocc.png"
    Image.fromarray(np.array([[0, 255, 128]], np.uint8)).save(path)
    np.testing.assert_array_equal(_read_mask(str(path), 255), [[False, True, False]])
    np.testing.assert_array_equal(_read_mask(str(path)), [[False, True, True]])
    with pytest.raises(io.FormatError, match="mask0nocc.png"):
        io.read_mask(path, max_pixels=2)
    path.write_bytes(path.read_bytes()[:30])  # truncated: our error, with the file's name
    with pytest.raises(io.FormatError, match="mask0nocc.png"):
        _read_mask(str(path))


def test_grouped_formats_cost_what_their_file_type_costs():
    # depth.pfm / conf.png16 are written like pfm / png16: an estimate that priced them at 0 let too much through
    from ghoststereo import memory

    for grouped, plain in (("depth.pfm", "pfm"), ("conf.png16", "png16"), ("conf.npy", "npy")):
        a = memory.estimate_pair(500, 700, [grouped]).parts["writers"]
        assert a == memory.estimate_pair(500, 700, [plain]).parts["writers"] > 0, grouped

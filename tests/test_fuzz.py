"""Structured fuzzing of the readers and the checkpoint loader (hypothesis; derandomized, so CI sees
the same inputs every run). Every input must end in our error type or a correct result, within the
time and memory bounds asserted here. Longer local runs: docs/ROBUSTNESS.md (atheris harness)."""

from __future__ import annotations

import io as _bytes_io
import json
import struct
import time
import zlib

import numpy as np
import pytest
import torch
from PIL import Image

hypothesis = pytest.importorskip("hypothesis")
from hypothesis import HealthCheck, given, settings  # noqa: E402
from hypothesis import strategies as st  # noqa: E402

from ghoststereo.data import io  # noqa: E402
from ghoststereo.models import loading  # noqa: E402

from helpers import peak_memory_mib, reset_peak_memory  # noqa: E402

SECONDS_PER_INPUT = 2.0  # on a contended 2-core CI machine; every input here decodes in milliseconds
PEAK_GROWTH_MIB = 256  # no input may take the process's high-water mark up by more than this

FUZZ = settings(
    max_examples=120,
    deadline=None,
    derandomize=True,
    database=None,
    suppress_health_check=[HealthCheck.too_slow, HealthCheck.function_scoped_fixture, HealthCheck.data_too_large],
)


def _peak_mib() -> float:
    return peak_memory_mib()


class Bounded:
    """Runs a reader: it must return or raise one of ``allowed``, in time; tracks the memory high-water."""

    def __call__(self, fn, *args, allowed=(io.FormatError,)):
        reset_peak_memory()
        self.start = _peak_mib()
        t0 = time.perf_counter()
        try:
            result = fn(*args)
        except allowed as exc:
            result = exc
            assert "\n" not in str(exc), str(exc)
        dt = time.perf_counter() - t0
        assert dt < SECONDS_PER_INPUT, f"{fn.__name__} took {dt:.2f} s"
        assert _peak_mib() - self.start < PEAK_GROWTH_MIB, f"{fn.__name__} grew the peak to {_peak_mib():.0f} MiB"
        return result


@pytest.fixture
def bounded():
    return Bounded()


def _write(tmp_path, name, data: bytes):
    p = tmp_path / name
    p.write_bytes(data)
    return p


def _mutate(data: bytes, draw) -> bytes:
    """Byte flips, truncation, insertion or a header field overwritten with a large number."""
    kind = draw(st.sampled_from(["flip", "truncate", "insert", "big_int", "none"]))
    data = bytearray(data)
    if kind == "flip" and data:
        for _ in range(draw(st.integers(1, 8))):
            i = draw(st.integers(0, len(data) - 1))
            data[i] ^= draw(st.integers(1, 255))
    elif kind == "truncate":
        data = data[: draw(st.integers(0, len(data)))]
    elif kind == "insert":
        i = draw(st.integers(0, len(data)))
        data[i:i] = draw(st.binary(min_size=1, max_size=16))
    elif kind == "big_int" and len(data) >= 8:
        i = draw(st.integers(0, min(len(data), 64) - 4))
        data[i : i + 4] = struct.pack(draw(st.sampled_from(["<I", ">I"])), draw(st.integers(2**16, 2**32 - 1)))
    return bytes(data)


# ---- PFM ------------------------------------------------------------------------------------------


@st.composite
def pfm_files(draw):
    magic = draw(st.sampled_from([b"Pf", b"PF", b"pf", b"P6", b""]))
    w = draw(st.one_of(st.integers(1, 6), st.integers(-3, 0), st.integers(2**20, 2**40)))
    h = draw(st.one_of(st.integers(1, 6), st.integers(-3, 0), st.integers(2**20, 2**40)))
    scale = draw(st.sampled_from([b"-1.0", b"1", b"0", b"nan", b"-inf", b"x", b"1e400"]))
    sep = draw(st.sampled_from([b"\n", b"\r\n", b" ", b"\n# comment\n"]))
    channels = 3 if magic == b"PF" else 1
    n = max(w, 0) * max(h, 0) * channels if max(w, h) < 2**20 else draw(st.integers(0, 8))
    extra = draw(st.integers(-4, 4))
    payload = draw(st.binary(min_size=max(0, 4 * n + extra), max_size=max(0, 4 * n + extra)))
    return magic + sep + str(w).encode() + b" " + str(h).encode() + sep + scale + b"\n" + payload, (w, h, channels)


@FUZZ
@given(case=pfm_files())
def test_fuzz_read_pfm(tmp_path, bounded, case):
    data, (w, h, channels) = case
    out = bounded(io.read_pfm, _write(tmp_path, "f.pfm", data))
    if isinstance(out, np.ndarray):
        assert out.dtype == np.float32 and out.shape[:2] == (h, w)
        assert out.shape == ((h, w) if channels == 1 else (h, w, 3))


@FUZZ
@given(data=st.binary(max_size=256))
def test_fuzz_read_pfm_raw_bytes(tmp_path, bounded, data):
    bounded(io.read_pfm, _write(tmp_path, "r.pfm", data))


# ---- images ---------------------------------------------------------------------------------------

_FORMATS = ["PNG", "BMP", "PPM", "TIFF", "GIF", "JPEG", "WEBP"]


def _encoded(fmt: str, mode: str, w: int, h: int, seed: int) -> bytes:
    rng = np.random.default_rng(seed)
    arr = rng.integers(0, 255, (h, w, 3), dtype=np.uint8)
    im = Image.fromarray(arr)
    if mode != "RGB":
        im = im.convert(mode)
    if fmt in ("JPEG", "PPM", "WEBP") and im.mode not in ("RGB", "L"):
        im = im.convert("RGB")
    buf = _bytes_io.BytesIO()
    im.save(buf, format=fmt)
    return buf.getvalue()


@st.composite
def image_files(draw):
    fmt = draw(st.sampled_from(_FORMATS))
    mode = draw(st.sampled_from(["RGB", "L", "P", "RGBA"]))
    w, h = draw(st.integers(1, 24)), draw(st.integers(1, 24))
    data = _encoded(fmt, mode, w, h, draw(st.integers(0, 3)))
    return _mutate(data, draw), data, fmt


@FUZZ
@given(case=image_files())
def test_fuzz_read_image(tmp_path, bounded, case):
    data, original, fmt = case
    p = _write(tmp_path, "i.img", data)
    out = bounded(io.read_image, p)
    if isinstance(out, np.ndarray):
        assert out.dtype == np.uint8 and out.ndim == 3 and out.shape[2] == 3
        with Image.open(p) as im:
            assert out.shape[:2] == (im.size[1], im.size[0])
        if data == original and fmt in ("PNG", "BMP", "TIFF"):  # lossless and untouched: the exact pixels
            ref = Image.open(_bytes_io.BytesIO(original))
            expected = np.asarray(ref.convert("RGBA" if ref.mode in ("P", "RGBA") else "RGB"))[..., :3]
            np.testing.assert_array_equal(out, expected)


def _tiff(width, height, rows, strip_bytes, bits, sample_format, spp, compression):
    entries = [
        (256, 4, width),
        (257, 4, height),
        (258, 3, bits),
        (259, 3, compression),
        (262, 3, 1 if spp == 1 else 2),
        (273, 4, 0),
        (277, 3, spp),
        (278, 4, rows),
        (279, 4, strip_bytes),
        (339, 3, sample_format),
    ]
    off = 8 + 2 + 12 * len(entries) + 4
    out = b"II*\x00" + struct.pack("<I", 8) + struct.pack("<H", len(entries))
    for tag, typ, value in entries:
        value = off if tag == 273 else value
        out += struct.pack("<HHIHH", tag, typ, 1, value, 0) if typ == 3 else struct.pack("<HHII", tag, typ, 1, value)
    return out + struct.pack("<I", 0) + bytes(min(strip_bytes, 4096))


@FUZZ
@given(
    w=st.one_of(st.integers(1, 8), st.integers(2**10, 2**24)),
    h=st.one_of(st.integers(1, 8), st.integers(2**10, 2**24)),
    rows=st.integers(1, 2**24),
    strip=st.integers(0, 4096),
    bits=st.sampled_from([1, 8, 16, 32]),
    fmt=st.sampled_from([1, 2, 3]),
    spp=st.sampled_from([1, 3]),
    compression=st.sampled_from([1, 5, 8, 32773]),
)
def test_fuzz_tiff_headers(tmp_path, bounded, w, h, rows, strip, bits, fmt, spp, compression):
    out = bounded(io.read_image, _write(tmp_path, "t.tif", _tiff(w, h, rows, strip, bits, fmt, spp, compression)))
    if isinstance(out, np.ndarray):
        assert out.shape == (h, w, 3) and w * h <= io.MAX_IMAGE_PIXELS


def _png(width, height, depth, colour, idat: bytes) -> bytes:
    def chunk(kind, data):
        return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data))

    ihdr = struct.pack(">IIBBBBB", width, height, depth, colour, 0, 0, 0)
    return b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", ihdr) + chunk(b"IDAT", idat) + chunk(b"IEND", b"")


@FUZZ
@given(
    w=st.one_of(st.integers(1, 16), st.integers(2**12, 2**31 - 1)),
    h=st.one_of(st.integers(1, 16), st.integers(2**12, 2**31 - 1)),
    depth=st.sampled_from([1, 8, 16]),
    colour=st.sampled_from([0, 2, 4, 6]),
    fill=st.integers(0, 4096),
)
def test_fuzz_png_headers_and_kitti(tmp_path, bounded, w, h, depth, colour, fill):
    data = _png(w, h, depth, colour, zlib.compress(bytes(fill)))
    p = _write(tmp_path, "d.png", data)
    img = bounded(io.read_image, p)
    disp = bounded(io.read_kitti_disparity, p)
    if isinstance(img, np.ndarray):
        assert img.shape == (h, w, 3)
    if not isinstance(disp, Exception):
        d, valid = disp
        assert depth == 16 and colour == 0 and d.shape == (h, w) and d.dtype == np.float32
        np.testing.assert_array_equal(valid, d > 0)


@st.composite
def kitti_pngs(draw):
    h, w = draw(st.integers(1, 12)), draw(st.integers(1, 12))
    values = draw(st.lists(st.integers(0, 65535), min_size=h * w, max_size=h * w))
    arr = np.array(values, np.uint16).reshape(h, w)
    buf = _bytes_io.BytesIO()
    Image.fromarray(arr).save(buf, format="PNG")
    return _mutate(buf.getvalue(), draw), buf.getvalue(), arr


@FUZZ
@given(case=kitti_pngs())
def test_fuzz_read_kitti_disparity(tmp_path, bounded, case):
    data, original, arr = case
    out = bounded(io.read_kitti_disparity, _write(tmp_path, "k.png", data))
    if not isinstance(out, Exception) and data == original:
        d, valid = out
        np.testing.assert_array_equal(d, arr.astype(np.float32) / 256)
        np.testing.assert_array_equal(valid, arr > 0)


@FUZZ
@given(
    shape=st.lists(st.integers(0, 2**40), min_size=0, max_size=3),
    descr=st.sampled_from(["<f4", "<f8", "|O", "<i2", "<c8", "V8", "<U4"]),
    body=st.integers(0, 512),
    version=st.sampled_from([b"\x01\x00", b"\x02\x00", b"\x03\x00", b"\x09\x00"]),
)
def test_fuzz_read_npy_headers(tmp_path, bounded, shape, descr, body, version):
    header = repr({"descr": descr, "fortran_order": False, "shape": tuple(shape)}).encode().ljust(117) + b"\n"
    size = struct.pack("<H", len(header)) if version == b"\x01\x00" else struct.pack("<I", len(header))
    data = b"\x93NUMPY" + version + size + header + bytes(body)
    out = bounded(io.read_npy, _write(tmp_path, "a.npy", data))
    if isinstance(out, np.ndarray):
        assert out.shape == tuple(shape) and out.nbytes == body


# ---- calibration ----------------------------------------------------------------------------------

_NUM = st.one_of(
    st.floats(allow_nan=True, allow_infinity=True, width=32).map(repr),
    st.integers(-5, 5000).map(str),
    st.sampled_from(["", "x", "1e999", "--1", "[", "]", ";"]),
)


@st.composite
def middlebury_texts(draw):
    lines = []
    for key in draw(
        st.lists(st.sampled_from(["cam0", "cam1", "doffs", "baseline", "width", "ndisp", "vmin", "junk"]), max_size=8)
    ):
        if key in ("cam0", "cam1"):
            rows = draw(st.integers(1, 4))
            cols = draw(st.integers(1, 4))
            body = "; ".join(" ".join(draw(_NUM) for _ in range(cols)) for _ in range(rows))
            lines.append(f"{key}=[{body}]")
        else:
            lines.append(f"{key}={draw(_NUM)}")
    if draw(st.booleans()):
        lines.insert(0, "cam0=[1000 0 300; 0 1000 200; 0 0 1]")
    text = "\n".join(lines) + draw(st.sampled_from(["", "\n", "\r\n", "\x00"]))
    encoding = draw(st.sampled_from(["utf-8", "utf-8-sig", "utf-16", "utf-16-le", "latin-1", "utf-32"]))
    return text.encode(encoding, errors="replace")


@FUZZ
@given(data=middlebury_texts())
def test_fuzz_read_calib(tmp_path, bounded, data):
    from ghoststereo import geometry

    p = _write(tmp_path, "calib.txt", data)
    out = bounded(io.read_calib, p)
    if isinstance(out, dict):
        assert out["cam0"].shape == (3, 3)
    cal = bounded(geometry.load_calibration, p, allowed=(ValueError,))
    if isinstance(cal, ValueError):
        assert "calib" in str(cal)
    else:
        assert cal.fx > 0 and cal.baseline > 0


@st.composite
def kitti_texts(draw):
    lines = []
    for key in draw(st.lists(st.sampled_from(["P2", "P3", "P_rect_02", "P_rect_03", "calib_time", "R0"]), max_size=6)):
        n = draw(st.sampled_from([12, 12, 9, 3, 0]))
        lines.append(f"{key}: " + " ".join(draw(_NUM) for _ in range(n)))
    return "\n".join(lines).encode(draw(st.sampled_from(["utf-8", "utf-16", "utf-16-be"])))


@FUZZ
@given(data=kitti_texts())
def test_fuzz_read_kitti_calib(tmp_path, bounded, data):
    out = bounded(io.read_kitti_calib, _write(tmp_path, "calib_cam_to_cam.txt", data))
    if isinstance(out, dict):
        assert out["P_left"].shape == (3, 4) and out["f"] > 0


# ---- checkpoints ----------------------------------------------------------------------------------


_CONFIG_VALUES = st.one_of(
    st.integers(-2, 2**40),
    st.floats(allow_nan=True, allow_infinity=True),
    st.booleans(),
    st.none(),
    st.text(max_size=4),
    st.lists(st.integers(-1, 2**20), max_size=4),
)


@FUZZ
@given(
    changes=st.dictionaries(
        st.sampled_from(
            [
                "max_disp",
                "groups",
                "k",
                "cva_channels",
                "ghost3d_dw_size",
                "cva_down_expansion",
                "cva_up_expansion",
                "variant",
                "se3d",
                "extra",
            ]
        ),
        _CONFIG_VALUES,
        max_size=3,
    )
)
def test_fuzz_config_validation(bounded, changes):
    from ghoststereo.models import GhostStereoConfig

    cfg = {**GhostStereoConfig(max_disp=64).to_dict(), **changes}
    out = bounded(loading.validate_config, cfg, "fuzz.safetensors", allowed=(loading.CheckpointError,))
    if isinstance(out, GhostStereoConfig):
        for key, (low, high) in loading.CONFIG_LIMITS.items():
            values = out.cva_channels if key == "cva_channels" else [getattr(out, key)]
            assert all(low <= v <= high for v in values)
    else:
        assert "fuzz.safetensors" in str(out)


@pytest.fixture(scope="module")
def model_file(tmp_path_factory):
    from ghoststereo.models import GhostStereo, GhostStereoConfig, save_model

    torch.manual_seed(0)
    p = tmp_path_factory.mktemp("fuzzmodel") / "m.safetensors"
    save_model(GhostStereo(GhostStereoConfig(max_disp=32, cva_channels=(8, 8, 8))), p)
    raw = p.read_bytes()
    n = struct.unpack("<Q", raw[:8])[0]
    return json.loads(raw[8 : 8 + n]), raw[8 + n :]


@settings(
    max_examples=40,
    deadline=None,
    derandomize=True,
    database=None,
    suppress_health_check=[HealthCheck.too_slow, HealthCheck.function_scoped_fixture],
)
@given(data=st.data())
def test_fuzz_safetensors_headers(tmp_path, bounded, model_file, data):
    header, body = model_file
    header = json.loads(json.dumps(header))
    keys = sorted(k for k in header if k != "__metadata__")
    for _ in range(data.draw(st.integers(1, 3))):
        key = data.draw(st.sampled_from(keys))
        if key not in header:
            continue
        what = data.draw(st.sampled_from(["dtype", "shape", "offsets", "drop", "config"]))
        if what == "dtype":
            header[key]["dtype"] = data.draw(st.sampled_from(["F16", "I16", "I32", "F32", "BF16", "U8", "BOOL", "F64"]))
        elif what == "shape":
            header[key]["shape"] = data.draw(st.lists(st.integers(0, 2**31), max_size=5))
        elif what == "offsets":
            a = data.draw(st.integers(0, len(body) + 64))
            header[key]["data_offsets"] = [a, data.draw(st.integers(0, len(body) + 64))]
        elif what == "drop":
            header.pop(key, None)
        else:
            cfg = json.loads(header["__metadata__"][loading.CONFIG_METADATA_KEY])
            cfg[data.draw(st.sampled_from(sorted(cfg)))] = data.draw(_CONFIG_VALUES)
            header["__metadata__"][loading.CONFIG_METADATA_KEY] = json.dumps(cfg)
    text = json.dumps(header).encode()
    p = _write(tmp_path, "m.safetensors", struct.pack("<Q", len(text)) + text + body)
    out = bounded(loading.load, p, allowed=(loading.CheckpointError,))
    if not isinstance(out, Exception):
        assert all(bool(torch.isfinite(t).all()) for t in out.state_dict().values() if t.is_floating_point())


@settings(
    max_examples=40,
    deadline=None,
    derandomize=True,
    database=None,
    suppress_health_check=[HealthCheck.too_slow, HealthCheck.function_scoped_fixture],
)
@given(data=st.binary(max_size=512), kind=st.sampled_from(["pt", "safetensors"]))
def test_fuzz_checkpoint_raw_bytes(tmp_path, bounded, data, kind):
    bounded(loading.load, _write(tmp_path, f"c.{kind}", data), allowed=(loading.CheckpointError,))
    bounded(loading.read_training_checkpoint, _write(tmp_path, "t.pt", data), allowed=(loading.CheckpointError,))

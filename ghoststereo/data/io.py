"""File formats of the stereo benchmarks: PFM, KITTI 16-bit PNG disparity, images, calibration files.

Everything here is numpy + Pillow only, so evaluation code can read ground truth without
torch-level imports. Disparity is always left-referenced, in pixels, float32.
"""

from __future__ import annotations

import codecs
import contextlib
import functools
import hashlib
import math
import os
import re
import warnings
from typing import Dict, Iterator, Optional, Tuple, Union

import numpy as np
from PIL import Image

PathLike = Union[str, os.PathLike]

__all__ = [
    "FormatError",
    "file_sha256",
    "ReadError",
    "MissingFileError",
    "MAX_IMAGE_PIXELS",
    "image_size",
    "read_npy",
    "read_pfm",
    "write_pfm",
    "read_kitti_disparity",
    "write_kitti_disparity",
    "read_image",
    "read_mask",
    "read_calib",
    "read_kitti_calib",
    "read_text",
    "middlebury_calib_keys",
    "kitti_calib_keys",
    "read_disparity",
]


class FormatError(ValueError):
    """A file that cannot be read as what it should be: ``path`` names it, ``problem`` says what was wrong."""

    def __init__(self, path: PathLike, problem: str, what: str = "path"):
        self.path = os.fspath(path)
        self.problem = problem
        super().__init__(f"{what}: {self.path!r} {problem}")


class ReadError(FormatError, OSError):
    """The file could not be read at all (permissions, a folder, an I/O error): both a ValueError and an OSError."""


class MissingFileError(ReadError, FileNotFoundError):
    """No file at ``path``: a FileNotFoundError, and a FormatError like every other reader failure."""


# Pillow's own DecompressionBombWarning threshold: one limit, whichever check meets the file first.
MAX_IMAGE_PIXELS = 89_478_485
# Decoded bytes per file byte that no real photo reaches (deflate tops out at 1032:1); a header
# claiming more describes pixels the file does not hold.
MAX_EXPANSION = 4096
_EXPANSION_SLACK = 64 << 20  # small files may decode to this much whatever their ratio
MAX_TEXT_BYTES = 1 << 20  # calibration files are a few hundred bytes


def _require_file(path: PathLike, what: str) -> str:
    path = os.fspath(path)
    if not os.path.isfile(path):
        problem = "is not a file" if os.path.exists(path) else "does not exist (expected a file)"
        raise MissingFileError(path, problem, what)
    return path


def _first_line(exc: BaseException) -> str:
    lines = [l.strip() for l in str(exc).splitlines() if l.strip()]
    return f"{type(exc).__name__}: {lines[0]}" if lines else type(exc).__name__


def file_sha256(path: PathLike) -> str:
    """sha256 of a file's bytes, read in 1 MiB chunks (weights, provenance, inputs)."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def _reader(fn):
    """Every failure of a reader becomes a FormatError naming the file (never a bare third-party exception)."""

    @functools.wraps(fn)
    def wrapper(path, *args, **kwargs):
        try:
            return fn(path, *args, **kwargs)
        except FormatError:
            raise
        except MemoryError:
            raise FormatError(path, "needs more memory than is available to decode") from None
        except OSError as exc:
            cls = ReadError if exc.errno is not None else FormatError  # errno: the OS failed, not the format
            raise cls(path, f"cannot be read ({_first_line(exc)})") from None
        except Exception as exc:
            raise FormatError(path, f"cannot be read ({_first_line(exc)})") from None

    return wrapper


# --------------------------------------------------------------------------- PFM


def _pfm_header(data: bytes, path: str) -> Tuple[list, int]:
    """The four header tokens (type, width, height, scale) and the offset just past the scale line.

    Tokens are whitespace separated; a '#' starts a comment that runs to the end of its line
    (some writers put one after the type line). Exactly one whitespace byte ends the scale token.
    """
    tokens = []
    i, n = 0, len(data)
    while len(tokens) < 4:
        while i < n and data[i : i + 1].isspace():
            i += 1
        if i >= n:
            raise FormatError(path, f"is not a PFM file (header ends after {len(tokens)} of 4 fields)")
        if data[i : i + 1] == b"#":
            while i < n and data[i : i + 1] not in (b"\n", b"\r"):
                i += 1
            continue
        j = i
        while j < n and not data[j : j + 1].isspace() and data[j : j + 1] != b"#":
            j += 1
        tokens.append(data[i:j])
        i = j
        if len(tokens) == 1 and tokens[0] not in (b"Pf", b"PF"):
            raise FormatError(path, f"is not a PFM file (magic {tokens[0][:8]!r}, expected b'Pf' or b'PF')")
    if i < n and data[i : i + 1].isspace():
        i += 1
    return tokens, i


@_reader
def read_pfm(path: PathLike) -> np.ndarray:
    """Read a PFM file as float32, top row first: (H, W) for ``Pf``, (H, W, 3) for ``PF``.

    Both byte orders are read (negative scale = little-endian). The magnitude of the scale is
    ignored (all benchmark files store 1). +inf values (unknown ground truth) are kept as they are.
    """
    path = _require_file(path, "path")
    with open(path, "rb") as fh:
        data = fh.read()  # the file's own size bounds this; the header's claim is checked against it below
    tokens, offset = _pfm_header(data, path)
    channels = 3 if tokens[0] == b"PF" else 1
    try:
        width, height, scale = int(tokens[1]), int(tokens[2]), float(tokens[3])
    except ValueError as exc:
        raise FormatError(path, f"has a malformed PFM header {tokens!r}") from exc
    if width <= 0 or height <= 0:
        raise FormatError(path, f"has PFM size {width}x{height}, expected positive width and height")
    if scale == 0 or not np.isfinite(scale):
        raise FormatError(path, f"has PFM scale {scale}, expected a non-zero number (its sign is the byte order)")
    expected = width * height * channels * 4
    payload = data[offset:]
    # A '\r\n' line end leaves its '\n' before the samples. Strip only that byte: a first sample
    # byte can itself look like whitespace, and dropping it would shift every value.
    if len(payload) > expected and data[offset - 1 : offset] == b"\r" and payload[:1] == b"\n":
        payload = payload[1:]
    if len(payload) < expected:
        raise FormatError(
            path, f"is truncated: {len(payload)} data bytes, expected {expected} for {width}x{height}x{channels}"
        )
    if payload[expected:].strip():  # trailing whitespace is harmless; more data means the header lies
        raise FormatError(
            path,
            f"has {len(payload) - expected} bytes after the {width}x{height}x{channels} "
            "samples: the header's size or type does not match the data",
        )
    dtype = np.dtype("<f4") if scale < 0 else np.dtype(">f4")
    arr = np.frombuffer(payload[:expected], dtype=dtype).reshape(height, width, channels)
    arr = np.flipud(arr).astype(np.float32)  # rows are stored bottom to top; astype copies to native order
    return arr[:, :, 0] if channels == 1 else arr


def write_pfm(path: PathLike, array, comment: str = "") -> None:
    """Write (H, W) / (H, W, 1) as ``Pf`` or (H, W, 3) as ``PF``: little-endian (scale -1), rows bottom to top.

    ``comment`` (one line of ASCII) goes on a ``#`` line after the type line, where ``read_pfm``
    and other comment-aware readers skip it; the PFM format itself defines no comments."""
    if any(c in comment for c in "\r\n") or not comment.isascii():
        raise ValueError(f"comment: expected one line of ASCII, got {comment!r}")
    arr = np.asarray(array.detach().cpu().numpy() if hasattr(array, "detach") else array)
    if arr.ndim == 3 and arr.shape[2] == 1:
        arr = arr[:, :, 0]
    if arr.ndim == 2:
        magic = b"Pf"
    elif arr.ndim == 3 and arr.shape[2] == 3:
        magic = b"PF"
    else:
        raise ValueError(f"array: expected shape (H, W), (H, W, 1) or (H, W, 3), got {arr.shape}")
    if arr.shape[0] == 0 or arr.shape[1] == 0:
        raise ValueError(f"array: expected a non-empty image, got shape {arr.shape}")
    if not (np.issubdtype(arr.dtype, np.floating) or np.issubdtype(arr.dtype, np.integer) or arr.dtype == bool):
        raise ValueError(f"array: expected numeric data, got dtype {arr.dtype}")
    h, w = arr.shape[:2]
    body = np.ascontiguousarray(np.flipud(arr).astype("<f4"))
    with open(os.fspath(path), "wb") as fh:
        fh.write(
            magic
            + b"\n"
            + (f"# {comment}\n".encode("ascii") if comment else b"")
            + f"{w} {h}\n".encode("ascii")
            + b"-1.0\n"
        )
        fh.write(body.tobytes())


# --------------------------------------------------------------------------- KITTI disparity PNG


@_reader
def read_kitti_disparity(path: PathLike, max_pixels: Optional[int] = None) -> Tuple[np.ndarray, np.ndarray]:
    """Read a KITTI 16-bit disparity PNG: ``disp = value / 256`` (float32 px), ``valid = value > 0``.

    An 8-bit file is refused: reading one as disparity is a classic silent protocol error. The
    header is checked (``max_pixels``, default ``MAX_IMAGE_PIXELS``) before anything is decoded.
    """
    path = _require_file(path, "path")
    with _open_image(path, max_pixels) as im:
        mode = im.mode
        if mode not in ("I;16", "I;16B", "I;16L", "I"):
            raise FormatError(path, f"is a {mode} image, expected a single-channel 16-bit PNG (KITTI disparity)")
        raw = _decode(im, path)
    if raw.ndim != 2:
        raise FormatError(path, f"is a {mode} image, expected a single-channel 16-bit PNG (KITTI disparity)")
    raw = raw.astype(np.int64)
    if raw.size and (raw.min() < 0 or raw.max() > 65535):
        raise FormatError(path, "has values outside the uint16 range")
    valid = raw > 0
    disp = (raw.astype(np.float32) / 256.0).astype(np.float32)
    return disp, valid


def write_kitti_disparity(path: PathLike, disp) -> None:
    """Write a KITTI 16-bit PNG: ``uint16(round(d * 256))``; non-finite or <= 0 becomes 0 (invalid), clipped to 65535."""
    d = np.asarray(disp.detach().cpu().numpy() if hasattr(disp, "detach") else disp)
    if d.ndim == 3 and d.shape[0] == 1:
        d = d[0]
    if d.ndim != 2:
        raise ValueError(f"disp: expected shape (H, W), got {d.shape}")
    d = d.astype(np.float64)
    bad = ~np.isfinite(d) | (d <= 0)
    d = np.where(bad, 0.0, d)
    value = np.clip(np.round(d * 256.0), 0, 65535).astype(np.uint16)
    # A tiny positive disparity would round to 0 and silently become "invalid"; keep it valid.
    value[(~bad) & (value == 0)] = 1
    Image.fromarray(value).save(os.fspath(path), format="PNG")


def _npy_header(fh, path: str):
    magic = fh.read(6)
    fh.seek(0)
    if magic[:4] == b"PK\x03\x04":
        raise FormatError(path, "holds a .npz archive, expected a single .npy array")
    try:
        version = np.lib.format.read_magic(fh)
        if version == (1, 0):
            return np.lib.format.read_array_header_1_0(fh)
        if version == (2, 0):
            return np.lib.format.read_array_header_2_0(fh)
    except (ValueError, EOFError, SyntaxError, TypeError) as exc:  # empty, truncated or a mangled header
        raise FormatError(path, f"is not a readable .npy array ({_first_line(exc)})") from None
    raise FormatError(
        path, f"is not a readable .npy array (format version {version[0]}.{version[1]}, expected 1.0 or 2.0)"
    )


@_reader
def read_npy(path: PathLike, max_bytes: Optional[int] = None) -> np.ndarray:
    """A numeric ``.npy`` array, never pickled objects; the header's size is checked against the file's
    (and ``max_bytes``) before anything is allocated."""
    path = _require_file(path, "path")
    with open(path, "rb") as fh:
        shape, fortran, dtype = _npy_header(fh, path)
        if dtype.hasobject or dtype.fields is not None or dtype.kind not in "biuf":
            raise FormatError(
                path,
                f"is not a readable .npy array: dtype {dtype} (expected numbers; pickled objects are never loaded)",
            )
        if any(not isinstance(n, int) or n < 0 for n in shape):
            raise FormatError(path, f"is not a readable .npy array: shape {shape!r}")
        count = math.prod(shape)
        need = count * dtype.itemsize
        have = os.fstat(fh.fileno()).st_size - fh.tell()
        if need != have:
            raise FormatError(
                path,
                f"is not a readable .npy array: its header declares shape {shape} {dtype} "
                f"({need} bytes) but {have} data bytes follow",
            )
        if max_bytes is not None and need > max_bytes:
            raise FormatError(path, f"holds {need} bytes ({shape} {dtype}), more than the limit of {max_bytes}")
        arr = np.fromfile(fh, dtype=dtype, count=count)
    return arr.reshape(shape[::-1]).transpose() if fortran else arr.reshape(shape)


@_reader
def read_disparity(path: PathLike) -> Tuple[np.ndarray, np.ndarray]:
    """Read ground truth by extension: ``.pfm`` (inf / non-finite = unknown), 16-bit ``.png`` (KITTI rule), ``.npy``.

    Returns ``(disp, valid)``: disp float32 (H, W) with unknown pixels set to +inf for PFM/NPY and 0 for PNG,
    valid = finite and > 0.
    """
    path = os.fspath(path)
    ext = os.path.splitext(path)[1].lower()
    if ext == ".pfm":
        disp = read_pfm(path)
    elif ext == ".png":
        return read_kitti_disparity(path)
    elif ext == ".npy":
        disp = read_npy(path)
    else:
        raise FormatError(path, f"has extension {ext!r}, expected .pfm, .png (16-bit) or .npy")
    if disp.ndim != 2:
        raise FormatError(path, f"holds shape {disp.shape}, expected a single-channel (H, W) disparity")
    disp = disp.astype(np.float32)
    valid = np.isfinite(disp) & (disp > 0)
    return disp, valid


# --------------------------------------------------------------------------- images


_MODE_BYTES = {"1": 0.125, "L": 1, "P": 1, "I;16": 2, "I;16B": 2, "I;16L": 2, "I;16N": 2, "I": 4, "F": 4}


def _check_header(im: Image.Image, path: str, max_pixels: Optional[int]) -> None:
    """Refuse, from the header alone, an image too large to decode or one whose data cannot fill it."""
    limit = MAX_IMAGE_PIXELS if max_pixels is None else int(max_pixels)
    w, h = im.size
    if w <= 0 or h <= 0:
        raise FormatError(path, f"declares a {w}x{h} image, expected positive width and height")
    if w * h > limit:
        raise FormatError(
            path,
            f"declares {w}x{h} = {w * h / 1e6:.1f} Mpx, more than the limit of "
            f"{limit / 1e6:.1f} Mpx (read_image's max_pixels)",
        )
    # A tile list that covers part of the canvas leaves the rest as zeros without an error; GIF
    # frames may legitimately be smaller than their canvas.
    extents = [t[1] for t in getattr(im, "tile", None) or []]
    if extents and im.format != "GIF" and all(e is not None and len(e) == 4 for e in extents):
        covered = sum(max(0, min(e[2], w) - max(e[0], 0)) * max(0, min(e[3], h) - max(e[1], 0)) for e in extents)
        if covered < w * h:
            raise FormatError(path, f"declares {w}x{h} pixels but its data covers only {covered} of them")
    decoded = w * h * _MODE_BYTES.get(im.mode, len(im.getbands()))
    size = os.path.getsize(path)
    if decoded > _EXPANSION_SLACK and decoded > MAX_EXPANSION * size:
        raise FormatError(
            path,
            f"declares {w}x{h} {im.mode} ({decoded / 2**20:.0f} MiB decoded) in a {size}-byte "
            f"file: more than {MAX_EXPANSION}:1, which no real image compresses to",
        )


@contextlib.contextmanager
def _open_image(path: str, max_pixels: Optional[int]) -> Iterator[Image.Image]:
    """``Image.open`` with the header checked and Pillow's decompression-bomb warning made our error."""
    with warnings.catch_warnings():
        warnings.simplefilter("error", Image.DecompressionBombWarning)
        try:
            im = Image.open(path)
        except (Image.DecompressionBombWarning, Image.DecompressionBombError) as exc:
            raise FormatError(path, f"declares too many pixels to decode ({_first_line(exc)})") from None
        except Image.UnidentifiedImageError:
            raise FormatError(path, "is not an image file Pillow can identify") from None
        with im:
            _check_header(im, path, max_pixels)
            yield im


def _load(im: Image.Image, path: str) -> Tuple[int, int]:
    """Decode ``im``; returns the header's (height, width) for checking the decoded array against."""
    w, h = im.size
    try:
        im.load()
    except OSError as exc:
        raise FormatError(path, f"is truncated or corrupt ({_first_line(exc)})") from None
    return h, w


def _checked(arr: np.ndarray, hw: Tuple[int, int], path: str) -> np.ndarray:
    if arr.shape[:2] != hw:
        raise FormatError(path, f"decoded to {arr.shape[1]}x{arr.shape[0]}, but its header declares {hw[1]}x{hw[0]}")
    return arr


def _decode(im: Image.Image, path: str) -> np.ndarray:
    return _checked(np.array(im), _load(im, path), path)


def image_size(path: PathLike, max_pixels: Optional[int] = None) -> Tuple[int, int]:
    """``(width, height)`` from the header, with ``read_image``'s checks and without decoding."""
    return _image_size(path, max_pixels)


@_reader
def _image_size(path, max_pixels):
    path = _require_file(path, "path")
    with _open_image(path, max_pixels) as im:
        return im.size


def _to_uint8_rgb(im: Image.Image, path: str) -> np.ndarray:
    mode = im.mode
    if mode in ("I;16", "I;16B", "I;16L", "I;16N", "I"):
        # 16-bit grey (PNG/TIFF/PGM); mode "I" is treated as 16-bit, its usual source.
        v = _decode(im, path).astype(np.float64)
        grey = np.clip(np.round(v / 257.0), 0, 255).astype(np.uint8)
        return np.repeat(grey[:, :, None], 3, axis=2)
    if mode == "F":
        v = np.nan_to_num(_decode(im, path).astype(np.float64), nan=0.0)
        scale = 255.0 if v.max(initial=0.0) <= 1.0 else 1.0  # float images are [0, 1] by convention
        grey = np.clip(np.round(v * scale), 0, 255).astype(np.uint8)
        return np.repeat(grey[:, :, None], 3, axis=2)
    hw = _load(im, path)
    if mode in ("P", "PA"):
        im = im.convert("RGBA")
    elif mode not in ("RGB",):
        # "1", "L", "LA", "RGBA", "RGBX", "CMYK", "YCbCr", "LAB", "HSV", ...: Pillow's own conversion;
        # alpha is dropped, not composited (stereo views carry no meaningful transparency).
        im = im.convert("RGBA") if "A" in mode else im.convert("RGB")
    arr = _checked(np.array(im), hw, path)  # a writable copy: callers augment in place
    if arr.ndim != 3 or arr.shape[2] not in (3, 4) or arr.dtype != np.uint8:
        raise FormatError(path, f"decoded to shape {arr.shape} {arr.dtype}, expected an RGB image")
    return arr if arr.shape[2] == 3 else np.ascontiguousarray(arr[:, :, :3])


@_reader
def read_image(path: PathLike, max_pixels: Optional[int] = None) -> np.ndarray:
    """Read any common image as RGB uint8 (H, W, 3).

    Grey and 1-bit are replicated to three channels, palette images expanded, alpha dropped,
    16-bit grey scaled by 1/257 (16-bit RGB is reduced to its high byte by Pillow), float
    images in [0, 1] scaled by 255. EXIF orientation is deliberately ignored: rotating one view of
    a rectified pair would break it. Before decoding, the header must declare at most
    ``max_pixels`` (default ``MAX_IMAGE_PIXELS``, which cannot exceed Pillow's own
    ``PIL.Image.MAX_IMAGE_PIXELS``) and data that can fill it; every failure is a ``FormatError``.
    """
    path = _require_file(path, "path")
    with _open_image(path, max_pixels) as im:
        return _to_uint8_rgb(im, path)


# --------------------------------------------------------------------------- calibration


def read_mask(path: PathLike, positive="nonzero", max_pixels: Optional[int] = None) -> np.ndarray:
    """A mask image as an HxW bool array, ``== positive`` (e.g. 255 in Middlebury/ETH3D mask0nocc) or
    any non-zero value, with ``read_image``'s header checks before decoding."""
    return _read_mask(path, positive, max_pixels)


@_reader
def _read_mask(path, positive, max_pixels):
    path = _require_file(path, "mask")
    with _open_image(path, max_pixels) as im:
        hw = _load(im, path)
        # a 1-bit or palette mask goes through "L": 0/255, so "== 255" keeps working
        arr = _checked(np.array(im.convert("L") if im.mode not in ("L", "I;16", "I") else im), hw, path)
    if arr.ndim == 3:
        arr = arr[..., 0]
    return arr != 0 if positive == "nonzero" else arr == positive


def read_text(path: PathLike, what: str = "path") -> str:
    """A small text file (calibration, lists) as str: UTF-8 with or without a byte-order mark, or
    UTF-16/UTF-32 with one; anything else is refused by name, as is a file over ``MAX_TEXT_BYTES``."""
    path = _require_file(path, what)
    size = os.path.getsize(path)
    if size > MAX_TEXT_BYTES:
        raise FormatError(path, f"is {size} bytes, more than the {MAX_TEXT_BYTES} a calibration text file can be", what)
    try:
        with open(path, "rb") as fh:
            data = fh.read(MAX_TEXT_BYTES + 1)
    except OSError as exc:
        raise ReadError(path, f"cannot be read ({_first_line(exc)})", what) from None
    boms = (
        (codecs.BOM_UTF32_LE, "utf-32"),
        (codecs.BOM_UTF32_BE, "utf-32"),
        (codecs.BOM_UTF8, "utf-8-sig"),
        (codecs.BOM_UTF16_LE, "utf-16"),
        (codecs.BOM_UTF16_BE, "utf-16"),
    )
    encoding = next((enc for bom, enc in boms if data.startswith(bom)), None)
    if encoding is None and b"\x00" in data:
        raise FormatError(
            path,
            "holds NUL bytes: UTF-16/UTF-32 text without a byte-order mark or a binary file, expected UTF-8 text",
            what,
        )
    try:
        text = data.decode(encoding or "utf-8")
    except UnicodeDecodeError as exc:
        raise FormatError(
            path,
            f"is not {(encoding or 'utf-8').upper()} text (byte {data[exc.start : exc.start + 1]!r} "
            f"at offset {exc.start}); save it as UTF-8",
            what,
        ) from None
    if "\x00" in text:
        raise FormatError(path, "holds NUL characters, expected a text file", what)
    return text


def _parse_number(text: str):
    try:
        value = float(text)
    except ValueError:
        return text
    if value.is_integer() and re.fullmatch(r"[+-]?\d+", text.strip()):
        return int(value)
    return value


def _parse_matrix(text: str, key: str, path: str) -> np.ndarray:
    body = text.strip().lstrip("[").rstrip("]")
    rows = [r.split() for r in body.split(";")]
    try:
        mat = np.array([[float(x) for x in r] for r in rows], dtype=np.float64)
    except ValueError:
        raise FormatError(path, f"has a malformed matrix for {key!r}: {text[:80]!r}") from None
    if mat.shape != (3, 3):
        raise FormatError(path, f"has {key!r} of shape {mat.shape}, expected a 3x3 matrix")
    return mat


@_reader
def read_calib(path: PathLike, text: Optional[str] = None) -> Dict[str, object]:
    """Parse a Middlebury 2014 / ETH3D two-view ``calib.txt``.

    Keys (units: pixels, and the file's baseline unit: millimetres for Middlebury and ETH3D):

    - ``cam0``, ``cam1``: 3x3 float64 intrinsics of the left / right view.
    - ``f`` (= ``fx``), ``fy``, ``cx``, ``cy``: from ``cam0``; ``cx1``: principal point x of ``cam1``.
    - ``doffs``: x-difference of the principal points (``cx1 - cx``), derived if the file lacks it.
    - ``baseline``, ``width``, ``height``, ``ndisp``, ``isint``, ``vmin``, ``vmax``, ``dyavg``, ``dymax``:
      as in the file (int where written as an integer), when present.
    - any other ``key=value`` line, as a number when it parses as one, else as the string.

    Depth in the baseline's unit: ``Z = baseline * f / (d + doffs)``. The text may be UTF-8 (with or
    without a byte-order mark) or UTF-16/32 with one (``read_text``); ``text``, when given, is the file's
    contents already read, and the file is not read again (``path`` then names it in errors).
    """
    path = os.fspath(path)
    out: Dict[str, object] = {}
    for lineno, line in enumerate((read_text(path) if text is None else text).splitlines(), 1):
        line = line.split("#", 1)[0].strip()
        if not line:
            continue
        if "=" not in line:
            raise FormatError(path, f"line {lineno}: expected 'key=value', got {line[:80]!r}")
        key, value = (s.strip() for s in line.split("=", 1))
        if value.startswith("["):
            out[key] = _parse_matrix(value, key, path)
        else:
            out[key] = _parse_number(value)
    if "cam0" not in out:
        raise FormatError(path, "has no 'cam0=[...]' line, expected a Middlebury/ETH3D calib.txt")
    try:
        out.update(middlebury_calib_keys(out))
    except ValueError as exc:
        raise FormatError(path, f"has a bad entry: {exc}") from None
    for key in ("baseline", "dyavg", "dymax"):
        if key in out and isinstance(out[key], (int, float)):
            out[key] = float(out[key])
    return out


def _intrinsics(m: np.ndarray) -> Dict[str, float]:
    """f (= fx), fy, cx, cy in px from a camera or projection matrix's upper-left 3x3."""
    return {"f": float(m[0, 0]), "fx": float(m[0, 0]), "fy": float(m[1, 1]), "cx": float(m[0, 2]), "cy": float(m[1, 2])}


def middlebury_calib_keys(values: Dict[str, object]) -> Dict[str, float]:
    """The keys ``read_calib`` derives from ``cam0`` (3x3) and, if present, ``cam1`` and ``doffs``:
    ``f`` (= ``fx``), ``fy``, ``cx``, ``cy``, ``cx1`` and ``doffs`` (the file's, else ``cx1 - cx``)."""
    cam0 = np.asarray(values["cam0"], dtype=np.float64)
    if cam0.shape != (3, 3):
        raise ValueError(f"cam0: expected a 3x3 matrix, got shape {cam0.shape}")
    out = _intrinsics(cam0)
    if "cam1" in values:
        cam1 = np.asarray(values["cam1"], dtype=np.float64)
        if cam1.shape != (3, 3):
            raise ValueError(f"cam1: expected a 3x3 matrix, got shape {cam1.shape}")
        out["cx1"] = float(cam1[0, 2])
    if "doffs" in values:
        if isinstance(values["doffs"], bool) or not isinstance(values["doffs"], (int, float, np.number)):
            raise ValueError(f"doffs: expected a number of pixels, got {values['doffs']!r}")
        out["doffs"] = float(values["doffs"])
    elif "cx1" in out:
        out["doffs"] = out["cx1"] - out["cx"]
    return out


@_reader
def read_kitti_calib(path: PathLike, cams: Tuple[int, int] = (2, 3), text: Optional[str] = None) -> Dict[str, object]:
    """Parse a KITTI calibration file: ``calib_cam_to_cam.txt`` (``P_rect_02:``) or a per-frame file (``P2:``).

    ``cams`` picks the rectified left/right cameras (2, 3 = the colour pair used by the stereo benchmarks).
    Keys: every line as a float64 array (``P_rect_02`` as 3x4 when it has 12 values), plus
    ``P_left``/``P_right`` (3x4), ``f`` (px, fx of the left), ``fy``, ``cx``, ``cy`` (px),
    ``baseline`` (metres, from the projection matrices' x translations), ``doffs`` (px, cx_right - cx_left, 0
    for KITTI). Depth in metres: ``Z = f * baseline / d``. ``text``: as for :func:`read_calib`.
    """
    path = os.fspath(path)
    raw: Dict[str, np.ndarray] = {}
    for line in (read_text(path) if text is None else text).splitlines():
        if ":" not in line:
            continue
        key, value = line.split(":", 1)
        try:
            nums = np.array([float(x) for x in value.split()], dtype=np.float64)
        except ValueError:
            continue  # e.g. "calib_time: 09-Jan-2012 13:57:47"
        raw[key.strip()] = nums.reshape(3, 4) if nums.size == 12 and key.strip().startswith("P") else nums
    mats = []
    for cam in cams:
        for key in (f"P_rect_{cam:02d}", f"P{cam}"):
            if key in raw and raw[key].shape == (3, 4):
                mats.append(raw[key])
                break
        else:
            raise FormatError(path, f"has no 'P_rect_{cam:02d}:' or 'P{cam}:' line with 12 values")
    pl, pr = mats
    out: Dict[str, object] = dict(raw)
    out["P_left"], out["P_right"] = pl, pr
    if not float(pl[0, 0]) > 0:
        raise FormatError(path, f"has focal length {float(pl[0, 0])}, expected > 0")
    try:
        out.update(kitti_calib_keys(pl, pr))
    except ValueError as exc:
        raise FormatError(path, f"has a bad entry: {exc}") from None
    return out


def kitti_calib_keys(p_left, p_right) -> Dict[str, float]:
    """The keys ``read_kitti_calib`` derives from the rectified 3x4 projection matrices of the left and
    right camera: ``f`` (= ``fx``), ``fy``, ``cx``, ``cy`` (px), ``baseline`` (metres; positive when the
    right camera is to the right) and ``doffs`` (px, ``cx_right - cx_left``)."""
    pl = np.asarray(p_left, dtype=np.float64)
    pr = np.asarray(p_right, dtype=np.float64)
    for name, m in (("p_left", pl), ("p_right", pr)):
        if m.shape != (3, 4):
            raise ValueError(f"{name}: expected a 3x4 projection matrix, got shape {m.shape}")
        if not m[0, 0] > 0:
            raise ValueError(f"{name}: expected a positive focal length P[0,0], got {m[0, 0]}")
    out = _intrinsics(pl)
    # P = K [I | t] in the rectified frame: P[0,3] = fx * t_x, so the baseline is the difference of t_x.
    out["baseline"] = float(pl[0, 3] / pl[0, 0] - pr[0, 3] / pr[0, 0])
    out["doffs"] = float(pr[0, 2] - pl[0, 2])
    return out

"""Run a stereo method on image pairs and write the disparity in the formats other tools read.

Pairs come from two files, two folders (matched by file name), two glob patterns (matched by
what their wildcards matched) or a list file (``LEFT RIGHT`` per line, relative to the list's folder). For a
left image ``NAME.ext`` the outputs are ``OUT/NAME.pfm`` (``Pf``, little-endian, +inf = no
estimate), ``OUT/NAME.png`` (KITTI uint16, round(d * 256), 0 = no estimate), ``OUT/NAME.npy``
(float32 HxW), ``OUT/NAME_color.png`` (colour map over the map's own 1st-99th percentile range or
``--color-range``, see ``visualize``), with a calibration ``OUT/NAME_depth.pfm`` / ``.npy`` (depth
in the calibration's unit, +inf = no estimate) and ``OUT/NAME.ply``, and for the network
``OUT/NAME_conf.pfm`` / ``.npy`` / ``.png`` (confidence in [0, 1]; the PNG is 16-bit,
round(c * 65535)). Every file is written to a temporary name and renamed only when all of that
pair's outputs are complete.

``MethodSpec`` is the one description of a method (the network, or SGBM and its settings) that
``predict``, ``evaluate`` and ``demo`` fill from their flags (``add_method_arguments``,
``method_spec_from_args``) and build (``build_method``).
"""

from __future__ import annotations

import contextlib
import glob
import itertools
import math
import numbers
import os
import re
import sys
import time
import warnings
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Dict, Iterable, List, Optional, Sequence, Tuple

import numpy as np

from ghoststereo import geometry, visualize

__all__ = [
    "FORMATS",
    "IMAGE_EXTENSIONS",
    "UNTRAINED_SEED",
    "default_checkpoint_path",
    "parse_formats",
    "discover_pairs",
    "build_model",
    "predict_pair",
    "write_outputs",
    "output_paths",
    "run",
    "METHODS",
    "MethodSpec",
    "add_method_arguments",
    "method_spec_from_args",
    "build_method",
]

FORMATS = (
    "pfm",
    "png16",
    "npy",
    "color",
    "depth",
    "depth.pfm",
    "depth.npy",
    "conf",
    "conf.pfm",
    "conf.npy",
    "conf.png16",
)
DEFAULT_FORMATS = ("pfm", "png16", "npy", "color")
# a bare name stands for all its file types
_FORMAT_GROUPS = {"depth": ("depth.pfm", "depth.npy"), "conf": ("conf.pfm", "conf.npy", "conf.png16")}
_SUFFIX = {
    "pfm": ".pfm",
    "png16": ".png",
    "npy": ".npy",
    "color": "_color.png",
    "depth.pfm": "_depth.pfm",
    "depth.npy": "_depth.npy",
    "conf.pfm": "_conf.pfm",
    "conf.npy": "_conf.npy",
    "conf.png16": "_conf.png",
}
METHODS = ("ghoststereo", "sgbm")
BACKENDS = ("torch", "openvino")
IMAGE_EXTENSIONS = (".png", ".jpg", ".jpeg", ".ppm", ".pgm", ".bmp", ".tif", ".tiff", ".webp")
UNTRAINED_SEED = 0
DEFAULT_MAX_DISP = 192
MIN_INPUT_SIDE = 16  # below this the 1/4-resolution cost volume has under 4 pixels a side: padding, not image
_ORPHAN_TEMP = re.compile(r"^\.(.+)\.(\d+)\.[0-9a-f]{8}\.tmp$")  # visualize.temp_file_beside's names


def default_checkpoint_path() -> Optional[Path]:
    """The best weights shipped with the package, or ``None`` while there are none.

    predict, demo and evaluate fall back to this when no ``--checkpoint`` is given: the file that
    ``ghoststereo.load_pretrained()`` reads, when this installation ships it.
    """
    from ghoststereo.models.pretrained import shipped_checkpoint_path

    return shipped_checkpoint_path()


UNTRAINED_WARNING = (
    "warning: no checkpoint given and none ships with ghoststereo yet: the network runs with "
    f"UNTRAINED weights (random init, seed {UNTRAINED_SEED}); its disparity is reproducible but meaningless. "
    "Pass --checkpoint FILE (.safetensors or training .pt), or use --method sgbm."
)


def parse_formats(text: str) -> Tuple[str, ...]:
    names = tuple(s.strip() for s in text.split(",") if s.strip())
    if not names:
        raise ValueError(f"format: expected a comma-separated list from {','.join(FORMATS)}, got {text!r}")
    bad = [n for n in names if n not in FORMATS]
    if bad:
        raise ValueError(f"format: unknown format {bad[0]!r}, expected a comma-separated list from {','.join(FORMATS)}")
    return tuple(dict.fromkeys(f for n in names for f in _FORMAT_GROUPS.get(n, (n,))))


# ---- pair discovery ----------------------------------------------------------------------------


def _is_pattern(s: str) -> bool:
    return any(c in s for c in "*?[")


def _images_in(folder: Path) -> Dict[str, Path]:
    return {p.name: p for p in sorted(folder.iterdir()) if p.is_file() and p.suffix.lower() in IMAGE_EXTENSIONS}


def _wildcard_regex(pattern: str) -> Optional[re.Pattern[str]]:
    """``pattern`` as a regex with one group per wildcard (``*``, ``?``, ``[...]``), read as glob reads
    it; None for a pattern the translation cannot express (the caller then pairs in sorted order)."""
    # glob's results never hold a doubled separator, whatever the pattern had (a leading // stays)
    pattern = re.sub("(?<=.)/{2,}", "/", pattern)
    out, i, n = [], 0, len(pattern)
    while i < n:
        c = pattern[i]
        i += 1
        if c == "*":
            while i < n and pattern[i] == "*":
                i += 1  # without recursive=True glob reads ** as *
            out.append("([^/]*)")
        elif c == "?":
            out.append("([^/])")
        elif c == "[":
            j = i  # fnmatch's scan: a leading ! negates, then a leading ] is a member
            if j < n and pattern[j] == "!":
                j += 1
            if j < n and pattern[j] == "]":
                j += 1
            while j < n and pattern[j] != "]":
                j += 1
            if j >= n:
                out.append(re.escape(c))
                continue
            body, i = pattern[i:j], j + 1
            negate = body.startswith("!")
            body = re.sub(r"([\\&~|\[^])", r"\\\1", body[1:] if negate else body)
            out.append("([" + ("^" if negate else "") + body + "])")
        else:
            out.append(re.escape(c))
    try:
        return re.compile("".join(out))
    except re.error:
        return None


def _wildcard_keys(pattern: str, paths: Sequence[str]) -> Dict[tuple, str]:
    rx = _wildcard_regex(pattern)
    keys = {}
    for p in paths:
        m = rx.fullmatch(p) if rx is not None else None
        keys[m.groups() if m else ("\0", p)] = p
    return keys


def _reduced_keys(keys: Dict[tuple, str]) -> Dict[tuple, str]:
    """The keys without what all of one side's files share: wildcards that matched the same text
    everywhere, and each wildcard's common prefix and suffix (``L_007`` -> ``07`` beside ``L_012``).
    Empty when that would make two files' keys equal."""
    cols = list(zip(*keys))
    if not cols or any(len(k) != len(cols) for k in keys):
        return {}
    kept = []
    for col in cols:
        if len(set(col)) == 1:
            continue
        pre = len(os.path.commonprefix(list(col)))
        suf = len(os.path.commonprefix([v[pre:][::-1] for v in col]))
        kept.append([v[pre : len(v) - suf] for v in col])
    reduced = {tuple(vals): path for vals, path in zip(zip(*kept), keys.values())} if kept else {}
    return reduced if len(reduced) == len(keys) else {}


def _match_keys(lk: Dict[tuple, str], rk: Dict[tuple, str], left: str, right: str) -> List[Tuple[Path, Path]]:
    for lonely, other, mine, theirs in ((lk, rk, "right", right), (rk, lk, "left", left)):
        missing = [k for k in lonely if k not in other]
        if missing:
            raise ValueError(
                f"{mine}: pattern {theirs!r} has no file to pair with {lonely[missing[0]]} (its "
                f"wildcards matched {'/'.join(missing[0])!r})"
                + (f" (and {len(missing) - 1} more)" if len(missing) > 1 else "")
            )
    return [(Path(lk[k]), Path(rk[k])) for k in lk]


def _pair_globs(left: str, right: str) -> List[Tuple[Path, Path]]:
    """Pair two glob patterns' files by what their wildcards matched (``scenes/*/im0.png`` with
    ``scenes/*/im1.png``, ``L/L_*.png`` with ``R/R_*.png``; ``L/*.png`` over ``L_007.png`` with
    ``R/*.png`` over ``R_007.png``, once what all of one side's names share is set aside): a file
    missing on one side is an error, not a shifted pairing. Where no file's key finds a partner
    the files pair in sorted order, with a warning."""
    ls, rs = sorted(glob.glob(left)), sorted(glob.glob(right))
    if not ls:
        raise ValueError(f"left: pattern {left!r} matches no file")
    if not rs:
        raise ValueError(f"right: pattern {right!r} matches 0 files, expected {len(ls)} like the left pattern")
    lk, rk = _wildcard_keys(left, ls), _wildcard_keys(right, rs)
    if lk.keys() & rk.keys():
        return _match_keys(lk, rk, left, right)
    lr, rr = _reduced_keys(lk), _reduced_keys(rk)
    if lr.keys() & rr.keys():
        return _match_keys(lr, rr, left, right)
    if len(ls) != len(rs):
        raise ValueError(f"right: pattern {right!r} matches {len(rs)} files, expected {len(ls)} like the left pattern")
    warnings.warn(
        f"left, right: no file's name pairs with one on the other side by what the patterns' wildcards "
        f"matched (e.g. {ls[0]!r} and {rs[0]!r}), so the {len(ls)} files pair in sorted order; give "
        "--list FILE to pair them explicitly",
        stacklevel=3,
    )
    return [(Path(a), Path(b)) for a, b in zip(ls, rs)]


def discover_pairs(
    left: Optional[str] = None, right: Optional[str] = None, list_file: Optional[str] = None
) -> List[Tuple[Path, Path]]:
    """Resolve the user's arguments into (left, right) file pairs; raises ValueError with the reason."""
    if list_file is not None:
        if left is not None or right is not None:
            raise ValueError("list: give either LEFT RIGHT or --list FILE, not both")
        lf = Path(list_file)
        if not lf.is_file():
            raise ValueError(f"list: file not found: {list_file}")
        pairs = []
        try:
            text = lf.read_text(encoding="utf-8")
        except UnicodeDecodeError:
            raise ValueError(f"list: {list_file} is not UTF-8 text (expected LEFT RIGHT per line)") from None
        for n, line in enumerate(text.splitlines(), 1):
            line = line.split("#", 1)[0].strip()
            if not line:
                continue
            parts = line.split()
            if len(parts) != 2:
                raise ValueError(f"list: {list_file} line {n}: expected 'LEFT RIGHT', got {line!r}")
            pairs.append(tuple((lf.parent / p) if not Path(p).is_absolute() else Path(p) for p in parts))
        if not pairs:
            raise ValueError(f"list: {list_file} names no pair")
        return pairs
    if left is None or right is None:
        raise ValueError("pairs: expected LEFT and RIGHT (files, folders or glob patterns) or --list FILE")
    if _is_pattern(left) or _is_pattern(right):
        return _pair_globs(left, right)
    lp, rp = Path(left), Path(right)
    if lp.is_dir() or rp.is_dir():
        if not (lp.is_dir() and rp.is_dir()):
            raise ValueError(
                f"right: expected a folder like left ({left}), got {right}"
                if lp.is_dir()
                else f"left: expected a folder like right ({right}), got {left}"
            )
        li, ri = _images_in(lp), _images_in(rp)
        if not li:
            raise ValueError(f"left: folder {left} holds no image ({', '.join(IMAGE_EXTENSIONS)})")
        missing = [n for n in li if n not in ri]
        if missing:
            raise ValueError(
                f"right: folder {right} has no {missing[0]!r} to pair with {lp / missing[0]}"
                + (f" (and {len(missing) - 1} more)" if len(missing) > 1 else "")
            )
        return [(li[n], ri[n]) for n in li]
    for name, p in (("left", lp), ("right", rp)):
        if not p.exists():
            raise ValueError(f"{name}: file not found: {p}")
    return [(lp, rp)]


def output_names(pairs: Sequence[Tuple[Path, Path]]) -> List[str]:
    """``NAME`` of each left ``NAME.ext``; where names collide (``scene/im0.png``) the folder is prefixed."""
    stems = [p[0].stem for p in pairs]
    counts: Dict[str, int] = {}
    for s in stems:
        counts[s] = counts.get(s, 0) + 1
    names = [f"{p[0].parent.name}_{s}" if counts[s] > 1 else s for p, s in zip(pairs, stems)]
    if len(set(names)) != len(names):
        names = [f"{i:05d}_{n}" for i, n in enumerate(names)]
    return names


def output_paths(out_dir: Path, name: str, formats: Iterable[str], ply: bool = False) -> Dict[str, Path]:
    paths = {f: out_dir / f"{name}{_SUFFIX[f]}" for f in formats}
    if ply:
        paths["ply"] = out_dir / f"{name}.ply"
    return paths


# ---- model ---------------------------------------------------------------------------------------


def resolve_device(device: str):
    import torch

    if device not in ("cpu", "cuda") and not device.startswith("cuda:"):
        raise ValueError(f"device: expected 'cpu' or 'cuda', got {device!r}")
    if device.startswith("cuda") and not torch.cuda.is_available():
        raise ValueError("device: 'cuda' requested but this torch build has no usable CUDA device; use --device cpu")
    return torch.device(device)


def build_model(
    checkpoint: Optional[str] = None,
    max_disp: Optional[int] = None,
    device: str = "cpu",
    use_fused_ops: bool = True,
    warn: Callable[[str], None] = None,
):
    """The network in eval mode: from ``checkpoint``, else ``default_checkpoint_path()``, else untrained
    (seeded random init, announced through ``warn``, default: stderr)."""
    from ghoststereo.models import loading

    warn = warn or (lambda msg: print(msg, file=sys.stderr))
    dev = resolve_device(device)
    if checkpoint is not None and not Path(checkpoint).is_file():
        raise ValueError(f"checkpoint: file not found: {checkpoint}")
    model = loading.resolve_and_load(
        checkpoint, default_checkpoint_path, max_disp, use_fused_ops, warn, UNTRAINED_WARNING, DEFAULT_MAX_DISP
    )
    return model.to(dev).eval()


def model_max_disp(model) -> int:
    return int(getattr(getattr(model, "config", None), "max_disp", DEFAULT_MAX_DISP))


# ---- running ----------------------------------------------------------------------------------


@dataclass
class Method:
    """What turns a (left, right) uint8 pair into HxW float32 disparity (inf = no estimate)."""

    name: str
    fn: Callable[[np.ndarray, np.ndarray], np.ndarray]
    max_disp: Optional[float]  # the search range in the input's pixels; None: set per pair from its width
    notes: List[str] = field(default_factory=list)
    left_border: int = 0  # columns on the left that get no (or a partial) search: SGBM's numDisparities
    # (left, right) -> (disparity, confidence in [0, 1]), for a method that has a confidence
    conf_fn: Optional[Callable[[np.ndarray, np.ndarray], Tuple[np.ndarray, np.ndarray]]] = None
    # width -> the Method with the settings a pair of that width gets, for a method whose settings
    # depend on it (a wrapper that changes the width must fix them first)
    for_width: Optional[Callable[[int], Method]] = None
    # (left, right) -> the right view's disparity, for a method that prepares per pair (adaptation) and whose
    # left-right check must not prepare again on the mirrored pair; None: ``fn`` on the mirrored pair
    right_view_fn: Optional[Callable[[np.ndarray, np.ndarray], np.ndarray]] = None

    def at_width(self, width: int) -> Method:
        return self if self.for_width is None else self.for_width(int(width))


def _checked_min_confidence(model, min_confidence) -> Optional[float]:
    from ghoststereo.models import GhostStereo

    if min_confidence is None:
        return None
    if isinstance(min_confidence, bool) or not isinstance(min_confidence, numbers.Real) or not 0 <= min_confidence <= 1:
        raise ValueError(f"min_confidence: expected a number in [0, 1], got {min_confidence!r}")
    if not isinstance(model, GhostStereo):
        raise ValueError(
            f"min_confidence: needs a GhostStereo model (its cost gives the confidence), got {type(model).__name__}"
        )
    return float(min_confidence)


def _inference_runner(model, optimize: bool, int8: bool):
    """The module that runs: ``model``, its inference copy, or that copy with int8 convolutions."""
    from ghoststereo.models import GhostStereo
    from ghoststereo.models.inference import optimize_for_inference

    if int8 and (not isinstance(model, GhostStereo) or model.training):
        raise ValueError("int8: needs a GhostStereo model in eval mode")
    if not (optimize or int8) or not isinstance(model, GhostStereo) or model.training:
        return model
    runner = optimize_for_inference(model)
    if int8:
        from ghoststereo.models.quantize import calibration_pairs, quantize_int8

        runner = quantize_int8(runner, calibration_pairs())
    return runner


def ghoststereo_method(
    model, optimize: bool = True, bf16: bool = False, min_confidence: Optional[float] = None, int8: bool = False
) -> Method:
    """``model.infer`` as a Method. ``optimize``: run an inference copy with BatchNorm folded and
    channels-last layouts (``models.inference.optimize_for_inference``; exact rewrites, about
    1e-4 px from the trained network); ``model`` itself is left as it is. ``bf16``: run the network
    under bfloat16 autocast on the model's device (about 1.5x faster on a CPU with AMX, a small
    accuracy cost: see docs/BENCHMARKS.md; on a CPU without hardware bf16 it is slower, and warns: see
    ``ghoststereo.cpu``); the output stays float32. ``min_confidence`` (in [0, 1]): pixels whose
    confidence (``GhostStereo.forward``'s, the softmax mass of the regressed bins) is below it
    become unknown (+inf). The Method's ``conf_fn`` gives the confidence as well (GhostStereo models).
    ``int8``: the inference copy with its dense 2D and 3D convolutions in oneDNN int8, calibrated on
    synthetic scenes (``models.quantize``; docs/INT8.md gives the speed and the accuracy cost)."""
    import torch

    from ghoststereo.models import GhostStereo

    min_confidence = _checked_min_confidence(model, min_confidence)
    if int8 and bf16:
        raise ValueError("int8: --int8 and --bf16 exclude each other")
    runner = _inference_runner(model, optimize, int8)
    tensors = itertools.chain(model.parameters(), model.buffers()) if isinstance(model, torch.nn.Module) else iter(())
    first = next(tensors, None)
    device_type = first.device.type if first is not None else "cpu"
    if bf16 and device_type == "cuda" and not torch.cuda.is_bf16_supported():
        raise ValueError("bf16: this CUDA device has no bfloat16 support; run without --bf16")
    if bf16 and device_type == "cpu":
        from ghoststereo.cpu import warn_if_no_native_bf16

        warn_if_no_native_bf16("bf16")

    def precision():
        # without bf16, leave any autocast of the caller as it is
        return torch.autocast(device_type, dtype=torch.bfloat16) if bf16 else contextlib.nullcontext()

    def conf_fn(left, right):
        with torch.inference_mode(), precision():
            disp, confidence = runner.infer(left, right, return_confidence=True)
        disp = np.asarray(disp, dtype=np.float32)
        confidence = np.asarray(confidence, dtype=np.float32)
        if min_confidence is not None:
            disp = np.where(confidence >= min_confidence, disp, np.float32(np.inf)).astype(np.float32, copy=False)
        return disp, confidence

    def fn(left, right):
        if min_confidence is not None:
            return conf_fn(left, right)[0]
        with torch.inference_mode(), precision():
            return np.asarray(runner.infer(left, right), dtype=np.float32)

    name = "ghoststereo (bf16 autocast)" if bf16 else "ghoststereo (int8 convs)" if int8 else "ghoststereo"
    notes = []
    if int8:
        notes.append("int8: the dense 2D and 3D convolutions run in oneDNN int8, calibrated on synthetic scenes")
    if min_confidence is not None:
        name += f" at confidence >= {min_confidence:g}"
        notes.append(
            f"confidence: pixels under {min_confidence:g} are unknown: +inf (PFM/npy), 0 (KITTI PNG), magenta (colour)"
        )
    return Method(name, fn, model_max_disp(model), notes, conf_fn=conf_fn if isinstance(model, GhostStereo) else None)


def openvino_method(checkpoint: Optional[str] = None, max_disp: Optional[int] = None, bf16: bool = False) -> Method:
    """The network as a Method run by OpenVINO (``openvino_backend.OpenVINONetwork``; no confidence)."""
    from ghoststereo.openvino_backend import OpenVINONetwork

    net = OpenVINONetwork(checkpoint, max_disp, bf16=bf16)
    note = f"backend: OpenVINO on the ONNX export ({net.precision}, {net.threads} threads)"
    return Method("ghoststereo (OpenVINO)", net.infer, net.max_disp, [note])


def sgbm_method(
    max_disp: Optional[int] = None,
    log: Callable[[str], None] = None,
    block_size: int = 5,
    mode: str = "3way",
    p1: Optional[int] = None,
    p2: Optional[int] = None,
) -> Method:
    """OpenCV StereoSGBM (``classical.sgbm``) as a Method. ``max_disp`` None: each pair gets
    ``classical.sgbm_default_max_disp(width)`` (an eighth of the width, 16..256 px)."""
    from ghoststereo import classical

    log = log or (lambda msg: print(msg, file=sys.stderr))
    if max_disp is None:
        said = set()

        def for_width(width):
            md = classical.sgbm_default_max_disp(width)
            if md not in said:
                said.add(md)
                log(
                    f"note: SGBM searches {md} px (numDisparities) on the {width} px wide pair: "
                    "an eighth of the width, rounded up to a multiple of 16, 16..256; --max-disp N sets it"
                )
            return sgbm_method(md, log, block_size, mode, p1, p2)

        def fn(left, right):
            return for_width(left.shape[1]).fn(left, right)

        return Method(
            "sgbm",
            fn,
            None,
            [
                f"SGBM ({mode}, block {block_size}): numDisparities an eighth of each pair's width; the "
                "leftmost numDisparities columns get no or partial search, pixels without an estimate are "
                "+inf (PFM/npy), 0 (KITTI PNG), magenta (colour)"
            ],
            left_border=0,
            for_width=for_width,
        )
    md = int(max_disp)
    border = classical.sgbm_left_border(md)

    def fn(left, right):
        width_cap = (left.shape[1] - 1) // 16 * 16
        if border > width_cap and width_cap >= 16:
            log(f"note: SGBM search range lowered from {border} to {width_cap} px for a {left.shape[1]} px wide image")
            return classical.sgbm(left, right, max_disp=width_cap, block_size=block_size, mode=mode, p1=p1, p2=p2)
        return classical.sgbm(left, right, max_disp=md, block_size=block_size, mode=mode, p1=p1, p2=p2)

    return Method(
        "sgbm",
        fn,
        md,
        [
            f"SGBM ({mode}, block {block_size}): numDisparities {border}; the leftmost {border} columns get "
            "no or partial search, pixels without an estimate are +inf (PFM/npy), 0 (KITTI PNG), magenta "
            "(colour)"
        ],
        left_border=border,
    )


def filled_method(method: Method) -> Method:
    """``method`` with every unknown pixel filled (``classical.fill_holes``: each run of unknown
    pixels on a row takes the smaller of its two neighbours, KITTI-devkit style)."""
    from ghoststereo import classical

    def fn(left, right):
        return classical.fill_holes(method.fn(left, right))

    conf_fn = None
    if method.conf_fn is not None:

        def conf_fn(left, right):
            disp, conf = method.conf_fn(left, right)
            return classical.fill_holes(disp), conf

    return Method(
        f"{method.name} with holes filled",
        fn,
        method.max_disp,
        method.notes
        + [
            "fill holes: every unknown pixel takes the smaller disparity of its row's nearest "
            "known neighbours (KITTI-devkit style); nothing stays unknown"
        ],
        left_border=0,
        conf_fn=conf_fn,
    )


def lr_checked_method(method: Method, tau: float = 1.0) -> Method:
    """``method`` with a left-right consistency check: it runs a second time on the mirrored,
    swapped pair, which gives the right view's disparity, and left pixels whose match disagrees by
    more than ``tau`` px (``geometry.left_right_consistent``) become unknown (+inf): mostly
    occlusions, the image's left border and mismatches. Twice the time (a method with a
    ``right_view_fn``, such as ``predict --adapt``, gets the right view from it: it adapts once)."""
    if isinstance(tau, bool) or not isinstance(tau, numbers.Real) or not tau >= 0:
        raise ValueError(f"lr_check: expected a number of pixels >= 0, got {tau!r}")
    tau = float(tau)

    def check(m: Method, left, right, disp):
        if m.right_view_fn is not None:
            right_view = m.right_view_fn(left, right)
        else:
            right_view = geometry.right_view_disparity(m.fn, left, right, m.left_border)
        ok = geometry.left_right_consistent(disp, right_view, tau)
        return np.where(ok, disp, np.float32(np.inf)).astype(np.float32, copy=False)

    def fn(left, right):
        m = method.at_width(left.shape[1])  # both runs search the same range
        return check(m, left, right, m.fn(left, right))

    conf_fn = None
    if method.conf_fn is not None:

        def conf_fn(left, right):
            m = method.at_width(left.shape[1])
            disp, conf = m.conf_fn(left, right)
            return check(m, left, right, disp), conf

    return Method(
        f"{method.name} with a left-right check",
        fn,
        method.max_disp,
        method.notes
        + [
            f"left-right check: pixels whose two views disagree by more than {tau:g} px are "
            "unknown: +inf (PFM/npy), 0 (KITTI PNG), magenta (colour); twice the time"
        ],
        left_border=method.left_border,
        conf_fn=conf_fn,
    )


def _resize_map(a: np.ndarray, size: Tuple[int, int]) -> np.ndarray:
    import torch
    import torch.nn.functional as F

    t = torch.from_numpy(np.ascontiguousarray(a, dtype=np.float32))[None, None]
    return F.interpolate(t, size=size, mode="bilinear", align_corners=False)[0, 0].numpy()


def _scaled_size_error(h: int, w: int, scale: float) -> Optional[str]:
    size = (max(1, round(h * scale)), max(1, round(w * scale)))
    if min(size) >= MIN_INPUT_SIDE:
        return None
    return (
        f"scale: {scale:g} shrinks the {w}x{h} pair to {size[1]}x{size[0]}, smaller than the network's minimum "
        f"input of {MIN_INPUT_SIDE} px a side; use --scale {min(1.0, MIN_INPUT_SIDE / min(h, w)):.3g} or more"
    )


def check_scale(sizes: Sequence[Tuple[int, int]], scale: float) -> None:
    """Refuse a ``--scale`` that would shrink a pair (``sizes``: (w, h) from ``precheck_pairs``) below the
    network's minimum input."""
    for w, h in sizes if scale != 1 else ():
        msg = _scaled_size_error(h, w, scale)
        if msg:
            raise ValueError(msg)


def scaled_method(method: Method, scale: float) -> Method:
    """``method`` run on the pair resized by ``scale`` (0 < scale <= 1; area means), its disparity
    brought back to the input's size and pixels (``data.transforms.upsample_disparity``). For pairs
    whose disparities exceed the search range, or too large for memory or time: 0.5 searches
    ``2 * max_disp`` input pixels at about a quarter of the work."""
    from ghoststereo.data.transforms import resize_image, upsample_disparity

    if isinstance(scale, bool) or not isinstance(scale, numbers.Real) or not 0 < scale <= 1:
        raise ValueError(f"scale: expected a number in (0, 1], got {scale!r}")
    if scale == 1:
        return method
    scale = float(scale)

    def run_small(left, right, with_conf):
        h, w = left.shape[:2]
        size = (max(1, round(h * scale)), max(1, round(w * scale)))
        if _scaled_size_error(h, w, scale):
            raise ValueError(_scaled_size_error(h, w, scale))
        try:
            small = (method.conf_fn if with_conf else method.fn)(resize_image(left, size), resize_image(right, size))
        except ValueError as e:
            raise ValueError(f"scale: {e} (at scale {scale:g} the {w}x{h} pair is {size[1]}x{size[0]})") from None
        if with_conf:
            return upsample_disparity(small[0], (h, w)), _resize_map(small[1], (h, w))
        return upsample_disparity(small, (h, w))

    search = (
        "the method's range / " + f"{scale:g}" if method.max_disp is None else f"about {method.max_disp / scale:.0f} px"
    )
    note = (
        f"scale {scale:g}: run on the pair resized to {scale:g}x, disparity brought back to the input's size "
        f"and pixels (search range {search}; pixel counts in the notes above are "
        f"the resized pair's: divide by {scale:g})"
    )
    return Method(
        f"{method.name} at scale {scale:g}",
        lambda l, r: run_small(l, r, False),
        None if method.max_disp is None else method.max_disp / scale,
        method.notes + [note],
        left_border=math.ceil(method.left_border / scale),
        conf_fn=None if method.conf_fn is None else (lambda l, r: run_small(l, r, True)),
    )


# ---- choosing and building a method: shared by predict, evaluate and demo -----------------------


@dataclass(frozen=True)
class MethodSpec:
    """Which method runs, with which settings. ``method``: 'ghoststereo' (the network: ``checkpoint``,
    default the shipped weights; ``device``; ``bf16``; ``int8``; ``min_confidence``) or 'sgbm' (OpenCV
    StereoSGBM: ``block_size`` default 5, ``mode`` default '3way', penalties ``p1``/``p2`` default
    ``classical.sgbm_penalties``). ``max_disp``: the search range in px (the network: a multiple of
    32, default the checkpoint's; SGBM: rounded up to a multiple of 16, default an eighth of each
    pair's width). ``fill_holes``: fill every unknown pixel at the end. None = the default."""

    method: str = "ghoststereo"
    max_disp: Optional[int] = None
    checkpoint: Optional[str] = None
    device: str = "cpu"
    bf16: bool = False
    int8: bool = False
    backend: str = "torch"
    min_confidence: Optional[float] = None
    block_size: Optional[int] = None
    mode: Optional[str] = None
    p1: Optional[int] = None
    p2: Optional[int] = None
    fill_holes: bool = False

    def problem(self) -> Optional[str]:
        """Why this spec cannot run, as a message naming the flag, or None; needs neither torch nor OpenCV."""
        from ghoststereo import classical

        if self.method not in METHODS:
            return f"method: expected one of {', '.join(METHODS)}, got {self.method!r}"
        md = self.max_disp
        if md is not None and (isinstance(md, bool) or not isinstance(md, numbers.Integral) or md < 1):
            return f"max_disp: expected a positive integer, got {md!r}"
        sgbm_only = [
            f
            for f, v in (
                ("--sgbm-block", self.block_size),
                ("--sgbm-mode", self.mode),
                ("--sgbm-p1", self.p1),
                ("--sgbm-p2", self.p2),
            )
            if v is not None
        ]
        if self.backend not in BACKENDS:
            return f"backend: expected one of {', '.join(BACKENDS)}, got {self.backend!r}"
        if self.method == "ghoststereo":
            if self.backend == "openvino":
                return self._openvino_problem()
            if self.int8 and self.bf16:
                return "int8: --int8 and --bf16 exclude each other"
            if self.int8 and self.device != "cpu":
                return f"int8: runs on the CPU (oneDNN), got --device {self.device}"
            if md is not None and md % 32:
                return (
                    f"max_disp: the network searches a multiple of 32 px, got {md} "
                    f"(e.g. {max(32, md // 32 * 32)} or {-(-md // 32) * 32})"
                )
            if sgbm_only:
                return (
                    f"{sgbm_only[0].lstrip('-').replace('-', '_')}: {sgbm_only[0]} is an SGBM setting (--method sgbm)"
                )
            return None
        for flag, given in (
            ("checkpoint", self.checkpoint is not None),
            ("bf16", self.bf16),
            ("int8", self.int8),
            ("backend", self.backend != "torch"),
            ("min_confidence", self.min_confidence is not None),
        ):
            if given:
                what = {
                    "checkpoint": "takes no checkpoint",
                    "bf16": "has no bfloat16 mode",
                    "int8": "has no int8 mode",
                    "backend": "has no backend choice",
                    "min_confidence": "has no confidence",
                }[flag]
                return f"{flag}: --method sgbm {what} (it is the network's option)"
        if self.device != "cpu":
            return f"device: --method sgbm runs on the CPU, got --device {self.device}"
        b = 5 if self.block_size is None else self.block_size
        if isinstance(b, bool) or not isinstance(b, numbers.Integral) or b < 1 or b % 2 == 0:
            return f"sgbm_block: expected an odd block size >= 1, got {b!r}"
        if self.mode is not None and self.mode not in classical.SGBM_MODES:
            return f"sgbm_mode: expected one of {', '.join(classical.SGBM_MODES)}, got {self.mode!r}"
        for name, v in (("sgbm_p1", self.p1), ("sgbm_p2", self.p2)):
            if v is not None and (isinstance(v, bool) or not isinstance(v, numbers.Integral) or v < 0):
                return f"{name}: expected an integer >= 0, got {v!r}"
        if self.p1 is not None or self.p2 is not None:
            # colour input's defaults; grey input's (a third) are checked by OpenCV's wrapper at run time
            d1, d2 = classical.sgbm_penalties(int(b), 3)
            p1 = d1 if self.p1 is None else self.p1
            p2 = d2 if self.p2 is None else self.p2
            if not p2 > p1:
                return f"sgbm_p2: expected more than P1 ({p1}), got {p2}"
        return None

    def _openvino_problem(self) -> Optional[str]:
        for flag, given in (("--int8", self.int8), ("--min-confidence", self.min_confidence is not None)):
            if given:
                return f"backend: --backend openvino runs the ONNX graph, which has no {flag}"
        if self.device != "cpu":
            return f"backend: --backend openvino runs on the CPU, got --device {self.device}"
        md = self.max_disp
        if md is not None and md % 32:
            return f"max_disp: the network searches a multiple of 32 px, got {md}"
        return None

    def predict_flags(self) -> List[str]:
        """The ``ghoststereo predict`` flags that give this spec."""
        flags = ["--method", self.method]
        if self.max_disp is not None:
            flags += ["--max-disp", str(self.max_disp)]
        for flag, v in (
            ("--checkpoint", self.checkpoint),
            ("--backend", None if self.backend == "torch" else self.backend),
            ("--min-confidence", self.min_confidence),
            ("--sgbm-block", self.block_size),
            ("--sgbm-mode", self.mode),
            ("--sgbm-p1", self.p1),
            ("--sgbm-p2", self.p2),
        ):
            if v is not None:
                flags += [flag, f"{v:g}" if isinstance(v, float) else str(v)]
        if self.device != "cpu":
            flags += ["--device", self.device]
        flags += ["--bf16"] * self.bf16 + ["--int8"] * self.int8 + ["--fill-holes"] * self.fill_holes
        return flags


def add_method_arguments(
    parser,
    *,
    choose: bool = True,
    search_flag: Optional[str] = "--max-disp",
    search_dest: str = "max_disp",
    network: bool = True,
    confidence: bool = True,
    sgbm: bool = True,
    fill: bool = True,
) -> None:
    """Add the flags a ``MethodSpec`` is read from (``method_spec_from_args``) to an argparse parser:
    ``--method``, ``--checkpoint --device --bf16 [--min-confidence]``, the search range,
    ``--sgbm-block --sgbm-mode --sgbm-p1 --sgbm-p2`` and ``--fill-holes``."""
    from ghoststereo._cli_util import positive_int, unit_interval

    if choose:
        parser.add_argument(
            "--method",
            choices=METHODS,
            default="ghoststereo",
            help="the network (default) or OpenCV StereoSGBM, the classical baseline",
        )
    if network:
        _add_network_arguments(parser)
    if search_flag:
        parser.add_argument(
            search_flag,
            dest=search_dest,
            type=positive_int,
            metavar="N",
            help="disparity search range in px. The network: a multiple of 32, at most the "
            "checkpoint's (default 192; a smaller range is faster, but cannot find larger "
            "disparities). SGBM: rounded up to a multiple of 16 (default: an eighth of each "
            "pair's width, rounded up to a multiple of 16, 16..256)",
        )
    if network and confidence:
        parser.add_argument(
            "--min-confidence",
            type=unit_interval,
            metavar="C",
            help="the network only: mark pixels whose confidence (the softmax mass of the disparity "
            "bins it regressed, 0..1) is below C as unknown; docs/USAGE.md's table gives error "
            "and coverage per C",
        )
    if sgbm:
        _add_sgbm_arguments(parser)
    if fill:
        parser.add_argument(
            "--fill-holes",
            action="store_true",
            help="fill every unknown pixel at the end: each run of unknown pixels on a row takes the "
            "smaller disparity of its two known neighbours (KITTI-devkit style: SGBM's holes, "
            "pixels a confidence or left-right check marked unknown)",
        )


def _add_network_arguments(parser) -> None:
    parser.add_argument(
        "--checkpoint",
        metavar="FILE",
        help=".safetensors model or training .pt checkpoint (default: the shipped weights)",
    )
    parser.add_argument("--device", default="cpu", help="cpu or cuda (default cpu)")
    parser.add_argument(
        "--bf16",
        action="store_true",
        help="run the network under bfloat16 autocast (about 1.5x faster on CPUs with AMX, slower "
        "on CPUs without hardware bf16, tens of times on AVX2, which get a warning; slightly "
        "less accurate)",
    )
    parser.add_argument(
        "--int8",
        action="store_true",
        help="run the dense 2D and 3D convolutions in oneDNN int8, calibrated on synthetic scenes "
        "(CPU; a few seconds of calibration per run; docs/INT8.md gives the speed and accuracy cost)",
    )
    _add_backend_argument(parser)


def _add_backend_argument(parser) -> None:
    parser.add_argument(
        "--backend",
        choices=BACKENDS,
        default="torch",
        help="torch (default: the package's own inference copy with the fused ops) or openvino (the "
        "ONNX export compiled by OpenVINO, float32, or bf16 with --bf16; needs the [openvino] extra; "
        "docs/PEERS.md has the speed)",
    )


def _add_sgbm_arguments(parser) -> None:
    from ghoststereo import classical
    from ghoststereo._cli_util import non_negative_int, positive_int

    parser.add_argument("--sgbm-block", type=positive_int, metavar="N", help="SGBM block size, odd (default 5)")
    parser.add_argument(
        "--sgbm-mode",
        choices=classical.SGBM_MODES,
        help="SGBM mode: 3way (OpenCV's MODE_SGBM_3WAY, default), sgbm (5 directions) or hh "
        "(8 directions, full-image memory)",
    )
    parser.add_argument(
        "--sgbm-p1",
        type=non_negative_int,
        metavar="P1",
        help="SGBM penalty for a disparity change of 1 px between neighbours (default 8 * channels * block^2)",
    )
    parser.add_argument(
        "--sgbm-p2",
        type=non_negative_int,
        metavar="P2",
        help="SGBM penalty for larger changes, more than P1 (default 32 * channels * block^2)",
    )


def method_spec_from_args(args, method: Optional[str] = None, search_dest: str = "max_disp") -> MethodSpec:
    """The ``MethodSpec`` of flags added by ``add_method_arguments``; a ``_cli_util.UsageError`` for a
    combination that cannot run (checked before torch or a model loads)."""
    from ghoststereo._cli_util import UsageError

    get = lambda name, default=None: getattr(args, name, default)  # noqa: E731
    spec = MethodSpec(
        method=method or get("method", "ghoststereo"),
        max_disp=get(search_dest),
        checkpoint=get("checkpoint"),
        device=get("device", "cpu"),
        bf16=bool(get("bf16", False)),
        int8=bool(get("int8", False)),
        backend=get("backend", "torch"),
        min_confidence=get("min_confidence"),
        block_size=get("sgbm_block"),
        mode=get("sgbm_mode"),
        p1=get("sgbm_p1"),
        p2=get("sgbm_p2"),
        fill_holes=bool(get("fill_holes", False)),
    )
    problem = spec.problem()
    if problem:
        raise UsageError(f"{search_dest}:{problem[len('max_disp:') :]}" if problem.startswith("max_disp:") else problem)
    return spec


def build_method(
    spec: MethodSpec,
    lr_check: Optional[float] = None,
    scale: float = 1.0,
    log: Callable[[str], None] = None,
    warn: Callable[[str], None] = None,
    adapt: Optional[int] = None,
    progress: bool = True,
    adapt_fuse: Optional[bool] = None,
) -> Method:
    """The Method a spec describes, then a left-right check (``lr_check`` px of the input, see
    ``lr_checked_method``), ``scale`` (``scaled_method``) and hole filling, in that order. ``log``
    gets the notes that describe it (default: stderr), ``warn`` the model loader's warnings.
    ``adapt``: the network adapts to each pair for that many steps first (``adapt.adapting_method``);
    ``adapt_fuse``: its output keeps the proxy labels (``adapt.fuse_proxy``; None: ``adapt_cli.DEFAULT_FUSE``)."""
    log = log or (lambda msg: print(msg, file=sys.stderr))
    problem = spec.problem()
    if problem:
        raise ValueError(problem)
    if spec.method == "sgbm":
        method = sgbm_method(
            spec.max_disp, log, 5 if spec.block_size is None else spec.block_size, spec.mode or "3way", spec.p1, spec.p2
        )
    elif spec.backend == "openvino":
        if adapt is not None:
            raise ValueError("backend: --adapt trains the network in torch; drop --backend openvino")
        method = openvino_method(spec.checkpoint, spec.max_disp, bf16=spec.bf16)
    elif adapt is not None:
        from ghoststereo.adapt import DEFAULT_FUSE, AdaptConfig, adapting_method

        method = adapting_method(
            build_model(spec.checkpoint, spec.max_disp, spec.device, warn=warn or log),
            AdaptConfig(steps=adapt),
            progress=progress,
            fuse=DEFAULT_FUSE if adapt_fuse is None else bool(adapt_fuse),
            bf16=spec.bf16,
            int8=spec.int8,
            min_confidence=spec.min_confidence,
        )
    else:
        method = ghoststereo_method(
            build_model(spec.checkpoint, spec.max_disp, spec.device, warn=warn or log),
            bf16=spec.bf16,
            int8=spec.int8,
            min_confidence=spec.min_confidence,
        )
    for note in method.notes:
        log(note)
    if lr_check is not None:  # on the pair the method sees, so TAU is in that pair's pixels
        method = lr_checked_method(method, lr_check * scale)
        log(
            method.notes[-1]
            if scale == 1
            else f"left-right check: pixels whose two views disagree by more than {lr_check:g} px of the input "
            f"({lr_check * scale:g} px of the pair at scale {scale:g}) are unknown; twice the time"
        )
    if scale != 1:
        method = scaled_method(method, scale)
        log(method.notes[-1])
    if spec.fill_holes:
        method = filled_method(method)
        log(method.notes[-1])
    return method


def predict_pair(method: Method, left_path: Path, right_path: Path, with_confidence: bool = False):
    """Read a pair and run the method -> (disparity float32 HxW, left image uint8 HxWx3), and with
    ``with_confidence`` the method's confidence (float32 HxW) third."""
    from ghoststereo.data import io

    left = _read(io, left_path, "left")
    right = _read(io, right_path, "right")
    if left.shape != right.shape:
        raise ValueError(
            f"right: {right_path} is {right.shape[1]}x{right.shape[0]} but left {left_path} is "
            f"{left.shape[1]}x{left.shape[0]}; a rectified pair needs equal sizes"
        )
    if with_confidence:
        if method.conf_fn is None:
            raise ValueError(f"format: conf needs a method with a confidence (the network), not {method.name}")
        disp, conf = method.conf_fn(left, right)
    else:
        disp, conf = method.fn(left, right), None
    if disp.shape != left.shape[:2] or (conf is not None and conf.shape != disp.shape):
        raise RuntimeError(f"{method.name} returned shape {disp.shape} for a {left.shape[:2]} image")
    disp = disp.astype(np.float32, copy=False)
    unknown = ~np.isfinite(disp)
    if unknown.any():  # NaN or -inf is no estimate too: written as +inf (PFM/npy) and 0 (KITTI PNG), never NaN
        disp = np.where(unknown, np.float32(np.inf), disp)
    return (disp, left, conf.astype(np.float32, copy=False)) if with_confidence else (disp, left)


def _read(io, path: Path, what: str) -> np.ndarray:
    try:
        return io.read_image(path)
    except FileNotFoundError:
        raise ValueError(f"{what}: file not found: {path}") from None
    except io.FormatError as exc:  # every reader failure, naming what was wrong
        raise ValueError(f"{what}: cannot read image {path}: {exc.problem}") from None


def _write_npy(path, arr):
    with open(path, "wb") as f:
        np.save(f, arr)


def _write_png16(path, values: np.ndarray) -> None:
    from PIL import Image

    Image.fromarray(values.astype(np.uint16)).save(path, format="PNG")


def _save_color(path, disp, color_range, color_bar) -> None:
    if color_range is None:
        vmin, vmax = visualize.robust_range(disp)
        source = "1st-99th percentile of the map's finite values"
    else:
        vmin, vmax = (float(v) for v in color_range)
        source = "fixed (--color-range)"
    visualize.save_disparity_png(
        path, disp, vmin, vmax, visualize.disparity_png_metadata(vmin, vmax, "px", source), color_bar=color_bar
    )


def write_outputs(
    paths: Dict[str, Path],
    disp: np.ndarray,
    left: Optional[np.ndarray] = None,
    vmax: Optional[float] = None,
    calib: Optional[geometry.Calibration] = None,
    ply_binary: bool = True,
    *,
    conf: Optional[np.ndarray] = None,
    color_range: Optional[Tuple[float, float]] = None,
    color_bar: bool = False,
) -> None:
    """Write every requested file next to its final name first, then rename them all; on any failure
    the temporary files are removed and no final file of this set is created or replaced.

    ``color_range``: (vmin, vmax) px of the colour PNG, default ``visualize.robust_range(disp)``
    (``vmax`` alone: 0..vmax); depth files need ``calib``, ``conf.*`` files ``conf``."""
    from ghoststereo.data import io

    if color_range is None and vmax is not None:
        color_range = (0.0, float(vmax))

    depth = None
    if any(k.startswith("depth") or k == "ply" for k in paths) and calib is None:
        key = next(k for k in paths if k.startswith("depth") or k == "ply")
        raise ValueError(f"{key.split('.')[0]}: needs a calibration (--calib FILE, or --focal and --baseline)")
    if any(k.startswith("depth") for k in paths):
        depth = geometry.disparity_to_depth(disp, calib.fx, calib.baseline, calib.doffs)
    if any(k.startswith("conf") for k in paths) and conf is None:
        raise ValueError("conf: needs the method's confidence (the network's)")
    unit = calib.unit if calib is not None else ""
    writers = {
        "pfm": lambda p: io.write_pfm(p, disp),
        "png16": lambda p: io.write_kitti_disparity(p, disp),
        "npy": lambda p: _write_npy(p, disp.astype(np.float32)),
        "color": lambda p: _save_color(p, disp, color_range, color_bar),
        # No unit comment in the PFM: OpenCV and other strict readers refuse any line PFM does not define.
        "depth.pfm": lambda p: io.write_pfm(p, depth),
        "depth.npy": lambda p: _write_npy(p, depth),
        "conf.pfm": lambda p: io.write_pfm(p, conf),
        "conf.npy": lambda p: _write_npy(p, conf.astype(np.float32)),
        "conf.png16": lambda p: _write_png16(p, np.rint(np.clip(conf, 0, 1) * 65535)),
        "ply": lambda p: geometry.write_ply(
            p,
            *geometry.disparity_to_points(disp, calib, left),
            binary=ply_binary,
            comments=(f"x y z in {unit} (left camera: x right, y down, z forward)",),
        ),
    }
    temps: Dict[str, str] = {}
    try:
        for key, final in paths.items():
            final.parent.mkdir(parents=True, exist_ok=True)
            tmp = visualize.temp_file_beside(final)
            temps[key] = tmp
            writers[key](tmp)
        for key, final in paths.items():
            os.replace(temps[key], final)
            temps.pop(key)
    finally:
        for tmp in temps.values():
            with contextlib.suppress(OSError):
                os.unlink(tmp)


def remove_orphan_temps(folder: Path, log: Callable[[str], None]) -> List[Path]:
    """Remove the ``.NAME.EXT.PID.HEX.tmp`` files that a killed run left in ``folder`` (their process is
    gone); those of a process still running (another run into the same folder) are reported and kept."""
    removed, kept = [], []
    if not Path(folder).is_dir():
        return removed
    for p in Path(folder).iterdir():
        m = _ORPHAN_TEMP.match(p.name)
        if not m or not p.is_file():
            continue
        pid = int(m.group(2))
        try:
            alive = pid != os.getpid() and (os.kill(pid, 0) or True)
        except ProcessLookupError:
            alive = False
        except (PermissionError, OverflowError):
            alive = True  # a process of another user holds that id: not ours to judge
        if alive:
            kept.append(p)
            continue
        with contextlib.suppress(OSError):
            p.unlink()
            removed.append(p)
    if removed:
        log(
            f"note: removed {len(removed)} temporary file(s) left by interrupted runs in {folder} "
            f"(e.g. {removed[0].name})"
        )
    if kept:
        log(
            f"note: {len(kept)} temporary file(s) in {folder} belong to a running process (e.g. {kept[0].name}); "
            "left alone"
        )
    return removed


def precheck_pairs(pairs: Sequence[Tuple[Path, Path]]) -> List[Tuple[int, int]]:
    """Catch unreadable files and size mismatches from the headers before any output is written;
    returns each pair's (w, h), so that later checks need not read the headers again."""
    from ghoststereo.data import io

    checked = []
    for lp, rp in pairs:
        sizes = []
        for what, p in (("left", lp), ("right", rp)):
            if not p.is_file():
                raise ValueError(f"{what}: file not found: {p}")
            try:
                sizes.append(io.image_size(p))  # read_image's header checks, before any output is written
            except io.FormatError as exc:
                raise ValueError(f"{what}: cannot read image {p}: {exc.problem}") from None
        if sizes[0] != sizes[1]:
            raise ValueError(
                f"right: {rp} is {sizes[1][0]}x{sizes[1][1]} but left {lp} is "
                f"{sizes[0][0]}x{sizes[0][1]}; a rectified pair needs equal sizes"
            )
        checked.append(sizes[0])
    return checked


def check_outputs(
    pairs: Sequence[Tuple[Path, Path]], names: Sequence[str], out_dir: Path, formats: Iterable[str], ply: bool = False
) -> None:
    """Refuse, before anything is written, an output that is an input image (``-o`` the input folder:
    the 16-bit ``NAME.png`` would replace ``NAME.png``) or that two pairs would both write
    (``a.png``'s ``a_color.png`` and ``a_color.png``'s ``a_color.png``)."""
    inputs = {p.resolve() for pair in pairs for p in pair}
    owner: Dict[Path, str] = {}
    for name in names:
        for path in output_paths(Path(out_dir), name, formats, ply).values():
            key = path.resolve()
            if key in inputs:
                raise ValueError(f"output: {path} would overwrite an input image; choose another -o folder")
            if key in owner:
                raise ValueError(
                    f"output: {path} would be written for both {owner[key]!r} and {name!r}; "
                    "rename one input or write to separate folders"
                )
            owner[key] = name


def run(
    pairs: Sequence[Tuple[Path, Path]],
    out_dir: Path,
    method: Method,
    formats: Sequence[str],
    calib=None,
    ply: bool = False,
    ply_binary: bool = True,
    progress: bool = True,
    log: Callable[[str], None] = None,
    color_range: Optional[Tuple[float, float]] = None,
    color_bar: bool = False,
) -> List[Dict[str, Path]]:
    """Predict every pair and write its files; returns the written paths per pair.

    ``calib`` is a ``geometry.Calibration`` or a function ``(H, W) -> Calibration`` (for flags that
    leave the principal point at the image centre); ``color_range``/``color_bar``: see ``write_outputs``."""
    log = log or (lambda msg: print(msg, file=sys.stderr))
    if ply and calib is None:
        raise ValueError("ply: a point cloud needs a calibration (--calib FILE, or --focal and --baseline)")
    if any(f.startswith("depth") for f in formats) and calib is None:
        raise ValueError("depth: needs a calibration (--calib FILE, or --focal and --baseline)")
    want_conf = any(f.startswith("conf") for f in formats)
    if want_conf and method.conf_fn is None:
        raise ValueError(f"format: conf is the network's confidence; {method.name} has none")
    precheck_pairs(pairs)
    out_dir = Path(out_dir)
    if out_dir.exists() and not out_dir.is_dir():
        raise ValueError(f"output: {out_dir} exists and is not a folder")
    names = output_names(pairs)
    check_outputs(pairs, names, out_dir, formats, ply)
    remove_orphan_temps(out_dir, log)
    written = []
    it = zip(pairs, names)
    bar = None
    if progress and len(pairs) > 1:
        from tqdm import tqdm

        bar = tqdm(total=len(pairs), unit="pair", file=sys.stderr)
    try:
        for (lp, rp), name in it:
            t0 = time.perf_counter()
            disp, left, *conf = predict_pair(method, lp, rp, with_confidence=want_conf)
            dt = time.perf_counter() - t0
            paths = output_paths(out_dir, name, formats, ply)
            pair_calib = calib(disp.shape) if callable(calib) else calib
            write_outputs(
                paths,
                disp,
                left,
                calib=pair_calib,
                ply_binary=ply_binary,
                conf=conf[0] if conf else None,
                color_range=color_range,
                color_bar=color_bar,
            )
            written.append(paths)
            if bar is not None:
                bar.update(1)
            else:
                finite = np.isfinite(disp)
                log(
                    f"{lp.name}: {disp.shape[1]}x{disp.shape[0]} {method.name} in {dt:.2f} s, disparity "
                    f"{np.nanmin(np.where(finite, disp, np.nan)) if finite.any() else float('nan'):.2f}.."
                    f"{np.nanmax(np.where(finite, disp, np.nan)) if finite.any() else float('nan'):.2f} px, "
                    f"{100 * (1 - finite.mean()):.1f} % without estimate -> "
                    + ", ".join(str(p) for p in paths.values())
                    + (
                        f" (depth in {pair_calib.unit or 'the baseline unit'})"
                        if pair_calib is not None and any(k.startswith("depth") for k in paths)
                        else ""
                    )
                )
    finally:
        if bar is not None:
            bar.close()
    return written

"""Turn a synthetic pre-training run into the shipped weights and their provenance file.

``python tools/release_weights.py export RUN_DIR [--checkpoint best.pt]`` reads a
``ghoststereo train`` checkpoint directory and writes, into ``ghoststereo/weights/``:

- ``ghoststereo_synthetic.safetensors``: float16 parameters (``models.pretrained.save_pretrained``);
- ``ghoststereo_synthetic.json``: the training command(s) and config, package version and git commit,
  generator version and seeds, steps, images seen, wall time, hardware, torch version, the synthetic
  validation curve, and the Motorcycle scores of the exported file beside OpenCV SGBM, all measured
  in this one run.

``python tools/release_weights.py compare RUN_DIR [--checkpoints best.pt last.pt] [--shipped]``
scores candidate checkpoints on fresh scenes of the run's synthetic validation seed (64 by default,
after the ones the run validated on and chose ``best.pt`` by) and writes ``RUN_DIR/compare.json``:
per-candidate mean EPE and D1, and paired per-scene EPE differences with their standard errors, so
that a difference can be told from the noise. ``export --comparison RUN_DIR/compare.json`` records
it in the provenance.

``python tools/release_weights.py launch RUN_DIR [--resume]`` starts (or resumes from
``RUN_DIR/last.pt``) the training detached from the terminal at the lowest CPU priority and records
the command in ``RUN_DIR/launches.jsonl`` so that the export can state it.

The Motorcycle pair (scikit-image's quarter-size Middlebury 2014 copy) is a test set: nothing here
selects a checkpoint on it; ``best.pt`` is chosen by the run's synthetic validation EPE.
"""

from __future__ import annotations

import argparse
import datetime
import hashlib
import json
import os
import platform
import shlex
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any, Dict, List, Optional, Sequence

import numpy as np
import torch

from ghoststereo import classical
from ghoststereo.scoring import Scorer, network_predict, pair_scores, score_items

__all__ = ["motorcycle_scores", "compare", "export", "launch", "main", "SGBM_SETTINGS"]

SGBM_SETTINGS = {"mode": "3way", "block_size": 5, "max_disp": 64}
_REPO = Path(__file__).resolve().parent.parent
_PROTOCOL = (
    "Middlebury 2014 Motorcycle, scikit-image copy (quarter size, 741 x 500): every pixel with finite "
    "ground truth (occluded pixels included, no mask ships), one image, full 741 x 500 resolution; "
    "bad-t = % of those pixels with |d - gt| > t px"
)


def _scores(pred: np.ndarray, gt: np.ndarray, valid: np.ndarray) -> Dict[str, float]:
    return pair_scores(pred, gt, valid, names=("epe", "bad1.0", "bad2.0"))


def untrained_network(max_disp: int = 192, seed: int = 0):
    """The seeded random-init network (``models.loading.untrained_model``), RNG of the caller untouched."""
    from ghoststereo.models.loading import untrained_model

    return untrained_model(max_disp, seed=seed)


def motorcycle_scores(model, untrained: bool = True) -> Dict[str, Any]:
    """The network (and, with ``untrained``, a seeded untrained one) beside SGBM on the Motorcycle pair.

    SGBM is OpenCV's MODE_SGBM_3WAY, block 5, 64 disparities, scored twice: holes filled KITTI-style
    (``classical.fill_holes``: the fair dense comparison) and with its holes counted as errors.
    """
    from ghoststereo.data.datasets import motorcycle_pair

    left, right, gt, valid, _ = motorcycle_pair()
    valid = valid & np.isfinite(gt)
    results: Dict[str, Any] = {"protocol": _PROTOCOL, "pixels": int(valid.sum()), "threads": torch.get_num_threads()}

    def timed(fn):
        t0 = time.perf_counter()
        out = fn()
        return out, time.perf_counter() - t0

    with torch.inference_mode():
        pred, sec = timed(lambda: np.asarray(model.infer(left, right), dtype=np.float32))
    results["ghoststereo"] = dict(_scores(pred, gt, valid), seconds=sec)
    if untrained:
        net = untrained_network(int(model.config.max_disp))
        with torch.inference_mode():
            pred_u, sec = timed(lambda: np.asarray(net.infer(left, right), dtype=np.float32))
        results["ghoststereo_untrained_seed0"] = dict(_scores(pred_u, gt, valid), seconds=sec)
    raw, sec = timed(
        lambda: classical.sgbm(
            left,
            right,
            max_disp=SGBM_SETTINGS["max_disp"],
            block_size=SGBM_SETTINGS["block_size"],
            mode=SGBM_SETTINGS["mode"],
        )
    )
    results["sgbm_3way_holes_as_errors"] = dict(_scores(raw, gt, valid), seconds=sec, **SGBM_SETTINGS)
    filled, fsec = timed(lambda: classical.fill_holes(raw))
    results["sgbm_3way_filled"] = dict(_scores(filled, gt, valid), seconds=sec + fsec, **SGBM_SETTINGS)
    return results


# --------------------------------------------------------------------------- provenance helpers


def _git(*args: str) -> Optional[str]:
    try:
        r = subprocess.run(["git", *args], cwd=_REPO, capture_output=True, text=True, timeout=20)
    except (OSError, subprocess.SubprocessError):
        return None
    return r.stdout.strip() if r.returncode == 0 else None


def _sha256(path: Path) -> str:
    from ghoststereo.train import file_sha256  # the one file digest

    return file_sha256(path)


def hardware() -> Dict[str, Any]:
    info: Dict[str, Any] = {
        "platform": platform.platform(),
        "python": platform.python_version(),
        "torch": torch.__version__,
        "cpu_capability": torch.backends.cpu.get_cpu_capability(),
    }
    try:
        out = subprocess.run(["lscpu"], capture_output=True, text=True, timeout=20).stdout
    except (OSError, subprocess.SubprocessError):
        out = ""
    fields = {}
    for line in out.splitlines():
        if ":" in line:
            k, v = line.split(":", 1)
            fields[k.strip()] = v.strip()
    info["cpu_model"] = fields.get("Model name")
    info["cpus"] = fields.get("CPU(s)")
    info["cores_per_socket"] = fields.get("Core(s) per socket")
    info["sockets"] = fields.get("Socket(s)")
    info["threads_per_core"] = fields.get("Thread(s) per core")
    info["amx"] = "amx_bf16" in fields.get("Flags", "")
    from ghoststereo.cpu import bf16_support

    info["bf16_support"] = bf16_support()
    return info


def _read_jsonl(path: Path) -> List[Dict[str, Any]]:
    if not path.is_file():
        return []
    out = []
    for line in path.read_text().splitlines():
        line = line.strip()
        if line:
            try:
                out.append(json.loads(line))
            except json.JSONDecodeError:
                continue
    return out


def _parse_utc(text: str) -> float:
    return datetime.datetime.fromisoformat(text).timestamp()


def _wall_time(launches: List[Dict[str, Any]], run_dir: Path, checkpoint_mtime: float) -> Optional[float]:
    """Seconds of training behind the checkpoint: each launch segment from its start to its log's last
    write, the last one cut at the checkpoint's write (gaps between sessions are not counted)."""
    total, seen = 0.0, False
    for rec in launches:
        start = _parse_utc(rec["started_utc"])
        if start >= checkpoint_mtime:
            break
        log = Path(rec.get("log") or "")
        log = log if log.is_absolute() else (Path(rec.get("cwd") or _REPO) / log)
        end = os.path.getmtime(log) if log.is_file() else checkpoint_mtime
        total += max(0.0, min(end, checkpoint_mtime) - start)
        seen = True
    return total if seen else None


# --------------------------------------------------------------------------- compare


def _snapshot(path: Path, into: Path) -> tuple:
    """A private copy of ``path`` and its sha256, from one read: a running training replaces
    ``last.pt`` and ``best.pt`` while we score them, and hash, step and weights must be one version."""
    data = path.read_bytes()
    copy = into / f"{len(list(into.iterdir()))}_{path.name}"
    copy.write_bytes(data)
    return copy, hashlib.sha256(data).hexdigest()


def _run_config(run_dir: Path, candidates: Sequence[Path]):
    from ghoststereo.train import TrainConfig, load_checkpoint

    path = run_dir / "train_config.json"
    if path.is_file():
        return TrainConfig.from_file(str(path))
    for c in candidates:
        if c.suffix == ".pt":
            found = load_checkpoint(str(c)).get("train_config")
            if not found:
                raise ValueError(f"checkpoints: {c} holds no train_config, and {run_dir} has no train_config.json")
            return TrainConfig.from_dict(found)
    raise FileNotFoundError(f"run_dir: {run_dir} has no train_config.json and no .pt candidate to read one from")


def _synthetic_streams(d: Dict[str, Any]) -> tuple:
    """(training seed, validation seed) of a synthetic run's config dict, options' overrides included."""
    from ghoststereo.train import VAL_SEED_OFFSET

    seed = d.get("seed", 0)
    return (
        (d.get("dataset_options") or {}).get("seed", seed),
        (d.get("val_options") or {}).get("seed", seed + VAL_SEED_OFFSET),
    )


def _launch_config_path(rec: Dict[str, Any]) -> Optional[Path]:
    """The ``--config`` file a launches.jsonl record names (a path relative to the launch's folder, or a
    packaged config name), or None."""
    from ghoststereo.train import config_path

    argv = shlex.split(rec.get("command", ""))
    if "--config" not in argv[:-1]:
        return None
    ref = argv[argv.index("--config") + 1]
    cwd = str(rec.get("cwd") or _REPO)
    try:
        return Path(config_path(ref, base_dir=cwd))
    except ValueError:  # gone since the launch: the path it named
        return Path(ref) if os.path.isabs(ref) else Path(cwd) / ref


def _launch_config(rec: Dict[str, Any]) -> Optional[Dict[str, Any]]:
    """A launches.jsonl record's training config, resolved as ``train`` resolved its command line (file,
    then flags); None where the line no longer parses here."""
    from ghoststereo.train import config_from_args

    argv = shlex.split(rec.get("command", ""))
    if "train" not in argv:
        return None
    argv = argv[argv.index("train") + 1 :]
    if "--config" in argv[:-1]:
        argv[argv.index("--config") + 1] = str(_launch_config_path(rec))
    try:
        return config_from_args(argv).to_dict()
    except (Exception, SystemExit):  # argparse exits on a flag this version lacks
        return None


def _launch_val_set(rec: Dict[str, Any]) -> Dict[str, Any]:
    """The validation set a launches.jsonl record trained against; ``val_set`` None where the line no
    longer parses here."""
    from ghoststereo.train import val_set_id, val_settings

    out = {"started_utc": rec.get("started_utc"), "val_set": None, "settings": None}
    cfg = _launch_config(rec)
    if cfg is None:
        return out
    return dict(out, val_set=val_set_id(cfg), settings=val_settings(cfg))


def _check_same_validation(label: str, theirs: Dict[str, Any], cfg) -> None:
    """Refuse a candidate that trained on, or was chosen on, scenes that this comparison scores.

    The comparison scores the run's validation stream from scene ``n`` on. A candidate whose training
    and validation streams are both other seeds saw none of them. One that trained on this stream is
    refused; one validated on it must have the same settings (other sizes or options render related
    scenes) and must have been chosen on no more than the first ``n``. Only the candidate's last
    configuration is known: a checkpoint resumed across phases is checked against its last phase.
    """
    ours = cfg.to_dict()
    our_val = _synthetic_streams(ours)[1]
    their_train, their_val = _synthetic_streams(theirs) if "seed" in theirs else (None, our_val)
    if their_train == our_val and theirs.get("dataset", "synthetic") == "synthetic":
        raise ValueError(
            f"checkpoints: {label} was trained on seed {their_train}, this run's validation seed: "
            "it has seen the scenes it would be scored on"
        )
    if their_val != our_val:
        return
    from ghoststereo.train import val_settings

    mine, other = val_settings(ours), val_settings(theirs)
    for k in sorted(other.keys() - {"val_length", "val_limit", "val_root"}):  # how many scenes: checked below
        if other[k] != mine.get(k):
            raise ValueError(
                f"checkpoints: {label} was trained with {k}={theirs[k]!r}, the run with "
                f"{ours.get(k)!r}: its validation scenes are not this run's"
            )
    if "val_length" in theirs:
        limit = theirs.get("val_limit")
        chosen_on = theirs["val_length"] if limit is None else min(limit, theirs["val_length"])
        seen = ours["val_length"] if ours.get("val_limit") is None else min(ours["val_limit"], ours["val_length"])
        if chosen_on > seen:
            raise ValueError(
                f"checkpoints: {label} was validated on {chosen_on} scenes, more than this run's "
                f"{seen}: some of the fresh scenes scored here chose it"
            )


def _candidate_files(run_dir: Path, checkpoints: Sequence[str], shipped: bool) -> tuple:
    """``(paths, labels)`` of the candidates, each checked to exist and named once."""
    from ghoststereo.models import pretrained

    paths = [Path(c) if os.path.isabs(c) else run_dir / c for c in checkpoints]
    for p in paths:
        if not p.is_file():
            raise FileNotFoundError(f"checkpoints: not found: {p}")
    if shipped:
        if pretrained.shipped_checkpoint_path() is None:
            raise FileNotFoundError(f"shipped: {pretrained.SHIPPED_WEIGHTS} is not in this checkout")
        if not pretrained.SHIPPED_PROVENANCE.is_file():
            raise FileNotFoundError(
                f"shipped: {pretrained.SHIPPED_PROVENANCE} is missing; the shipped weights must "
                "come with their provenance"
            )
    if not paths and not shipped:
        raise ValueError("checkpoints: expected at least one candidate (or --shipped)")
    labels = [os.path.relpath(p, run_dir) if not os.path.isabs(c) else str(p) for c, p in zip(checkpoints, paths)]
    labels += ["shipped"] if shipped else []
    if len(set(labels)) != len(labels):
        raise ValueError(f"checkpoints: each candidate must be named once, got {labels}")
    return paths, labels


def _load_candidates(labels: Sequence[str], paths: Sequence[Path], shipped: bool, cfg) -> List[Dict[str, Any]]:
    """Each candidate's label, file, sha256, step and network, from one private copy of its file."""
    from ghoststereo.models import load_model, pretrained
    from ghoststereo.train import load_checkpoint

    candidates = []
    with tempfile.TemporaryDirectory() as tmp:
        for label, p in zip(labels, paths):
            copy, sha = _snapshot(p, Path(tmp))
            step = None
            if p.suffix == ".pt":
                ck = load_checkpoint(str(copy))
                step = ck.get("step")
                _check_same_validation(label, ck.get("train_config") or {}, cfg)
            candidates.append(
                {"label": label, "file": str(p), "sha256": sha, "step": step, "model": load_model(str(copy))}
            )
        if shipped:
            prov = json.loads(pretrained.SHIPPED_PROVENANCE.read_text())
            _check_same_validation("shipped", (prov.get("training") or {}).get("resolved_config") or {}, cfg)
            copy, sha = _snapshot(pretrained.SHIPPED_WEIGHTS, Path(tmp))
            candidates.append(
                {
                    "label": "shipped",
                    "file": str(pretrained.SHIPPED_WEIGHTS),
                    "sha256": sha,
                    "step": (prov.get("training") or {}).get("steps"),
                    "model": pretrained.load_pretrained(copy),
                }
            )
    for c in candidates:
        if int(c["model"].config.max_disp) != int(cfg.max_disp):
            raise ValueError(
                f"checkpoints: {c['label']} has max_disp {c['model'].config.max_disp}, the run {cfg.max_disp}"
            )
    return candidates


def _score_candidates(candidates, val_set, seen: int, protocol, bf16: bool) -> List[Dict[str, Any]]:
    """Per-scene EPE and D1 of every candidate on scenes ``seen..``, and its mean EPE on visible pixels."""
    from ghoststereo.data.transforms import eval_transform

    # visible pixels only, as a second view: about half the all-pixel EPE is occluded or out-of-view pixels
    scorers = [(Scorer(protocol), Scorer(protocol.with_(pixels="noc"))) for _ in candidates]
    if bf16:
        from ghoststereo.cpu import warn_if_no_native_bf16

        warn_if_no_native_bf16("compare", advice="the run's config asks for bf16, so this comparison will be slow")
    transform = eval_transform()
    scenes = ((str(i), transform(val_set[i])) for i in range(seen, len(val_set)))
    methods = [(network_predict(c["model"].eval(), bf16=bf16), pair) for c, pair in zip(candidates, scorers)]
    with torch.inference_mode():
        score_items(scenes, methods)  # each scene rendered once, scored by every candidate
    rows = []
    for c, (scorer, noc_scorer) in zip(candidates, scorers):
        del c["model"]
        c["epe_noc"] = float(np.mean([r["epe"] for r in noc_scorer.rows]))
        c["epe_per_scene"] = [float(r["epe"]) for r in scorer.rows]
        c["d1_per_scene"] = [float(r["d1"]) for r in scorer.rows]
        c["epe"] = float(np.mean(c["epe_per_scene"]))
        c["d1"] = float(np.mean(c["d1_per_scene"]))
        rows.append(c)
    return rows


def compare(
    run_dir: str | os.PathLike,
    checkpoints: Sequence[str] = ("best.pt", "last.pt"),
    shipped: bool = False,
    val_length: int = 64,
    out: str | os.PathLike | None = None,
) -> Dict[str, Any]:
    """Score candidates on ``val_length`` fresh scenes of the run's synthetic validation seed.

    The scenes are indices ``[n, n + val_length)`` of the run's validation sequence, where ``n`` is
    the number the run validated on: ``best.pt`` was chosen on those ``n``, so scoring them again
    would favour it. ``checkpoints`` are files in RUN_DIR (or absolute paths): training ``.pt``
    checkpoints or model files; ``shipped`` adds the package's shipped weights. Each candidate gets
    its mean EPE and D1, and its paired per-scene EPE difference, with the standard error, to the
    first candidate and to the best one. Writes ``out`` (default ``RUN_DIR/compare.json``).
    """
    import dataclasses

    from ghoststereo.train import build_val_set, val_protocol

    run_dir = Path(run_dir)
    if isinstance(val_length, bool) or int(val_length) != val_length or val_length < 2:
        raise ValueError(f"val_length: expected an integer >= 2 (a standard error needs two scenes), got {val_length}")
    out = Path(out) if out is not None else run_dir / "compare.json"
    if not out.parent.is_dir():
        raise FileNotFoundError(f"out: the folder {out.parent} does not exist")
    paths, labels = _candidate_files(run_dir, checkpoints, shipped)
    cfg = _run_config(run_dir, paths)
    if cfg.dataset != "synthetic" or cfg.val_dataset not in (None, "synthetic"):
        raise ValueError(
            f"run_dir: compare needs a run validated on synthetic scenes, this one trains on "
            f"{cfg.dataset!r} and validates on {cfg.val_dataset!r}"
        )
    if "length" in cfg.val_options:
        raise ValueError("val_length: the run's val_options set 'length', which would override it")
    seen = cfg.val_length if cfg.val_limit is None else min(cfg.val_limit, cfg.val_length)
    val_set = build_val_set(dataclasses.replace(cfg, val_length=seen + int(val_length), val_limit=None))
    protocol = val_protocol(cfg)

    candidates = _load_candidates(labels, paths, shipped, cfg)
    rows = _score_candidates(candidates, val_set, seen, protocol, cfg.bf16)
    best = min(rows, key=lambda r: r["epe"])
    for c in rows:
        for ref, key in ((rows[0], "first"), (best, "best")):
            diff = np.array(c["epe_per_scene"]) - np.array(ref["epe_per_scene"])
            c[f"epe_minus_{key}"] = float(diff.mean())
            c[f"epe_minus_{key}_stderr"] = float(diff.std(ddof=1) / np.sqrt(len(diff)))
    result = {
        "format": "ghoststereo-compare-1",
        "run_dir": str(run_dir),
        "created_utc": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
        "validation": {
            "seed": val_set.seed,
            "scenes": len(val_set) - seen,
            "first_scene": seen,
            "size": list(val_set.size),
            "textures": len(val_set.photos) + len(val_set.patterns),
            "run_validated_on_first": seen,
            "dtype": "bfloat16 autocast" if cfg.bf16 else "float32",
            "protocol": protocol.describe(),
        },
        "threads": torch.get_num_threads(),
        "candidates": rows,
        "best": best["label"],
        "best_sha256": best["sha256"],
    }
    out.write_text(json.dumps(result, indent=2) + "\n")
    return result


# --------------------------------------------------------------------------- export


def _selected_by(name: str, comparison: Optional[Dict[str, Any]], chosen: Optional[Dict[str, Any]]) -> str:
    if comparison is not None and chosen is not None:
        v = comparison.get("validation", {})
        n = len(comparison["candidates"])
        if comparison.get("best_sha256") == chosen.get("sha256"):
            others = [c for c in comparison["candidates"] if c.get("sha256") != chosen.get("sha256")]
            runner = min(others, key=lambda c: c["epe"]) if others else None
            margin = (
                (
                    f", {runner['epe_minus_best']:+.3f} +- {runner['epe_minus_best_stderr']:.3f} px ahead of "
                    f"{runner['label']}"
                )
                if runner
                else ""
            )
            rank = f"the lowest mean EPE ({chosen['epe']:.3f} px{margin})"
        else:
            rank = (
                f"not the lowest mean EPE ({chosen['epe']:.3f} px, {chosen['epe_minus_best']:+.3f} +- "
                f"{chosen['epe_minus_best_stderr']:.3f} px behind {comparison.get('best')})"
            )
        return (
            f"{name}: {rank} of {n} candidates on {v.get('scenes')} fresh synthetic validation scenes "
            f"(seed {v.get('seed')}, from scene {v.get('first_scene')}; release_weights compare)"
        )
    if name == "best.pt":
        return "lowest synthetic validation EPE (best.pt)"
    return f"explicitly chosen file {name}"


def _read_comparison(path: str | os.PathLike, ckpt_sha: str, ckpt_name: str) -> tuple:
    """``(comparison, chosen)``: a ``compare`` result and its entry for the checkpoint with ``ckpt_sha``."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"comparison: not found: {path}")
    try:
        comparison = json.loads(path.read_text())
    except json.JSONDecodeError as exc:
        raise ValueError(f"comparison: {path} is not JSON ({exc})") from None
    if not isinstance(comparison, dict) or comparison.get("format") != "ghoststereo-compare-1":
        raise ValueError(f"comparison: {path} is not a `release_weights compare` result (format ghoststereo-compare-1)")
    chosen = next((c for c in comparison.get("candidates", []) if c.get("sha256") == ckpt_sha), None)
    if chosen is None:
        raise ValueError(f"comparison: {path} does not score {ckpt_name} (no candidate with its sha256)")
    if not all(k in chosen for k in ("epe", "epe_minus_best", "epe_minus_best_stderr", "label")):
        raise ValueError(f"comparison: {path}'s entry for {ckpt_name} lacks its scores")
    return comparison, chosen


def _started_from(launches: List[Dict[str, Any]]) -> Optional[str]:
    """``init_weights`` of the last launch that did not resume (the one the resumes continue), as its
    command line resolved it; None when it names none."""
    for rec in reversed(launches):
        if not rec.get("resume"):
            return (_launch_config(rec) or {}).get("init_weights")
    return None


def _initialisation(
    init_weights: Optional[str], launches_cwd: Path, loaded_sha256: Optional[str] = None
) -> Optional[Dict[str, Any]]:
    """What a run that started from ``init_weights`` started from: the file's hash and, where the
    provenance beside it describes that very file, that provenance (a chain, for the steps in all).

    ``loaded_sha256``: the hash the run recorded when it loaded the file (checkpoints written
    before that record existed have none; then the file as it is at export stands in)."""
    if not init_weights:
        return None
    path = Path(init_weights)
    path = path if path.is_absolute() else launches_cwd / path
    out: Dict[str, Any] = {
        "file": init_weights,
        "sha256_loaded": loaded_sha256,
        "sha256_at_export": None,
        "provenance": None,
        "steps_total": 0,
        "note": "the run recorded the hash it loaded"
        if loaded_sha256
        else "the run recorded no hash: the file as it was at export stands in",
    }
    if not path.is_file():
        out["note"] = "the file no longer exists at export"
        return out
    out["sha256_at_export"] = _sha256(path)
    started_from = loaded_sha256 or out["sha256_at_export"]
    if started_from != out["sha256_at_export"]:
        out["note"] = "the file changed after the run loaded it; the chain stops here"
        return out
    beside = path.with_suffix(".json")
    if beside.is_file():
        prior = json.loads(beside.read_text())
        if (prior.get("weights") or {}).get("sha256") == started_from:
            training = prior.get("training") or {}
            out["provenance"] = {
                k: prior.get(k)
                for k in (
                    "created_utc",
                    "source",
                    "training",
                    "data",
                    "hardware",
                    "software",
                    "validation_curve",
                    "throughput_measurements",
                    "motorcycle",
                )
                if k in prior
            }
            out["steps_total"] = int(training.get("steps_including_initialisation", training.get("steps") or 0))
        else:
            out["note"] = f"{beside.name} describes another file (its sha256 differs); the chain stops here"
    return out


def _training_entry(launches, cfg, cfg_dict, ckpt, step: int, world: int, initialised_from, mtime: float, run_dir):
    """The provenance's ``training``: commands, configs, steps, images seen and wall time."""
    config_files = {}
    for rec in launches:
        p = _launch_config_path(rec)
        if p is not None and p.is_file():
            argv = shlex.split(rec.get("command", ""))
            config_files[argv[argv.index("--config") + 1]] = json.loads(p.read_text())
    return {
        "commands": [
            {
                k: rec.get(k)
                for k in ("command", "started_utc", "cwd", "launcher", "resume", "git_commit", "git_dirty", "torch")
            }
            for rec in launches
        ],
        "config_files_at_export": config_files,
        "resolved_config": cfg_dict,
        "steps": step,
        "steps_including_initialisation": step + (initialised_from or {}).get("steps_total", 0),
        "initialised_from": initialised_from,
        "epoch": ckpt.get("epoch"),
        "world_size": world,
        "images_seen": step * cfg.batch_size * world,
        "crop": cfg.crop,
        "wall_time_s": _wall_time(launches, run_dir, mtime),
        "wall_time_note": "from each launch to its log's last write, the last cut at the checkpoint's write; "
        "includes periodic validation and checkpointing; machine shared with other work",
        "checkpoint_written_utc": datetime.datetime.fromtimestamp(mtime, datetime.timezone.utc).isoformat(
            timespec="seconds"
        ),
    }


def _data_entry(launches, cfg, cfg_dict) -> Dict[str, Any]:
    """The provenance's ``data``: the generator's source and the training and validation scenes."""
    import ghoststereo
    from ghoststereo.train import build_train_set, build_val_set, val_set_id

    train_set = build_train_set(cfg) if cfg.dataset == "synthetic" else None
    val_set = build_val_set(cfg)
    synthetic_py = Path(ghoststereo.__file__).resolve().parent / "data" / "synthetic.py"
    return {
        "generator": "ghoststereo.data.synthetic.SyntheticStereo",
        "generator_source_sha256": _sha256(synthetic_py),
        "generator_last_commit": _git("log", "-1", "--format=%H", "--", "ghoststereo/data/synthetic.py"),
        "train": None
        if train_set is None
        else {
            "seed": train_set.seed,
            "length": len(train_set),
            "size": list(train_set.size),
            "max_disp": train_set.max_disp,
            "options": cfg.dataset_options,
            "augmentation_seed": f"SeedSequence([{cfg.seed}, epoch, index])",
        },
        "validation": None
        if val_set is None
        else {
            "seed": getattr(val_set, "seed", None),
            "length": len(val_set),
            "size": list(getattr(val_set, "size", [])),
            "limit": cfg.val_limit,
            "options": cfg.val_options,
            "val_set": val_set_id(cfg_dict),
            "metric": "per-image mean EPE over 0 < gt < max_disp, all pixels",
        },
        # each launch's validation set, by the id its log entries carry (entries written before
        # the id existed have none: they follow the launches' order)
        "validation_set_by_launch": [_launch_val_set(rec) for rec in launches],
        "test_set_note": "the Motorcycle pair is never trained on nor used to choose hyper-parameters or checkpoints",
    }


def _write_weights(model, out_dir: Path, source: str, step: int) -> tuple:
    """Save the float16 weights; ``(path, the network loaded back from them, the provenance's entry)``."""
    from ghoststereo.models import pretrained

    weights_path = out_dir / pretrained.SHIPPED_WEIGHTS.name
    pretrained.save_pretrained(
        model,
        weights_path,
        extra_metadata={
            "source_checkpoint": source,
            "step": str(step),
            "provenance": pretrained.SHIPPED_PROVENANCE.name,
        },
    )
    shipped = pretrained.load_pretrained(weights_path)
    entry = {
        "file": weights_path.name,
        "sha256": _sha256(weights_path),
        "bytes": weights_path.stat().st_size,
        "parameter_dtype_on_disk": "float16",
        "buffers_dtype_on_disk": "float32",
        "dtype_after_load": "float32",
        "parameters": sum(p.numel() for p in shipped.parameters()),
        "model_config": shipped.config.to_dict(),
    }
    return weights_path, shipped, entry


def export(
    run_dir: str | os.PathLike,
    checkpoint: str = "best.pt",
    out_dir: str | os.PathLike | None = None,
    evaluate: bool = True,
    comparison: str | os.PathLike | None = None,
) -> Dict[str, Any]:
    """Write the float16 weights and the provenance JSON from ``RUN_DIR/checkpoint``; returns the provenance.

    ``comparison``: a ``compare`` result that scored this checkpoint, recorded as the selection.
    """
    import ghoststereo
    from ghoststereo.models import load_model, pretrained
    from ghoststereo.train import TrainConfig, load_checkpoint

    run_dir = Path(run_dir)
    ckpt_path = Path(checkpoint) if os.path.isabs(checkpoint) else run_dir / checkpoint
    if not ckpt_path.is_file():
        raise FileNotFoundError(
            f"checkpoint: not found: {ckpt_path} (a ghoststereo train checkpoint directory holds last.pt and best.pt)"
        )
    out_dir = Path(out_dir) if out_dir is not None else pretrained.WEIGHTS_DIR
    mtime = os.path.getmtime(ckpt_path)
    with tempfile.TemporaryDirectory() as tmp:  # one read: the training run may replace the file meanwhile
        copy, ckpt_sha = _snapshot(ckpt_path, Path(tmp))
        ckpt = load_checkpoint(str(copy))
        model = load_model(str(copy)).eval()
    chosen = None
    if comparison is not None:
        comparison, chosen = _read_comparison(comparison, ckpt_sha, str(ckpt_path))
    cfg_dict = ckpt.get("train_config") or {}
    cfg = TrainConfig.from_dict(cfg_dict)
    world = int(ckpt.get("world_size", 1))
    step = int(ckpt["step"])
    launches = _read_jsonl(run_dir / "launches.jsonl")
    # read before the weights are written: the run may have started from the file this export replaces.
    # A resumed phase's config need not name the file the run started from; the launch that started it does.
    init_weights = cfg.init_weights or (_started_from(launches) if ckpt.get("init_weights_sha256") else None)
    initialised_from = _initialisation(
        init_weights,
        Path(launches[0].get("cwd") or _REPO) if launches else _REPO,
        loaded_sha256=ckpt.get("init_weights_sha256"),
    )
    weights_path, shipped, weights_entry = _write_weights(model, out_dir, ckpt_path.name, step)
    curve = _read_jsonl(run_dir / "log.jsonl") or list(ckpt.get("history", []))
    prov: Dict[str, Any] = {
        "format": "ghoststereo-provenance-1",
        "created_utc": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
        "weights": weights_entry,
        "source": {
            "run_dir": str(run_dir),
            "checkpoint": ckpt_path.name,
            "checkpoint_sha256": ckpt_sha,
            "selected_by": _selected_by(ckpt_path.name, comparison, chosen),
            "best_val_epe_px": ckpt.get("best_val_epe"),
            "best_step": ckpt.get("best_step"),
        },
        "training": _training_entry(launches, cfg, cfg_dict, ckpt, step, world, initialised_from, mtime, run_dir),
        "data": _data_entry(launches, cfg, cfg_dict),
        "software": {
            "ghoststereo": ghoststereo.__version__,
            "git_commit_at_export": _git("rev-parse", "HEAD"),
            "git_dirty_at_export": bool(_git("status", "--porcelain", "ghoststereo")),
            "torch": torch.__version__,
            "numpy": np.__version__,
        },
        "hardware": dict(hardware(), torch_threads_training=cfg.threads),
        "validation_curve": curve,
    }
    if comparison is not None:
        prov["source"]["comparison"] = comparison
    throughput = run_dir / "throughput.json"
    if throughput.is_file():
        prov["throughput_measurements"] = json.loads(throughput.read_text())
    if evaluate:
        prov["motorcycle"] = motorcycle_scores(shipped)
        prov["motorcycle"]["evaluated_file"] = weights_path.name
    _write_json_atomically(out_dir / pretrained.SHIPPED_PROVENANCE.name, prov)
    return prov


def _write_json_atomically(path: Path, obj) -> None:
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps(obj, indent=2, allow_nan=True) + "\n")
    os.replace(tmp, path)


# --------------------------------------------------------------------------- launch


def launch(
    run_dir: str | os.PathLike, config: str = "pretrain_synthetic", resume: bool = False, extra: Sequence[str] = ()
) -> int:
    """Start ``ghoststereo train`` detached (own session, nice 19), logging to RUN_DIR; returns its pid."""
    run_dir = Path(run_dir)
    run_dir.mkdir(parents=True, exist_ok=True)
    argv = [sys.executable, "-m", "ghoststereo", "train", "--config", config, "--checkpoint-dir", str(run_dir)]
    if resume:
        last = run_dir / "last.pt"
        if not last.is_file():
            raise FileNotFoundError(f"resume: {last} not found")
        argv += ["--resume", str(last)]
    argv += list(extra)
    n = len(_read_jsonl(run_dir / "launches.jsonl"))
    log = run_dir / ("train.log" if n == 0 else f"train.{n}.log")
    command = shlex.join(["python"] + argv[1:])
    rec = {
        "command": command,
        "started_utc": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
        "cwd": os.getcwd(),
        "log": str(log),
        "launcher": f"setsid nice -n 19 <command> > {log} 2>&1",
        "resume": str(run_dir / "last.pt") if resume else None,
        "git_commit": _git("rev-parse", "HEAD"),
        "git_dirty": bool(_git("status", "--porcelain", "ghoststereo")),
        "torch": torch.__version__,
    }
    with open(run_dir / "launches.jsonl", "a") as f:
        f.write(json.dumps(rec) + "\n")
    with open(log, "ab") as out:
        proc = subprocess.Popen(
            ["nice", "-n", "19"] + argv,
            stdout=out,
            stderr=subprocess.STDOUT,
            stdin=subprocess.DEVNULL,
            start_new_session=True,
        )
    return proc.pid


# --------------------------------------------------------------------------- command line


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="python tools/release_weights.py",
        description="Ship the weights of a synthetic pre-training run, with provenance.",
    )
    sub = p.add_subparsers(dest="cmd", required=True)
    e = sub.add_parser("export", help="write ghoststereo/weights/ghoststereo_synthetic.{safetensors,json}")
    e.add_argument("run_dir", help="the --checkpoint-dir of the training run")
    e.add_argument(
        "--checkpoint", default="best.pt", help="file in RUN_DIR (default best.pt: best synthetic validation EPE)"
    )
    e.add_argument("--out-dir", help="where to write (default: the package's weights folder)")
    e.add_argument("--no-evaluate", action="store_true", help="skip the Motorcycle scores")
    e.add_argument("--threads", type=int, help="torch threads for the evaluation")
    e.add_argument(
        "--comparison",
        help="a `compare` result (compare.json) that scored the checkpoint: recorded "
        "in the provenance as the selection",
    )
    c = sub.add_parser(
        "compare",
        help="score candidate checkpoints on a larger copy of the run's synthetic "
        "validation set (paired differences with standard errors)",
    )
    c.add_argument("run_dir")
    c.add_argument(
        "--checkpoints",
        nargs="*",
        default=["best.pt", "last.pt"],
        help="files in RUN_DIR or absolute paths (default: best.pt last.pt); the first is the reference",
    )
    c.add_argument("--shipped", action="store_true", help="add the package's shipped weights as a candidate")
    c.add_argument(
        "--val-length",
        type=int,
        default=64,
        help="fresh scenes of the run's validation seed, after the ones the run validated on (default 64)",
    )
    c.add_argument("--out", help="where to write the result (default RUN_DIR/compare.json)")
    c.add_argument("--threads", type=int, help="torch threads (default: torch's, all cores)")
    l = sub.add_parser("launch", help="start (or --resume) the training run detached, recording the command")
    l.add_argument("run_dir")
    l.add_argument(
        "--config", default="pretrain_synthetic", help="a config file or packaged name (default: pretrain_synthetic)"
    )
    l.add_argument("--resume", action="store_true", help="continue from RUN_DIR/last.pt")
    return p


def _print_comparison(res: Dict[str, Any]) -> None:
    v = res["validation"]
    print(
        f"{v['scenes']} fresh synthetic validation scenes (seed {v['seed']}, scenes {v['first_scene']}.."
        f"{v['first_scene'] + v['scenes'] - 1}, {v['size'][0]} x {v['size'][1]}); paired EPE differences"
    )
    for r in res["candidates"]:
        step = "?" if r["step"] is None else r["step"]
        print(
            f"  {r['label']:<20} step {step:>6}  EPE {r['epe']:6.3f} px  D1 {r['d1']:6.2f} %  "
            f"(visible {r['epe_noc']:6.3f} px)  "
            f"vs first {r['epe_minus_first']:+.3f} +- {r['epe_minus_first_stderr']:.3f} px  "
            f"vs best {r['epe_minus_best']:+.3f} +- {r['epe_minus_best_stderr']:.3f} px"
        )
    print(f"lowest mean EPE: {res['best']}")


def _print_export(prov: Dict[str, Any]) -> None:
    print(
        f"wrote {prov['weights']['file']} ({prov['weights']['bytes'] / 1e6:.1f} MB) from {prov['source']['checkpoint']} "
        f"at step {prov['training']['steps']}; selected by: {prov['source']['selected_by']}"
    )
    if "motorcycle" in prov:
        m = prov["motorcycle"]
        print(f"Motorcycle: {m['protocol']}")
        for key in ("ghoststereo", "ghoststereo_untrained_seed0", "sgbm_3way_filled", "sgbm_3way_holes_as_errors"):
            r = m[key]
            print(
                f"  {key:<28} EPE {r['epe_px']:7.2f} px  bad-1.0 {r['bad1.0_percent']:6.2f} %  "
                f"bad-2.0 {r['bad2.0_percent']:6.2f} %  coverage {r['coverage_percent']:5.1f} %"
            )


def main(argv: Optional[Sequence[str]] = None) -> int:
    p = _parser()
    args, extra = p.parse_known_args(argv)
    try:
        if args.cmd == "launch":
            pid = launch(args.run_dir, args.config, args.resume, extra)
            print(f"started pid {pid}; log and checkpoints in {args.run_dir}")
            return 0
        if extra:
            p.error(f"unrecognized arguments: {' '.join(extra)}")
        if args.threads:
            torch.set_num_threads(args.threads)
        if args.cmd == "compare":
            res = compare(args.run_dir, args.checkpoints, args.shipped, args.val_length, args.out)
            _print_comparison(res)
            return 0
        prov = export(
            args.run_dir, args.checkpoint, args.out_dir, evaluate=not args.no_evaluate, comparison=args.comparison
        )
    except (FileNotFoundError, ValueError) as exc:
        print(f"release_weights: error: {exc}", file=sys.stderr)
        return 2
    _print_export(prov)
    return 0


if __name__ == "__main__":
    sys.exit(main())

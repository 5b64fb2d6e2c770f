"""``ghoststereo bench``: latency of the whole network and of its three custom ops, fused vs reference.

Both paths run in the same process on the same inputs and weights (seeded, untrained: latency
does not depend on the weight values), fused and reference runs alternating. Each number is the
median of ``repeat`` timed runs after ``warmup`` untimed ones, batch 1, float32 (``bf16``: the whole
model under bfloat16 autocast, the op rows still float32), CPU, ``torch.get_num_threads()`` threads;
speedup is reference median / fused median. The paper's figures are GPU (RTX 3090) times, printed
beside ours only as the paper's claim, not as a comparable measurement.

``train=True`` adds one training step as ``ghoststereo train`` takes it (forward in train mode, the
package's two-scale loss, backward, Adam step; float32) at 256x512, batch 2 (quick: 64x128,
batch 1), fused and reference alternating; both start from the same weights and data. The
reference path swaps the three ops only: the depthwise conv3d weight gradient of the 3D blocks
is ``ops``' on both paths.

The whole-model numbers time the inference copy that predict runs, ``models.inference.
optimize_for_inference`` (BatchNorm folded into the convs, channels-last layouts, fewer copies in
the Ghost bottlenecks: exact rewrites), for both paths alike so that fused vs reference stays
like for like; ``fold=False`` (``--no-fold``) times the network as trained instead.
"""

from __future__ import annotations

import json
import os
import statistics
import sys
import time
from typing import Callable, Dict, List, Optional

__all__ = [
    "RESOLUTIONS",
    "QUICK_RESOLUTIONS",
    "TRAIN_SIZE",
    "QUICK_TRAIN_SIZE",
    "MAX_DISP",
    "FEATURE_CHANNELS",
    "GROUPS",
    "TOPK_K",
    "UPSAMPLE",
    "op_sizes",
    "SPEEDUP",
    "time_call",
    "time_interleaved",
    "bench_ops",
    "bench_model",
    "make_train_step",
    "bench_train_step",
    "thp_mode",
    "run",
    "main",
]

# The benchmarked shapes: one definition for `ghoststereo bench` and the pytest-benchmark suites in benchmarks/.
# name, height, width (padded to a multiple of 32), the paper's RTX 3090 seconds per pair
RESOLUTIONS = (("SceneFlow", 544, 960, 0.04), ("KITTI", 384, 1248, 0.037))
# --quick: about an eighth of the side (multiples of 32), for smoke tests; not the paper's sizes
QUICK_RESOLUTIONS = (("SceneFlow/8 (quick)", 64, 128, None), ("KITTI/8 (quick)", 64, 160, None))
MAX_DISP = 192
FEATURE_CHANNELS = 48
GROUPS = 8
TOPK_K = 2
UPSAMPLE = 4  # the ops run at 1/4 resolution, with MAX_DISP // 4 disparity bins
# height, width, batch of the training-step row: the training recipe's crop (quick: an eighth of the area)
TRAIN_SIZE = (256, 512, 2)
QUICK_TRAIN_SIZE = (64, 128, 1)


def op_sizes(quick: bool = False) -> Dict[str, tuple]:
    """The ops' 1/4-resolution (h, w) per benchmark size: {"sceneflow": (136, 240), "kitti": (96, 312)},
    or one quick size."""
    if quick:
        _, height, width, _ = QUICK_RESOLUTIONS[0]
        return {"quick": (height // UPSAMPLE, width // UPSAMPLE)}
    return {name.lower(): (height // UPSAMPLE, width // UPSAMPLE) for name, height, width, _ in RESOLUTIONS}


SPEEDUP = "reference median / fused median"
_THP_PATH = "/sys/kernel/mm/transparent_hugepage/enabled"


def _check_counts(repeat, warmup) -> None:
    if isinstance(repeat, bool) or not isinstance(repeat, int) or repeat < 1:
        raise ValueError(f"repeat: expected an integer >= 1, got {repeat!r}")
    if isinstance(warmup, bool) or not isinstance(warmup, int) or warmup < 0:
        raise ValueError(f"warmup: expected an integer >= 0, got {warmup!r}")


def thp_mode(path: str = _THP_PATH) -> Optional[str]:
    """The system's transparent-huge-page mode ("always", "madvise", "never"), None where the file
    is missing: the fused kernels' MADV_HUGEPAGE hint only matters under "madvise" or "always"."""
    try:
        with open(path) as f:
            text = f.read()
    except OSError:
        return None
    for word in text.split():
        if word.startswith("[") and word.endswith("]"):
            return word[1:-1]
    return text.strip() or None


def time_call(fn: Callable[[], object], repeat: int, warmup: int) -> float:
    """Median wall-clock seconds of ``fn()`` over ``repeat`` runs after ``warmup`` untimed runs."""
    _check_counts(repeat, warmup)
    for _ in range(warmup):
        fn()
    times = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return statistics.median(times)


def time_interleaved(fn_a: Callable[[], object], fn_b: Callable[[], object], repeat: int, warmup: int):
    """Median seconds of ``fn_a`` and of ``fn_b``, timed alternately (a, b, a, b, ...) so that a change
    in machine load during the run hits both paths alike instead of whichever ran second."""
    _check_counts(repeat, warmup)
    for _ in range(warmup):
        fn_a()
        fn_b()
    ta, tb = [], []
    for _ in range(repeat):
        for fn, times in ((fn_a, ta), (fn_b, tb)):
            t0 = time.perf_counter()
            fn()
            times.append(time.perf_counter() - t0)
    return statistics.median(ta), statistics.median(tb)


def _row(fused: float, ref: float) -> Dict[str, float]:
    return {"fused_s": fused, "reference_s": ref, "speedup": ref / fused if fused > 0 else float("nan")}


def bench_ops(height: int, width: int, repeat: int, warmup: int, name: str = "") -> List[dict]:
    """The three ops at the shapes the network gives them for an input of height x width."""
    import torch

    from ghoststereo import ops, reference

    g = torch.Generator().manual_seed(0)
    h, w, d = height // UPSAMPLE, width // UPSAMPLE, MAX_DISP // UPSAMPLE
    fl = torch.randn(1, FEATURE_CHANNELS, h, w, generator=g)
    fr = torch.randn(1, FEATURE_CHANNELS, h, w, generator=g)
    cost = torch.randn(1, d, h, w, generator=g)
    disp4 = torch.rand(1, 1, h, w, generator=g) * d
    weights = torch.softmax(torch.randn(1, 9, height, width, generator=g), dim=1)
    cases = [
        (
            "gwc_volume",
            f"features 1x{FEATURE_CHANNELS}x{h}x{w}, D={d}, G={GROUPS}, normalize",
            lambda m: m.gwc_volume(fl, fr, d, GROUPS, normalize=True),
        ),
        ("topk_regression", f"cost 1x{d}x{h}x{w}, k={TOPK_K}", lambda m: m.topk_regression(cost, TOPK_K)),
        (
            "context_upsample",
            f"disp 1x1x{h}x{w}, weights 1x9x{height}x{width}",
            lambda m: m.context_upsample(disp4, weights),
        ),
    ]
    rows = []
    with torch.inference_mode():
        for op, shapes, call in cases:
            fused, ref = time_interleaved(lambda c=call: c(ops), lambda c=call: c(reference), repeat, warmup)
            rows.append(
                {"op": op, "resolution": name, "height": height, "width": width, "shapes": shapes, **_row(fused, ref)}
            )
    return rows


def bench_model(
    name: str,
    height: int,
    width: int,
    paper_s: Optional[float],
    repeat: int,
    warmup: int,
    fold: bool = True,
    bf16: bool = False,
    max_disp: int = MAX_DISP,
    int8: bool = False,
) -> dict:
    import torch

    from ghoststereo.models.inference import optimize_for_inference
    from ghoststereo.models.loading import untrained_model

    models = {fused: untrained_model(max_disp, fused, seed=0) for fused in (True, False)}
    models[False].load_state_dict(models[True].state_dict())  # the same weights on both paths, whatever the seed
    if fold:
        models = {k: optimize_for_inference(m) for k, m in models.items()}
    g = torch.Generator().manual_seed(0)
    left = torch.randn(1, 3, height, width, generator=g)
    right = torch.randn(1, 3, height, width, generator=g)
    with torch.inference_mode(), torch.autocast("cpu", dtype=torch.bfloat16, enabled=bf16):
        fused, ref = time_interleaved(
            lambda: models[True](left, right), lambda: models[False](left, right), repeat, warmup
        )
    row = {
        "name": name,
        "height": height,
        "width": width,
        "max_disp": max_disp,
        **_row(fused, ref),
        "paper_rtx3090_s": paper_s,
        "inference_rewrites": fold,
        "dtype": "bfloat16 autocast" if bf16 else "float32",
    }
    if int8:
        row.update(_int8_row(models[True], left, right, repeat, warmup))
    return row


def _int8_row(float_model, left, right, repeat: int, warmup: int) -> dict:
    """The int8 copy of ``float_model`` (fused ops) against it, timed alternately in the same run."""
    import torch

    from ghoststereo.models.quantize import calibration_pairs, quantize_int8

    t0 = time.perf_counter()
    q = quantize_int8(float_model, calibration_pairs())
    calibration = time.perf_counter() - t0
    with torch.inference_mode():
        q_s, f_s = time_interleaved(lambda: q(left, right), lambda: float_model(left, right), repeat, warmup)
    return {"int8_s": q_s, "float32_s": f_s, "int8_speedup": f_s / q_s, "int8_calibration_s": calibration}


def make_train_step(use_fused_ops: bool, height: int, width: int, batch: int) -> Callable[[], float]:
    """One optimiser step of ``ghoststereo train`` as a closure: forward in train mode, the two-scale
    loss of ``losses.stereo_loss`` with TrainConfig's default weights and max_disp, backward, the
    training's Adam (``train.make_optimizer``) with TrainConfig's default lr, betas and weight decay; float32. Returns the loss. Seeded: the same weights
    and data for either value of ``use_fused_ops``. The training-only LR schedule is left out (it costs
    nothing per step)."""
    import torch

    from ghoststereo.losses import stereo_loss
    from ghoststereo.models.loading import untrained_model
    from ghoststereo.train import TrainConfig, make_optimizer

    cfg = TrainConfig()
    model = untrained_model(cfg.max_disp, use_fused_ops, seed=0).train()
    optimizer = make_optimizer(model.parameters(), cfg)
    g = torch.Generator().manual_seed(0)
    left = torch.randn(batch, 3, height, width, generator=g)
    right = torch.randn(batch, 3, height, width, generator=g)
    # disparities spread over the whole range, some at or past max_disp so the mask has work to do
    gt = torch.rand(batch, height, width, generator=g) * (cfg.max_disp * 1.05)
    valid = torch.ones(batch, height, width, dtype=torch.bool)

    def step() -> float:
        full, quarter = model(left, right)
        loss, _ = stereo_loss(full.float(), quarter.float(), gt, valid, cfg.max_disp, cfg.loss_weights)
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        optimizer.step()
        return float(loss.detach())

    return step


def bench_train_step(height: int, width: int, batch: int, repeat: int, warmup: int) -> dict:
    """Seconds per training step (:func:`make_train_step`), fused vs reference, timed alternately."""
    from ghoststereo.train import TrainConfig

    fused, ref = time_interleaved(
        make_train_step(True, height, width, batch), make_train_step(False, height, width, batch), repeat, warmup
    )
    return {
        "height": height,
        "width": width,
        "batch": batch,
        "max_disp": TrainConfig().max_disp,
        **_row(fused, ref),
        "dtype": "float32",
        "optimizer": "Adam",
        "loss": "losses.stereo_loss",
        "step": "forward (train mode) + loss + backward + Adam step",
        # what "reference" switches, so that a small training speedup is not read as the ops' whole effect
        "reference_path": "use_fused_ops=False: gwc_volume, topk_regression and context_upsample from "
        "ghoststereo.reference; the Ghost3D depthwise convs' weight gradient "
        "(models.blocks3d) calls ops.depthwise_conv3d_weight_grad on both paths",
    }


def run(
    quick: bool = False,
    threads: Optional[int] = None,
    repeat: Optional[int] = None,
    warmup: Optional[int] = None,
    model: bool = True,
    log: Callable[[str], None] = None,
    fold: bool = True,
    bf16: bool = False,
    train: bool = False,
    max_disp: int = MAX_DISP,
    int8: bool = False,
) -> dict:
    import torch

    from ghoststereo import allocator, ops
    from ghoststereo.cpu import cpu_name

    log = log or (lambda m: print(m, file=sys.stderr))
    # None means the default; 0 is a mistake, not a request for it
    repeat = (1 if quick else 5) if repeat is None else repeat
    warmup = (1 if quick else 2) if warmup is None else warmup
    _check_counts(repeat, warmup)
    if isinstance(max_disp, bool) or not isinstance(max_disp, int) or max_disp < 32 or max_disp % 32:
        raise ValueError(f"max_disp: expected a positive multiple of 32, got {max_disp!r}")
    if threads is not None:
        if isinstance(threads, bool) or not isinstance(threads, int) or threads < 1:
            raise ValueError(f"threads: expected an integer >= 1, got {threads!r}")
        torch.set_num_threads(threads)
    resolutions = QUICK_RESOLUTIONS if quick else RESOLUTIONS
    out = {
        "schema": "ghoststereo.bench/3",
        "quick": quick,
        "device": "cpu",
        "cpu": cpu_name(),
        "threads": torch.get_num_threads(),
        "dtype": "float32",
        "batch": 1,
        "torch": torch.__version__,
        "fused_ops_available": bool(ops.has_fused()),
        "warmup": warmup,
        "repeat": repeat,
        "statistic": "median",
        "speedup": SPEEDUP,
        "inference_rewrites": bool(fold),
        "malloc": allocator.state()["malloc"],
        "thp": thp_mode(),
        "thp_mem_alloc_enable": os.environ.get("THP_MEM_ALLOC_ENABLE"),
        "model_dtype": "bfloat16 autocast" if bf16 else "float32",
        "model": [],
        "ops": [],
        "train": [],
    }
    if not out["fused_ops_available"]:
        log("note: the fused C++ ops are not built here, so the 'fused' path runs the reference code too")
    if bf16 and model:
        from ghoststereo.cpu import bf16_support, warn_if_no_native_bf16

        warn_if_no_native_bf16("bench --bf16")
        out["bf16_support"] = bf16_support()
    for name, h, w, paper in resolutions:
        log(f"ops at {name} {h}x{w} ...")
        out["ops"].extend(bench_ops(h, w, repeat, warmup, name))
        if model:
            log(f"whole model at {name} {h}x{w} (fused and reference, {warmup} warm-up + {repeat} timed each) ...")
            row = bench_model(name, h, w, paper, repeat, warmup, fold=fold, bf16=bf16, max_disp=max_disp, int8=int8)
            out["model"].append(row)
    if train:
        h, w, b = QUICK_TRAIN_SIZE if quick else TRAIN_SIZE
        log(f"training step at {h}x{w}, batch {b} (fused and reference, {warmup} warm-up + {repeat} timed each) ...")
        out["train"].append(bench_train_step(h, w, b, repeat, warmup))
    return out


def format_table(res: dict) -> str:
    lines = [
        f"ghoststereo bench: CPU {res['cpu']}, {res['threads']} threads, {res['dtype']}, batch {res['batch']}, "
        f"torch {res['torch']}, median of {res['repeat']} after {res['warmup']} warm-up"
        + (
            ", model with inference rewrites (BN folded)"
            if res.get("inference_rewrites", False) and res["model"]
            else ""
        )
        + f", malloc {res.get('malloc', 'default')}"
        + (f", THP {res['thp']}" if res.get("thp") else "")
        + (
            f"; whole model in {res['model_dtype']}"
            if res["model"] and res.get("model_dtype", "float32") != "float32"
            else ""
        )
        + "".join(
            sorted(
                {
                    f"; whole model at max_disp {r['max_disp']}"
                    for r in res["model"]
                    if r.get("max_disp", MAX_DISP) != MAX_DISP
                }
            )
        )
        + ("" if res["fused_ops_available"] else "; fused ops NOT built (both columns run the reference code)")
    ]
    if res["model"]:
        lines += [
            "",
            f"{'whole model':<22} {'input':>10} {'fused s':>9} {'reference s':>12} {'speedup':>8} "
            f"{'paper, RTX 3090 GPU s':>22}",
        ]
        for r in res["model"]:
            paper = "-" if r["paper_rtx3090_s"] is None else f"{r['paper_rtx3090_s']:.3f}"
            lines.append(
                f"{r['name']:<22} {r['height']:>4}x{r['width']:<5} {r['fused_s']:>9.3f} "
                f"{r['reference_s']:>12.3f} {r['speedup']:>7.2f}x {paper:>22}"
                + (
                    f"  int8 {r['int8_s']:.3f} s: {r['int8_speedup']:.2f}x float32 in the same run"
                    if "int8_s" in r
                    else ""
                )
            )
    if res.get("train"):
        lines += [
            "",
            f"{'training step':<22} {'input':>10} {'batch':>5} {'fused s':>9} {'reference s':>12} {'speedup':>8}",
        ]
        for r in res["train"]:
            lines.append(
                f"{'float32, Adam':<22} {r['height']:>4}x{r['width']:<5} {r['batch']:>5} {r['fused_s']:>9.3f} "
                f"{r['reference_s']:>12.3f} {r['speedup']:>7.2f}x"
            )
    lines += ["", f"{'op':<18} {'at':<20} {'fused ms':>9} {'reference ms':>13} {'speedup':>8}  shapes"]
    for r in res["ops"]:
        lines.append(
            f"{r['op']:<18} {r['resolution']:<20} {1e3 * r['fused_s']:>9.2f} {1e3 * r['reference_s']:>13.2f} "
            f"{r['speedup']:>7.2f}x  {r['shapes']}"
        )
    lines += ["", f"speedup = {res.get('speedup', SPEEDUP)}"]
    return "\n".join(lines)


def main(
    as_json: bool = False,
    quick: bool = False,
    threads: Optional[int] = None,
    repeat: Optional[int] = None,
    warmup: Optional[int] = None,
    model: bool = True,
    fold: bool = True,
    bf16: bool = False,
    train: bool = False,
    max_disp: int = MAX_DISP,
    int8: bool = False,
) -> int:
    res = run(
        quick=quick,
        threads=threads,
        repeat=repeat,
        warmup=warmup,
        model=model,
        fold=fold,
        bf16=bf16,
        train=train,
        max_disp=max_disp,
        int8=int8,
    )
    if as_json:
        print(json.dumps(res))
    else:
        print(format_table(res))
    return 0

"""Print the fused-vs-reference ratios of pytest-benchmark JSON files as markdown.

    pytest benchmarks/ --benchmark-enable --benchmark-json=bench.json
    THP_MEM_ALLOC_ENABLE=1 pytest benchmarks/ --benchmark-enable --benchmark-json=bench_thp.json
    python -m benchmarks.report bench.json [bench_thp.json ...]

Rows are paired by extra_info (impl, op, mode, size, dtype), which bench_ops.py and bench_model.py
set. Times are medians in ms (``--stat min`` for the fastest round, the better estimate when the
cores are shared and rounds are slowed by other processes; the suites give both sides the same
round count, printed per row, so that the minimum of either has the same chances); the ratio is
reference / fused (higher is better). A run with the quick sizes gets no met / MISSED verdicts:
its tiny inputs say nothing about the targets, which are for the full sizes.
"""

from __future__ import annotations

import argparse
import json
from collections import defaultdict

TARGETS = {
    ("gwc_volume (normalize)", "fwd"): 6.0,
    ("gwc_volume (normalize)", "fwdbwd"): 25.0,
    ("topk_regression (k=2)", "fwd"): 5.0,
    ("topk_regression (k=2)", "fwdbwd"): 5.0,
    ("context_upsample (x4)", "fwd"): 3.0,
    ("context_upsample (x4)", "fwdbwd"): 3.0,
}
FLOOR_TARGET = 1.5
_PASSES = {
    "fwd": "forward",
    "fwdbwd": "forward+backward",
    "wgrad": "weight gradient",
    "infer": "inference",
    "train": "training step",
}


def _unset(value, none: str = "unset"):
    return none if value is None else value


def _conditions(data: dict) -> str:
    m = data.get("machine_info", {})
    cpu = m.get("cpu", {}).get("brand_raw", m.get("processor", "?"))
    fused = m.get("ghoststereo_fused", "?")
    if fused is False:
        fused = "False (the fused side ran the reference code)"
    return (
        f"{cpu}, torch {m.get('torch', '?')}, {m.get('torch_threads', '?')} threads, "
        f"fused ops built: {fused}, THP {_unset(m.get('thp', '?'), 'unknown')}, "
        f"THP_MEM_ALLOC_ENABLE={_unset(m.get('thp_mem_alloc_enable', '?'))}, malloc {m.get('malloc', '?')}"
        + (", QUICK sizes (no verdicts)" if m.get("quick") else "")
    )


def table(data: dict, stat: str = "median") -> str:
    quick = bool(data.get("machine_info", {}).get("quick"))
    rows = defaultdict(dict)
    rounds = defaultdict(dict)
    floors = {}
    for b in data["benchmarks"]:
        info = b.get("extra_info", {})
        if "impl" not in info:
            continue
        ms = b["stats"][stat] * 1e3
        if info["impl"] == "floor":
            floors[(info["size"], info.get("pages", "default"))] = (ms, b["stats"].get("rounds", "?"))
            continue
        key = (info["op"], info["mode"], info["size"], info.get("dtype", "float32"))
        rows[key][info["impl"]] = ms
        rounds[key][info["impl"]] = b["stats"].get("rounds", "?")
    lines = [
        f"Conditions: {_conditions(data)}; statistic: {stat} of the rounds",
        "",
        "| op | size | dtype | pass | reference ms | fused ms | rounds (reference / fused) | reference / fused "
        "| target |",
        "|---|---|---|---|---:|---:|---:|---:|---|",
    ]
    for key, r in sorted(rows.items()):
        if "fused" not in r or "reference" not in r:
            continue
        op, mode, size, dtype = key
        ratio = r["reference"] / r["fused"]
        target = TARGETS.get((op, mode)) if dtype == "float32" else None
        if target is None:
            verdict = ""
        elif quick:
            verdict = f">= {target:g}x (full sizes only)"
        else:
            verdict = f">= {target:g}x: {'met' if ratio >= target else 'MISSED'}"
        n = rounds[key]
        lines.append(
            f"| {op} | {size} | {dtype} | {_PASSES.get(mode, mode)} | {r['reference']:.2f} | "
            f"{r['fused']:.2f} | {n['reference']} / {n['fused']} | {ratio:.1f}x | {verdict} |"
        )
    against = [(k, r) for k, r in sorted(rows.items()) if "fused" in r and "onednn" in r]
    if against:
        # ops.narrow_conv3d replaces oneDNN's conv in the inference copy: that ratio is the one it is kept for
        lines += [
            "",
            "| op | size | pass | oneDNN ms | fused ms | rounds (oneDNN / fused) | oneDNN / fused |",
            "|---|---|---|---:|---:|---:|---:|",
        ]
        for key, r in against:
            op, mode, size, _ = key
            n = rounds[key]
            lines.append(
                f"| {op} | {size} | {_PASSES.get(mode, mode)} | {r['onednn']:.2f} | {r['fused']:.2f} | "
                f"{n['onednn']} / {n['fused']} | {r['onednn'] / r['fused']:.2f}x |"
            )
    if floors:
        lines += [
            "",
            "| gwc forward vs write floor | size | floor ms | fused (normalize) ms | rounds (floor / fused) "
            f"| fused / floor | target <= {FLOOR_TARGET:g}x |",
            "|---|---|---:|---:|---:|---:|---|",
        ]
        for (size, pages), (floor, floor_rounds) in sorted(floors.items()):
            key = ("gwc_volume (normalize)", "fwd", size, "float32")
            fused = rows.get(key, {}).get("fused")
            if fused is None:
                continue
            ratio = fused / floor
            what = "empty(n).fill_(0)" if pages == "default" else "empty(n), MADV_HUGEPAGE, fill_(0)"
            verdict = "(full sizes only)" if quick else ("met" if ratio <= FLOOR_TARGET else "MISSED")
            lines.append(
                f"| {what} | {size} | {floor:.2f} | {fused:.2f} | {floor_rounds} / {rounds[key]['fused']} "
                f"| {ratio:.2f}x | {verdict} |"
            )
    return "\n".join(lines)


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("json", nargs="+", help="pytest-benchmark JSON files (--benchmark-json)")
    parser.add_argument(
        "--stat",
        default="median",
        choices=["median", "min", "mean"],
        help="pytest-benchmark statistic to compare (default: median)",
    )
    args = parser.parse_args(argv)
    for path in args.json:
        with open(path) as f:
            data = json.load(f)
        print(f"### {path}\n")
        print(table(data, args.stat))
        print()


if __name__ == "__main__":
    main()

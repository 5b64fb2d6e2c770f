"""Print the fused-vs-reference ratios of pytest-benchmark JSON files as markdown.

    pytest benchmarks/ --benchmark-json=bench.json
    THP_MEM_ALLOC_ENABLE=1 pytest benchmarks/ --benchmark-json=bench_thp.json
    python -m benchmarks.report bench.json [bench_thp.json ...]

Times are medians in ms (``--stat min`` for the fastest round, the better estimate when the
cores are shared and rounds are slowed by other processes); the ratio is reference / fused
(higher is better).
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


def _conditions(data: dict) -> str:
    m = data.get("machine_info", {})
    cpu = m.get("cpu", {}).get("brand_raw", m.get("processor", "?"))
    return (f"{cpu}, torch {m.get('torch', '?')}, {m.get('torch_threads', '?')} threads, "
            f"THP_MEM_ALLOC_ENABLE={m.get('thp_mem_alloc_enable', '?')}, malloc {m.get('malloc', '?')}, float32"
            + (", QUICK sizes" if m.get("quick") else ""))


def table(data: dict, stat: str = "median") -> str:
    rows = defaultdict(dict)
    floors = {}
    for b in data["benchmarks"]:
        info = b.get("extra_info", {})
        if "impl" not in info:
            continue
        median_ms = b["stats"][stat] * 1e3
        if info["impl"] == "floor":
            floors[(info["size"], info.get("pages", "default"))] = median_ms
        else:
            rows[(info["op"], info["mode"], info["size"])][info["impl"]] = median_ms
    lines = [f"Conditions: {_conditions(data)}; statistic: {stat} of the rounds", "",
             "| op | size | pass | reference ms | fused ms | reference / fused | target |",
             "|---|---|---|---:|---:|---:|---|"]
    for (op, mode, size), r in sorted(rows.items()):
        if "fused" not in r or "reference" not in r:
            continue
        ratio = r["reference"] / r["fused"]
        target = TARGETS.get((op, mode))
        verdict = "" if target is None else (f">= {target:g}x: {'met' if ratio >= target else 'MISSED'}")
        lines.append(f"| {op} | {size} | {'forward' if mode == 'fwd' else 'forward+backward'} | "
                     f"{r['reference']:.2f} | {r['fused']:.2f} | {ratio:.1f}x | {verdict} |")
    if floors:
        lines += ["", "| gwc forward vs write floor | size | floor ms | fused (normalize) ms | fused / floor | "
                      f"target <= {FLOOR_TARGET:g}x |", "|---|---|---:|---:|---:|---|"]
        for (size, pages), floor in sorted(floors.items()):
            fused = rows.get(("gwc_volume (normalize)", "fwd", size), {}).get("fused")
            if fused is None:
                continue
            ratio = fused / floor
            what = "empty(n).fill_(0)" if pages == "default" else "empty(n), MADV_HUGEPAGE, fill_(0)"
            lines.append(f"| {what} | {size} | {floor:.2f} | {fused:.2f} | {ratio:.2f}x | "
                         f"{'met' if ratio <= FLOOR_TARGET else 'MISSED'} |")
    return "\n".join(lines)


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("json", nargs="+", help="pytest-benchmark JSON files (--benchmark-json)")
    parser.add_argument("--stat", default="median", choices=["median", "min", "mean"],
                        help="pytest-benchmark statistic to compare (default: median)")
    args = parser.parse_args(argv)
    for path in args.json:
        with open(path) as f:
            data = json.load(f)
        print(f"### {path}\n")
        print(table(data, args.stat))
        print()


if __name__ == "__main__":
    main()

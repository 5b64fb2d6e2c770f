"""The shifted synthetic table of docs/ADAPT.md from shifted4_0.json and shifted4_16.json.

python experiments/adapt4/summarize_shifted4.py
"""

import json
import math

rows = []
for f in ("experiments/adapt4/shifted4_0.json", "experiments/adapt4/shifted4_16.json"):
    rows += json.load(open(f))["rows"]
names = [
    ("unadapted", "unadapted"),
    ("unadapted_fused", "unadapted, fused with the kept labels"),
    ("adapted", "adapt, the defaults (60 steps), network alone"),
    ("adapted_fused", "`predict --adapt` (the defaults, fused)"),
    ("sgbm_raw", "SGBM_3WAY raw (numDisparities 64; holes count)"),
    ("sgbm_filled", "SGBM_3WAY + hole filling"),
]
print(f"{len(rows)} scenes\n")
print("| method | bad-1.0 % | bad-2.0 % | EPE px |\n|---|---|---|---|")
for k, label in names:
    m = {q: sum(r[k][q] for r in rows) / len(rows) for q in ("bad1", "bad2", "epe")}
    print(f"| {label} | {m['bad1']:.2f} | {m['bad2']:.2f} | {m['epe']:.2f} |")
for k in ("adapted", "adapted_fused"):
    d = [r[k]["epe"] - r["unadapted"]["epe"] for r in rows]
    mean = sum(d) / len(d)
    se = math.sqrt(sum((x - mean) ** 2 for x in d) / (len(d) - 1) / len(d))
    worst = max(range(len(d)), key=lambda i: d[i])
    print(
        f"\n{k} - unadapted EPE: mean {mean:+.3f} px (SE {se:.3f}), lower on {sum(x < 0 for x in d)} of {len(d)}; "
        f"largest rise scene {rows[worst]['scene']}: {rows[worst]['unadapted']['epe']:.2f} -> {rows[worst][k]['epe']:.2f}"
    )
secs = [r["adapted"]["seconds"] for r in rows]
print(
    f"\nadapt seconds per scene: median {sorted(secs)[len(secs) // 2]:.1f}, step {sum(r['adapted']['step_s'] for r in rows) / len(rows):.2f} s"
)

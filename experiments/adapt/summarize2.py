"""The second round's shifted-scene table: shifted2_n60_*.json (60 steps, plan2.md) beside the first round's
shifted_*.json (20 steps) on the same evaluation scenes (seed 1000).

python experiments/adapt/summarize2.py
"""

import glob
import json
import math

import numpy as np

new = {
    r["scene"]: r
    for f in sorted(glob.glob("experiments/adapt/shifted2_n60_*.json"))
    for r in json.load(open(f))["rows"]
}
old = {r["scene"]: r for f in sorted(glob.glob("experiments/adapt/shifted_*.json")) for r in json.load(open(f))["rows"]}
scenes = sorted(s for s in new if s in old)
print(f"{len(scenes)} scenes: {scenes}")
rows = {
    "unadapted": [new[s]["unadapted"] for s in scenes],
    "adapt 20 (plan.md)": [old[s]["adapted"] for s in scenes],
    "adapt 60 (plan2.md)": [new[s]["adapted"] for s in scenes],
    "SGBM_3WAY raw": [new[s]["sgbm_raw"] for s in scenes],
    "SGBM_3WAY filled": [new[s]["sgbm_filled"] for s in scenes],
}
print("| method | bad-1.0 % | bad-2.0 % | EPE px |\n|---|---|---|---|")
for k, v in rows.items():
    m = {q: float(np.mean([x[q] for x in v])) for q in ("bad1", "bad2", "epe")}
    print(
        f"| {k} | {m['bad1']:.2f} | {m['bad2']:.2f} | {m['epe']:.2f} |"
        if math.isfinite(m["epe"])
        else f"| {k} | {m['bad1']:.2f} | {m['bad2']:.2f} | inf |"
    )
d = np.array([new[s]["adapted"]["epe"] - old[s]["adapted"]["epe"] for s in scenes])
print(
    f"EPE 60 - 20: mean {d.mean():+.3f} px (SE {d.std(ddof=1) / math.sqrt(len(d)):.3f}), lower on {(d < 0).sum()} "
    f"of {len(d)}, higher on {(d > 0).sum()}; worst {scenes[int(d.argmax())]} ({d.max():+.2f})"
)
u = np.array([new[s]["adapted"]["epe"] - new[s]["unadapted"]["epe"] for s in scenes])
print(f"EPE 60 - unadapted: mean {u.mean():+.3f} px, lower on {(u < 0).sum()} of {len(u)}")
print("selected steps:", [new[s]["adapted"]["selected"] for s in scenes])
print("seconds per scene, mean:", round(float(np.mean([new[s]["adapted"]["seconds"] for s in scenes])), 1))

"""Markdown tables from the raw JSON of motorcycle.py, shifted.py and collapse.py (prints to stdout)."""

import glob
import json
import math

import numpy as np

root = "experiments/adapt"


def f(v, nd=2):
    return "n/a" if v is None or (isinstance(v, float) and not math.isfinite(v)) else f"{v:.{nd}f}"


try:
    m = json.load(open(f"{root}/motorcycle.json"))
    print(f"### Motorcycle ({m['image']}); {m['hardware']['cpu']}, {m['hardware']['torch_threads']} torch thread(s)\n")
    print("| method | bad-1.0 % | bad-2.0 % | EPE px | time per pair s |")
    print("|---|---|---|---|---|")
    names = [
        ("unadapted", "shipped weights, unadapted"),
        ("adapt_5", "predict --adapt 5"),
        ("adapt_20", "predict --adapt 20 (default)"),
        ("adapt_50", "predict --adapt 50"),
        ("sgbm_3way_raw", "SGBM_3WAY raw (holes count as errors)"),
        ("sgbm_3way_filled", "SGBM_3WAY + hole filling"),
    ]
    for k, title in names:
        r = m["rows"].get(k)
        if r is None:
            continue
        t = r.get("seconds_pair", r.get("seconds"))
        extra = f" (kept step {r['selected_step']})" if "selected_step" in r else ""
        print(f"| {title}{extra} | {f(r['bad1'])} | {f(r['bad2'])} | {f(r['epe'])} | {f(t, 1)} |")
    if "adapt_report" in m:
        a = m["adapt_report"]
        print(
            f"\nadaptation: {f(a['seconds_per_step'])} s per step (crop 256 x 512), preparation (network guess for "
            f"the proxy range + SGBM twice) {f(a['seconds_prepare'])} s; proxy {a['proxy']}"
        )
        print("held-out loss:", ", ".join(f"{v['step']}: {v['held_out']:.4f}" for v in a["validation"]))
    if "step_time_fused_vs_reference" in m:
        t = m["step_time_fused_vs_reference"]
        print(
            f"\nstep time, same run: fused {f(t['fused']['seconds_per_step'])} s, reference "
            f"{f(t['reference']['seconds_per_step'])} s (ratio {t['reference']['seconds_per_step'] / t['fused']['seconds_per_step']:.2f})"
        )
except FileNotFoundError:
    print("(no motorcycle.json)")

rows = []
for p in sorted(glob.glob(f"{root}/shifted_*.json")):
    rows += json.load(open(p))["rows"]
if rows:
    print(f"\n### Shifted synthetic scenes: {len(rows)} scenes, 128 x 256, seed 1000, adapt N = 20 (defaults)\n")
    print("| method | bad-1.0 % | bad-2.0 % | EPE px |")
    print("|---|---|---|---|")
    for k, title in (
        ("unadapted", "unadapted"),
        ("adapted", "adapt 20"),
        ("sgbm_raw", "SGBM_3WAY raw"),
        ("sgbm_filled", "SGBM_3WAY filled"),
    ):
        vals = {m_: np.mean([r[k][m_] for r in rows]) for m_ in ("bad1", "bad2", "epe")}
        print(f"| {title} | {f(vals['bad1'])} | {f(vals['bad2'])} | {f(vals['epe'])} |")
    d = np.array([r["adapted"]["epe"] - r["unadapted"]["epe"] for r in rows])
    print(
        f"\nEPE change adapted - unadapted: mean {d.mean():+.3f} px, SE {d.std(ddof=1) / np.sqrt(len(d)) if len(d) > 1 else float('nan'):.3f}, "
        f"better on {int((d < 0).sum())} of {len(d)}, worst {d.max():+.3f}; mean seconds per scene "
        f"{np.mean([r['adapted']['seconds'] for r in rows]):.1f}, per step {np.mean([r['adapted']['step_s'] for r in rows]):.2f}; "
        f"kept step 0 (start weights) on {sum(r['adapted']['selected'] == 0 for r in rows)}"
    )

for p in sorted(glob.glob(f"{root}/collapse_*.json")):
    c = json.load(open(p))
    print(
        f"\n### Collapse study, tuning scene {c['scene']} (seed {c['seed']}), proxy weight {c['config']['proxy_weight']}\n"
    )
    u = c["unadapted"]
    print(f"unadapted: EPE {f(u['epe'])}, bad-2 {f(u['bad2'])} %\n")
    print("| N | raw EPE | raw bad-2 % | selected EPE | selected bad-2 % | kept step |")
    print("|---|---|---|---|---|---|")
    for n, e in sorted(c["points"].items(), key=lambda kv: int(kv[0])):
        print(
            f"| {n} | {f(e['raw']['epe'])} | {f(e['raw']['bad2'])} | {f(e['selected']['epe'])} | "
            f"{f(e['selected']['bad2'])} | {e['selected_step']} |"
        )

"""Prints the fourth round's tuning table from tune4_*.json: per candidate and N, the mean bad-2.0 / EPE over the
five real tuning pairs (the adapted network alone, and fused with the kept proxy labels where measured), and the
per-pair bad-2.0. Candidates stopped before their fifth pair are marked partial.

python experiments/adapt4/summarize4.py
"""

import glob
import json
import os

PAIRS = ["tsukuba", "cones", "teddy", "art", "aloe"]


def row(name, pairs, key):
    have = [p for p in PAIRS if p in pairs and key in pairs[p]]
    if not have:
        return None
    b2 = [pairs[p][key]["bad2"] for p in have]
    epe = [pairs[p][key]["epe"] for p in have]
    part = "" if len(have) == len(PAIRS) else f" (partial: {len(have)} pairs)"
    per = " / ".join(f"{v:.2f}" for v in b2)
    return f"| {name}{part} | {key} | {sum(b2) / len(b2):.2f} | {sum(epe) / len(epe):.3f} | {per} |"


def main():
    print("| candidate | N | mean bad-2.0 % | mean EPE px | bad-2.0 per pair (" + ", ".join(PAIRS) + ") |")
    print("|---|---|---|---|---|")
    base = json.load(open("experiments/adapt4/baseline.json"))["pairs"]
    for k in ("unadapted", "sgbm_3way_raw", "sgbm_3way_filled"):
        print(row("baseline", base, k))
    proto = "experiments/adapt4/guided_proto.json"
    if os.path.exists(proto):
        g = json.load(open(proto))
        print(row("unadapted fused with the kept labels", {p: g[p] for p in PAIRS}, "replace"))
    for f in sorted(glob.glob("experiments/adapt4/tune4_*.json")):
        d = json.load(open(f))
        pairs = d["pairs"]
        keys = [k for k in next(iter(pairs.values())) if k[0].isdigit()]
        for k in sorted(keys, key=lambda s: (int(s.split("_")[0]), s)):
            r = row(d["candidate"], pairs, k)
            if r:
                print(r)


if __name__ == "__main__":
    main()

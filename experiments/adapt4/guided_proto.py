"""Prototype: guided cost volume (Poggi et al., CVPR 2019) with the adaptation's own proxy labels as hints,
on the five real tuning pairs (never Motorcycle). Not the package's code; it measures whether the idea pays.

python experiments/adapt4/guided_proto.py OUT.json [threads]
"""

import json
import sys

sys.path.insert(0, "experiments/adapt")
sys.path.insert(0, "experiments/adapt4")
import numpy as np
import torch
import torch.nn.functional as F

torch.set_num_threads(int(sys.argv[2]) if len(sys.argv) > 2 else 1)
import realpairs  # noqa: E402
from common import finite_gt_scores as score  # noqa: E402

from ghoststereo import classical  # noqa: E402
from ghoststereo.adapt import AdaptConfig, kept_proxy_labels  # noqa: E402
from ghoststereo.data.transforms import unpad  # noqa: E402
from ghoststereo.models import load_pretrained  # noqa: E402
from ghoststereo.models.ghost_stereo import _at_least_float32, prepare_pair  # noqa: E402


def quarter_hints(hints, pads, frac=0.5):
    """full-res hints (+inf unknown) -> (valid, h4 in bins) at 1/4 resolution of the padded pair."""
    t, b, l, r = pads
    h = torch.from_numpy(np.pad(hints, ((t, b), (l, r)), constant_values=np.inf))[None, None]
    v = torch.isfinite(h).float()
    s = F.avg_pool2d(torch.nan_to_num(h, posinf=0.0) * v, 4)
    n = F.avg_pool2d(v, 4)
    return (n >= frac).float()[:, 0], (s / n.clamp_min(1e-6))[:, 0] / 4


def guided_forward(m, left, right, valid4, h4, where, k, w):
    b = 1
    both = torch.cat([left, right], 0)
    feats = m.decoder(m.encoder(both))
    stem2, stem4 = m.stem(both)
    fused = torch.cat([feats[0], stem4], 1)
    match = m.descriptor(fused)
    f = m._ops
    vol = f.gwc_volume(match[:b], match[b:], m.config.num_bins, m.config.groups, normalize=True).contiguous()
    D = vol.shape[2]
    bins = torch.arange(D, dtype=torch.float32)[None, :, None, None]
    g = torch.exp(-((bins - h4[:, None]) ** 2) / (2 * w * w))  # (1, D, h, w)
    vmask = valid4[:, None]
    if where == "volume":
        vol = vol * (1 - vmask + vmask * k * g)[:, None]
    fl = fused[:b]
    vol = m.cve(vol, fl)
    cost = m.cva(vol, [x[:b] for x in feats]).squeeze(1).contiguous()
    if where == "cost":
        cost = cost + vmask * k * (g - 1)
    disp4 = f.topk_regression(_at_least_float32(cost), m.config.k)
    return m.head.upsample(m.head(fl, stem2[:b]), (disp4,), f)[0].squeeze(1) * 4


def main():
    model = load_pretrained().eval()
    cfg = AdaptConfig(proxy_ambiguity=0.5)
    res = {}
    variants = [("volume", 10, 1), ("volume", 10, 2), ("volume", 3, 1), ("cost", 5, 1), ("cost", 20, 1), ("cost", 5, 2)]
    for name, (left, right, gt) in realpairs.all_pairs().items():
        ref = model.infer(left, right)
        p, _ = kept_proxy_labels(model, left, right, cfg, reference=ref)
        rows = {"unadapted": score(ref, gt), "hints_only": score(np.where(np.isfinite(p), p, np.nan), gt)}
        rows["replace"] = score(np.where(np.isfinite(p), p, ref), gt)
        sg = classical.sgbm(left, right, max_disp=96, block_size=5, mode="3way")
        rows["sgbm_filled"] = score(classical.fill_holes(sg), gt)
        pair, pads = prepare_pair(left, right, model.config.max_disp)
        valid4, h4 = quarter_hints(p, pads)
        with torch.no_grad():
            for where, k, w in variants:
                d = guided_forward(model, pair[0:1], pair[1:2], valid4, h4, where, k, w)
                rows[f"{where}_k{k}_w{w}"] = score(unpad(d, pads)[0].numpy(), gt)
        res[name] = rows
        print(
            name,
            {k: (round(v["bad2"], 2), round(v["epe"], 3), round(v["coverage"], 1)) for k, v in rows.items()},
            flush=True,
        )
    res["mean"] = {
        k: {m: float(np.mean([res[n][k][m] for n in realpairs.PAIRS])) for m in ("bad2", "epe")} for k in rows
    }
    print("mean", {k: (round(v["bad2"], 2), round(v["epe"], 3)) for k, v in res["mean"].items()})
    json.dump(res, open(sys.argv[1], "w"), indent=1)


if __name__ == "__main__":
    main()

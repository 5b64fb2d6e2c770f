"""Parameter and multiply-accumulate counts of GhostStereo, per part.

MACs come from ``torch.utils.flop_counter.FlopCounterMode`` (convolutions, transposed
convolutions, matmuls; FLOPs / 2) on a meta-device copy of the network, so counting costs no
compute. Element-wise work (BN, activations, the cost volume, regression and upsampling ops)
is not included, as is usual for MAC counts. The encoder, decoder and stem run on both views
(their MACs count both); the other parts run once.

``python -m ghoststereo.models.counting`` prints the table for every variant at 544 x 960.
"""

from __future__ import annotations

import argparse
from typing import Dict

import torch
from torch.utils.flop_counter import FlopCounterMode

from ghoststereo.models.ghost_stereo import VARIANTS, GhostStereo, GhostStereoConfig

__all__ = ["PARTS", "parameter_counts", "mac_counts", "count_table"]

PARTS = ("encoder", "decoder", "stem", "descriptor", "cve", "cva", "head")


def parameter_counts(model: GhostStereo) -> Dict[str, int]:
    """Trainable parameters per part, plus ``"total"``."""
    counts = {p: sum(t.numel() for t in getattr(model, p).parameters()) for p in PARTS}
    counts["total"] = sum(t.numel() for t in model.parameters())
    if counts["total"] != sum(counts[p] for p in PARTS):
        raise RuntimeError("parameter_counts: some parameters belong to no part; update PARTS")
    return counts


def mac_counts(
    config: GhostStereoConfig | GhostStereo, height: int = 544, width: int = 960, batch: int = 1
) -> Dict[str, int]:
    """MACs per part for one forward pass at ``height`` x ``width`` (multiples of 32), plus ``"total"``."""
    if isinstance(config, GhostStereo):
        config = config.config
    cfg = GhostStereoConfig.from_dict({**config.to_dict(), "use_fused_ops": False})
    with torch.device("meta"):
        model = GhostStereo(cfg).eval()
        left = torch.empty(batch, 3, height, width)
    counter = FlopCounterMode(display=False, depth=2)
    with torch.no_grad(), counter:
        model(left, left.clone())
    per_module = counter.get_flop_counts()
    counts = {}
    for p in PARTS:
        key = f"GhostStereo.{p}"
        counts[p] = int(sum(per_module.get(key, {}).values())) // 2
    counts["total"] = int(counter.get_total_flops()) // 2
    return counts


def count_table(config: GhostStereoConfig | None = None, height: int = 544, width: int = 960) -> str:
    """Markdown table: parameters and MACs per part."""
    config = GhostStereoConfig() if config is None else config
    params = parameter_counts(GhostStereo(config))
    macs = mac_counts(config, height, width)
    lines = [f"| part ({config.variant}) | parameters | GMACs @ {height}x{width} |", "|---|---:|---:|"]
    for p in PARTS + ("total",):
        lines.append(f"| {p} | {params[p] / 1e6:.3f} M | {macs[p] / 1e9:.2f} |")
    return "\n".join(lines)


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--height", type=int, default=544)
    parser.add_argument("--width", type=int, default=960)
    parser.add_argument("--variant", choices=sorted(VARIANTS), nargs="*", default=["full", "cva", "cve", "baseline"])
    args = parser.parse_args(argv)
    for v in args.variant:
        print(count_table(GhostStereoConfig(variant=v), args.height, args.width))
        print()


if __name__ == "__main__":
    main()

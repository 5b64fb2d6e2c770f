"""``ghoststereo export``: the network as an ONNX graph of plain tensor ops.

The graph uses the reference op path (``use_fused_ops=False``: no custom C++ ops) and PyTorch's
own 3-D convolution (``conv3d_onednn=False``) in the default memory layout
(``channels_last_3d=False`` where the config has it), so any ONNX runtime can run it. Inputs ``left``
and ``right`` are (1, 3, H, W) float32, RGB in [0, 1] then ImageNet-normalised
(``ghoststereo.data.transforms.normalize``), H and W multiples of 32 (pad at the top and the right
with ``pad_to_multiple`` and crop the output back); output ``disparity`` is (1, H, W) float32 px.
The input size is fixed at export time.
"""

from __future__ import annotations

import dataclasses
import io as _io
import os
import sys
import warnings
from pathlib import Path
from typing import Optional

__all__ = ["export_model", "export_onnx", "onnx_op_types"]

_CPU_ONLY_SWITCHES = ("use_fused_ops", "conv3d_onednn", "channels_last_3d")


def export_model(checkpoint: Optional[str] = None, max_disp: Optional[int] = None):
    """The eval-mode network on the plain-tensor path: ``checkpoint``, else the shipped weights, else seeded untrained ones."""
    from ghoststereo import predict
    from ghoststereo.models import GhostStereo, GhostStereoConfig

    src = predict.build_model(checkpoint, max_disp, "cpu")
    # CPU-speed switches that have no ONNX meaning (custom ops, oneDNN calls, memory layouts) go off;
    # each is looked up so that a config without it still exports
    off = {k: False for k in _CPU_ONLY_SWITCHES if hasattr(src.config, k)}
    cfg = dataclasses.replace(src.config, **off)
    model = GhostStereo(cfg)
    model.load_state_dict(src.state_dict())
    return model.eval()


def onnx_op_types(path) -> list:
    import onnx

    return sorted({n.op_type for n in onnx.load(str(path)).graph.node})


def export_onnx(path, height: int = 384, width: int = 1248, checkpoint: Optional[str] = None,
                max_disp: Optional[int] = None, opset: int = 17) -> dict:
    """Write ``path`` and return ``{"path", "opset", "height", "width", "exporter"}``."""
    import torch

    for name, v in (("height", height), ("width", width)):
        if not isinstance(v, int) or v < 32 or v % 32:
            raise ValueError(f"{name}: expected a positive multiple of 32, got {v!r}")
    path = Path(path)
    if path.suffix.lower() != ".onnx":
        raise ValueError(f"onnx: expected a file name ending in .onnx, got {str(path)!r}")
    if not path.parent.is_dir():
        raise ValueError(f"onnx: folder {str(path.parent)!r} does not exist")
    from ghoststereo._optional import require

    require("onnx", "export")  # torch.onnx.export needs it
    model = export_model(checkpoint, max_disp)
    g = torch.Generator().manual_seed(0)
    args = (torch.randn(1, 3, height, width, generator=g), torch.randn(1, 3, height, width, generator=g))
    from ghoststereo.visualize import temp_file_beside

    tmp = temp_file_beside(path)
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # the TorchScript exporter's deprecation notice
            torch.onnx.export(model, args, tmp, input_names=["left", "right"], output_names=["disparity"],
                              opset_version=opset, dynamo=False, do_constant_folding=True)
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)
    return {"path": str(path), "opset": opset, "height": height, "width": width, "exporter": "torchscript"}

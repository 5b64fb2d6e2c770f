"""``ghoststereo export``: the network as an ONNX graph of plain tensor ops.

The graph uses the reference op path (``use_fused_ops=False``: no custom C++ ops) and PyTorch's
own 3-D convolution (``conv3d_onednn=False``) in the default memory layout
(``channels_last_3d=False`` where the config has it), so any ONNX runtime can run it. Inputs ``left``
and ``right`` are (1, 3, H, W) float32, RGB in [0, 1] then ImageNet-normalised
(``ghoststereo.data.transforms.normalize``), H and W any multiples of 32 (dynamic axes ``height``
and ``width``; pad at the top and the right with ``pad_to_multiple`` and crop the output back);
output ``disparity`` is (1, H, W) float32 px. The height and width given at export are only the
size it is traced at. The file's metadata properties (:data:`METADATA_KEYS`) state the
normalisation, the padding multiple, max_disp and the weights' sha256; docs/EXPORT.md has the rest.
"""

from __future__ import annotations

import dataclasses
import os
import warnings
from pathlib import Path
from typing import Optional

__all__ = ["export_model", "export_onnx", "onnx_op_types", "onnx_metadata", "METADATA_KEYS"]

_CPU_ONLY_SWITCHES = ("use_fused_ops", "conv3d_onednn", "channels_last_3d")

METADATA_KEYS = (
    "input_range",
    "mean",
    "std",
    "pad_multiple",
    "padding",
    "max_disp",
    "output",
    "dynamic_axes",
    "weights",
    "weights_sha256",
)


def export_model(checkpoint: Optional[str] = None, max_disp: Optional[int] = None):
    """The eval-mode network on the plain-tensor path: ``checkpoint``, else the shipped weights, else seeded untrained ones."""
    from ghoststereo import predict
    from ghoststereo.models import GhostStereo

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


def onnx_metadata(path) -> dict:
    """The metadata properties of an exported file, as a dict of strings."""
    import onnx

    return {p.key: p.value for p in onnx.load(str(path), load_external_data=False).metadata_props}


def _metadata(model, weights_path) -> dict:
    from ghoststereo.data.io import file_sha256
    from ghoststereo.data.transforms import IMAGENET_MEAN, IMAGENET_STD
    from ghoststereo.models.ghost_stereo import SIZE_MULTIPLE

    fmt = lambda v: ",".join(f"{x:g}" for x in v)
    return {
        "input_range": "RGB float32 in [0, 1], then (x - mean) / std per channel",
        "mean": fmt(IMAGENET_MEAN),
        "std": fmt(IMAGENET_STD),
        "pad_multiple": str(SIZE_MULTIPLE),
        "padding": "pad H and W up to multiples of pad_multiple at the top and on the right (replicate), "
        "crop the output back",
        "max_disp": str(model.config.max_disp),
        "output": "disparity (1, H, W) float32, pixels, left image referenced",
        "dynamic_axes": "height, width (multiples of pad_multiple)",
        "weights": Path(weights_path).name if weights_path is not None else "untrained (seeded random init)",
        "weights_sha256": file_sha256(weights_path) if weights_path is not None else "none",
    }


def export_onnx(
    path,
    height: int = 384,
    width: int = 1248,
    checkpoint: Optional[str] = None,
    max_disp: Optional[int] = None,
    opset: int = 17,
) -> dict:
    """Write ``path`` and return ``{"path", "opset", "height", "width", "exporter", "metadata"}``.

    ``height`` and ``width`` are the size the graph is traced at; the file takes any multiples of 32.
    """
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

    onnx = require("onnx", "export")  # torch.onnx.export needs it, and the metadata is written with it
    from ghoststereo import predict

    model = export_model(checkpoint, max_disp)
    metadata = _metadata(model, checkpoint if checkpoint is not None else predict.default_checkpoint_path())
    g = torch.Generator().manual_seed(0)
    args = (torch.randn(1, 3, height, width, generator=g), torch.randn(1, 3, height, width, generator=g))
    from ghoststereo.visualize import temp_file_beside

    tmp = temp_file_beside(path)
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # the TorchScript exporter's deprecation notice
            torch.onnx.export(
                model,
                args,
                tmp,
                input_names=["left", "right"],
                output_names=["disparity"],
                opset_version=opset,
                dynamo=False,
                do_constant_folding=True,
                dynamic_axes={
                    "left": {2: "height", 3: "width"},
                    "right": {2: "height", 3: "width"},
                    "disparity": {1: "height", 2: "width"},
                },
            )
        graph = onnx.load(tmp)
        for key, value in metadata.items():
            graph.metadata_props.add(key=key, value=value)
        onnx.save(graph, tmp)
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)
    return {
        "path": str(path),
        "opset": opset,
        "height": height,
        "width": width,
        "exporter": "torchscript",
        "metadata": metadata,
    }

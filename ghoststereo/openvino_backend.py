"""The network run by OpenVINO: the package's ONNX export compiled for OpenVINO's CPU plugin.

The graph is the plain-tensor one of ``ghoststereo export`` (no custom ops), exported once per process
at a small size (its height and width axes are dynamic) and compiled with the thread count torch uses,
in float32 unless ``bf16`` (OpenVINO's own default on CPUs with bf16 instructions, which is why the
precision is always set here). docs/PEERS.md gives the speed of both against the package's own path.
"""

from __future__ import annotations

import tempfile
from pathlib import Path
from typing import Optional

import numpy as np

__all__ = ["OpenVINONetwork", "TRACE_SIZE"]

# the size the graph is traced at; the file takes any multiple of 32
TRACE_SIZE = (128, 256)


class OpenVINONetwork:
    """``infer(left, right)`` like ``GhostStereo.infer`` (any size, uint8 HxWx3 / HxW), run by OpenVINO.

    checkpoint, max_disp: as ``predict --checkpoint/--max-disp`` (default the shipped weights).
    threads: OpenVINO's inference threads (default torch's thread count).
    bf16: OpenVINO's inference precision bf16 instead of f32.
    """

    def __init__(
        self,
        checkpoint: Optional[str] = None,
        max_disp: Optional[int] = None,
        threads: Optional[int] = None,
        bf16: bool = False,
    ):
        import torch

        from ghoststereo._optional import require
        from ghoststereo.export import export_onnx

        ov = require("openvino", "--backend openvino")
        require("onnx", "--backend openvino")
        threads = torch.get_num_threads() if threads is None else int(threads)
        if threads < 1:
            raise ValueError(f"threads: expected an integer >= 1, got {threads}")
        with tempfile.TemporaryDirectory() as folder:
            path = Path(folder) / "ghoststereo.onnx"
            info = export_onnx(path, *TRACE_SIZE, checkpoint=checkpoint, max_disp=max_disp)
            core = ov.Core()
            config = {"INFERENCE_NUM_THREADS": threads, "INFERENCE_PRECISION_HINT": "bf16" if bf16 else "f32"}
            self.compiled = core.compile_model(core.read_model(str(path)), "CPU", config)
        self.max_disp = int(info["metadata"]["max_disp"])
        self.threads = threads
        self.precision = "bf16" if bf16 else "float32"

    def infer(self, left_img, right_img) -> np.ndarray:
        import torch

        from ghoststereo.data.transforms import unpad
        from ghoststereo.models.ghost_stereo import prepare_pair

        pair, pads = prepare_pair(left_img, right_img, self.max_disp, stacklevel=3)
        out = self.compiled({"left": pair[0:1].numpy(), "right": pair[1:2].numpy()})
        disp = torch.from_numpy(np.asarray(out[self.compiled.output(0)], dtype=np.float32))
        return unpad(disp, pads)[0].numpy().astype(np.float32, copy=False)

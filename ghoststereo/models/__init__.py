"""The Ghost-Stereo network: GhostNet encoder, U-decoder, Ghost-CVE, Ghost-CVA, regression, upsampling."""

from ghoststereo.models.ghost_stereo import VARIANTS, GhostStereo, GhostStereoConfig
from ghoststereo.models.ghostnet import GhostNetEncoder
from ghoststereo.models.inference import optimize_for_inference
from ghoststereo.models.pretrained import load_pretrained, shipped_checkpoint_path
from ghoststereo.models.quantize import calibration_pairs, quantize_int8
from ghoststereo.models.serialization import load_model, save_model

__all__ = [
    "GhostStereo",
    "GhostStereoConfig",
    "GhostNetEncoder",
    "VARIANTS",
    "save_model",
    "load_model",
    "load_pretrained",
    "shipped_checkpoint_path",
    "optimize_for_inference",
    "quantize_int8",
    "calibration_pairs",
]

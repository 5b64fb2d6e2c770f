"""ghoststereo: Ghost-Stereo stereo matching with fused CPU kernels."""

__version__ = "0.1.0"

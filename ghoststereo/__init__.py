"""ghoststereo: Ghost-Stereo stereo matching with fused CPU kernels.

The subpackages load on demand (``ghoststereo.ops``, ``ghoststereo.models``, ...) so that
``import ghoststereo`` stays cheap; ``ghoststereo.load_pretrained`` is the shipped network.
"""

__version__ = "0.1.0"


def __getattr__(name):
    if name == "load_pretrained":
        from ghoststereo.models.pretrained import load_pretrained

        return load_pretrained
    raise AttributeError(f"module 'ghoststereo' has no attribute {name!r}")

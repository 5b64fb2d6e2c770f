"""Data layer: file formats, datasets, synthetic scenes and transforms (imports nothing above it).

- ``io``: PFM, KITTI 16-bit disparity PNG, RGB image reading, calibration files.
- ``datasets``: SceneFlow, KITTI 2012/2015, Middlebury 2014, ETH3D, plain folders, the bundled
  Motorcycle pair, and ``build_dataset(name, root, **kw)``.
- ``synthetic``: ``SyntheticStereo``, procedural scenes with exact ground truth.
- ``transforms``: tensor helpers and the training / evaluation sample transforms.
"""

import importlib

# Names resolve lazily (PEP 562) so that ``ghoststereo.data.io`` stays a numpy + Pillow import
# for numpy-level callers; datasets / synthetic / transforms pull in torch.
_EXPORTS = {
    "io": (
        "read_calib",
        "read_disparity",
        "read_image",
        "read_kitti_calib",
        "read_kitti_disparity",
        "read_pfm",
        "write_kitti_disparity",
        "write_pfm",
    ),
    "datasets": (
        "ETH3D",
        "KITTI",
        "MOTORCYCLE_CALIB",
        "Middlebury2014",
        "MotorcyclePair",
        "SceneFlow",
        "StereoFolder",
        "build_dataset",
        "motorcycle_pair",
    ),
    "synthetic": ("SyntheticStereo",),
    "transforms": ("eval_transform", "train_transform"),
}
_WHERE = {name: mod for mod, names in _EXPORTS.items() for name in names}
__all__ = sorted(_WHERE)


def __getattr__(name):
    if name in _WHERE:
        return getattr(importlib.import_module(f".{_WHERE[name]}", __name__), name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def __dir__():
    return sorted(list(globals()) + __all__)

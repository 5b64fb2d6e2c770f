"""Stereo datasets in their official folder layouts, plus a plain folder layout for users' own data.

Every dataset returns, for ``ds[i]``, a dict (after its optional ``transform``)::

    {"left": uint8 (H, W, 3), "right": uint8 (H, W, 3),
     "disp": float32 (H, W) left-referenced disparity in px (0 or +inf where unknown),
     "valid": bool (H, W) pixels with ground truth,
     "noc": bool (H, W) non-occluded pixels  -- only for datasets that ship one,
     "name": str}

Splits without ground truth (KITTI / Middlebury / ETH3D ``test``, a folder without ``disp/``)
return no ``disp``/``valid``/``noc`` keys at all, so a missing label can never be scored as zero.
A missing root or file raises ``FileNotFoundError`` naming the expected path.
"""

from __future__ import annotations

import os
import re
from typing import Callable, Dict, List, Optional, Sequence, Tuple, Union

import numpy as np
from torch.utils.data import Dataset

from .io import read_calib, read_disparity, read_image, read_kitti_calib, read_kitti_disparity, read_mask, read_pfm

__all__ = [
    "StereoDataset",
    "SceneFlow",
    "KITTI",
    "Middlebury2014",
    "ETH3D",
    "StereoFolder",
    "MotorcyclePair",
    "motorcycle_pair",
    "MOTORCYCLE_CALIB",
    "build_dataset",
    "DATASET_NAMES",
]

IMAGE_EXTS = (".png", ".jpg", ".jpeg", ".ppm", ".pgm", ".bmp", ".tif", ".tiff", ".webp")
DISP_EXTS = (".pfm", ".png", ".npy")


def _need_dir(path: str, what: str) -> str:
    if not os.path.isdir(path):
        raise FileNotFoundError(f"{what}: expected a folder at {path!r}, found none")
    return path


def _need_file(path: str, what: str) -> str:
    if not os.path.isfile(path):
        raise FileNotFoundError(f"{what}: expected a file at {path!r}, found none")
    return path


def _read_mask(path: str, positive: Union[int, str] = "nonzero") -> np.ndarray:
    """A mask PNG as bool: ``== positive`` (e.g. 255 in Middlebury/ETH3D mask0nocc) or any non-zero value."""
    return read_mask(_need_file(path, "mask"), positive)


def _and_valid(mask: np.ndarray, valid: np.ndarray, path: str) -> np.ndarray:
    if mask.shape != valid.shape:
        raise ValueError(
            f"noc: {path!r} is {mask.shape[1]}x{mask.shape[0]}, expected the disparity's size "
            f"{valid.shape[1]}x{valid.shape[0]}"
        )
    return mask & valid


class StereoDataset(Dataset):
    """Shared loading: subclasses fill ``self.samples`` with dicts of paths and readers."""

    has_noc = False

    def __init__(self, transform: Optional[Callable[[dict], dict]] = None):
        if transform is not None and not callable(transform):
            raise ValueError(
                f"transform: expected a callable taking and returning a sample dict, got {type(transform).__name__}"
            )
        self.transform = transform
        self.samples: List[dict] = []

    def __len__(self) -> int:
        return len(self.samples)

    @property
    def has_gt(self) -> bool:
        return bool(self.samples) and self.samples[0].get("disp") is not None

    def _load_gt(self, s: dict) -> Dict[str, np.ndarray]:
        disp, valid = read_disparity(_need_file(s["disp"], "disp"))
        return {"disp": disp, "valid": valid}

    def load(self, index: int) -> dict:
        """The raw sample dict, before ``transform``."""
        if not -len(self) <= index < len(self):
            raise IndexError(f"index: {index} out of range for {type(self).__name__} of length {len(self)}")
        s = self.samples[index]
        left = read_image(_need_file(s["left"], "left"))
        right = read_image(_need_file(s["right"], "right"))
        if left.shape != right.shape:
            raise ValueError(
                f"right: {s['right']!r} is {right.shape[:2]}, expected the left view's size {left.shape[:2]}"
            )
        out = {"left": left, "right": right}
        if s.get("disp") is not None:
            gt = self._load_gt(s)
            if gt["disp"].shape != left.shape[:2]:
                raise ValueError(f"disp: {s['disp']!r} is {gt['disp'].shape}, expected the image size {left.shape[:2]}")
            out.update(gt)
        out["name"] = s["name"]
        return out

    def __getitem__(self, index: int) -> dict:
        sample = self.load(index)
        return self.transform(sample) if self.transform is not None else sample

    def __repr__(self) -> str:
        return f"{type(self).__name__}(n={len(self)})"


# --------------------------------------------------------------------------- SceneFlow


class SceneFlow(StereoDataset):
    """SceneFlow (FlyingThings3D + Driving + Monkaa), ``finalpass`` images and PFM disparity.

    With ``list_file``: one sample per line, ``left right disp`` paths relative to ``root``
    (the GwcNet / CGI-Stereo ``sceneflow_train.txt`` format; blank lines and ``#`` comments skipped).

    Without it, the official layout is searched below ``root``::

        root/FlyingThings3D/frames_finalpass/{TRAIN,TEST}/{A,B,C}/0000/{left,right}/0006.png
        root/FlyingThings3D/disparity/{TRAIN,TEST}/{A,B,C}/0000/left/0006.pfm
        root/Driving/frames_finalpass/15mm_focallength/scene_forwards/fast/{left,right}/0001.png
        root/Driving/disparity/15mm_focallength/scene_forwards/fast/left/0001.pfm
        root/Monkaa/frames_finalpass/a_rain_of_stones_x2/{left,right}/0000.png
        root/Monkaa/disparity/a_rain_of_stones_x2/left/0000.pfm

    (folder names matched case-insensitively). ``split="train"``: FlyingThings3D TRAIN + Driving +
    Monkaa (the standard 35,454 pairs); ``split="test"``: FlyingThings3D TEST (4,370 pairs).
    ``render_pass="cleanpass"`` selects ``frames_cleanpass`` instead.
    """

    def __init__(
        self,
        root: str,
        split: str = "train",
        list_file: Optional[str] = None,
        render_pass: str = "finalpass",
        transform=None,
    ):
        super().__init__(transform)
        if split not in ("train", "test"):
            raise ValueError(f"split: expected 'train' or 'test', got {split!r}")
        self.root, self.split = os.fspath(root), split
        _need_dir(self.root, "root")
        if list_file is not None:
            self._from_list(os.fspath(list_file))
        else:
            self._from_layout(f"frames_{render_pass}")
            self.samples.sort(key=lambda s: s["name"])

    def _from_list(self, list_file: str) -> None:
        _need_file(list_file, "list_file")
        with open(list_file, encoding="utf-8") as fh:
            for lineno, line in enumerate(fh, 1):
                line = line.split("#", 1)[0].strip()
                if not line:
                    continue
                parts = line.split()
                if len(parts) not in (2, 3):
                    raise ValueError(
                        f"list_file: {list_file!r} line {lineno}: expected 'left right disp', got {line!r}"
                    )
                paths = [os.path.join(self.root, p) for p in parts]
                self.samples.append(
                    {
                        "left": paths[0],
                        "right": paths[1],
                        "disp": paths[2] if len(paths) == 3 else None,
                        "name": parts[0],
                    }
                )
        if not self.samples:
            raise ValueError(f"list_file: {list_file!r} lists no samples")

    def _from_layout(self, frames: str) -> None:
        frames = frames.lower()
        for dirpath, dirnames, filenames in os.walk(self.root):
            dirnames.sort()
            if os.path.basename(dirpath).lower() != "left":
                continue
            rel = os.path.relpath(dirpath, self.root)
            parts = rel.split(os.sep)
            lower = [p.lower() for p in parts]
            if frames not in lower:
                continue
            # Only FlyingThings3D has TRAIN/TEST folders, and its archive unpacks to frames_*/TEST/...
            # without a FlyingThings3D folder above: decide on the TEST folder alone, so that such a
            # root never puts test pairs into the training split.
            in_test = "test" in lower
            if (self.split == "test") != in_test:
                continue
            k = lower.index(frames)
            disp_dir = os.path.join(self.root, *parts[:k], "disparity", *parts[k + 1 :])
            right_dir = os.path.join(
                self.root, *parts[:-1], parts[-1].replace("left", "right").replace("Left", "Right")
            )
            for fn in sorted(filenames):
                stem, ext = os.path.splitext(fn)
                if ext.lower() not in IMAGE_EXTS:
                    continue
                self.samples.append(
                    {
                        "left": os.path.join(dirpath, fn),
                        "right": os.path.join(right_dir, fn),
                        "disp": os.path.join(disp_dir, stem + ".pfm"),
                        "name": os.path.join(rel, stem),
                    }
                )
        if not self.samples:
            raise FileNotFoundError(
                f"root: no SceneFlow {self.split} images found under {self.root!r}; expected e.g. "
                f"{os.path.join(self.root, 'FlyingThings3D', frames, 'TRAIN' if self.split == 'train' else 'TEST', 'A', '0000', 'left', '0006.png')}"
                " (or pass list_file)"
            )


# --------------------------------------------------------------------------- KITTI

_KITTI_LAYOUT = {
    2015: {
        "left": "image_2",
        "right": "image_3",
        "occ": "disp_occ_0",
        "noc": "disp_noc_0",
        "calib": "calib_cam_to_cam",
    },
    2012: {"left": "colored_0", "right": "colored_1", "occ": "disp_occ", "noc": "disp_noc", "calib": "calib"},
}


def _parse_ids(val_ids) -> List[int]:
    if isinstance(val_ids, (str, os.PathLike)):
        path = _need_file(os.fspath(val_ids), "val_ids")
        with open(path, encoding="utf-8") as fh:
            tokens = fh.read().split()
        val_ids = [os.path.basename(t).split("_")[0].split(".")[0] for t in tokens]
    out = []
    for v in val_ids:
        try:
            out.append(int(v))
        except (TypeError, ValueError) as exc:
            raise ValueError(f"val_ids: expected frame numbers (ints or '000123' strings), got {v!r}") from exc
    return out


class KITTI(StereoDataset):
    """KITTI 2012 / 2015 stereo, frame ``_10`` of each sequence, 16-bit PNG disparity.

    Layout (``root`` is the folder holding ``training/`` and ``testing/``)::

        2015: training/image_2/000000_10.png  image_3/  disp_occ_0/000000_10.png  disp_noc_0/
        2012: training/colored_0/000000_10.png  colored_1/  disp_occ/000000_10.png  disp_noc/
        test: testing/{image_2,image_3} (2015), testing/{colored_0,colored_1} (2012), no ground truth

    ``disp``/``valid`` come from ``disp_occ`` (all pixels with ground truth, the D1-all set) and
    ``noc`` is the valid set of ``disp_noc``. ``split``: ``all`` (every training frame), ``train``
    (training minus ``val_ids``), ``val`` (``val_ids``), ``test``. ``val_ids``: frame numbers,
    ``'000123'`` strings or a file of them; default every 5th frame (0, 5, 10, ...: 40 of 200 for
    2015, 39 of 194 for 2012).
    """

    has_noc = True

    def __init__(self, root: str, year: int = 2015, split: str = "train", val_ids=None, transform=None):
        super().__init__(transform)
        if year not in _KITTI_LAYOUT:
            raise ValueError(f"year: expected 2012 or 2015, got {year!r}")
        if split not in ("train", "val", "all", "test"):
            raise ValueError(f"split: expected 'train', 'val', 'all' or 'test', got {split!r}")
        self.root, self.year, self.split = _need_dir(os.fspath(root), "root"), year, split
        lay = _KITTI_LAYOUT[year]
        sub = os.path.join(self.root, "testing" if split == "test" else "training")
        left_dir = _need_dir(os.path.join(sub, lay["left"]), f"KITTI {year} left images")
        right_dir = os.path.join(sub, lay["right"])
        frames = sorted(f for f in os.listdir(left_dir) if re.fullmatch(r"\d+_10\.png", f))
        if not frames:
            raise FileNotFoundError(f"root: no '*_10.png' frames in {left_dir!r}")
        if split != "test":
            _need_dir(os.path.join(sub, lay["occ"]), f"KITTI {year} ground truth")
        ids = [int(f.split("_")[0]) for f in frames]
        val = set(_parse_ids(val_ids)) if val_ids is not None else set(ids[::5])
        for f, i in zip(frames, ids):
            if split == "train" and i in val or split == "val" and i not in val:
                continue
            s = {"left": os.path.join(left_dir, f), "right": os.path.join(right_dir, f), "name": f[:-4], "disp": None}
            if split != "test":
                s["disp"] = os.path.join(sub, lay["occ"], f)
                s["noc"] = os.path.join(sub, lay["noc"], f)
            self.samples.append(s)
        if not self.samples:
            raise ValueError(f"val_ids: split {split!r} of KITTI {year} at {self.root!r} is empty")

    def _load_gt(self, s: dict) -> Dict[str, np.ndarray]:
        disp, valid = read_kitti_disparity(_need_file(s["disp"], "disp"))
        _, noc = read_kitti_disparity(_need_file(s["noc"], "noc"))
        return {"disp": disp, "valid": valid, "noc": _and_valid(noc, valid, s["noc"])}

    def calib(self, index: int) -> dict:
        """``read_kitti_calib`` of the sample's calibration file, when the calibration archive is unpacked beside it."""
        s = self.samples[index]
        sub = os.path.dirname(os.path.dirname(s["left"]))
        frame = s["name"].split("_")[0]
        folder = os.path.join(sub, _KITTI_LAYOUT[self.year]["calib"])
        return read_kitti_calib(_need_file(os.path.join(folder, frame + ".txt"), "calib"))


# --------------------------------------------------------------------------- Middlebury 2014


def _scene_dirs(folder: str, marker: str) -> List[str]:
    return sorted(d for d in os.listdir(folder) if os.path.isfile(os.path.join(folder, d, marker)))


class Middlebury2014(StereoDataset):
    """Middlebury 2014 in the MiddEval3 layout (``im0.png im1.png disp0GT.pfm mask0nocc.png calib.txt``).

    Supported layouts (``root`` may be the MiddEval3 folder or the folder holding it)::

        MiddEval3/training{F,H,Q}/Adirondack/{im0.png, im1.png, disp0GT.pfm, mask0nocc.png, calib.txt}
        MiddEval3/test{F,H,Q}/Australia/{im0.png, im1.png, calib.txt}        (split="test", no GT)
        root/Adirondack-perfect/{im0.png, im1.png, disp0.pfm, calib.txt}     (the full-size 2014 scene
                                                                              archives; resolution "F" only)

    (The MiddEval3 ground truth comes in a separate archive ``MiddEval3-GT0-{F,H,Q}.zip``: unzip it
    into the same tree.) ``resolution``: ``F`` full, ``H`` half (the paper's protocol), ``Q``
    quarter. ``noc``: ``mask0nocc.png == 255`` (128 = occluded, 0 = no ground truth); ``valid``:
    finite ``disp0GT`` (+inf = unknown).
    """

    has_noc = True

    def __init__(self, root: str, resolution: str = "H", split: str = "train", transform=None):
        super().__init__(transform)
        if resolution not in ("F", "H", "Q"):
            raise ValueError(f"resolution: expected 'F', 'H' or 'Q', got {resolution!r}")
        if split not in ("train", "test"):
            raise ValueError(f"split: expected 'train' or 'test', got {split!r}")
        self.root, self.resolution, self.split = _need_dir(os.fspath(root), "root"), resolution, split
        folder_name = f"{'training' if split == 'train' else 'test'}{resolution}"
        candidates = [os.path.join(self.root, folder_name), os.path.join(self.root, "MiddEval3", folder_name)]
        folder = next((c for c in candidates if os.path.isdir(c)), None)
        if folder is not None:
            for scene in _scene_dirs(folder, "im0.png"):
                d = os.path.join(folder, scene)
                self.samples.append(
                    {
                        "left": os.path.join(d, "im0.png"),
                        "right": os.path.join(d, "im1.png"),
                        "disp": None if split == "test" else os.path.join(d, "disp0GT.pfm"),
                        "noc": os.path.join(d, "mask0nocc.png"),
                        "calib": os.path.join(d, "calib.txt"),
                        "name": scene,
                    }
                )
        else:
            flat = [
                s
                for s in _scene_dirs(self.root, "im0.png")
                if os.path.isfile(os.path.join(self.root, s, "disp0.pfm"))
                or os.path.isfile(os.path.join(self.root, s, "disp0GT.pfm"))
            ]
            if not flat or split == "test":
                raise FileNotFoundError(
                    f"root: expected Middlebury scenes in {candidates[1]!r} "
                    f"(or {candidates[0]!r}), e.g. {os.path.join(candidates[1], 'Adirondack', 'im0.png')}"
                )
            if resolution != "F":
                raise ValueError(
                    f"resolution: the scene folders in {self.root!r} hold full-size images; pass "
                    f"resolution='F' (or use MiddEval3/training{resolution}/)"
                )
            for scene in flat:
                d = os.path.join(self.root, scene)
                gt = os.path.join(d, "disp0GT.pfm")
                self.samples.append(
                    {
                        "left": os.path.join(d, "im0.png"),
                        "right": os.path.join(d, "im1.png"),
                        "disp": gt if os.path.isfile(gt) else os.path.join(d, "disp0.pfm"),
                        "noc": os.path.join(d, "mask0nocc.png"),
                        "calib": os.path.join(d, "calib.txt"),
                        "name": scene,
                    }
                )
        if not self.samples:
            raise FileNotFoundError(f"root: no scene with im0.png in {folder!r}")

    def _load_gt(self, s: dict) -> Dict[str, np.ndarray]:
        disp = read_pfm(_need_file(s["disp"], "disp"))
        valid = np.isfinite(disp) & (disp > 0)
        out = {"disp": disp, "valid": valid}
        if os.path.isfile(s["noc"]):
            out["noc"] = _and_valid(_read_mask(s["noc"], 255), valid, s["noc"])
        elif self.resolution != "F" or os.path.basename(s["disp"]) == "disp0GT.pfm":
            raise FileNotFoundError(f"noc: expected a file at {s['noc']!r}, found none")
        return out

    def calib(self, index: int) -> dict:
        """``read_calib`` of the scene's ``calib.txt`` (focal, doffs in px, baseline in mm, ndisp, ...)."""
        return read_calib(_need_file(self.samples[index]["calib"], "calib"))


# --------------------------------------------------------------------------- ETH3D


class ETH3D(StereoDataset):
    """ETH3D low-res two-view stereo.

    Supported layouts::

        official:  root/two_view_training/<scene>/{im0.png, im1.png, calib.txt}
                   root/two_view_training_gt/<scene>/{disp0GT.pfm, mask0nocc.png}
        combined:  root/two_view_training/<scene>/{im0.png, im1.png, disp0GT.pfm, mask0nocc.png}
                   or the scene folders directly in root
        test:      root/two_view_test/<scene>/{im0.png, im1.png}             (split="test", no GT)

    ``noc``: ``mask0nocc.png == 255``; ``valid``: finite ``disp0GT`` (+inf = unknown).
    """

    has_noc = True

    def __init__(self, root: str, split: str = "train", transform=None):
        super().__init__(transform)
        if split not in ("train", "test"):
            raise ValueError(f"split: expected 'train' or 'test', got {split!r}")
        self.root, self.split = _need_dir(os.fspath(root), "root"), split
        sub = os.path.join(self.root, "two_view_training" if split == "train" else "two_view_test")
        folder = sub if os.path.isdir(sub) else self.root
        scenes = _scene_dirs(folder, "im0.png")
        if not scenes:
            raise FileNotFoundError(
                f"root: expected ETH3D scenes like {os.path.join(sub, 'delivery_area_1l', 'im0.png')}"
            )
        gt_root = os.path.join(self.root, "two_view_training_gt")
        for scene in scenes:
            d = os.path.join(folder, scene)
            s = {
                "left": os.path.join(d, "im0.png"),
                "right": os.path.join(d, "im1.png"),
                "calib": os.path.join(d, "calib.txt"),
                "name": scene,
                "disp": None,
            }
            if split == "train":
                g = d if os.path.isfile(os.path.join(d, "disp0GT.pfm")) else os.path.join(gt_root, scene)
                s["disp"] = os.path.join(g, "disp0GT.pfm")
                s["noc"] = os.path.join(g, "mask0nocc.png")
            self.samples.append(s)

    def _load_gt(self, s: dict) -> Dict[str, np.ndarray]:
        disp = read_pfm(_need_file(s["disp"], "disp"))
        valid = np.isfinite(disp) & (disp > 0)
        return {"disp": disp, "valid": valid, "noc": _and_valid(_read_mask(s["noc"], 255), valid, s["noc"])}

    def calib(self, index: int) -> dict:
        return read_calib(_need_file(self.samples[index]["calib"], "calib"))


# --------------------------------------------------------------------------- user folders


def _stems(folder: str, exts: Sequence[str]) -> Dict[str, str]:
    out: Dict[str, str] = {}
    for fn in sorted(os.listdir(folder)):
        stem, ext = os.path.splitext(fn)
        if ext.lower() in exts and os.path.isfile(os.path.join(folder, fn)):
            if stem in out:
                raise ValueError(
                    f"root: two files with stem {stem!r} in {folder!r}: {os.path.basename(out[stem])!r} and {fn!r}"
                )
            out[stem] = os.path.join(folder, fn)
    return out


class StereoFolder(StereoDataset):
    """Your own data: ``root/left/``, ``root/right/`` and optionally ``root/disp/`` and ``root/noc/``.

    Files are matched by stem (``left/0001.png`` + ``right/0001.png`` + ``disp/0001.pfm``). Images:
    any common format. Disparity: ``.pfm`` (+inf / non-finite = unknown), 16-bit ``.png`` (KITTI
    rule: value / 256, 0 = unknown) or ``.npy`` (float, non-finite or <= 0 = unknown). ``noc``
    masks: any image, non-zero = non-occluded. Without ``disp/`` samples carry no ground truth.
    """

    def __init__(self, root: str, transform=None):
        super().__init__(transform)
        self.root = _need_dir(os.fspath(root), "root")
        lefts = _stems(_need_dir(os.path.join(self.root, "left"), "left images"), IMAGE_EXTS)
        rights = _stems(_need_dir(os.path.join(self.root, "right"), "right images"), IMAGE_EXTS)
        disp_dir, noc_dir = os.path.join(self.root, "disp"), os.path.join(self.root, "noc")
        disps = _stems(disp_dir, DISP_EXTS) if os.path.isdir(disp_dir) else None
        nocs = _stems(noc_dir, IMAGE_EXTS) if os.path.isdir(noc_dir) else None
        self.has_noc = nocs is not None
        if not lefts:
            raise FileNotFoundError(f"root: no images in {os.path.join(self.root, 'left')!r}")
        for stem, lp in lefts.items():
            if stem not in rights:
                raise FileNotFoundError(
                    f"right: expected a file at {os.path.join(self.root, 'right', stem + os.path.splitext(lp)[1])!r}, found none"
                )
            s = {"left": lp, "right": rights[stem], "name": stem, "disp": None}
            if disps is not None:
                if stem not in disps:
                    raise FileNotFoundError(
                        f"disp: expected a file at {os.path.join(disp_dir, stem + '.pfm')!r} (or .png/.npy), found none"
                    )
                s["disp"] = disps[stem]
                if nocs is not None:
                    if stem not in nocs:
                        raise FileNotFoundError(
                            f"noc: expected a file at {os.path.join(noc_dir, stem + '.png')!r}, found none"
                        )
                    s["noc"] = nocs[stem]
            self.samples.append(s)

    def _load_gt(self, s: dict) -> Dict[str, np.ndarray]:
        out = super()._load_gt(s)
        if "noc" in s:
            out["noc"] = _and_valid(_read_mask(s["noc"]), out["valid"], s["noc"])
        return out


# --------------------------------------------------------------------------- the bundled real pair

#: Calibration of scikit-image's quarter-size Middlebury 2014 Motorcycle pair (741 x 500).
MOTORCYCLE_CALIB = {
    "f": 994.978,
    "doffs": 31.086,
    "baseline": 193.001,
    "baseline_unit": "mm",
    "width": 741,
    "height": 500,
}


def motorcycle_pair() -> Tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, dict]:
    """``(left, right, disp, valid, calib)`` of the Middlebury 2014 Motorcycle pair shipped in scikit-image.

    left/right uint8 (500, 741, 3); disp float32 (500, 741) with +inf where unknown (~7 %);
    valid = finite; calib as ``MOTORCYCLE_CALIB`` (f, doffs in px, baseline in mm).
    Needs scikit-image (the ``demo``/``test`` extra); reads its bundled file, downloads nothing.
    """
    from ghoststereo._optional import require

    skdata = require("skimage", "the Motorcycle pair").data
    left, right, disp = skdata.stereo_motorcycle()
    disp = np.asarray(disp, dtype=np.float32)
    if disp.ndim == 3:
        disp = disp[..., 0]
    disp = np.where(np.isfinite(disp), disp, np.float32(np.inf)).astype(np.float32)
    valid = np.isfinite(disp) & (disp > 0)
    return (
        np.ascontiguousarray(left[..., :3], dtype=np.uint8),
        np.ascontiguousarray(right[..., :3], dtype=np.uint8),
        disp,
        valid,
        dict(MOTORCYCLE_CALIB),
    )


class MotorcyclePair(StereoDataset):
    """A one-sample dataset of ``motorcycle_pair()`` (no noc mask ships with it); ``root`` is ignored."""

    def __init__(self, root: Optional[str] = None, transform=None):
        super().__init__(transform)
        self.samples = [{"name": "motorcycle", "disp": "skimage"}]

    def load(self, index: int) -> dict:
        if not -1 <= index < 1:
            raise IndexError(f"index: {index} out of range for MotorcyclePair of length 1")
        left, right, disp, valid, _ = motorcycle_pair()
        return {"left": left, "right": right, "disp": disp, "valid": valid, "name": "motorcycle"}

    def calib(self, index: int = 0) -> dict:
        return dict(MOTORCYCLE_CALIB)


# --------------------------------------------------------------------------- factory

DATASET_NAMES = ("sceneflow", "kitti12", "kitti15", "middlebury", "eth3d", "folder", "synthetic", "motorcycle")


def build_dataset(name: str, root: Optional[str] = None, **kwargs) -> StereoDataset:
    """Build a dataset by name: ``sceneflow``, ``kitti12``, ``kitti15``, ``middlebury``, ``eth3d``,
    ``folder``, ``synthetic`` (``root`` ignored; kwargs go to ``SyntheticStereo``), ``motorcycle``.

    Extra keyword arguments go to the class (``split=``, ``transform=``, ``resolution=``, ...).
    """
    key = name.lower()
    if key == "synthetic":
        from .synthetic import SyntheticStereo

        kwargs.setdefault("length", 1000)
        return SyntheticStereo(**kwargs)
    if key == "motorcycle":
        return MotorcyclePair(root, **kwargs)
    if key not in DATASET_NAMES:
        raise ValueError(f"name: unknown dataset {name!r}, expected one of {', '.join(DATASET_NAMES)}")
    if root is None:
        raise ValueError(f"root: dataset {name!r} needs a root folder")
    if key == "sceneflow":
        return SceneFlow(root, **kwargs)
    if key in ("kitti12", "kitti15"):
        return KITTI(root, year=2012 if key == "kitti12" else 2015, **kwargs)
    if key == "middlebury":
        return Middlebury2014(root, **kwargs)
    if key == "eth3d":
        return ETH3D(root, **kwargs)
    return StereoFolder(root, **kwargs)

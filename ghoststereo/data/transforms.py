"""Image preparation shared by training, evaluation and inference."""

from __future__ import annotations

import os
from typing import Callable, List, Optional, Sequence, Tuple

import numpy as np
import torch
import torch.nn.functional as F

IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)

Pads = Tuple[int, int, int, int]  # (top, bottom, left, right)


def array_to_tensor(array: np.ndarray) -> torch.Tensor:
    """torch.from_numpy of a C-contiguous copy when needed; a read-only array (np.asarray of a PIL image)
    is copied, since torch.from_numpy warns on one and a tensor sharing it could be written."""
    return torch.from_numpy(np.ascontiguousarray(array) if array.flags.writeable else np.array(array))


def image_to_tensor(image) -> torch.Tensor:
    """uint8 HxWx3 / HxW array or tensor (or float CHW tensor in [0, 1]) -> float32 (3, H, W) in [0, 1]."""
    if isinstance(image, np.ndarray):
        image = array_to_tensor(image)
    if not isinstance(image, torch.Tensor):
        raise ValueError(f"image: expected a numpy array or torch.Tensor, got {type(image).__name__}")
    if image.dtype == torch.uint8:
        if image.dim() == 2:
            image = image[:, :, None].expand(-1, -1, 3)
        if image.dim() != 3 or image.shape[2] not in (1, 3, 4):
            raise ValueError(f"image: expected a uint8 HxW or HxWx3 array, got shape {tuple(image.shape)}")
        if image.shape[2] == 1:
            image = image.expand(-1, -1, 3)
        image = image[:, :, :3].permute(2, 0, 1).float() / 255.0
    elif image.is_floating_point():
        if image.dim() == 2:
            image = image[None].expand(3, -1, -1)
        if image.dim() != 3 or image.shape[0] != 3:
            raise ValueError(f"image: expected a float (3, H, W) tensor in [0, 1], got shape {tuple(image.shape)}")
        image = image.float()
        # 0-255 floats (e.g. a uint8 image cast with .float()) would be normalised as if in [0, 1]
        if image.numel():
            lo, hi = (float(v) for v in torch.aminmax(image))  # one pass over the image
            if not (lo >= 0.0 and hi <= 1.0):  # also false for NaN
                raise ValueError(
                    f"image: expected float values in [0, 1], got [{lo:g}, {hi:g}]; pass uint8 data or divide by 255"
                )
    else:
        raise ValueError(f"image: expected uint8 or floating-point data, got {image.dtype}")
    return image.contiguous()


def normalize(image: torch.Tensor) -> torch.Tensor:
    """ImageNet mean/std normalisation of a (..., 3, H, W) tensor in [0, 1]."""
    mean = image.new_tensor(IMAGENET_MEAN).view(3, 1, 1)
    std = image.new_tensor(IMAGENET_STD).view(3, 1, 1)
    return (image - mean) / std


def pad_to_multiple(x: torch.Tensor, multiple: int = 32) -> Tuple[torch.Tensor, Pads]:
    """Pad the last two dims up to a multiple, at the top and on the right (KITTI convention).

    Replicate padding keeps the border statistics; a pad of 0 returns ``x`` unchanged.
    """
    if multiple < 1:
        raise ValueError(f"multiple: expected an integer >= 1, got {multiple}")
    h, w = x.shape[-2:]
    top = (-h) % multiple
    right = (-w) % multiple
    pads = (top, 0, 0, right)
    if top == 0 and right == 0:
        return x, pads
    squeeze = x.dim() == 3
    y = x[None] if squeeze else x
    y = F.pad(y, (0, right, top, 0), mode="replicate")
    return (y[0] if squeeze else y), pads


def unpad(x: torch.Tensor, pads: Pads) -> torch.Tensor:
    """Undo ``pad_to_multiple`` on the last two dims; explicit end indices so a pad of 0 never yields an empty crop."""
    top, bottom, left, right = pads
    h, w = x.shape[-2:]
    return x[..., top : h - bottom, left : w - right]


def downscale_disparity(disp: np.ndarray, factor: int) -> np.ndarray:
    """Ground-truth disparity (H, W) for images downscaled by the integer ``factor`` k as k x k block means.

    The images' output pixel (i, j) averages the block of rows k*i .. k*i+k-1 (columns likewise), whose
    centre is the input position k*i + (k-1)/2. The disparity is sampled at that same centre: the input
    pixel there for odd k, the mean of the 2 x 2 pixels around it for even k; then divided by k. An output
    pixel is +inf (unknown) when any of those centre pixels is not finite, so unknown values never blend
    into known ones. Rows/columns beyond the last full block are dropped, as for the images. To downscale a
    bool mask the same way, pass ``np.where(mask, 0, np.inf)`` and take ``np.isfinite`` of the result.
    """
    if isinstance(factor, bool) or not isinstance(factor, (int, np.integer)) or factor < 1:
        raise ValueError(f"factor: expected an integer >= 1, got {factor!r}")
    disp = np.asarray(disp, dtype=np.float32)
    if disp.ndim != 2:
        raise ValueError(f"disp: expected an (H, W) array, got shape {disp.shape}")
    k = int(factor)
    h, w = disp.shape[0] // k, disp.shape[1] // k
    if h == 0 or w == 0:
        raise ValueError(f"disp: expected at least {k} x {k} pixels for factor {k}, got shape {disp.shape}")
    lo, hi = (k - 1) // 2, k // 2  # the centre pixel(s) of a block: equal for odd k, adjacent for even k
    taps = [disp[dy : dy + k * h : k, dx : dx + k * w : k] for dy in {lo, hi} for dx in {lo, hi}]
    stack = np.stack(taps)
    out = np.full((h, w), np.inf, dtype=np.float32)
    known = np.isfinite(stack).all(axis=0)
    out[known] = stack.mean(axis=0)[known] / k
    return out


def resize_image(image: np.ndarray, size: Tuple[int, int]) -> np.ndarray:
    """uint8 (H, W) or (H, W, C) image at ``size`` = (h, w), rounded back to uint8.

    Shrinking: each output pixel is the mean of the whole input pixels its window touches (adaptive
    average pooling: exact k x k block means for an integer factor k; for other ratios the windows
    can overlap by a pixel, a slight blur and up to half an input pixel of offset, the same in both
    views of a pair). Growing: bilinear with pixel centres aligned."""
    image = np.asarray(image)
    if image.dtype != np.uint8 or image.ndim not in (2, 3):
        raise ValueError(f"image: expected a uint8 (H, W) or (H, W, C) array, got {image.dtype} {image.shape}")
    h, w = (int(v) for v in size)
    if h < 1 or w < 1:
        raise ValueError(f"size: expected a positive (h, w), got {tuple(size)}")
    if (h, w) == image.shape[:2]:
        return image.copy()
    t = array_to_tensor(image).float()
    t = t[None, None] if image.ndim == 2 else t.permute(2, 0, 1)[None]
    shrink = h <= image.shape[0] and w <= image.shape[1]
    t = (
        F.interpolate(t, size=(h, w), mode="area")
        if shrink
        else F.interpolate(t, size=(h, w), mode="bilinear", align_corners=False)
    )
    out = t[0, 0] if image.ndim == 2 else t[0].permute(1, 2, 0)
    return out.round_().clamp_(0, 255).to(torch.uint8).numpy()


def upsample_disparity(disp: np.ndarray, size: Tuple[int, int]) -> np.ndarray:
    """Disparity (h, w) of a pair resized to that size, back at ``size`` = (H, W) in that size's pixels.

    Values are interpolated bilinearly (pixel centres aligned, as ``resize_image`` places them) and
    multiplied by W / w, since disparity is a horizontal length. Unknown values (+inf, NaN) never blend
    into known ones: each output pixel interpolates only its known neighbours, and is +inf where the
    nearest input pixel is unknown.
    """
    disp = np.asarray(disp, dtype=np.float32)
    if disp.ndim != 2:
        raise ValueError(f"disp: expected an (h, w) array, got shape {disp.shape}")
    H, W = (int(v) for v in size)
    if H < 1 or W < 1:
        raise ValueError(f"size: expected a positive (H, W), got {tuple(size)}")
    known = np.isfinite(disp)
    d = torch.from_numpy(np.where(known, disp, 0.0).astype(np.float32))[None, None]
    k = torch.from_numpy(known.astype(np.float32))[None, None]
    num = F.interpolate(d, size=(H, W), mode="bilinear", align_corners=False)[0, 0]
    den = F.interpolate(k, size=(H, W), mode="bilinear", align_corners=False)[0, 0]
    near = F.interpolate(k, size=(H, W), mode="nearest-exact")[0, 0] > 0.5
    out = (num / den.clamp_min(1e-12)) * (W / disp.shape[1])
    out = torch.where(near & (den > 0), out, torch.full_like(out, float("inf")))
    return out.numpy().astype(np.float32, copy=False)


# --------------------------------------------------------------------------- sample-dict transforms
#
# These act on the dicts the datasets return ({"left", "right": uint8 (H, W, 3), "disp": float32
# (H, W), "valid"/"noc": bool (H, W), "name": str, ...}) and return a new dict.


class _Random:
    """Where a transform's randomness comes from.

    ``seed`` given: a ``numpy.random.Generator`` seeded with it, so the stream is a pure function of
    the seed (note that copies of one seeded instance in several DataLoader workers repeat the same
    stream: build one per item, as ``ghoststereo.train`` does, or pass ``seed=None``).
    ``seed=None``: seeded lazily from ``torch.initial_seed()``, which DataLoader makes distinct per
    worker and per epoch, and which ``torch.manual_seed`` fixes in the main process.
    ``rng``: a ``numpy.random.Generator`` used as it is, or a ``torch.Generator`` from which one
    seed is drawn at construction.
    """

    def __init__(self, seed: Optional[int] = None, rng=None):
        if isinstance(rng, torch.Generator):  # a torch generator seeds a numpy stream (one draw, here)
            rng = np.random.default_rng(int(torch.randint(0, 2**62, (1,), generator=rng).item()))
        if rng is not None and not isinstance(rng, np.random.Generator):
            raise ValueError(f"rng: expected a numpy.random.Generator or torch.Generator, got {type(rng).__name__}")
        if seed is not None and (int(seed) != seed or seed < 0):
            raise ValueError(f"seed: expected a non-negative integer or None, got {seed!r}")
        self.seed = None if seed is None else int(seed)
        self._gen = rng if rng is not None else (np.random.default_rng(self.seed) if seed is not None else None)
        self._key = None

    def __call__(self) -> np.random.Generator:
        if self.seed is None and (self._gen is None or self._key is not None):
            key = (os.getpid(), torch.initial_seed())
            if key != self._key:
                self._gen = np.random.default_rng(key[1] & 0xFFFFFFFFFFFFFFFF)
                self._key = key
        return self._gen


def _check_sample(sample, name: str) -> None:
    if not isinstance(sample, dict) or "left" not in sample or "right" not in sample:
        raise ValueError(f"{name}: expected a sample dict with 'left' and 'right', got {type(sample).__name__}")


class Compose:
    """Apply transforms in order."""

    def __init__(self, transforms: Sequence[Callable[[dict], dict]]):
        for t in transforms:
            if not callable(t):
                raise ValueError(f"transforms: expected callables, got {type(t).__name__}")
        self.transforms = list(transforms)

    def __call__(self, sample: dict) -> dict:
        for t in self.transforms:
            sample = t(sample)
        return sample

    def __repr__(self) -> str:
        return "Compose([" + ", ".join(repr(t) for t in self.transforms) + "])"


class RandomCrop:
    """Crop the same (h, w) window out of every per-pixel array of the sample (both views, disp,
    valid, noc, ...: any numpy value whose first two dims are the image size).

    An image smaller than the crop is first padded at the top and on the right (like
    ``pad_to_multiple``) with zeros: black pixels, disparity 0, masks False, so padding is never scored.
    Left-referenced disparity is unchanged by a crop taken at the same place in both views.
    """

    def __init__(self, h: int, w: int, seed: Optional[int] = None, rng: Optional[np.random.Generator] = None):
        if int(h) != h or int(w) != w or h < 1 or w < 1:
            raise ValueError(f"h, w: expected positive integers, got {h}, {w}")
        self.h, self.w = int(h), int(w)
        self._rng = _Random(seed, rng)

    def __call__(self, sample: dict) -> dict:
        _check_sample(sample, "sample")
        H, W = sample["left"].shape[:2]
        top, right = max(self.h - H, 0), max(self.w - W, 0)
        Hp, Wp = H + top, W + right
        rng = self._rng()
        y0 = int(rng.integers(0, Hp - self.h + 1))
        x0 = int(rng.integers(0, Wp - self.w + 1))
        out = {}
        for k, v in sample.items():
            if isinstance(v, np.ndarray) and v.ndim >= 2 and v.shape[:2] == (H, W):
                if top or right:
                    v = np.pad(v, ((top, 0), (0, right)) + ((0, 0),) * (v.ndim - 2))
                v = np.ascontiguousarray(v[y0 : y0 + self.h, x0 : x0 + self.w])
            out[k] = v
        return out

    def __repr__(self) -> str:
        return f"RandomCrop({self.h}, {self.w})"


class PhotometricJitter:
    """Colour augmentation drawn independently for each view (the paper's per-image jitter).

    Per view: brightness factor, contrast (blend with the mean grey), saturation (blend with the
    grey image; 0 = grey), gamma; applied in that order in float and rounded back to uint8.
    Default ranges follow CGI-Stereo's loader. ``asymmetric=False`` draws one set for both views.
    """

    def __init__(
        self,
        brightness=(0.5, 2.0),
        contrast=(0.8, 1.2),
        saturation=(0.0, 1.4),
        gamma=(0.8, 1.2),
        asymmetric: bool = True,
        p: float = 1.0,
        seed: Optional[int] = None,
        rng: Optional[np.random.Generator] = None,
    ):
        for name, r in (
            ("brightness", brightness),
            ("contrast", contrast),
            ("saturation", saturation),
            ("gamma", gamma),
        ):
            if len(r) != 2 or not 0 <= r[0] <= r[1] or (name in ("brightness", "gamma") and r[0] <= 0):
                raise ValueError(f"{name}: expected a (low, high) range with 0 <= low <= high, got {r}")
        if not 0 <= p <= 1:
            raise ValueError(f"p: expected a probability in [0, 1], got {p}")
        self.brightness, self.contrast, self.saturation, self.gamma = (
            tuple(map(float, r)) for r in (brightness, contrast, saturation, gamma)
        )
        self.asymmetric, self.p = bool(asymmetric), float(p)
        self._rng = _Random(seed, rng)

    def _params(self, rng) -> Tuple[float, float, float, float]:
        return (
            rng.uniform(*self.brightness),
            rng.uniform(*self.contrast),
            rng.uniform(*self.saturation),
            rng.uniform(*self.gamma),
        )

    @staticmethod
    def apply(image: np.ndarray, brightness: float, contrast: float, saturation: float, gamma: float) -> np.ndarray:
        """One view: uint8 (H, W, 3) -> uint8 (H, W, 3)."""
        x = image.astype(np.float32) * np.float32(brightness / 255.0)
        x = np.clip(x, 0.0, 1.0)
        grey = x @ np.array([0.299, 0.587, 0.114], np.float32)
        x = (x - grey.mean()) * np.float32(contrast) + grey.mean()
        x = np.clip(x, 0.0, 1.0)
        grey = (x @ np.array([0.299, 0.587, 0.114], np.float32))[..., None]
        x = np.clip((x - grey) * np.float32(saturation) + grey, 0.0, 1.0)
        x = x ** np.float32(gamma)
        return (x * 255.0 + 0.5).astype(np.uint8)

    def __call__(self, sample: dict) -> dict:
        _check_sample(sample, "sample")
        rng = self._rng()
        if rng.random() >= self.p:
            return dict(sample)
        pl = self._params(rng)
        pr = self._params(rng) if self.asymmetric else pl
        out = dict(sample)
        out["left"] = self.apply(sample["left"], *pl)
        out["right"] = self.apply(sample["right"], *pr)
        return out

    def __repr__(self) -> str:
        return (
            f"PhotometricJitter(brightness={self.brightness}, contrast={self.contrast}, "
            f"saturation={self.saturation}, gamma={self.gamma}, asymmetric={self.asymmetric})"
        )


class RightOcclusion:
    """With probability ``p``, paint ``count`` rectangles of the right view with its mean colour.

    Teaches the network to rely on context where the right view cannot match (CGI-Stereo's
    occlusion augmentation). The left-referenced ground truth is unchanged: those pixels still have a
    true disparity, the right view just stops showing it.
    """

    def __init__(
        self,
        p: float = 0.5,
        size=(50, 100),
        count=(1, 1),
        seed: Optional[int] = None,
        rng: Optional[np.random.Generator] = None,
    ):
        if not 0 <= p <= 1:
            raise ValueError(f"p: expected a probability in [0, 1], got {p}")
        if len(size) != 2 or not 1 <= size[0] <= size[1]:
            raise ValueError(f"size: expected (low, high) side lengths with 1 <= low <= high, got {size}")
        if len(count) != 2 or not 1 <= count[0] <= count[1]:
            raise ValueError(f"count: expected (low, high) with 1 <= low <= high, got {count}")
        self.p, self.size, self.count = float(p), (int(size[0]), int(size[1])), (int(count[0]), int(count[1]))
        self._rng = _Random(seed, rng)

    def __call__(self, sample: dict) -> dict:
        _check_sample(sample, "sample")
        rng = self._rng()
        out = dict(sample)
        if rng.random() >= self.p:
            return out
        right = np.array(sample["right"], copy=True)
        H, W = right.shape[:2]
        fill = right.reshape(-1, right.shape[-1]).mean(axis=0).round().astype(right.dtype)
        for _ in range(int(rng.integers(self.count[0], self.count[1] + 1))):
            ph = min(int(rng.integers(self.size[0], self.size[1] + 1)), H)
            pw = min(int(rng.integers(self.size[0], self.size[1] + 1)), W)
            y0 = int(rng.integers(0, H - ph + 1))
            x0 = int(rng.integers(0, W - pw + 1))
            right[y0 : y0 + ph, x0 : x0 + pw] = fill
        out["right"] = right
        return out

    def __repr__(self) -> str:
        return f"RightOcclusion(p={self.p}, size={self.size}, count={self.count})"


class ToTensorNormalize:
    """numpy sample -> tensors: left/right float32 (3, H, W) ImageNet-normalised, disp float32 (H, W)
    with unknown pixels (not ``valid``: 0, inf, NaN) set to 0 so no inf reaches a loss, valid/noc
    bool (H, W). Other keys pass through unchanged; samples without ground truth stay without it."""

    def __call__(self, sample: dict) -> dict:
        _check_sample(sample, "sample")
        out = dict(sample)
        out["left"] = normalize(image_to_tensor(sample["left"]))
        out["right"] = normalize(image_to_tensor(sample["right"]))
        if "disp" in sample:
            disp = np.asarray(sample["disp"], dtype=np.float32)
            valid = np.asarray(sample["valid"], bool) if "valid" in sample else np.isfinite(disp) & (disp > 0)
            valid = valid & np.isfinite(disp)
            out["disp"] = torch.from_numpy(np.where(valid, disp, np.float32(0)).astype(np.float32))
            out["valid"] = torch.from_numpy(np.ascontiguousarray(valid))
        if "noc" in sample:
            out["noc"] = torch.from_numpy(np.ascontiguousarray(np.asarray(sample["noc"], bool)))
        return out

    def __repr__(self) -> str:
        return "ToTensorNormalize()"


def train_transform(
    crop: Tuple[int, int] = (256, 512), seed: Optional[int] = None, jitter: bool = True, occlusion: bool = True
) -> Compose:
    """The paper's training augmentation: random crop, per-view photometric jitter, right-view
    occlusion patches, ImageNet normalisation. ``seed`` makes the whole chain a pure function of it."""
    if len(crop) != 2:
        raise ValueError(f"crop: expected (h, w), got {crop}")
    seeds = np.random.SeedSequence(seed).spawn(3) if seed is not None else [None] * 3
    rngs = [np.random.default_rng(s) if s is not None else None for s in seeds]
    steps: List[Callable[[dict], dict]] = [RandomCrop(crop[0], crop[1], rng=rngs[0])]
    if jitter:
        steps.append(PhotometricJitter(rng=rngs[1]))
    if occlusion:
        steps.append(RightOcclusion(rng=rngs[2]))
    steps.append(ToTensorNormalize())
    return Compose(steps)


def eval_transform() -> Compose:
    """Evaluation: tensors and normalisation only, at full size (pad with ``pad_to_multiple`` in the model call)."""
    return Compose([ToTensorNormalize()])

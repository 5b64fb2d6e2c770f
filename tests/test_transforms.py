import numpy as np
import pytest
import torch

from ghoststereo.data.transforms import (
    IMAGENET_MEAN,
    IMAGENET_STD,
    Compose,
    PhotometricJitter,
    RandomCrop,
    RightOcclusion,
    ToTensorNormalize,
    eval_transform,
    image_to_tensor,
    normalize,
    pad_to_multiple,
    resize_image,
    train_transform,
    unpad,
    upsample_disparity,
)


def _sample(h=40, w=60, seed=0):
    rng = np.random.default_rng(seed)
    left = rng.integers(0, 256, size=(h, w, 3), dtype=np.uint8)
    right = rng.integers(0, 256, size=(h, w, 3), dtype=np.uint8)
    yy, xx = np.mgrid[0:h, 0:w]
    disp = (yy * 1000 + xx).astype(np.float32)  # encodes its own position
    valid = (xx % 3) != 0
    noc = (yy % 2) == 0
    return {"left": left, "right": right, "disp": disp, "valid": valid, "noc": noc, "name": "s"}


# ------------------------------------------------------------------ existing helpers


def test_pad_to_multiple_and_unpad_round_trip_including_zero_pad():
    x = torch.arange(2 * 3 * 30 * 50, dtype=torch.float32).view(2, 3, 30, 50)
    y, pads = pad_to_multiple(x, 32)
    assert y.shape[-2:] == (32, 64) and pads == (2, 0, 0, 14)
    torch.testing.assert_close(y[..., 2:, :50], x)
    torch.testing.assert_close(y[..., 0, :50], x[..., 0, :])  # replicate at the top
    torch.testing.assert_close(unpad(y, pads), x)
    z, pads0 = pad_to_multiple(torch.zeros(1, 3, 64, 96), 32)
    assert pads0 == (0, 0, 0, 0) and unpad(z, pads0).shape == z.shape
    img = torch.zeros(3, 33, 65)
    p, pd = pad_to_multiple(img, 32)
    assert p.shape == (3, 64, 96) and unpad(p, pd).shape == img.shape
    with pytest.raises(ValueError, match="multiple"):
        pad_to_multiple(x, 0)


def test_image_to_tensor_and_normalize():
    img = np.full((2, 3, 3), 255, np.uint8)
    t = image_to_tensor(img)
    assert t.shape == (3, 2, 3) and t.dtype == torch.float32 and float(t.max()) == 1.0
    n = normalize(t)
    torch.testing.assert_close(n[:, 0, 0], torch.tensor([(1 - m) / s for m, s in zip(IMAGENET_MEAN, IMAGENET_STD)]))
    assert image_to_tensor(np.zeros((4, 5), np.uint8)).shape == (3, 4, 5)
    with pytest.raises(ValueError, match="image"):
        image_to_tensor(np.zeros((4, 5), np.int32))
    floats = torch.rand(3, 4, 5)
    torch.testing.assert_close(image_to_tensor(floats), floats)
    with pytest.raises(ValueError, match=r"image: expected float values in \[0, 1\], got \[0, 255\]"):
        image_to_tensor(torch.from_numpy(np.array([0, 255], np.uint8)).float().repeat(3, 2, 1))
    with pytest.raises(ValueError, match="in \\[0, 1\\]"):
        image_to_tensor(torch.full((3, 2, 2), float("nan")))


# ------------------------------------------------------------------ RandomCrop


def test_random_crop_same_window_everywhere():
    s = _sample()
    out = RandomCrop(16, 24, seed=3)(s)
    d = out["disp"]
    assert d.shape == (16, 24) and out["left"].shape == (16, 24, 3)
    y0, x0 = int(d[0, 0]) // 1000, int(d[0, 0]) % 1000
    np.testing.assert_array_equal(out["left"], s["left"][y0 : y0 + 16, x0 : x0 + 24])
    np.testing.assert_array_equal(out["right"], s["right"][y0 : y0 + 16, x0 : x0 + 24])
    np.testing.assert_array_equal(out["valid"], s["valid"][y0 : y0 + 16, x0 : x0 + 24])
    np.testing.assert_array_equal(out["noc"], s["noc"][y0 : y0 + 16, x0 : x0 + 24])
    assert out["name"] == "s"
    # windows vary and cover the range
    crop = RandomCrop(16, 24, seed=4)
    corners = {int(crop(s)["disp"][0, 0]) for _ in range(50)}
    assert len(corners) > 10


def test_random_crop_pads_small_images():
    s = _sample(10, 20)
    out = RandomCrop(16, 24, seed=0)(s)
    assert out["left"].shape == (16, 24, 3) and out["disp"].shape == (16, 24)
    # padding is at the top and on the right: zeros, invalid, never scored
    assert not out["valid"][:6].any() and not out["valid"][:, 20:].any()
    assert (out["left"][:6] == 0).all() and (out["disp"][:, 20:] == 0).all()
    np.testing.assert_array_equal(out["left"][6:, :20], s["left"])


def test_random_crop_seeding():
    s = _sample()
    a = [RandomCrop(8, 8, seed=11)(s)["disp"][0, 0] for _ in range(3)]
    b = [RandomCrop(8, 8, seed=11)(s)["disp"][0, 0] for _ in range(3)]
    assert a == b
    crop = RandomCrop(8, 8, rng=np.random.default_rng(5))
    seq = [crop(s)["disp"][0, 0] for _ in range(5)]
    crop2 = RandomCrop(8, 8, rng=np.random.default_rng(5))
    assert seq == [crop2(s)["disp"][0, 0] for _ in range(5)]
    torch.manual_seed(123)
    x = [RandomCrop(8, 8)(s)["disp"][0, 0] for _ in range(2)]
    torch.manual_seed(123)
    y = [RandomCrop(8, 8)(s)["disp"][0, 0] for _ in range(2)]
    assert x == y
    with pytest.raises(ValueError, match="h, w"):
        RandomCrop(0, 5)
    g1, g2 = torch.Generator().manual_seed(7), torch.Generator().manual_seed(7)
    assert RandomCrop(8, 8, rng=g1)(s)["disp"][0, 0] == RandomCrop(8, 8, rng=g2)(s)["disp"][0, 0]
    with pytest.raises(ValueError, match="rng"):
        RandomCrop(4, 4, rng=42)


# ------------------------------------------------------------------ photometric jitter


def test_photometric_apply_by_hand():
    img = np.array([[[100, 50, 200], [0, 255, 128]]], np.uint8)
    same = PhotometricJitter.apply(img, 1.0, 1.0, 1.0, 1.0)
    assert np.abs(same.astype(int) - img).max() <= 1
    bright = PhotometricJitter.apply(img, 2.0, 1.0, 1.0, 1.0)
    np.testing.assert_array_equal(bright, np.clip(img.astype(int) * 2, 0, 255))
    grey = PhotometricJitter.apply(img, 1.0, 1.0, 0.0, 1.0)
    assert (grey[..., 0] == grey[..., 1]).all() and (grey[..., 1] == grey[..., 2]).all()
    expected = round(0.299 * 100 + 0.587 * 50 + 0.114 * 200)
    assert abs(int(grey[0, 0, 0]) - expected) <= 1
    g = PhotometricJitter.apply(img, 1.0, 1.0, 1.0, 2.0)
    assert abs(int(g[0, 0, 0]) - round(255 * (100 / 255) ** 2)) <= 1
    flat = PhotometricJitter.apply(img, 1.0, 0.0, 1.0, 1.0)
    assert np.ptp(flat.astype(int)) <= 1  # zero contrast: everything at the mean grey


def test_photometric_per_view_and_seeded():
    s = _sample()
    a = PhotometricJitter(seed=1)(s)
    b = PhotometricJitter(seed=1)(s)
    np.testing.assert_array_equal(a["left"], b["left"])
    np.testing.assert_array_equal(a["right"], b["right"])
    # per view: the two views get different factors (compare mean brightness ratios)
    ratios = []
    jit = PhotometricJitter(seed=2, contrast=(1, 1), saturation=(1, 1), gamma=(1, 1), brightness=(0.5, 0.9))
    for _ in range(5):
        o = jit(s)
        ratios.append((o["left"].mean() / s["left"].mean()) / (o["right"].mean() / s["right"].mean()))
    assert np.std(ratios) > 0.01
    sym = PhotometricJitter(
        seed=2, asymmetric=False, contrast=(1, 1), saturation=(1, 1), gamma=(1, 1), brightness=(0.5, 0.9)
    )(s)
    assert abs(sym["left"].mean() / s["left"].mean() - sym["right"].mean() / s["right"].mean()) < 0.01
    assert a["disp"] is s["disp"]  # geometry untouched
    with pytest.raises(ValueError, match="brightness"):
        PhotometricJitter(brightness=(2.0, 1.0))


# ------------------------------------------------------------------ right occlusion


def test_right_occlusion_patches():
    s = _sample(80, 120)
    out = RightOcclusion(p=1.0, size=(10, 20), seed=0)(s)
    np.testing.assert_array_equal(out["left"], s["left"])
    changed = (out["right"] != s["right"]).any(axis=2)
    ys, xs = np.nonzero(changed)
    assert changed.any()
    h, w = ys.max() - ys.min() + 1, xs.max() - xs.min() + 1
    assert 10 <= h <= 20 and 10 <= w <= 20
    patch = out["right"][ys.min() : ys.max() + 1, xs.min() : xs.max() + 1]
    fill = s["right"].reshape(-1, 3).mean(axis=0).round()
    np.testing.assert_array_equal(patch, np.broadcast_to(fill.astype(np.uint8), patch.shape))
    np.testing.assert_array_equal(out["disp"], s["disp"])
    never = RightOcclusion(p=0.0, seed=0)(s)
    np.testing.assert_array_equal(never["right"], s["right"])
    hits = sum((RightOcclusion(p=0.5, seed=i)(s)["right"] != s["right"]).any() for i in range(40))
    assert 8 < hits < 32


# ------------------------------------------------------------------ tensors and composers


def test_to_tensor_normalize():
    s = _sample()
    s["disp"][0, 0] = np.inf
    s["valid"][0, 0] = True  # an inconsistent input: inf is never kept as valid
    out = ToTensorNormalize()(s)
    assert out["left"].shape == (3, 40, 60) and out["left"].dtype == torch.float32
    torch.testing.assert_close(out["left"], normalize(image_to_tensor(s["left"])))
    assert out["disp"].dtype == torch.float32 and out["disp"].shape == (40, 60)
    assert out["valid"].dtype == torch.bool and not out["valid"][0, 0]
    assert torch.isfinite(out["disp"]).all() and (out["disp"][~out["valid"]] == 0).all()
    assert out["noc"].dtype == torch.bool and out["name"] == "s"
    nogt = ToTensorNormalize()({"left": s["left"], "right": s["right"], "name": "x"})
    assert "disp" not in nogt and "valid" not in nogt


def test_train_and_eval_transform():
    s = _sample(300, 600)
    a = train_transform(crop=(256, 512), seed=9)(s)
    b = train_transform(crop=(256, 512), seed=9)(s)
    c = train_transform(crop=(256, 512), seed=10)(s)
    assert a["left"].shape == (3, 256, 512) and a["disp"].shape == (256, 512) and a["valid"].dtype == torch.bool
    for k in ("left", "right", "disp", "valid"):
        torch.testing.assert_close(a[k], b[k])
    assert not torch.equal(a["left"], c["left"])
    e = eval_transform()(s)
    assert e["left"].shape == (3, 300, 600)
    assert isinstance(train_transform(seed=1), Compose)
    s["valid"][:] = True  # so the position code in disp survives ToTensorNormalize
    plain = train_transform(crop=(32, 32), seed=1, jitter=False, occlusion=False)(s)
    d = plain["disp"]
    y0, x0 = int(d[0, 0]) // 1000, int(d[0, 0]) % 1000
    torch.testing.assert_close(plain["left"], normalize(image_to_tensor(s["left"][y0 : y0 + 32, x0 : x0 + 32])))


def test_downscale_disparity_by_hand():
    from ghoststereo.data.transforms import downscale_disparity

    disp = np.arange(20, dtype=np.float32).reshape(4, 5)
    # k=2: 2x2 block centres (the blocks' means), the 5th column dropped like the images'
    np.testing.assert_allclose(downscale_disparity(disp, 2), [[1.5, 2.5], [6.5, 7.5]])
    d6 = np.arange(36, dtype=np.float32).reshape(6, 6)
    # k=3: the block's centre pixel (1, 1) = 7 and (1, 4) = 10, divided by 3
    np.testing.assert_allclose(downscale_disparity(d6, 3), [[7 / 3, 10 / 3], [25 / 3, 28 / 3]])
    np.testing.assert_array_equal(downscale_disparity(disp, 1), disp)
    disp[1, 1] = np.inf  # a centre pixel of block (0, 0) for k=2
    out = downscale_disparity(disp, 2)
    assert np.isinf(out[0, 0]) and np.isfinite(out[0, 1])
    d6[0, 0] = np.inf  # not a centre pixel for k=3: the block stays known
    assert np.isfinite(downscale_disparity(d6, 3)[0, 0])
    for bad in (0, 1.5, True):
        with pytest.raises(ValueError, match="factor"):
            downscale_disparity(disp, bad)
    with pytest.raises(ValueError, match="disp"):
        downscale_disparity(np.zeros((1, 5)), 2)


def test_resize_image_takes_area_means_when_shrinking():
    img = np.zeros((4, 6, 3), np.uint8)
    img[:2, :2] = (10, 20, 30)
    img[2:, 4:] = 200
    small = resize_image(img, (2, 3))
    assert small.dtype == np.uint8 and small.shape == (2, 3, 3)
    np.testing.assert_array_equal(small[0, 0], (10, 20, 30))
    np.testing.assert_array_equal(small[1, 2], (200, 200, 200))
    assert (small[0, 1:] == 0).all() and (small[1, :2] == 0).all()
    grey = np.arange(24, dtype=np.uint8).reshape(4, 6)
    np.testing.assert_array_equal(resize_image(grey, (2, 3)), np.round(grey.reshape(2, 2, 3, 2).mean((1, 3))))
    assert resize_image(grey, (8, 12)).shape == (8, 12)  # growing: bilinear
    with pytest.raises(ValueError, match="image: expected a uint8"):
        resize_image(grey.astype(np.float32), (2, 3))
    with pytest.raises(ValueError, match="size: expected a positive"):
        resize_image(grey, (0, 3))


def test_upsample_disparity_scales_values_and_never_blends_unknown_pixels():
    d = np.full((5, 8), 3.0, np.float32)
    up = upsample_disparity(d, (10, 16))
    assert up.shape == (10, 16) and up.dtype == np.float32
    np.testing.assert_allclose(up, 6.0, rtol=1e-6)  # disparity is a horizontal length: x 16/8
    np.testing.assert_allclose(upsample_disparity(d, (10, 24)), 9.0, rtol=1e-6)
    d[:, :4] = np.inf
    d[0, 7] = np.nan
    up = upsample_disparity(d, (10, 16))
    assert np.isinf(up[:, :8]).all() and np.isinf(up[:2, 14:]).all()
    rest = np.isfinite(up)
    assert rest[2:, 8:].all() and not np.isnan(up).any()
    np.testing.assert_allclose(up[rest], 6.0, rtol=1e-6)  # known pixels keep their value next to unknown ones
    ramp = np.tile(np.arange(4, dtype=np.float32), (2, 1))
    # pixel centres aligned: output column x samples input column (x + 0.5) / 2 - 0.5, then x 2
    np.testing.assert_allclose(
        upsample_disparity(ramp, (2, 8))[0, 2:6], 2 * np.array([0.75, 1.25, 1.75, 2.25]), rtol=1e-6
    )
    with pytest.raises(ValueError, match="disp: expected an"):
        upsample_disparity(np.zeros(3), (2, 2))

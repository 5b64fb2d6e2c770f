import numpy as np
import pytest

from ghoststereo.data.datasets import build_dataset
from ghoststereo.data.synthetic import SyntheticStereo, procedural_textures, warp_right_to_left

SIZE = (96, 192)
MAXD = 64


@pytest.fixture(scope="module")
def plain():
    return SyntheticStereo(6, size=SIZE, max_disp=MAXD, seed=3, photometric=False)


def _warp_error(sample, disp=None):
    img, inside = warp_right_to_left(sample["right"], sample["disp"] if disp is None else disp)
    err = np.abs(img - sample["left"].astype(np.float32)).mean(axis=2)
    return err, inside


def test_sample_contents(plain):
    s = plain[0]
    assert s["left"].shape == s["right"].shape == SIZE + (3,) and s["left"].dtype == np.uint8
    assert s["disp"].shape == SIZE and s["disp"].dtype == np.float32
    assert s["valid"].all() and s["noc"].dtype == bool
    assert 0.3 < s["noc"].mean() < 1.0
    assert s["disp"].min() >= plain.min_disp and s["disp"].max() < MAXD
    assert s["name"] == "synthetic_3_0" and len(plain) == 6
    assert s["left"].std() > 10  # textured, not blank


def test_deterministic_by_seed_and_index():
    a = SyntheticStereo(4, size=SIZE, max_disp=MAXD, seed=7)
    b = SyntheticStereo(4, size=SIZE, max_disp=MAXD, seed=7)
    c = SyntheticStereo(4, size=SIZE, max_disp=MAXD, seed=8)
    first = a[2]
    _ = a[1]  # order of access must not matter
    again = a[2]
    other = b[2]
    for k in ("left", "right", "disp", "noc"):
        np.testing.assert_array_equal(first[k], again[k])
        np.testing.assert_array_equal(first[k], other[k])
    assert not np.array_equal(first["disp"], c[2]["disp"])
    assert not np.array_equal(first["left"], a[3]["left"])
    np.testing.assert_array_equal(a[-1]["disp"], a[3]["disp"])
    with pytest.raises(IndexError):
        a[4]


def test_warping_right_by_gt_reproduces_left_on_noc(plain):
    for i in range(len(plain)):
        s = plain[i]
        err, inside = _warp_error(s)
        noc = s["noc"]
        assert np.median(err[noc]) < 1.0, i
        assert err[noc].mean() < 3.0, i
        # the same check with a wrong disparity fails: the agreement is not a property of the textures
        shifted, _ = _warp_error(s, s["disp"] + 2.0)
        assert shifted[noc].mean() > 3 * err[noc].mean() + 1.0, i
        occ = inside & ~noc
        if occ.sum() > 200:
            assert err[occ].mean() > 3 * err[noc].mean(), i


def test_warping_is_sub_level_exact_with_smooth_textures():
    smooth = [procedural_textures(1, size=128)[5]]  # low-frequency noise: interpolation error vanishes
    ds = SyntheticStereo(3, size=SIZE, max_disp=MAXD, seed=1, photometric=False, textures=smooth)
    for i in range(3):
        s = ds[i]
        err, _ = _warp_error(s)
        assert err[s["noc"]].mean() < 0.6 and np.percentile(err[s["noc"]], 99) < 3.0


def test_right_view_shows_nearest_layer(plain):
    for i in range(3):
        s = plain.render(i, right_disparity=True)
        d, dr = s["disp"], s["disp_right"]
        h, w = d.shape
        rows = np.arange(h)[:, None]
        xr = np.arange(w)[None, :] - d
        inside = (xr >= 0) & (xr <= w - 1)
        xi = np.clip(np.round(xr), 0, w - 1).astype(int)
        seen = dr[rows, xi]
        noc = s["noc"]
        # visible points: the right view sees the same surface (same disparity up to the rounding of x)
        assert np.abs(seen - d)[noc].max() < 1.0
        # every left point that lands on a right pixel centre: the right view shows that point or
        # something nearer (larger disparity), never a farther surface -- the z-buffer ordering
        near = inside & (np.abs(xr - np.round(xr)) < 0.02)
        assert (seen[near] < d[near] - 0.2).sum() <= max(1, 0.01 * near.sum())
        hidden = near & (seen > d + 1.0)
        assert hidden.sum() > 0 and not noc[hidden].any()


def test_photometric_differences_between_views():
    a = SyntheticStereo(2, size=SIZE, max_disp=MAXD, seed=5, photometric=True)
    b = SyntheticStereo(2, size=SIZE, max_disp=MAXD, seed=5, photometric=False)
    np.testing.assert_array_equal(a[0]["disp"], b[0]["disp"])
    ea, _ = _warp_error(a[0])
    eb, _ = _warp_error(b[0])
    noc = a[0]["noc"]
    assert ea[noc].mean() > eb[noc].mean() + 1.0


def test_disparity_distribution_covers_range():
    ds = SyntheticStereo(12, size=(64, 256), max_disp=192, seed=0)
    d = np.concatenate([ds[i]["disp"].ravel() for i in range(len(ds))])
    assert d.min() < 0.1 * 192 and d.max() > 0.6 * 192
    assert np.median(d) < 0.5 * 192  # more mass at small and medium disparities


def test_default_scenes_are_those_rendered_before_range_scale_existed():
    # sha256 of left, right, disp, noc as rendered by the generator at commit ec5e631 (the one the
    # step-14,400 weights were trained on): the option must not change the default scenes
    import hashlib

    want = [
        "906f5ef6a97a344cc29a71c718c1cc80249f7eaf32b83b1f8b5bd9d7b00ec2e4",
        "24ed07046ff46b598ab3496973b90c956d18a06a2fae645acd03e04b069529c1",
        "ff98a69ac11f3e8eb02e1db09d6f90b254bd1832452ea6ead5ee47f576d16c1c",
    ]
    ds = SyntheticStereo(3, size=(48, 96), max_disp=40, seed=7)
    for i, w in enumerate(want):
        h = hashlib.sha256()
        for k in ("left", "right", "disp", "noc"):
            h.update(np.ascontiguousarray(ds[i][k]).tobytes())
        assert h.hexdigest() == w, i


def test_range_scale_moves_mass_to_small_disparities_per_scene():
    plain = SyntheticStereo(24, size=(64, 256), max_disp=192, seed=3)
    same = SyntheticStereo(24, size=(64, 256), max_disp=192, seed=3, range_scale=(1.0, 1.0))
    for i in (0, 5):  # (1, 1) changes nothing: the scale has its own random stream
        a, b = plain[i], same[i]
        assert all(np.array_equal(a[k], b[k]) for k in ("left", "right", "disp", "noc"))
    ds = SyntheticStereo(24, size=(64, 256), max_disp=192, seed=3, range_scale=(0.25, 1.0), photometric=False)
    tops = np.array([ds.scene_top(i) for i in range(len(ds))])
    assert tops.min() >= 48 - 1e-9 and tops.max() <= 192 and tops.min() < 80 and tops.max() > 140
    assert ds.scene_top(4) == SyntheticStereo(1, size=(64, 256), seed=3, range_scale=(0.25, 1.0)).scene_top(4)
    for i in range(6):
        s = ds[i]
        assert s["disp"].max() < tops[i] and s["disp"].min() >= 0.5
        err, _ = _warp_error(s)  # the right view is still the left one shifted by the ground truth
        noc = s["noc"]
        assert np.median(err[noc]) < 1.0 and err[noc].mean() < 3.0, i
        assert _warp_error(s, s["disp"] + 2.0)[0][noc].mean() > 3 * err[noc].mean() + 1.0, i
    small = np.concatenate([ds[i]["disp"].ravel() for i in range(12)])
    full = np.concatenate([plain[i]["disp"].ravel() for i in range(12)])
    assert np.median(small) < 0.75 * np.median(full)
    assert SyntheticStereo(1, size=(32, 256), range_scale=[np.float32(0.5), 1]).range_scale == (0.5, 1.0)
    for bad in ((0.0, 1.0), (0.5, 0.25), (0.5, 1.5), (0.5,), "0.5", (True, 1.0), (float("nan"), 1.0)):
        with pytest.raises(ValueError, match="range_scale"):
            SyntheticStereo(2, size=(32, 256), max_disp=192, range_scale=bad)
    with pytest.raises(ValueError, match="range_scale"):  # a top under min_disp + 1 px
        SyntheticStereo(2, size=(32, 48), max_disp=16, range_scale=(0.05, 1.0))


def test_transform_and_factory():
    ds = build_dataset(
        "synthetic", length=3, size=(32, 48), max_disp=16, transform=lambda s: {**s, "tag": s["disp"].shape}
    )
    assert len(ds) == 3 and ds[0]["tag"] == (32, 48)


def test_argument_checks():
    with pytest.raises(ValueError, match="max_disp"):
        SyntheticStereo(2, size=(32, 48), max_disp=64)
    with pytest.raises(ValueError, match="size"):
        SyntheticStereo(2, size=(4, 48), max_disp=2)
    with pytest.raises(ValueError, match="length"):
        SyntheticStereo(-1)
    with pytest.raises(ValueError, match="textures"):
        SyntheticStereo(2, size=(32, 48), max_disp=16, textures=[np.zeros((5, 5))])


def test_pickles_small_and_renders_the_same():
    import pickle

    ds = SyntheticStereo(3, size=(32, 64), max_disp=16, seed=2)
    blob = pickle.dumps(ds)
    assert len(blob) < 10_000  # the texture bank is rebuilt in a spawned worker, not shipped
    copy = pickle.loads(blob)
    np.testing.assert_array_equal(copy[1]["left"], ds[1]["left"])
    custom = SyntheticStereo(2, size=(32, 64), max_disp=16, textures=[procedural_textures(0, size=32)[2]])
    np.testing.assert_array_equal(pickle.loads(pickle.dumps(custom))[0]["right"], custom[0]["right"])


def test_missing_scikit_image_is_announced(monkeypatch):
    import sys

    from ghoststereo.data import synthetic

    monkeypatch.setitem(sys.modules, "skimage", None)  # import skimage now raises ImportError
    with pytest.warns(RuntimeWarning, match="scikit-image is not installed"):
        assert synthetic._load_photos(64) == []

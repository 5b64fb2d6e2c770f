"""OpenCV SGBM baseline on the real Motorcycle pair, and KITTI-style hole filling."""

import numpy as np
import pytest

pytest.importorskip("cv2", reason="the SGBM baseline needs opencv-python-headless (extra 'demo')")

from ghoststereo import classical, metrics  # noqa: E402
from ghoststereo.data.datasets import motorcycle_pair  # noqa: E402


@pytest.fixture(scope="module")
def motorcycle():
    left, right, disp, valid, _ = motorcycle_pair()
    return left, right, disp, valid


def test_sgbm_on_motorcycle_is_in_the_known_range(motorcycle):
    left, right, gt, valid = motorcycle
    d = classical.sgbm(left, right, max_disp=64, block_size=5)
    assert d.dtype == np.float32 and d.shape == gt.shape
    holes = ~np.isfinite(d)
    assert 0.08 < holes.mean() < 0.20  # ARCHITECTURE.md: about 13 %
    assert holes[:, :60].mean() > 0.9  # the left border without a full search range
    est = valid & ~holes
    assert 4.0 < metrics.bad(d, gt, est, 2.0) < 10.0  # estimated pixels only: ~7-8 %
    assert 14.0 < metrics.bad(d, gt, valid, 2.0) < 25.0  # holes count as errors: ~19-20 %
    assert np.nanmax(np.where(holes, np.nan, d)) <= 64
    filled = classical.fill_holes(d)
    assert np.isfinite(filled).all()
    assert metrics.bad(filled, gt, valid, 2.0) < metrics.bad(d, gt, valid, 2.0)
    np.testing.assert_array_equal(filled[~holes], d[~holes])


def test_sgbm_modes_and_rounding(motorcycle):
    left, right, _, _ = motorcycle
    small_l, small_r = left[::4, ::4].copy(), right[::4, ::4].copy()
    a = classical.sgbm(small_l, small_r, max_disp=17)  # rounded up to 32
    b = classical.sgbm(small_l, small_r, max_disp=32)
    np.testing.assert_array_equal(a, b)
    c = classical.sgbm(small_l, small_r, max_disp=32, mode="3way")
    assert c.shape == a.shape and np.isfinite(c).mean() > 0.5
    assert classical.sgbm_left_border(17) == 32
    with pytest.raises(ValueError, match="mode"):
        classical.sgbm(small_l, small_r, mode="bm")
    with pytest.raises(ValueError, match="block_size"):
        classical.sgbm(small_l, small_r, block_size=4)
    with pytest.raises(ValueError, match="right: expected the same shape"):
        classical.sgbm(small_l, small_r[:, :-1])
    with pytest.raises(ValueError, match="max_disp"):
        classical.sgbm(small_l, small_r, max_disp=512)


def test_fill_holes_by_hand():
    inf = np.inf
    d = np.array(
        [
            [1.0, inf, inf, 3.0, inf],  # inner run -> min(1, 3); right border run -> its one neighbour
            [inf, 5.0, 2.0, inf, 4.0],
            [inf, inf, inf, inf, inf],  # no valid pixel: filled along the column afterwards
            [7.0, 8.0, inf, 6.0, 9.0],
        ],
        np.float32,
    )
    f = classical.fill_holes(d)
    np.testing.assert_array_equal(f[0], [1, 1, 1, 3, 3])
    np.testing.assert_array_equal(f[1], [5, 5, 2, 2, 4])
    np.testing.assert_array_equal(f[3], [7, 8, 6, 6, 9])
    np.testing.assert_array_equal(f[2], np.minimum(f[1], f[3]))
    np.testing.assert_array_equal(classical.fill_holes(np.full((2, 3), np.nan)), np.zeros((2, 3)))


def test_default_search_range_follows_the_width():
    from ghoststereo.classical import sgbm_default_max_disp

    # an eighth of the width rounded up to 16, 16..256, and a full-search column left
    assert [sgbm_default_max_disp(w) for w in (20, 128, 129, 741, 1242, 2964, 10000)] == [16, 16, 32, 96, 160, 256, 256]
    assert sgbm_default_max_disp(40) == 16 and sgbm_default_max_disp(17) == 16
    with pytest.raises(ValueError, match="width"):
        sgbm_default_max_disp(0)


def test_penalties_reach_opencv(motorcycle):
    left, right = motorcycle[0][::2, ::2].copy(), motorcycle[1][::2, ::2].copy()
    sgbm, sgbm_penalties = classical.sgbm, classical.sgbm_penalties
    default = sgbm(left, right, max_disp=32, block_size=5, mode="3way")
    p1, p2 = sgbm_penalties(5, 3)
    assert (p1, p2) == (600, 2400)
    np.testing.assert_array_equal(sgbm(left, right, max_disp=32, block_size=5, mode="3way", p1=p1, p2=p2), default)
    smooth = sgbm(left, right, max_disp=32, block_size=5, mode="3way", p1=p1, p2=20 * p2)
    assert not np.array_equal(smooth, default)
    with pytest.raises(ValueError, match="p2: expected more than p1"):
        sgbm(left, right, max_disp=32, p1=100, p2=100)
    with pytest.raises(ValueError, match="p1: expected an integer"):
        sgbm(left, right, max_disp=32, p1=-1)

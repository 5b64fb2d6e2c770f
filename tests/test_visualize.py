"""Colour map, error map, colour bar and panels."""

import numpy as np
import pytest
from PIL import Image

from ghoststereo import visualize as vis


def test_colour_map_is_documented_and_unknown_stands_out():
    d = np.array([[0.0, 192.0, 96.0, -5.0, 500.0, np.inf, np.nan]])
    c = vis.colorize_disparity(d, 0.0, 192.0)
    assert c.dtype == np.uint8 and c.shape == (1, 7, 3)
    np.testing.assert_array_equal(c[0, 0], vis.DISPARITY_COLORS[0])  # vmin: dark blue
    np.testing.assert_array_equal(c[0, 1], vis.DISPARITY_COLORS[-1])  # vmax: dark red
    np.testing.assert_array_equal(c[0, 2], [0, 255, 0])  # middle control point: green
    np.testing.assert_array_equal(c[0, 3], c[0, 0])  # clipped below
    np.testing.assert_array_equal(c[0, 4], c[0, 1])  # clipped above
    assert (c[0, 5:] == vis.UNKNOWN_COLOR).all()  # unknown: magenta, a colour the map never reaches
    ramp = vis.colorize_disparity(np.linspace(0, 192, 5000)[None], 0, 192)[0]
    assert not ((ramp[:, 0] > 128) & (ramp[:, 2] > 128)).any()
    # the same disparity gets the same colour whatever else is in the image
    np.testing.assert_array_equal(vis.colorize_disparity(np.array([[96.0]]))[0, 0], c[0, 2])
    with pytest.raises(ValueError, match="vmax"):
        vis.colorize_disparity(d, 5, 5)


def test_error_map_bins():
    gt = np.array([[10.0, 10, 10, 10, 10, 10, 10, np.inf]])
    pred = np.array([[10.2, 10.7, 11.5, 13.0, 16.0, 30.0, np.inf, 3.0]])
    e = vis.error_map(pred, gt)
    expected = [c for _, c in vis.ERROR_BINS] + [vis.MISSING_COLOR, (0, 0, 0)]
    np.testing.assert_array_equal(e[0], np.array(expected, np.uint8))
    with pytest.raises(ValueError, match="shape"):
        vis.error_map(pred[:, :3], gt)


def test_png_metadata_colour_bar_and_panel(tmp_path):
    c = vis.colorize_disparity(np.linspace(0, 64, 200).reshape(10, 20), 0, 64)
    vis.save_png(tmp_path / "c.png", c, vis.disparity_png_metadata(0, 64))
    with Image.open(tmp_path / "c.png") as im:
        assert im.text["disparity_vmin"] == "0" and im.text["disparity_vmax"] == "64"
        assert im.text["disparity_unit"] == "px" and "magenta (255,0,255) = unknown" in im.text["colormap"]
        np.testing.assert_array_equal(np.asarray(im), c)
    assert [p.name for p in tmp_path.iterdir()] == ["c.png"]  # no temporary left behind
    bar = vis.colorbar(300, 0, 64)
    assert bar.shape == (40, 300, 3)
    np.testing.assert_array_equal(bar[0, 0], vis.DISPARITY_COLORS[0])
    np.testing.assert_array_equal(bar[0, -1], vis.DISPARITY_COLORS[-1])
    panel = vis.side_by_side([c, c, np.zeros((5, 30, 3), np.uint8)], ["a", "b", "c"], columns=2)
    # rows: max(10, 10)+22 caption and 5+22; columns: max(20, 30) and 20, gap 4
    assert panel.shape == ((10 + 22) + 4 + (5 + 22), 30 + 4 + 20, 3)


def test_colour_map_interpolates_between_control_points():
    # the table the map is drawn from is the piecewise-linear map itself, at 1/1020 of a segment
    d = np.random.default_rng(0).uniform(-5, 70, (1, 20000))
    t = np.clip(d / 64.0, 0, 1) * (len(vis.DISPARITY_COLORS) - 1)
    i0 = np.minimum(np.floor(t).astype(int), len(vis.DISPARITY_COLORS) - 2)
    exact = vis.DISPARITY_COLORS[i0] * (1 - (t - i0))[..., None] + vis.DISPARITY_COLORS[i0 + 1] * (t - i0)[..., None]
    got = vis.colorize_disparity(d, 0, 64).astype(float)
    assert np.abs(got - exact).max() <= 1.0


def test_robust_range_is_the_maps_own_percentiles():
    rng = np.random.default_rng(1)
    d = rng.uniform(7, 60, (50, 80)).astype(np.float32)
    d[0, :5] = 1e6  # outliers do not stretch the range
    d[1, :10] = np.inf
    lo, hi = vis.robust_range(d)
    np.testing.assert_allclose((lo, hi), np.percentile(d[np.isfinite(d)], [1, 99]), rtol=1e-6)
    assert 7 <= lo < 8 and 59 < hi <= 60
    assert vis.robust_range(np.full((3, 3), np.inf)) == (0.0, 1.0)
    assert vis.robust_range(np.full((3, 3), 4.0)) == (3.5, 4.5)
    # larger maps: a regular sample, close to the exact percentiles
    big = rng.uniform(0, 100, (600, 700)).astype(np.float32)
    lo, hi = vis.robust_range(big, max_samples=10000)
    np.testing.assert_allclose((lo, hi), np.percentile(big, [1, 99]), atol=1.0)


@pytest.mark.parametrize("bar", [False, True])
def test_save_disparity_png_streams_the_colour_map_with_metadata_and_bar(tmp_path, bar):
    d = np.random.default_rng(2).uniform(0, 60, (123, 77)).astype(np.float32)
    d[3:9, 5:20] = np.nan
    meta = vis.disparity_png_metadata(5.5, 50, "px", "fixed (--color-range)")
    vis.save_disparity_png(tmp_path / "d.png", d, 5.5, 50, meta, color_bar=bar)
    with Image.open(tmp_path / "d.png") as im:
        a = np.asarray(im.convert("RGB"))
        assert im.mode == "RGB" and im.text == meta
    np.testing.assert_array_equal(a[:123], vis.colorize_disparity(d, 5.5, 50))
    assert a.shape[0] == (123 + 4 + 40 if bar else 123)
    if bar:
        np.testing.assert_array_equal(a[127, 0], vis.DISPARITY_COLORS[0])
        np.testing.assert_array_equal(a[127, -1], vis.DISPARITY_COLORS[-1])
    assert [p.name for p in tmp_path.iterdir()] == ["d.png"]


def test_save_disparity_png_memory_does_not_grow_with_the_map(tmp_path):
    import tracemalloc

    peaks = []
    for h in (500, 2000):  # 1.5 and 6 Mpx
        d = np.linspace(0, 60, h * 3000, dtype=np.float32).reshape(h, 3000)
        tracemalloc.start()
        vis.save_disparity_png(tmp_path / "m.png", d, 0, 60)
        peaks.append(tracemalloc.get_traced_memory()[1])
        tracemalloc.stop()
    # a whole-image writer needs >= 3 bytes per pixel for the RGB image alone (18 MB at 6 Mpx)
    assert peaks[1] < 1.3 * peaks[0] + 2e6 and peaks[1] < 40e6, peaks
    with Image.open(tmp_path / "m.png") as im:
        assert im.size == (3000, 2000)
        np.testing.assert_array_equal(np.asarray(im)[::97], vis.colorize_disparity(d[::97], 0, 60))

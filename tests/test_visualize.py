"""Colour map, error map, colour bar and panels."""

import numpy as np
import pytest
from PIL import Image

from ghoststereo import visualize as vis


def test_colour_map_is_fixed_and_documented():
    d = np.array([[0.0, 192.0, 96.0, -5.0, 500.0, np.inf, np.nan]])
    c = vis.colorize_disparity(d, 0.0, 192.0)
    assert c.dtype == np.uint8 and c.shape == (1, 7, 3)
    np.testing.assert_array_equal(c[0, 0], vis.DISPARITY_COLORS[0])  # vmin: dark blue
    np.testing.assert_array_equal(c[0, 1], vis.DISPARITY_COLORS[-1])  # vmax: dark red
    np.testing.assert_array_equal(c[0, 2], [0, 255, 0])  # middle control point: green
    np.testing.assert_array_equal(c[0, 3], c[0, 0])  # clipped below
    np.testing.assert_array_equal(c[0, 4], c[0, 1])  # clipped above
    assert (c[0, 5:] == 0).all()  # unknown: black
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
        assert "black = unknown" in im.text["colormap"]
        np.testing.assert_array_equal(np.asarray(im), c)
    assert [p.name for p in tmp_path.iterdir()] == ["c.png"]  # no temporary left behind
    bar = vis.colorbar(300, 0, 64)
    assert bar.shape == (40, 300, 3)
    np.testing.assert_array_equal(bar[0, 0], vis.DISPARITY_COLORS[0])
    np.testing.assert_array_equal(bar[0, -1], vis.DISPARITY_COLORS[-1])
    panel = vis.side_by_side([c, c, np.zeros((5, 30, 3), np.uint8)], ["a", "b", "c"], columns=2)
    # rows: max(10, 10)+22 caption and 5+22; columns: max(20, 30) and 20, gap 4
    assert panel.shape == ((10 + 22) + 4 + (5 + 22), 30 + 4 + 20, 3)

import struct

import numpy as np
import pytest
from PIL import Image

from ghoststereo.data.io import (
    read_calib,
    read_disparity,
    read_image,
    read_kitti_calib,
    read_kitti_disparity,
    read_pfm,
    write_kitti_disparity,
    write_pfm,
)

# ----------------------------------------------------------------- PFM


def test_pfm_round_trip_grey_keeps_inf_and_orientation(tmp_path):
    rng = np.random.default_rng(0)
    a = rng.uniform(0, 200, size=(5, 7)).astype(np.float32)
    a[0, 0] = np.inf
    a[4, 6] = -3.5
    p = tmp_path / "a.pfm"
    write_pfm(p, a)
    b = read_pfm(p)
    assert b.dtype == np.float32 and b.shape == (5, 7)
    np.testing.assert_array_equal(a, b)
    raw = p.read_bytes()
    assert raw.startswith(b"Pf\n7 5\n-1.0\n")
    # rows are stored bottom to top: the first sample on disk is the bottom-left pixel
    assert struct.unpack("<f", raw[12:16])[0] == a[4, 0]


def test_pfm_round_trip_colour(tmp_path):
    a = np.arange(2 * 3 * 3, dtype=np.float32).reshape(2, 3, 3)
    p = tmp_path / "c.pfm"
    write_pfm(p, a)
    assert p.read_bytes().startswith(b"PF\n")
    np.testing.assert_array_equal(read_pfm(p), a)


def test_pfm_big_endian_hand_made(tmp_path):
    # 3 wide, 2 high; top row (1, 2, 3), bottom row (4, 5, inf). Disk order: bottom row first.
    body = struct.pack(">6f", 4.0, 5.0, float("inf"), 1.0, 2.0, 3.0)
    p = tmp_path / "be.pfm"
    p.write_bytes(b"Pf\n3 2\n1.0\n" + body)
    got = read_pfm(p)
    assert got.dtype == np.float32 and got.dtype.byteorder in ("=", "<", "|")
    np.testing.assert_array_equal(got, np.array([[1, 2, 3], [4, 5, np.inf]], np.float32))


def test_pfm_little_endian_with_comments_and_crlf(tmp_path):
    body = struct.pack("<4f", 9.0, 8.0, 7.0, 6.0)
    p = tmp_path / "le.pfm"
    p.write_bytes(b"Pf\r\n# written by a tool\r\n2 2\r\n-1.000000\r\n" + body)
    np.testing.assert_array_equal(read_pfm(p), np.array([[7, 6], [9, 8]], np.float32))


def test_pfm_first_sample_byte_that_looks_like_whitespace(tmp_path):
    # The first data byte is 0x20 (a space) and the file has a trailing newline: the reader must not
    # take that byte for part of the header's line end.
    first = struct.unpack("<f", b"\x20\x00\x80\x3f")[0]
    body = struct.pack("<2f", first, 2.0)
    p = tmp_path / "ws.pfm"
    p.write_bytes(b"Pf\n2 1\n-1.0\n" + body + b"\n")
    np.testing.assert_array_equal(read_pfm(p), np.array([[first, 2.0]], np.float32))
    # colour data under a grey header (three times the samples) is refused, not cut to its bottom rows
    p.write_bytes(b"Pf\n2 1\n-1.0\n" + struct.pack("<6f", *range(6)))
    with pytest.raises(ValueError, match="bytes after the 2x1x1 samples"):
        read_pfm(p)


def test_pfm_big_endian_colour_hand_made(tmp_path):
    body = struct.pack(">6f", 10, 11, 12, 20, 21, 22)  # 1 wide, 2 high; bottom pixel first
    p = tmp_path / "bec.pfm"
    p.write_bytes(b"PF\n1 2\n1\n" + body)
    np.testing.assert_array_equal(read_pfm(p), np.array([[[20, 21, 22]], [[10, 11, 12]]], np.float32))


def test_pfm_errors(tmp_path):
    with pytest.raises(FileNotFoundError, match="missing.pfm"):
        read_pfm(tmp_path / "missing.pfm")
    p = tmp_path / "bad.pfm"
    p.write_bytes(b"P6\n2 2\n255\n" + bytes(12))
    with pytest.raises(ValueError, match="magic"):
        read_pfm(p)
    p.write_bytes(b"Pf\n4 4\n-1\n" + bytes(8))
    with pytest.raises(ValueError, match="truncated"):
        read_pfm(p)
    with pytest.raises(ValueError, match="array"):
        write_pfm(tmp_path / "x.pfm", np.zeros((2, 2, 2)))


# ----------------------------------------------------------------- KITTI PNG


def test_kitti_disparity_rounding_and_invalid(tmp_path):
    d = np.array([[0.0, 1.0, 1.001953125, -2.0], [np.inf, np.nan, 300.0, 1.5 / 256]], np.float64)
    p = tmp_path / "d.png"
    write_kitti_disparity(p, d)
    with Image.open(p) as im:
        assert im.mode.startswith("I")
        raw = np.array(im).astype(np.int64)
    # round(d*256): 1.001953125*256 = 256.5 -> 256 (numpy rounds half to even), 300*256 = 76800 -> clipped
    np.testing.assert_array_equal(raw, [[0, 256, 256, 0], [0, 0, 65535, 2]])
    disp, valid = read_kitti_disparity(p)
    assert disp.dtype == np.float32 and valid.dtype == bool
    np.testing.assert_array_equal(valid, [[False, True, True, False], [False, False, True, True]])
    np.testing.assert_allclose(disp[0, 1], 1.0)
    np.testing.assert_allclose(disp[1, 2], 65535 / 256)


def test_kitti_disparity_tiny_positive_stays_valid(tmp_path):
    p = tmp_path / "t.png"
    write_kitti_disparity(p, np.array([[0.001, 0.0]], np.float32))  # round(0.256) = 0 would mean "invalid"
    disp, valid = read_kitti_disparity(p)
    np.testing.assert_array_equal(valid, [[True, False]])
    assert disp[0, 0] == pytest.approx(1 / 256)


def test_kitti_disparity_round_trip_precision(tmp_path):
    rng = np.random.default_rng(1)
    d = rng.uniform(0.5, 250, size=(20, 30)).astype(np.float32)
    p = tmp_path / "r.png"
    write_kitti_disparity(p, d)
    back, valid = read_kitti_disparity(p)
    assert valid.all()
    assert np.abs(back - d).max() <= 0.5 / 256 + 1e-6


def test_kitti_disparity_refuses_8bit(tmp_path):
    p = tmp_path / "u8.png"
    Image.fromarray(np.full((3, 3), 7, np.uint8)).save(p)
    with pytest.raises(ValueError, match="16-bit"):
        read_kitti_disparity(p)


def test_read_disparity_dispatch(tmp_path):
    a = np.array([[1.0, np.inf], [0.0, 4.0]], np.float32)
    write_pfm(tmp_path / "a.pfm", a)
    np.save(tmp_path / "a.npy", a)
    for name in ("a.pfm", "a.npy"):
        d, v = read_disparity(tmp_path / name)
        np.testing.assert_array_equal(v, [[True, False], [False, True]])
    with pytest.raises(ValueError, match="extension"):
        read_disparity(tmp_path / "a.tif")
    (tmp_path / "empty.npy").write_bytes(b"")
    with pytest.raises(ValueError, match="not a readable .npy array"):
        read_disparity(tmp_path / "empty.npy")
    np.savez(tmp_path / "z.npz", a=a)
    (tmp_path / "z.npz").rename(tmp_path / "z.npy")
    with pytest.raises(ValueError, match="expected a single .npy array"):
        read_disparity(tmp_path / "z.npy")


# ----------------------------------------------------------------- images


def _rgb(h=4, w=5):
    return (np.arange(h * w * 3).reshape(h, w, 3) * 3 % 256).astype(np.uint8)


@pytest.mark.parametrize("ext", ["png", "ppm", "bmp", "tif"])
def test_read_image_rgb_lossless(tmp_path, ext):
    a = _rgb()
    p = tmp_path / f"a.{ext}"
    Image.fromarray(a).save(p)
    b = read_image(p)
    assert b.dtype == np.uint8 and b.shape == (4, 5, 3)
    np.testing.assert_array_equal(a, b)


def test_read_image_grey_rgba_palette(tmp_path):
    g = (np.arange(20).reshape(4, 5) * 10).astype(np.uint8)
    Image.fromarray(g).save(tmp_path / "g.png")
    out = read_image(tmp_path / "g.png")
    assert out.shape == (4, 5, 3)
    np.testing.assert_array_equal(out[..., 0], g)
    np.testing.assert_array_equal(out[..., 2], g)

    a = _rgb()
    rgba = np.concatenate([a, np.full((4, 5, 1), 9, np.uint8)], axis=2)
    Image.fromarray(rgba).save(tmp_path / "a.png")
    np.testing.assert_array_equal(read_image(tmp_path / "a.png"), a)

    pal = Image.fromarray(a).quantize(colors=8)
    pal.save(tmp_path / "p.png")
    expected = np.array(pal.convert("RGB"))
    np.testing.assert_array_equal(read_image(tmp_path / "p.png"), expected)

    Image.fromarray(g > 100).save(tmp_path / "b.png")  # 1-bit
    np.testing.assert_array_equal(read_image(tmp_path / "b.png")[..., 1], np.where(g > 100, 255, 0))


def test_read_image_16bit_scaled(tmp_path):
    v = np.array([[0, 257, 65535], [32896, 1000, 514]], np.uint16)
    Image.fromarray(v).save(tmp_path / "g16.png")
    out = read_image(tmp_path / "g16.png")
    np.testing.assert_array_equal(out[..., 0], [[0, 1, 255], [128, 4, 2]])
    cv2 = pytest.importorskip("cv2")
    rgb16 = np.stack([v, v // 2, v // 4], axis=2)
    cv2.imwrite(str(tmp_path / "c16.png"), rgb16[..., ::-1])  # OpenCV writes BGR
    out = read_image(tmp_path / "c16.png")
    assert out.dtype == np.uint8 and out.shape == (2, 3, 3)
    assert np.abs(out.astype(int) - np.round(rgb16 / 257.0)).max() <= 1


def test_read_image_missing_names_path(tmp_path):
    with pytest.raises(FileNotFoundError, match="nothere.png"):
        read_image(tmp_path / "nothere.png")


# ----------------------------------------------------------------- calibration

MIDDLEBURY_CALIB = """cam0=[3997.684 0 1176.728; 0 3997.684 1011.728; 0 0 1]
cam1=[3997.684 0 1307.839; 0 3997.684 1011.728; 0 0 1]
doffs=131.111
baseline=193.001
width=2964
height=1988
ndisp=280
isint=0
vmin=31
vmax=257
dyavg=0.918
dymax=1.516
"""


def test_read_calib_middlebury(tmp_path):
    p = tmp_path / "calib.txt"
    p.write_text(MIDDLEBURY_CALIB)
    c = read_calib(p)
    assert c["f"] == pytest.approx(3997.684) and c["fy"] == pytest.approx(3997.684)
    assert c["cx"] == pytest.approx(1176.728) and c["cy"] == pytest.approx(1011.728)
    assert c["cx1"] == pytest.approx(1307.839)
    assert c["doffs"] == pytest.approx(131.111) and c["baseline"] == pytest.approx(193.001)
    assert c["width"] == 2964 and c["height"] == 1988 and c["ndisp"] == 280
    assert isinstance(c["ndisp"], int) and c["cam1"].shape == (3, 3)
    assert c["dymax"] == pytest.approx(1.516)


def test_read_calib_eth3d_without_doffs_derives_it(tmp_path):
    p = tmp_path / "calib.txt"
    p.write_text(
        "cam0=[541.764 0 553.869; 0 541.764 232.396; 0 0 1]\n"
        "cam1=[541.764 0 563.869; 0 541.764 232.396; 0 0 1]\n"
        "baseline=59.9544\nwidth=941\nheight=490\nndisp=32\n"
    )
    c = read_calib(p)
    assert c["doffs"] == pytest.approx(10.0)
    assert c["baseline"] == pytest.approx(59.9544) and c["ndisp"] == 32


def test_read_calib_errors(tmp_path):
    p = tmp_path / "calib.txt"
    p.write_text("baseline=1\n")
    with pytest.raises(ValueError, match="cam0"):
        read_calib(p)
    p.write_text("cam0=[1 0 0; 0 1 0]\n")
    with pytest.raises(ValueError, match="3x3"):
        read_calib(p)
    with pytest.raises(FileNotFoundError, match="none.txt"):
        read_calib(tmp_path / "none.txt")


KITTI_CAM_TO_CAM = """calib_time: 09-Jan-2012 13:57:47
corner_dist: 9.950000e-02
P_rect_00: 7.215377e+02 0.000000e+00 6.095593e+02 0.000000e+00 0.000000e+00 7.215377e+02 1.728540e+02 0.000000e+00 0.000000e+00 0.000000e+00 1.000000e+00 0.000000e+00
P_rect_02: 7.215377e+02 0.000000e+00 6.095593e+02 4.485728e+01 0.000000e+00 7.215377e+02 1.728540e+02 2.163791e-01 0.000000e+00 0.000000e+00 1.000000e+00 2.745884e-03
P_rect_03: 7.215377e+02 0.000000e+00 6.095593e+02 -3.395242e+02 0.000000e+00 7.215377e+02 1.728540e+02 2.199936e+00 0.000000e+00 0.000000e+00 1.000000e+00 2.729905e-03
"""


def test_read_kitti_calib_both_styles(tmp_path):
    p = tmp_path / "calib_cam_to_cam.txt"
    p.write_text(KITTI_CAM_TO_CAM)
    c = read_kitti_calib(p)
    assert c["f"] == pytest.approx(721.5377)
    assert c["baseline"] == pytest.approx((44.85728 + 339.5242) / 721.5377)  # ~0.5327 m
    assert 0.53 < c["baseline"] < 0.54
    assert c["cx"] == pytest.approx(609.5593) and c["doffs"] == pytest.approx(0.0)
    q = tmp_path / "000000.txt"
    q.write_text(KITTI_CAM_TO_CAM.replace("P_rect_02", "P2").replace("P_rect_03", "P3"))
    assert read_kitti_calib(q)["baseline"] == pytest.approx(c["baseline"])
    with pytest.raises(ValueError, match="P_rect_01"):
        read_kitti_calib(p, cams=(0, 1))


def test_derived_calib_keys_by_hand():
    from ghoststereo.data.io import kitti_calib_keys, middlebury_calib_keys

    pl = np.array([[700.0, 0, 600, 70.0], [0, 710, 170, 0], [0, 0, 1, 0]])
    pr = np.array([[700.0, 0, 602, -280.0], [0, 710, 170, 0], [0, 0, 1, 0]])
    k = kitti_calib_keys(pl, pr)
    assert (k["f"], k["fy"], k["cx"], k["cy"], k["doffs"]) == (700.0, 710.0, 600.0, 170.0, 2.0)
    assert k["baseline"] == pytest.approx(0.5)  # t_x 0.1 m - (-0.4 m)
    assert kitti_calib_keys(pr, pl)["baseline"] == pytest.approx(-0.5)  # the sign is kept, never abs()
    with pytest.raises(ValueError, match="p_right: expected a 3x4"):
        kitti_calib_keys(pl, pr[:, :3])
    with pytest.raises(ValueError, match="p_left: expected a positive focal"):
        kitti_calib_keys(-pl, pr)
    cam0 = np.array([[500.0, 0, 300], [0, 501, 200], [0, 0, 1]])
    cam1 = cam0.copy()
    cam1[0, 2] = 310
    m = middlebury_calib_keys({"cam0": cam0, "cam1": cam1})
    assert (m["f"], m["fy"], m["cx"], m["cy"], m["cx1"], m["doffs"]) == (500.0, 501.0, 300.0, 200.0, 310.0, 10.0)
    assert middlebury_calib_keys({"cam0": cam0, "cam1": cam1, "doffs": 4})["doffs"] == 4.0
    assert "doffs" not in middlebury_calib_keys({"cam0": cam0})
    with pytest.raises(ValueError, match="doffs: expected a number"):
        middlebury_calib_keys({"cam0": cam0, "doffs": "x"})
    with pytest.raises(ValueError, match="cam1: expected a 3x3"):
        middlebury_calib_keys({"cam0": cam0, "cam1": cam0[:2]})


def test_read_image_returns_a_writable_copy_with_the_header_size(tmp_path):
    from ghoststereo.data.io import image_size

    for mode in ("RGB", "RGBA", "L", "I;16"):
        p = tmp_path / f"{mode.replace(';', '')}.png"
        Image.new(mode, (7, 5)).save(p)
        out = read_image(p)
        assert out.flags.writeable and out.flags.c_contiguous and out.shape == (5, 7, 3)
        assert image_size(p) == (7, 5)

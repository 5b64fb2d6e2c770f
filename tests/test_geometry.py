"""Depth, point clouds, PLY files and calibration parsing against hand calculations."""

import struct

import numpy as np
import pytest

from ghoststereo import cli, geometry
from ghoststereo.geometry import Calibration


def test_depth_formula_by_hand():
    # Middlebury units: f and doffs in px, baseline in mm -> depth in mm
    d = np.array([[10.0, 0.0, np.inf], [-31.086, 68.914, np.nan]], np.float32)
    z = geometry.disparity_to_depth(d, focal_px=994.978, baseline=193.001, doffs=31.086)
    assert z[0, 0] == pytest.approx(994.978 * 193.001 / 41.086, rel=1e-6)  # 4673.81 mm
    assert z[0, 1] == pytest.approx(994.978 * 193.001 / 31.086, rel=1e-6)
    assert z[1, 1] == pytest.approx(994.978 * 193.001 / 100.0, rel=1e-6)  # 1920.32 mm
    assert np.isinf(z[0, 2]) and np.isinf(z[1, 0]) and np.isinf(z[1, 2])  # unknown, and d + doffs <= 0
    # KITTI: 721.5377 px * 0.5327 m / 40 px = 9.609 m
    assert geometry.disparity_to_depth(np.array([40.0]), 721.5377, 0.5327)[0] == pytest.approx(9.60903, rel=1e-5)
    with pytest.raises(ValueError, match="focal_px"):
        geometry.disparity_to_depth(d, 0, 1)


@pytest.mark.parametrize(
    "field, value",
    [("cx", float("nan")), ("cy", float("inf")), ("doffs", float("nan")), ("fy", 0.0), ("fy", float("nan"))],
)
def test_calibration_refuses_non_finite_or_zero_fields(field, value):
    fields = dict(fx=100.0, baseline=0.5, cx=10.0, cy=8.0)
    Calibration(**fields)
    with pytest.raises(ValueError, match=f"^{field}: expected"):
        Calibration(**{**fields, field: value})


def test_points_by_hand_and_dropping_rules():
    calib = Calibration(fx=100.0, baseline=0.5, cx=1.0, cy=0.5, doffs=0.0, unit="m")
    disp = np.array([[1.0, 2.0, 10.0], [np.inf, 1.0, 0.0]], np.float32)
    img = np.arange(18, dtype=np.uint8).reshape(2, 3, 3)
    pts, cols = geometry.disparity_to_points(disp, calib, img)
    # kept: (0,0) d=1 x-d=-1 dropped; (0,1) d=2 x-d=-1 dropped; (0,2) d=10 dropped; (1,0) inf dropped;
    # (1,1) d=1 kept; (1,2) d=0 dropped (point at infinity)
    assert pts.shape == (1, 3)
    z = 100.0 * 0.5 / 1.0
    np.testing.assert_allclose(pts[0], [(1 - 1.0) * z / 100, (1 - 0.5) * z / 100, z])
    np.testing.assert_array_equal(cols[0], img[1, 1])
    disp2 = np.array([[np.inf, 1.0, 2.0, 1.0]], np.float32)
    pts2, cols2 = geometry.disparity_to_points(disp2, calib, valid=np.array([[True, False, True, True]]))
    np.testing.assert_allclose(pts2[:, 2], [25.0, 50.0])  # x=2 (x - d = 0 is still inside) and x=3
    np.testing.assert_allclose(pts2[:, 0], [(2 - 1) * 25 / 100, (3 - 1) * 50 / 100])
    np.testing.assert_allclose(pts2[:, 1], [(0 - 0.5) * 25 / 100, (0 - 0.5) * 50 / 100])
    assert (cols2 == 128).all()


def _parse_binary_ply_by_hand(path):
    data = path.read_bytes()
    head, body = data.split(b"end_header\n", 1)
    lines = head.decode().splitlines()
    assert lines[:2] == ["ply", "format binary_little_endian 1.0"]
    n = int([l for l in lines if l.startswith("element vertex")][0].split()[-1])
    props = [l.split()[1:] for l in lines if l.startswith("property")]
    assert props == [
        ["float", "x"],
        ["float", "y"],
        ["float", "z"],
        ["uchar", "red"],
        ["uchar", "green"],
        ["uchar", "blue"],
    ]
    assert len(body) == n * 15
    return [struct.unpack_from("<fffBBB", body, 15 * i) for i in range(n)]


def test_ply_binary_and_ascii_parse_back(tmp_path):
    rng = np.random.default_rng(0)
    pts = rng.normal(size=(50, 3)).astype(np.float32)
    cols = rng.integers(0, 256, (50, 3), dtype=np.uint8)
    geometry.write_ply(tmp_path / "b.ply", pts, cols, binary=True)
    geometry.write_ply(tmp_path / "a.ply", pts, cols, binary=False)
    rows = _parse_binary_ply_by_hand(tmp_path / "b.ply")
    np.testing.assert_array_equal(np.array([r[:3] for r in rows], np.float32), pts)
    np.testing.assert_array_equal(np.array([r[3:] for r in rows], np.uint8), cols)
    text = (tmp_path / "a.ply").read_text().split("end_header\n")[1].split("\n")
    first = text[0].split()
    np.testing.assert_allclose([float(v) for v in first[:3]], pts[0], rtol=1e-7)
    assert [int(v) for v in first[3:]] == list(cols[0])
    for name in ("a.ply", "b.ply"):
        p, c = geometry.read_ply(tmp_path / name)
        np.testing.assert_allclose(p, pts, rtol=1e-7)
        np.testing.assert_array_equal(c, cols)


MIDDLEBURY = """cam0=[3997.684 0 1176.728; 0 3997.684 1011.728; 0 0 1]
cam1=[3997.684 0 1307.839; 0 3997.684 1011.728; 0 0 1]
doffs=131.111
baseline=193.001
width=2964
height=1988
ndisp=280
"""
KITTI = """P0: 7.215377e+02 0.000000e+00 6.095593e+02 0.000000e+00 0.000000e+00 7.215377e+02 1.728540e+02 0.000000e+00 0.000000e+00 0.000000e+00 1.000000e+00 0.000000e+00
P1: 7.215377e+02 0.000000e+00 6.095593e+02 -3.875744e+02 0.000000e+00 7.215377e+02 1.728540e+02 0.000000e+00 0.000000e+00 0.000000e+00 1.000000e+00 0.000000e+00
P2: 7.215377e+02 0.000000e+00 6.095593e+02 4.485728e+01 0.000000e+00 7.215377e+02 1.728540e+02 2.163791e-01 0.000000e+00 0.000000e+00 1.000000e+00 2.745884e-03
P3: 7.215377e+02 0.000000e+00 6.095593e+02 -3.395242e+02 0.000000e+00 7.215377e+02 1.728540e+02 2.199936e+00 0.000000e+00 0.000000e+00 1.000000e+00 2.729905e-03
"""


def test_load_calibration_reads_its_file_once(tmp_path, monkeypatch):
    from ghoststereo.data import io

    reads = []
    real = io.read_text
    monkeypatch.setattr(io, "read_text", lambda path, *a, **k: reads.append(path) or real(path, *a, **k))
    for name, text in (("calib.txt", MIDDLEBURY), ("000000.txt", KITTI)):
        (tmp_path / name).write_text(text)
        reads.clear()
        geometry.load_calibration(tmp_path / name)
        assert len(reads) == 1, reads


def test_calibration_files(tmp_path):
    (tmp_path / "calib.txt").write_text(MIDDLEBURY)
    c = geometry.load_calibration(tmp_path / "calib.txt")
    assert (c.fx, c.cx, c.cy, c.doffs, c.baseline, c.unit) == (3997.684, 1176.728, 1011.728, 131.111, 193.001, "mm")
    (tmp_path / "000000.txt").write_text(KITTI)
    k = geometry.load_calibration(tmp_path / "000000.txt")
    assert k.fx == pytest.approx(721.5377) and k.cx == pytest.approx(609.5593) and k.unit == "m"
    assert k.baseline == pytest.approx((44.85728 + 339.5242) / 721.5377, rel=1e-6)  # 0.5327 m
    assert k.doffs == 0.0
    (tmp_path / "junk.txt").write_text("hello\n")
    with pytest.raises(ValueError, match="neither"):
        geometry.load_calibration(tmp_path / "junk.txt")
    (tmp_path / "mm.txt").write_text(MIDDLEBURY.replace("baseline=193.001", "baseline=193mm"))
    with pytest.raises(ValueError, match="baseline"):
        geometry.load_calibration(tmp_path / "mm.txt")
    half = c.scaled(0.5)
    assert (half.fx, half.doffs, half.baseline) == (3997.684 / 2, 131.111 / 2, 193.001)
    # pixel-centre convention: the 2x2 block of old pixels 0 and 1 becomes new pixel 0
    assert half.cx == pytest.approx((1176.728 + 0.5) / 2 - 0.5)
    centre = geometry.Calibration(fx=100.0, baseline=1.0, cx=(9 - 1) / 2, cy=(6 - 1) / 2)
    third = centre.scaled(1 / 3)  # a 9 x 6 image's centre stays the centre of the 3 x 2 image
    assert (third.cx, third.cy) == (pytest.approx((3 - 1) / 2), pytest.approx((2 - 1) / 2))
    for bad in (0.0, -1.0, float("nan"), "half", "0.5", None, True):
        with pytest.raises(ValueError, match="factor"):
            c.scaled(bad)


def test_calibration_is_built_from_the_io_derived_keys(tmp_path):
    from ghoststereo.data import io

    # The right camera's P3 with its own focal length: the baseline is t_x(left) - t_x(right) with each
    # t_x = P[0,3] / P[0,0] (io's formula), not (P2[0,3] - P3[0,3]) / fx_left.
    kitti = KITTI.replace("P3: 7.215377e+02", "P3: 7.300000e+02")
    (tmp_path / "k.txt").write_text(kitti)
    keys = io.read_kitti_calib(tmp_path / "k.txt")
    k = geometry.load_calibration(tmp_path / "k.txt")
    assert (k.fx, k.fy, k.cx, k.cy, k.baseline, k.doffs) == (
        keys["f"],
        keys["fy"],
        keys["cx"],
        keys["cy"],
        keys["baseline"],
        keys["doffs"],
    )
    assert k.baseline == pytest.approx(44.85728 / 721.5377 + 339.5242 / 730.0, rel=1e-12)
    assert geometry.calibration_from_kitti(keys) == k
    assert geometry.calibration_from_kitti({key: str(v) for key, v in keys.items() if key in ("P2", "P3")}) == k

    # Swapped cameras give a negative baseline: an error, not a silently mirrored rig (no abs()).
    with pytest.raises(ValueError, match="baseline"):
        geometry.calibration_from_kitti(keys, left="3", right="2")

    # Middlebury / ETH3D: doffs from the file, else from cam1, by io's rule; text matrices accepted.
    (tmp_path / "calib.txt").write_text(MIDDLEBURY.replace("doffs=131.111\n", ""))
    mk = io.read_calib(tmp_path / "calib.txt")
    m = geometry.load_calibration(tmp_path / "calib.txt")
    assert (m.fx, m.cx, m.cy, m.doffs, m.baseline) == (mk["f"], mk["cx"], mk["cy"], mk["doffs"], mk["baseline"])
    assert m.doffs == pytest.approx(1307.839 - 1176.728)
    text = {
        "cam0": "[3997.684 0 1176.728; 0 3997.684 1011.728; 0 0 1]",
        "cam1": "[3997.684 0 1307.839; 0 3997.684 1011.728; 0 0 1]",
        "baseline": "193.001",
    }
    assert geometry.calibration_from_middlebury(text) == m
    assert geometry.calibration_from_middlebury({**text, "doffs": 5}).doffs == 5.0
    assert geometry.calibration_from_middlebury({"cam0": text["cam0"], "baseline": 1.0}).doffs == 0.0
    with pytest.raises(ValueError, match="baseline"):
        geometry.calibration_from_middlebury({"cam0": text["cam0"]})
    (tmp_path / "nob.txt").write_text("cam0=[1 0 0; 0 1 0; 0 0 1]\n")
    with pytest.raises(ValueError, match="baseline"):
        geometry.load_calibration(tmp_path / "nob.txt")


def test_predict_ply_with_calib_file_and_flags(tmp_path, capsys):
    from PIL import Image

    rng = np.random.default_rng(0)
    base = rng.integers(0, 256, (40, 110, 3), dtype=np.uint8)
    Image.fromarray(base[:, 6:]).save(tmp_path / "l.png")
    Image.fromarray(base[:, :-6]).save(tmp_path / "r.png")
    (tmp_path / "calib.txt").write_text(MIDDLEBURY)
    rc = cli.main(
        [
            "predict",
            str(tmp_path / "l.png"),
            str(tmp_path / "r.png"),
            "-o",
            str(tmp_path / "o"),
            "--method",
            "sgbm",
            "--max-disp",
            "32",
            "--format",
            "npy",
            "--calib",
            str(tmp_path / "calib.txt"),
            "--ply",
        ]
    )
    assert rc == 0, capsys.readouterr().err
    disp = np.load(tmp_path / "o" / "l.npy")
    pts, cols = geometry.read_ply(tmp_path / "o" / "l.ply")
    xs = np.arange(disp.shape[1])[None, :].repeat(disp.shape[0], 0)
    keep = np.isfinite(disp) & (disp + 131.111 > 0) & (xs - disp >= 0)
    assert len(pts) == keep.sum() > 0
    np.testing.assert_allclose(np.sort(pts[:, 2]), np.sort(3997.684 * 193.001 / (disp[keep] + 131.111)), rtol=1e-5)
    rc = cli.main(
        [
            "predict",
            str(tmp_path / "l.png"),
            str(tmp_path / "r.png"),
            "-o",
            str(tmp_path / "f"),
            "--method",
            "sgbm",
            "--max-disp",
            "32",
            "--format",
            "npy",
            "--focal",
            "500",
            "--baseline",
            "0.1",
            "--ply",
            "--ply-ascii",
        ]
    )
    assert rc == 0, capsys.readouterr().err
    assert b"format ascii 1.0" in (tmp_path / "f" / "l.ply").read_bytes()[:100]
    p2, _ = geometry.read_ply(tmp_path / "f" / "l.ply")
    np.testing.assert_allclose(
        np.sort(p2[:, 2]), np.sort(500 * 0.1 / disp[np.isfinite(disp) & (disp > 0) & (xs - disp >= 0)]), rtol=1e-5
    )
    rc = cli.main(["predict", str(tmp_path / "l.png"), str(tmp_path / "r.png"), "--focal", "500", "--ply"])
    assert rc == cli.EXIT_USAGE and "go together" in capsys.readouterr().err


def test_occluded_by_hand():
    from ghoststereo.geometry import occluded

    d = np.full((2, 12), 2.0)
    d[:, 6:9] = 6.0  # a nearer bar lands on right columns 0-2, where left columns 2-4 land too
    assert np.flatnonzero(occluded(d)[0]).tolist() == [2, 3, 4]
    assert not occluded(d, tol=4.5).any()  # a 4 px step is no occlusion at a 4.5 px tolerance
    d[1, 7] = np.inf  # unknown pixels hide nothing: left column 3 lands where column 7 would
    assert np.flatnonzero(occluded(d)[1]).tolist() == [2, 4]
    assert not occluded(np.full((3, 5), np.inf)).any()
    assert not occluded(np.full((1, 6), 9.0)).any()  # everything lands outside the right image
    with pytest.raises(ValueError, match="disp"):
        occluded(np.zeros(5))
    with pytest.raises(ValueError, match="tol"):
        occluded(d, tol=-1)


def test_left_right_consistent_by_hand():
    from ghoststereo.geometry import left_right_consistent

    dl = np.full((2, 10), 3.0)
    dr = np.full((2, 10), 3.0)
    ok = left_right_consistent(dl, dr, 1.0)
    assert not ok[:, :3].any() and ok[:, 3:].all()  # left x < 3 matches outside the right image
    dr[0, 5] = 4.5  # left pixel 8 matches right column 5
    dl[1, 6] = np.inf
    dr[1, 2] = np.nan  # left pixel 5 of row 1 matches right column 2
    ok = left_right_consistent(dl, dr, 1.0)
    assert not ok[0, 8] and ok[0, 7] and ok[0, 9]
    assert not ok[1, 6] and not ok[1, 5] and ok[1, 4]
    assert left_right_consistent(dl, dr, 1.5)[0, 8]  # |3 - 4.5| <= tau passes
    dl2 = np.full((1, 6), 2.4)  # left x = 2 matches right -0.4: outside, although it rounds to column 0
    assert left_right_consistent(dl2, np.full((1, 6), 2.0), 0.5)[0].tolist() == [False, False, False, True, True, True]
    with pytest.raises(ValueError, match="disp_right: expected the shape"):
        left_right_consistent(dl, dr[:, :5])
    with pytest.raises(ValueError, match="tau: expected"):
        left_right_consistent(dl, dr, -1)


def test_left_right_consistent_interpolates_the_right_view():
    from ghoststereo.geometry import left_right_consistent

    # a slanted plane seen consistently: right disparity 2 + 0.5 u, so left d = 2 + 0.5 (x - d)
    w = 40
    u = np.arange(w, dtype=np.float64)
    dr = np.tile(2 + 0.5 * u, (2, 1))
    dl = np.tile((2 + 0.5 * u) / 1.5, (2, 1))
    ok = left_right_consistent(dl, dr, 1e-6)
    inside = (u - dl[0]) >= 0
    np.testing.assert_array_equal(ok[0], inside)  # rounding the match column would fail most of them
    # next to an unknown right value the nearer column decides
    dl = np.full((1, 8), 2.25)  # left x = 5 matches 2.75: columns 2 and 3 (the nearer)
    dr = np.full((1, 8), 2.25)
    dr[0, 2] = np.nan
    assert left_right_consistent(dl, dr, 0.1)[0, 5]
    dr[0, 2], dr[0, 3] = 2.25, np.inf
    assert not left_right_consistent(dl, dr, 0.1)[0, 5]
    dr[0, 3] = 3.25  # both known: 0.25 * 2.25 + 0.75 * 3.25 = 3.0, off by 0.75
    assert not left_right_consistent(dl, dr, 0.7)[0, 5] and left_right_consistent(dl, dr, 0.8)[0, 5]


def test_right_view_disparity_runs_the_mirrored_swapped_pair_and_crops_its_border():
    seen = []

    def match(a, b):
        seen.append((a.copy(), b.copy()))
        return np.tile(np.arange(a.shape[1], dtype=np.float32), (a.shape[0], 1))

    left = np.arange(5, dtype=np.uint8)[None, :].repeat(3, 0)
    right = left + 10
    d = geometry.right_view_disparity(match, left, right, border=2)
    ((a, b),) = seen
    np.testing.assert_array_equal(a[0], [14, 14, 14, 13, 12, 11, 10])  # right mirrored, its new left edge replicated
    np.testing.assert_array_equal(b[0], [4, 4, 4, 3, 2, 1, 0])
    np.testing.assert_array_equal(d[0], [6, 5, 4, 3, 2])  # column x of the result is column border + (W-1-x)


def test_left_border_searched_pads_both_views_on_the_left_and_crops():
    seen = []

    def match(a, b):
        seen.append((a.copy(), b.copy()))
        return (a.astype(np.float32) - b.astype(np.float32))[..., 0] + np.arange(a.shape[1])[None, :]

    left = np.arange(4, dtype=np.uint8)[None, :, None].repeat(2, 0).repeat(3, 2)
    right = left + 5
    d = geometry.left_border_searched(match, left, right, border=3)
    ((a, b),) = seen
    np.testing.assert_array_equal(a[0, :, 0], [0, 0, 0, 0, 1, 2, 3])  # left edge replicated 3 times
    np.testing.assert_array_equal(b[1, :, 2], [5, 5, 5, 5, 6, 7, 8])
    np.testing.assert_array_equal(d, np.array([[-2, -1, 0, 1]] * 2, np.float32))  # padded columns 3-6, cropped
    with pytest.raises(RuntimeError, match="shape"):
        geometry.left_border_searched(lambda a, b: a[:, 1:, 0], left, right, border=3)

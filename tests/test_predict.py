"""Pair discovery, output naming and the atomic writers of ghoststereo.predict."""

from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from ghoststereo import cli, predict


def _img(path, h=24, w=40, seed=0):
    path.parent.mkdir(parents=True, exist_ok=True)
    Image.fromarray(np.random.default_rng(seed).integers(0, 256, (h, w, 3), dtype=np.uint8)).save(path)
    return path


def test_default_checkpoint_is_the_shipped_file_or_none(tmp_path, monkeypatch):
    from ghoststereo.models import pretrained

    # this installation: the shipped file when it is there, None otherwise
    shipped = pretrained.SHIPPED_WEIGHTS
    assert predict.default_checkpoint_path() == (shipped if shipped.is_file() else None)
    absent = tmp_path / "absent.safetensors"
    monkeypatch.setattr(pretrained, "SHIPPED_WEIGHTS", absent)
    assert predict.default_checkpoint_path() is None
    absent.write_bytes(b"x")  # existence is the contract; loading it is build_model's job
    assert predict.default_checkpoint_path() == absent


def test_single_pair_and_missing_file(tmp_path):
    l, r = _img(tmp_path / "l.png"), _img(tmp_path / "r.png")
    assert predict.discover_pairs(str(l), str(r)) == [(l, r)]
    with pytest.raises(ValueError, match="right: file not found"):
        predict.discover_pairs(str(l), str(tmp_path / "x.png"))


def test_two_folders_match_by_name(tmp_path):
    for n in ("000001_10.png", "000000_10.png"):
        _img(tmp_path / "image_2" / n)
        _img(tmp_path / "image_3" / n)
    (tmp_path / "image_2" / "notes.txt").write_text("not an image")
    pairs = predict.discover_pairs(str(tmp_path / "image_2"), str(tmp_path / "image_3"))
    assert [(a.name, b.parent.name) for a, b in pairs] == [("000000_10.png", "image_3"), ("000001_10.png", "image_3")]
    _img(tmp_path / "image_2" / "000002_10.png")
    with pytest.raises(ValueError, match="has no '000002_10.png'"):
        predict.discover_pairs(str(tmp_path / "image_2"), str(tmp_path / "image_3"))
    with pytest.raises(ValueError, match="expected a folder like left"):
        predict.discover_pairs(str(tmp_path / "image_2"), str(tmp_path / "image_3" / "000000_10.png"))


def test_glob_patterns_pair_scene_by_scene_and_names_stay_unique(tmp_path):
    for scene in ("Bicycle", "Adiron"):
        _img(tmp_path / scene / "im0.png")
        _img(tmp_path / scene / "im1.png")
    pairs = predict.discover_pairs(str(tmp_path / "*" / "im0.png"), str(tmp_path / "*" / "im1.png"))
    assert [p[0].parent.name for p in pairs] == ["Adiron", "Bicycle"]
    assert all(a.parent == b.parent for a, b in pairs)
    assert predict.output_names(pairs) == ["Adiron_im0", "Bicycle_im0"]
    with pytest.raises(ValueError, match="matches 0 files, expected 2"):
        predict.discover_pairs(str(tmp_path / "*" / "im0.png"), str(tmp_path / "*" / "im9.png"))
    with pytest.raises(ValueError, match="matches no file"):
        predict.discover_pairs(str(tmp_path / "*.jpg"), str(tmp_path / "*.png"))


def test_glob_patterns_pair_by_what_the_wildcards_matched(tmp_path):
    # sorted order would pair x1_left with x and x_left with x1 ('1' < '_' but '.' < '1')
    for key in ("x", "x1"):
        _img(tmp_path / "L" / f"{key}_left.png")
        _img(tmp_path / "R" / f"{key}.png")
    pairs = predict.discover_pairs(str(tmp_path / "L" / "*_left.png"), str(tmp_path / "R" / "*.png"))
    assert [(a.name, b.name) for a, b in pairs] == [("x1_left.png", "x1.png"), ("x_left.png", "x.png")]
    # a file missing on one side is named, not absorbed by a shifted pairing (the counts are equal)
    for scene, views in (("A", "01"), ("B", "0"), ("C", "01"), ("D", "1")):
        for v in views:
            _img(tmp_path / "s" / scene / f"im{v}.png")
    left, right = str(tmp_path / "s" / "*" / "im0.png"), str(tmp_path / "s" / "*" / "im1.png")
    with pytest.raises(ValueError, match=r"right: .* no file to pair with .*B.im0\.png .*'B'"):
        predict.discover_pairs(left, right)
    _img(tmp_path / "s" / "B" / "im1.png")
    with pytest.raises(ValueError, match=r"left: .* no file to pair with .*D.im1\.png"):
        predict.discover_pairs(left, right)


def test_glob_keys_pair_once_what_each_side_shares_is_set_aside(tmp_path):
    # L/*.png over L_001.png and R/*.png over R_001.png: the wildcards match L_001 and R_001, which
    # pair once each side's common prefix is set aside; a missing file is still named
    for n in ("001", "002", "010"):
        _img(tmp_path / "L" / f"L_{n}.png")
    for n in ("001", "003", "010"):
        _img(tmp_path / "R" / f"R_{n}.png")
    left, right = str(tmp_path / "L" / "*.png"), str(tmp_path / "R" / "*.png")
    with pytest.raises(ValueError, match=r"no file to pair with .*L_002\.png"):
        predict.discover_pairs(left, right)
    (tmp_path / "R" / "R_003.png").unlink()
    _img(tmp_path / "R" / "R_002.png")
    pairs = predict.discover_pairs(left, right)
    assert [(a.name, b.name) for a, b in pairs] == [
        ("L_001.png", "R_001.png"),
        ("L_002.png", "R_002.png"),
        ("L_010.png", "R_010.png"),
    ]
    # a wildcard that differs between the sides by design (im[0] vs im[1]) is set aside too
    for scene in ("A", "B"):
        for v in "01":
            _img(tmp_path / "s" / scene / f"im{v}.png")
    pairs = predict.discover_pairs(str(tmp_path / "s" / "*" / "im[0].png"), str(tmp_path / "s" / "*" / "im[1].png"))
    assert [(a.parent.name, a.name, b.parent.name, b.name) for a, b in pairs] == [
        ("A", "im0.png", "A", "im1.png"),
        ("B", "im0.png", "B", "im1.png"),
    ]


def test_glob_patterns_with_no_common_key_pair_in_sorted_order_with_a_warning(tmp_path):
    for a, b in (("left_x", "right_p"), ("left_y", "right_q")):
        _img(tmp_path / "L" / f"{a}.png")
        _img(tmp_path / "R" / f"{b}.png")
    with pytest.warns(UserWarning, match="pair in sorted order"):
        pairs = predict.discover_pairs(str(tmp_path / "L" / "*.png"), str(tmp_path / "R" / "*.png"))
    assert [(a.name, b.name) for a, b in pairs] == [("left_x.png", "right_p.png"), ("left_y.png", "right_q.png")]
    _img(tmp_path / "R" / "right_r.png")
    with pytest.raises(ValueError, match="matches 3 files, expected 2"):
        predict.discover_pairs(str(tmp_path / "L" / "*.png"), str(tmp_path / "R" / "*.png"))


def test_glob_pairing_survives_doubled_slashes_and_odd_brackets(tmp_path):
    for scene, views in (("A", "01"), ("B", "0"), ("C", "01"), ("D", "1")):
        for v in views:
            _img(tmp_path / "s" / scene / f"im{v}.png")
    # glob's results have single slashes whatever the pattern had: the keys must still match
    with pytest.raises(ValueError, match=r"no file to pair with .*B.im0\.png"):
        predict.discover_pairs(f"{tmp_path}/s//*/im0.png", f"{tmp_path}/s/*//im1.png")
    (tmp_path / "s" / "B" / "im1.png").write_bytes((tmp_path / "s" / "A" / "im1.png").read_bytes())
    (tmp_path / "s" / "D" / "im1.png").unlink()
    (tmp_path / "s" / "D").rmdir()
    pairs = predict.discover_pairs(f"{tmp_path}/s//*/im0.png", f"{tmp_path}/s/*/im1.png")
    assert [a.parent.name for a, _ in pairs] == ["A", "B", "C"] and all(a.parent == b.parent for a, b in pairs)
    # a folder named with brackets, escaped as glob.escape writes it: no error, no warning
    import glob as _glob
    import warnings as _warnings

    for v in "01":
        _img(tmp_path / "run[1]" / "x" / f"im{v}.png")
    base = _glob.escape(str(tmp_path / "run[1]"))
    with _warnings.catch_warnings():
        _warnings.simplefilter("error")
        pairs = predict.discover_pairs(base + "/*/im0.png", base + "/*/im1.png")
    assert [(a.name, b.name) for a, b in pairs] == [("im0.png", "im1.png")]


@pytest.mark.parametrize(
    "pattern,path,groups",
    [
        ("a/*/im0.png", "a/Bike/im0.png", ("Bike",)),
        ("a/**.png", "a/x.png", ("x",)),
        ("a/?_[0-9][!a].p[n]g", "a/q_7b.png", ("q", "7", "b", "n")),
        ("a/[]x]/*.png", "a/]/k.png", ("]", "k")),
        ("a/[!]x]b", "a/qb", ("q",)),
        ("a/[^&]b", "a/^b", ("^",)),
        ("a/[[]b", "a/[b", ("[",)),
        ("a//*.png", "a/k.png", ("k",)),
        ("a/im(1)+.png", "a/im(1)+.png", ()),
    ],
)
def test_wildcard_regex_captures_each_wildcard(pattern, path, groups):
    m = predict._wildcard_regex(pattern).fullmatch(path)
    assert m is not None and m.groups() == groups


def test_wildcard_regex_stops_at_folders_and_gives_up_on_what_it_cannot_express():
    assert predict._wildcard_regex("a/*.png").fullmatch("a/b/c.png") is None  # * stops at a folder
    assert predict._wildcard_regex("a/[!]x]b").fullmatch("a/xb") is None
    assert predict._wildcard_regex("a/[z-a].png") is None  # a reversed range: sorted-order pairing instead


def test_list_file_relative_to_its_folder(tmp_path):
    _img(tmp_path / "a" / "l.png")
    _img(tmp_path / "a" / "r.png")
    lst = tmp_path / "pairs.txt"
    lst.write_text("# left right\na/l.png  a/r.png\n\n")
    assert predict.discover_pairs(list_file=str(lst)) == [(tmp_path / "a" / "l.png", tmp_path / "a" / "r.png")]
    lst.write_text("a/l.png\n")
    with pytest.raises(ValueError, match="line 1: expected 'LEFT RIGHT'"):
        predict.discover_pairs(list_file=str(lst))
    with pytest.raises(ValueError, match="not both"):
        predict.discover_pairs("x", "y", list_file=str(lst))


def test_parse_formats():
    assert predict.parse_formats("npy, pfm,npy") == ("npy", "pfm")
    with pytest.raises(ValueError, match="unknown format 'exr'"):
        predict.parse_formats("pfm,exr")
    with pytest.raises(ValueError, match="comma-separated"):
        predict.parse_formats(" , ")


def test_many_pairs_through_the_cli_with_progress(tmp_path, capsys):
    for n in ("b.png", "a.png", "c.png"):
        _img(tmp_path / "L" / n, h=32, w=64, seed=1)
        _img(tmp_path / "R" / n, h=32, w=64, seed=2)
    rc = cli.main(
        [
            "predict",
            str(tmp_path / "L"),
            str(tmp_path / "R"),
            "-o",
            str(tmp_path / "o"),
            "--method",
            "sgbm",
            "--max-disp",
            "16",
            "--format",
            "npy,color",
        ]
    )
    err = capsys.readouterr().err
    assert rc == 0, err
    assert "3/3" in err  # the progress bar
    assert sorted(p.name for p in (tmp_path / "o").iterdir()) == [
        "a.npy",
        "a_color.png",
        "b.npy",
        "b_color.png",
        "c.npy",
        "c_color.png",
    ]


def test_batch_precheck_stops_before_writing_anything(tmp_path, capsys):
    _img(tmp_path / "L" / "a.png")
    _img(tmp_path / "R" / "a.png")
    _img(tmp_path / "L" / "b.png")
    _img(tmp_path / "R" / "b.png", w=30)
    rc = cli.main(["predict", str(tmp_path / "L"), str(tmp_path / "R"), "-o", str(tmp_path / "o"), "--method", "sgbm"])
    assert rc == cli.EXIT_INPUT
    assert capsys.readouterr().err.strip().splitlines()[-1].startswith("error: right:")
    assert not (tmp_path / "o").exists()


def test_outputs_never_overwrite_inputs_or_each_other(tmp_path, capsys):
    left, right = _img(tmp_path / "L" / "a.png", seed=1), _img(tmp_path / "R" / "a.png", seed=2)
    before = left.read_bytes()
    # -o the left folder: the 16-bit a.png would replace the left image itself
    rc = cli.main(
        [
            "predict",
            str(left),
            str(right),
            "-o",
            str(tmp_path / "L"),
            "--method",
            "sgbm",
            "--max-disp",
            "16",
            "--format",
            "png16",
        ]
    )
    assert rc == cli.EXIT_INPUT
    assert "would overwrite an input image" in capsys.readouterr().err
    assert left.read_bytes() == before and sorted(p.name for p in (tmp_path / "L").iterdir()) == ["a.png"]
    # a.png's colour map a_color.png and a_color.png's 16-bit a_color.png are the same file
    _img(tmp_path / "L" / "a_color.png"), _img(tmp_path / "R" / "a_color.png")
    pairs = predict.discover_pairs(str(tmp_path / "L"), str(tmp_path / "R"))
    with pytest.raises(ValueError, match="written for both"):
        predict.check_outputs(pairs, predict.output_names(pairs), tmp_path / "o", ("png16", "color"))
    predict.check_outputs(pairs, predict.output_names(pairs), tmp_path / "o", ("npy", "pfm"))  # no clash


def test_write_outputs_cleans_temporaries_on_failure(tmp_path):
    disp = np.full((8, 10), 3.5, np.float32)
    paths = predict.output_paths(tmp_path, "x", ("pfm", "npy"), ply=True)
    with pytest.raises(ValueError, match="needs a calibration"):
        predict.write_outputs(paths, disp)
    assert list(tmp_path.iterdir()) == []
    paths = predict.output_paths(tmp_path, "x", ("pfm", "npy"))
    predict.write_outputs(paths, disp)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["x.npy", "x.pfm"]
    (tmp_path / "plain").write_bytes(b"")  # a file made the ordinary way sets the expected permissions
    assert (tmp_path / "x.npy").stat().st_mode & 0o777 == (tmp_path / "plain").stat().st_mode & 0o777


def test_oversized_image_and_non_utf8_list_are_input_errors(tmp_path, monkeypatch):
    from PIL import Image as PILImage

    left, right = _img(tmp_path / "L" / "a.png"), _img(tmp_path / "R" / "a.png")
    monkeypatch.setattr(PILImage, "MAX_IMAGE_PIXELS", 100)  # 24 x 40 is more than twice this: a "bomb"
    with pytest.raises(ValueError, match="left: cannot read image"):
        predict.precheck_pairs([(left, right)])
    lst = tmp_path / "pairs.txt"
    lst.write_bytes(b"L/a.png R/a\xe9.png\n")
    with pytest.raises(ValueError, match="not UTF-8 text"):
        predict.discover_pairs(list_file=str(lst))


def test_max_disp_narrows_a_checkpoint_and_never_widens_it(tmp_path):
    import torch

    from ghoststereo.models import GhostStereo, GhostStereoConfig, save_model

    torch.manual_seed(0)
    path = tmp_path / "m64.safetensors"
    save_model(GhostStereo(GhostStereoConfig(max_disp=64)), path)
    said = []
    same = predict.build_model(str(path), 64, warn=said.append)
    assert same.config.max_disp == 64 and said == []
    narrow = predict.build_model(str(path), 32, warn=said.append)
    assert narrow.config.max_disp == 32 and predict.model_max_disp(narrow) == 32
    assert len(said) == 1 and "up to 32 px instead of the checkpoint's 64" in said[0]
    said.clear()
    wide = predict.build_model(str(path), 96, warn=said.append)
    assert wide.config.max_disp == 64
    assert len(said) == 1 and "--max-disp 96 ignored" in said[0] and "narrowed, not widened" in said[0]
    with pytest.raises(ValueError, match="max_disp: expected a multiple of 32"):
        predict.build_model(str(path), 40, warn=said.append)
    # the narrowed network is the checkpoint's weights at the smaller range
    left, right = (torch.randn(1, 3, 64, 96, generator=torch.Generator().manual_seed(s)) for s in (1, 2))
    built = GhostStereo(GhostStereoConfig(max_disp=32)).eval()
    built.load_state_dict(same.state_dict())
    with torch.no_grad():
        torch.testing.assert_close(narrow(left, right), built(left, right), rtol=0, atol=0)


def test_scaled_method_resizes_the_pair_and_brings_disparity_back():
    seen = []

    def fake(left, right):
        seen.append((left.shape, right.shape))
        return np.full(left.shape[:2], 5.0, np.float32)

    m = predict.scaled_method(predict.Method("fake", fake, 64), 0.5)
    assert m.max_disp == 128 and "at scale 0.5" in m.name
    rng = np.random.default_rng(0)
    left = rng.integers(0, 256, (33, 65, 3), dtype=np.uint8)
    disp = m.fn(left, left.copy())
    assert seen == [((16, 32, 3), (16, 32, 3))]  # round(16.5), round(32.5)
    assert disp.shape == (33, 65)
    np.testing.assert_allclose(disp, 5.0 * 65 / 32, rtol=1e-6)  # scaled by the exact width ratio
    assert predict.scaled_method(m, 1) is m
    for bad in (0, 1.01, -1, True, "0.5"):
        with pytest.raises(ValueError, match="scale: expected a number in"):
            predict.scaled_method(m, bad)


def test_scaled_network_keeps_shape_on_odd_sizes():
    import torch

    from ghoststereo.models import GhostStereo, GhostStereoConfig

    torch.manual_seed(0)
    method = predict.scaled_method(predict.ghoststereo_method(GhostStereo(GhostStereoConfig(max_disp=32)).eval()), 0.5)
    rng = np.random.default_rng(1)
    left = rng.integers(0, 256, (45, 77, 3), dtype=np.uint8)
    disp = method.fn(left, np.roll(left, -4, axis=1))
    assert disp.shape == (45, 77) and np.isfinite(disp).all()


def test_min_confidence_marks_exactly_the_less_confident_pixels_unknown():
    import torch

    from ghoststereo.models import GhostStereo, GhostStereoConfig

    torch.manual_seed(0)
    model = GhostStereo(GhostStereoConfig(max_disp=32)).eval()
    rng = np.random.default_rng(2)
    left = rng.integers(0, 256, (45, 77, 3), dtype=np.uint8)
    right = np.roll(left, -4, axis=1)
    disp, conf = model.infer(left, right, return_confidence=True)
    cut = float(np.median(conf))
    method = predict.ghoststereo_method(model, optimize=False, min_confidence=cut)
    assert "confidence >= " in method.name and any("confidence" in n for n in method.notes)
    got = method.fn(left, right)
    np.testing.assert_array_equal(np.isinf(got), conf < cut)
    np.testing.assert_array_equal(got[conf >= cut], disp[conf >= cut])
    assert 0.3 < np.isinf(got).mean() < 0.7
    everything = predict.ghoststereo_method(model, optimize=False, min_confidence=0).fn(left, right)
    np.testing.assert_array_equal(everything, disp)
    # the inference copy gives the same confidence to float precision
    fast = predict.ghoststereo_method(model, min_confidence=cut).fn(left, right)
    assert (np.isinf(fast) != np.isinf(got)).mean() < 0.01
    for bad in (-0.1, 1.5, True, "0.5", float("nan")):
        with pytest.raises(ValueError, match="min_confidence: expected a number in"):
            predict.ghoststereo_method(model, min_confidence=bad)
    with pytest.raises(ValueError, match="min_confidence: needs a GhostStereo model"):
        predict.ghoststereo_method(torch.nn.Identity(), min_confidence=0.5)


def test_lr_checked_method_runs_the_mirrored_swapped_pair_and_drops_disagreeing_pixels():
    calls = []

    def fake(left, right):
        calls.append((left, right))
        d = np.full(left.shape[:2], 4.0, np.float32)
        if len(calls) == 1:
            d[2, 10] = 9.0  # left pixel (2, 10) disagrees with the right view at its match
        return d

    m = predict.lr_checked_method(predict.Method("fake", fake, 64), 1.0)
    rng = np.random.default_rng(0)
    left = rng.integers(0, 256, (5, 16, 3), dtype=np.uint8)
    right = rng.integers(0, 256, (5, 16, 3), dtype=np.uint8)
    disp = m.fn(left, right)
    np.testing.assert_array_equal(calls[1][0], right[:, ::-1])  # the second run: mirrored right as its left
    np.testing.assert_array_equal(calls[1][1], left[:, ::-1])
    assert np.isinf(disp[:, :4]).all() and np.isinf(disp[2, 10])  # out of view; inconsistent
    rest = np.ones(disp.shape, bool)
    rest[:, :4] = False
    rest[2, 10] = False
    np.testing.assert_array_equal(disp[rest], 4.0)
    for bad in (-1, float("nan"), True):
        with pytest.raises(ValueError, match="lr_check: expected"):
            predict.lr_checked_method(m, bad)


def test_lr_check_maps_the_mirrored_run_back_column_for_column_and_pads_a_left_border():
    calls = []

    def fake(left, right):
        calls.append(left.shape)
        d = np.full(left.shape[:2], 4.0, np.float32)
        if len(calls) == 2:
            d[:, pad + 8] = 9.0  # mirrored column 8 is right column 16 - 1 - 8 = 7
        return d

    for pad in (0, 3):
        calls.clear()
        m = predict.lr_checked_method(predict.Method("fake", fake, 64, left_border=pad), 1.0)
        img = np.zeros((4, 16, 3), np.uint8)
        disp = m.fn(img, img)
        assert calls == [(4, 16, 3), (4, 16 + pad, 3)]  # the mirrored pair gets the border's columns
        assert np.isinf(disp[:, 11]).all()  # left 11 matches right 7
        assert np.isfinite(disp[:, [4, 10, 12, 15]]).all()
        assert m.left_border == pad


MIDDLEBURY_CALIB = """cam0=[3997.684 0 1176.728; 0 3997.684 1011.728; 0 0 1]
cam1=[3997.684 0 1307.839; 0 3997.684 1011.728; 0 0 1]
doffs=131.111
baseline=193.001
width=2964
height=1988
"""


def _shifted_pair(tmp_path, h=40, w=110, shift=6):
    base = np.random.default_rng(0).integers(0, 256, (h, w + shift, 3), dtype=np.uint8)
    Image.fromarray(base[:, :w]).save(tmp_path / "l.png")  # left x matches right x - shift
    Image.fromarray(base[:, shift:]).save(tmp_path / "r.png")
    return tmp_path / "l.png", tmp_path / "r.png"


def test_depth_files_are_in_the_calibrations_unit_and_say_so(tmp_path, capsys):
    from ghoststereo.data import io

    lp, rp = _shifted_pair(tmp_path)
    (tmp_path / "calib.txt").write_text(MIDDLEBURY_CALIB)
    rc = cli.main(
        [
            "predict",
            str(lp),
            str(rp),
            "-o",
            str(tmp_path / "o"),
            "--method",
            "sgbm",
            "--max-disp",
            "32",
            "--format",
            "npy,depth",
            "--calib",
            str(tmp_path / "calib.txt"),
            "--ply",
        ]
    )
    assert rc == 0, capsys.readouterr().err
    out = tmp_path / "o"
    assert sorted(p.name for p in out.iterdir()) == ["l.npy", "l.ply", "l_depth.npy", "l_depth.pfm"]
    disp = np.load(out / "l.npy")
    depth = np.load(out / "l_depth.npy")
    assert depth.dtype == np.float32 and depth.shape == disp.shape
    known = np.isfinite(disp)
    assert known.mean() > 0.5 and (np.isinf(depth) == ~known).all()
    np.testing.assert_allclose(depth[known], 3997.684 * 193.001 / (disp[known] + 131.111), rtol=1e-6)
    np.testing.assert_array_equal(io.read_pfm(out / "l_depth.pfm"), depth)
    # strict PFM readers (OpenCV) must read it: no comment line in the header
    cv2 = pytest.importorskip("cv2")
    np.testing.assert_array_equal(cv2.imread(str(out / "l_depth.pfm"), cv2.IMREAD_UNCHANGED), depth)
    assert b"comment x y z in mm" in (out / "l.ply").read_bytes()[:300]
    assert "(depth in mm)" in capsys.readouterr().err
    # one file type of a group, and the flags' calibration (its unit: the baseline's)
    rc = cli.main(
        [
            "predict",
            str(lp),
            str(rp),
            "-o",
            str(tmp_path / "f"),
            "--method",
            "sgbm",
            "--max-disp",
            "32",
            "--format",
            "depth.pfm",
            "--focal",
            "500",
            "--baseline",
            "0.1",
        ]
    )
    assert rc == 0, capsys.readouterr().err
    assert [p.name for p in (tmp_path / "f").iterdir()] == ["l_depth.pfm"]
    d2 = io.read_pfm(tmp_path / "f" / "l_depth.pfm")
    np.testing.assert_allclose(d2[known], 50.0 / disp[known], rtol=1e-6)


def test_parse_formats_expands_depth_and_conf():
    assert predict.parse_formats("npy,depth") == ("npy", "depth.pfm", "depth.npy")
    assert predict.parse_formats("conf.png16,conf") == ("conf.png16", "conf.pfm", "conf.npy")
    assert predict.output_paths(Path("o"), "a", ("conf.png16", "depth.npy")) == {
        "conf.png16": Path("o/a_conf.png"),
        "depth.npy": Path("o/a_depth.npy"),
    }


def test_conf_files_are_the_networks_confidence(tmp_path, capsys, monkeypatch):
    from ghoststereo.data import io
    from ghoststereo.models import pretrained

    monkeypatch.setattr(pretrained, "SHIPPED_WEIGHTS", tmp_path / "no_shipped.safetensors")
    lp, rp = _shifted_pair(tmp_path, h=32, w=64)
    rc = cli.main(["predict", str(lp), str(rp), "-o", str(tmp_path / "o"), "--max-disp", "32", "--format", "npy,conf"])
    assert rc == 0, capsys.readouterr().err
    out = tmp_path / "o"
    conf = np.load(out / "l_conf.npy")
    model = predict.build_model(None, 32, "cpu", warn=lambda m: None)
    _, expected = model.infer(io.read_image(lp), io.read_image(rp), return_confidence=True)
    assert conf.dtype == np.float32 and conf.shape == (32, 64) and 0 <= conf.min() and conf.max() <= 1
    np.testing.assert_allclose(conf, expected, atol=1e-4)  # the CLI runs the folded inference copy
    np.testing.assert_array_equal(io.read_pfm(out / "l_conf.pfm"), conf)
    png = np.asarray(Image.open(out / "l_conf.png"))
    assert png.dtype == np.uint16 or png.dtype == np.int32
    np.testing.assert_array_equal(png.astype(np.int64), np.rint(conf * 65535).astype(np.int64))


def test_methods_without_confidence_refuse_conf(tmp_path):
    m = predict.sgbm_method(16, log=lambda s: None)
    assert m.conf_fn is None
    with pytest.raises(ValueError, match="conf is the network's confidence"):
        predict.run([(tmp_path / "a.png", tmp_path / "b.png")], tmp_path / "o", m, ("conf.npy",))


def test_sgbm_default_range_follows_each_pairs_width_and_the_lr_check_keeps_it():
    pytest.importorskip("cv2")
    from ghoststereo import classical

    rng = np.random.default_rng(3)
    base = rng.integers(0, 256, (48, 400 + 9, 3), dtype=np.uint8)
    left, right = base[:, :400].copy(), base[:, 9:].copy()
    notes = []
    m = predict.build_method(predict.MethodSpec("sgbm"), log=notes.append)
    assert m.max_disp is None and m.at_width(400).max_disp == 64 and m.at_width(741).max_disp == 96
    np.testing.assert_array_equal(
        m.fn(left, right), classical.sgbm(left, right, max_disp=64, block_size=5, mode="3way")
    )
    assert any("searches 64 px" in n for n in notes)
    # the mirrored run sees a wider (padded) pair but searches the same 64 px
    seen = []
    real = classical.sgbm
    try:
        classical.sgbm = lambda l, r, max_disp, **k: seen.append(max_disp) or real(l, r, max_disp=max_disp, **k)
        checked = predict.lr_checked_method(m, 1.0)
        d = checked.fn(left, right)
    finally:
        classical.sgbm = real
    assert seen == [64, 64] and d.shape == (48, 400)


def test_method_spec_round_trips_through_the_predict_flags():
    spec = predict.MethodSpec("sgbm", max_disp=48, block_size=7, mode="hh", p1=100, p2=900, fill_holes=True)
    parser = cli.build_parser()
    args = parser.parse_args(["predict", "l.png", "r.png", *spec.predict_flags()])
    assert predict.method_spec_from_args(args) == spec
    net = predict.MethodSpec("ghoststereo", max_disp=64, checkpoint="w.safetensors", bf16=True, min_confidence=0.5)
    assert predict.method_spec_from_args(parser.parse_args(["predict", "l", "r", *net.predict_flags()])) == net
    assert predict.MethodSpec("ghoststereo", max_disp=100).problem().startswith("max_disp: the network searches")
    with pytest.raises(ValueError, match="sgbm_mode"):
        predict.build_method(predict.MethodSpec("sgbm", mode="fast"))
    q = predict.MethodSpec("ghoststereo", int8=True, min_confidence=0.25)
    assert predict.method_spec_from_args(parser.parse_args(["predict", "l", "r", *q.predict_flags()])) == q


def test_int8_method_spec_problems_name_the_flag():
    assert predict.MethodSpec(int8=True).problem() is None
    for spec, text in (
        (predict.MethodSpec(int8=True, bf16=True), "int8: --int8 and --bf16 exclude each other"),
        (predict.MethodSpec(int8=True, device="cuda"), "int8: runs on the CPU"),
        (predict.MethodSpec("sgbm", int8=True), "int8: --method sgbm has no int8 mode"),
    ):
        assert spec.problem().startswith(text), spec.problem()


def test_fill_holes_fills_after_the_check_and_keeps_known_pixels():
    def fn(left, right):
        d = np.full(left.shape[:2], 5.0, np.float32)
        d[:, :4] = np.inf
        d[2, 10:13] = np.inf
        return d

    m = predict.filled_method(predict.Method("fake", fn, 32))
    img = np.zeros((6, 20, 3), np.uint8)
    out = m.fn(img, img)
    assert np.isfinite(out).all() and (out == 5.0).all()
    assert "holes filled" in m.name


def test_confidence_passes_through_the_check_the_scale_and_the_filling():
    def conf_fn(left, right):
        h, w = left.shape[:2]
        return np.full((h, w), 4.0, np.float32), np.tile(np.linspace(0, 1, w, dtype=np.float32), (h, 1))

    base = predict.Method("fake", lambda l, r: conf_fn(l, r)[0], 32, conf_fn=conf_fn)
    img = np.zeros((32, 40, 3), np.uint8)  # at scale 0.5 still the network's minimum of 16 px a side
    m = predict.filled_method(predict.scaled_method(predict.lr_checked_method(base, 1.0), 0.5))
    disp, conf = m.conf_fn(img, img)
    assert disp.shape == conf.shape == (32, 40) and np.isfinite(disp).all()
    np.testing.assert_array_equal(disp, m.fn(img, img))
    # the confidence is resized, not scaled like a disparity: still 0..1, increasing along x
    assert 0 <= conf.min() < 0.05 and 0.95 < conf.max() <= 1 and (np.diff(conf[0]) >= 0).all()
    assert predict.scaled_method(predict.sgbm_method(16, log=lambda s: None), 0.5).conf_fn is None


def test_cli_warnings_print_as_one_line_without_a_source_path(tmp_path, capsys):
    import warnings

    for a, b in (("left_x", "right_p"), ("left_y", "right_q")):
        _img(tmp_path / "L" / f"{a}.png", h=24, w=64)
        _img(tmp_path / "R" / f"{b}.png", h=24, w=64)
    before = warnings.showwarning
    rc = cli.main(
        [
            "predict",
            str(tmp_path / "L" / "*.png"),
            str(tmp_path / "R" / "*.png"),
            "-o",
            str(tmp_path / "o"),
            "--method",
            "sgbm",
            "--max-disp",
            "16",
            "--format",
            "npy",
            "--no-progress",
        ]
    )
    err = capsys.readouterr().err
    assert rc == 0, err
    lines = [l for l in err.splitlines() if "pair in sorted order" in l]
    assert len(lines) == 1 and lines[0].startswith("warning: left, right: no file's name pairs"), err
    assert "predict.py" not in err and "UserWarning" not in err and "warnings.warn" not in err
    assert warnings.showwarning is before  # restored for the caller


def test_write_outputs_colour_range_default_fixed_and_legacy_vmax(tmp_path):
    disp = np.linspace(0, 50, 8 * 100, dtype=np.float32).reshape(8, 100)
    disp[0, 0] = np.inf
    for name, kwargs, expected in (
        ("auto", {}, np.percentile(disp[np.isfinite(disp)], [1, 99])),
        ("fixed", {"color_range": (5.0, 45.0)}, (5.0, 45.0)),
        ("vmax", {"vmax": 64}, (0.0, 64.0)),
    ):
        paths = predict.output_paths(tmp_path / name, "x", ("color",))
        predict.write_outputs(paths, disp, **kwargs)
        with Image.open(paths["color"]) as im:
            got = (float(im.text["disparity_vmin"]), float(im.text["disparity_vmax"]))
            np.testing.assert_allclose(got, expected, rtol=1e-5)
            assert tuple(np.asarray(im)[0, 0]) == (255, 0, 255)  # unknown

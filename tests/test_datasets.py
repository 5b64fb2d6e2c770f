import os

import numpy as np
import pytest
from PIL import Image

from ghoststereo.data.datasets import (
    ETH3D,
    KITTI,
    MOTORCYCLE_CALIB,
    Middlebury2014,
    SceneFlow,
    StereoFolder,
    build_dataset,
    motorcycle_pair,
)
from ghoststereo.data.io import write_kitti_disparity, write_pfm

H, W = 6, 8


def _img(path, seed):
    os.makedirs(os.path.dirname(path), exist_ok=True)
    a = np.random.default_rng(seed).integers(0, 256, size=(H, W, 3), dtype=np.uint8)
    Image.fromarray(a).save(path)
    return a


def _pfm(path, value, inf_at=None):
    os.makedirs(os.path.dirname(path), exist_ok=True)
    d = np.full((H, W), value, np.float32)
    if inf_at is not None:
        d[inf_at] = np.inf
    write_pfm(path, d)
    return d


def _mask(path, values):
    os.makedirs(os.path.dirname(path), exist_ok=True)
    Image.fromarray(values.astype(np.uint8)).save(path)


def _check(sample, has_noc=False):
    assert sample["left"].dtype == np.uint8 and sample["left"].shape == (H, W, 3)
    assert sample["right"].shape == (H, W, 3)
    assert sample["disp"].dtype == np.float32 and sample["disp"].shape == (H, W)
    assert sample["valid"].dtype == bool and sample["valid"].shape == (H, W)
    assert isinstance(sample["name"], str)
    assert ("noc" in sample) == has_noc
    if has_noc:
        assert sample["noc"].dtype == bool and not (sample["noc"] & ~sample["valid"]).any()


# ------------------------------------------------------------------ SceneFlow


def _sceneflow_tree(root):
    files = {}
    for i, rel in enumerate(
        [
            "FlyingThings3D/{f}/TRAIN/A/0000/{s}/0006",
            "FlyingThings3D/{f}/TEST/A/0001/{s}/0007",
            "Driving/{f}/15mm_focallength/scene_forwards/fast/{s}/0001",
            "Monkaa/{f}/treeflight_x2/{s}/0000",
        ]
    ):
        left = _img(os.path.join(root, rel.format(f="frames_finalpass", s="left") + ".png"), 2 * i)
        _img(os.path.join(root, rel.format(f="frames_finalpass", s="right") + ".png"), 2 * i + 1)
        _img(os.path.join(root, rel.format(f="frames_cleanpass", s="left") + ".png"), 99)  # must be ignored
        _pfm(os.path.join(root, rel.format(f="disparity", s="left") + ".pfm"), 10.0 + i)
        files[rel] = left
    return files


def test_sceneflow_glob_layout_splits(tmp_path):
    files = _sceneflow_tree(str(tmp_path))
    train = SceneFlow(tmp_path, split="train")
    test = SceneFlow(tmp_path, split="test")
    assert len(train) == 3 and len(test) == 1
    s = test[0]
    _check(s)
    assert "TEST" in s["name"]
    np.testing.assert_array_equal(s["left"], files["FlyingThings3D/{f}/TEST/A/0001/{s}/0007"])
    assert np.all(s["disp"] == 11.0) and s["valid"].all()
    names = [train[i]["name"] for i in range(3)]
    assert any("Driving" in n for n in names) and any("Monkaa" in n for n in names)
    assert not any("TEST" in n for n in names)
    assert len(SceneFlow(tmp_path, split="test", render_pass="cleanpass")) == 1
    # root may be one of the three datasets
    things = tmp_path / "FlyingThings3D"
    assert len(SceneFlow(things, split="train")) == 1 and len(SceneFlow(things, split="test")) == 1


def test_sceneflow_merged_archive_layout_keeps_test_out_of_train(tmp_path):
    # The FlyingThings3D archives unpack to frames_finalpass/TRAIN|TEST and disparity/ with no
    # FlyingThings3D folder above, often beside Driving's and Monkaa's scenes.
    for i, rel in enumerate(
        ["{f}/TRAIN/A/0000/{s}/0006", "{f}/TEST/A/0001/{s}/0007", "{f}/15mm_focallength/scene_forwards/fast/{s}/0001"]
    ):
        _img(os.path.join(tmp_path, rel.format(f="frames_finalpass", s="left") + ".png"), 2 * i)
        _img(os.path.join(tmp_path, rel.format(f="frames_finalpass", s="right") + ".png"), 2 * i + 1)
        _pfm(os.path.join(tmp_path, rel.format(f="disparity", s="left") + ".pfm"), 10.0 + i)
    train = [SceneFlow(tmp_path, split="train")[i]["name"] for i in range(2)]
    test = SceneFlow(tmp_path, split="test")
    assert len(SceneFlow(tmp_path, split="train")) == 2 and not any("TEST" in n for n in train)
    assert len(test) == 1 and "TEST" in test[0]["name"] and np.all(test[0]["disp"] == 11.0)


def test_sceneflow_list_file(tmp_path):
    _sceneflow_tree(str(tmp_path))
    lst = tmp_path / "list.txt"
    lst.write_text(
        "# left right disp\n"
        "Monkaa/frames_finalpass/treeflight_x2/left/0000.png Monkaa/frames_finalpass/treeflight_x2/right/0000.png "
        "Monkaa/disparity/treeflight_x2/left/0000.pfm\n\n"
    )
    ds = SceneFlow(tmp_path, list_file=lst)
    assert len(ds) == 1 and np.all(ds[0]["disp"] == 13.0)
    lst.write_text("a.png b.png missing.pfm\n")
    with pytest.raises(FileNotFoundError, match="a.png"):
        SceneFlow(tmp_path, list_file=lst)[0]


def test_sceneflow_missing_root_names_expected_path(tmp_path):
    with pytest.raises(FileNotFoundError, match="nowhere"):
        SceneFlow(tmp_path / "nowhere")
    with pytest.raises(FileNotFoundError, match="frames_finalpass"):
        SceneFlow(tmp_path)


# ------------------------------------------------------------------ KITTI


def _kitti_tree(root, year, n=6):
    lay = {
        2015: ("image_2", "image_3", "disp_occ_0", "disp_noc_0"),
        2012: ("colored_0", "colored_1", "disp_occ", "disp_noc"),
    }[year]
    for i in range(n):
        f = f"{i:06d}_10.png"
        _img(os.path.join(root, "training", lay[0], f), i)
        _img(os.path.join(root, "training", lay[1], f), 100 + i)
        _img(os.path.join(root, "training", lay[0], f"{i:06d}_11.png"), 7)  # the second frame: ignored
        occ = np.full((H, W), 20.0 + i)
        occ[0, :] = 0  # no ground truth on the top row
        noc = occ.copy()
        noc[:, 0] = 0  # the first column is occluded
        os.makedirs(os.path.join(root, "training", lay[2]), exist_ok=True)
        os.makedirs(os.path.join(root, "training", lay[3]), exist_ok=True)
        write_kitti_disparity(os.path.join(root, "training", lay[2], f), occ)
        write_kitti_disparity(os.path.join(root, "training", lay[3], f), noc)
    for i in range(2):
        f = f"{i:06d}_10.png"
        _img(os.path.join(root, "testing", lay[0], f), 50 + i)
        _img(os.path.join(root, "testing", lay[1], f), 60 + i)


@pytest.mark.parametrize("year", [2012, 2015])
def test_kitti_layouts_and_splits(tmp_path, year):
    _kitti_tree(str(tmp_path), year)
    ds = KITTI(tmp_path, year=year, split="all")
    assert len(ds) == 6 and ds[0]["name"] == "000000_10"
    s = ds[3]
    _check(s, has_noc=True)
    assert s["disp"][1, 1] == pytest.approx(23.0) and s["disp"][0, 3] == 0
    assert not s["valid"][0].any() and s["valid"][1:].all()
    assert not s["noc"][:, 0].any() and s["noc"][1:, 1:].all()
    val = KITTI(tmp_path, year=year, split="val")
    train = KITTI(tmp_path, year=year, split="train")
    assert [x["name"] for x in val.samples] == ["000000_10", "000005_10"]
    assert len(train) == 4
    custom = KITTI(tmp_path, year=year, split="val", val_ids=["000002", 4])
    assert [x["name"] for x in custom.samples] == ["000002_10", "000004_10"]
    (tmp_path / "ids.txt").write_text("000001_10.png\n000003_10.png\n")
    assert len(KITTI(tmp_path, year=year, split="train", val_ids=str(tmp_path / "ids.txt"))) == 4
    test = KITTI(tmp_path, year=year, split="test")
    assert len(test) == 2 and "disp" not in test[0] and test[1]["left"].shape == (H, W, 3)


def test_kitti_errors_name_paths(tmp_path):
    _kitti_tree(str(tmp_path), 2015, n=2)
    with pytest.raises(FileNotFoundError, match="colored_0"):
        KITTI(tmp_path, year=2012)
    with pytest.raises(ValueError, match="year"):
        KITTI(tmp_path, year=2013)
    os.remove(tmp_path / "training" / "disp_noc_0" / "000001_10.png")
    ds = KITTI(tmp_path, split="all")
    with pytest.raises(FileNotFoundError, match="disp_noc_0"):
        ds[1]
    # a stray file beside the frames is skipped; a noc map of another size is named
    _img(os.path.join(tmp_path, "training", "image_2", "notes_10.png"), 3)
    write_kitti_disparity(str(tmp_path / "training" / "disp_noc_0" / "000001_10.png"), np.full((H, W + 2), 5.0))
    ds = KITTI(tmp_path, split="all")
    assert [x["name"] for x in ds.samples] == ["000000_10", "000001_10"]
    with pytest.raises(ValueError, match=r"noc: .*000001_10.png.* expected the disparity's size"):
        ds[1]


def test_kitti_calib_from_tree(tmp_path):
    _kitti_tree(str(tmp_path), 2015, n=1)
    calib = tmp_path / "training" / "calib_cam_to_cam"
    calib.mkdir()
    (calib / "000000.txt").write_text(
        "P_rect_02: 721.5 0 609.5 44.9 0 721.5 172.8 0.2 0 0 1 0.003\n"
        "P_rect_03: 721.5 0 609.5 -339.5 0 721.5 172.8 2.2 0 0 1 0.003\n"
    )
    c = KITTI(tmp_path, split="all").calib(0)
    assert c["baseline"] == pytest.approx((44.9 + 339.5) / 721.5)


# ------------------------------------------------------------------ Middlebury 2014


def _middlebury_scene(d, seed, with_gt=True):
    _img(os.path.join(d, "im0.png"), seed)
    _img(os.path.join(d, "im1.png"), seed + 1)
    with open(os.path.join(d, "calib.txt"), "w") as fh:
        fh.write(
            "cam0=[1000 0 300; 0 1000 200; 0 0 1]\ncam1=[1000 0 330; 0 1000 200; 0 0 1]\n"
            "doffs=30\nbaseline=176.252\nwidth=8\nheight=6\nndisp=64\n"
        )
    if with_gt:
        _pfm(os.path.join(d, "disp0GT.pfm"), 33.0, inf_at=(slice(0, 1), slice(None)))
        m = np.full((H, W), 255)
        m[:, :2] = 128
        m[0] = 0
        _mask(os.path.join(d, "mask0nocc.png"), m)


def test_middlebury_middeval3_layout(tmp_path):
    for res in ("H", "Q"):
        for i, scene in enumerate(["Adirondack", "Jadeplant"]):
            _middlebury_scene(str(tmp_path / "MiddEval3" / f"training{res}" / scene), i)
    _middlebury_scene(str(tmp_path / "MiddEval3" / "testH" / "Australia"), 9, with_gt=False)
    ds = Middlebury2014(tmp_path, resolution="H")
    assert [s["name"] for s in ds.samples] == ["Adirondack", "Jadeplant"]
    s = ds[1]
    _check(s, has_noc=True)
    assert np.isinf(s["disp"][0]).all() and not s["valid"][0].any() and s["valid"][1:].all()
    assert not s["noc"][:, :2].any() and s["noc"][1:, 2:].all()
    assert ds.calib(0)["baseline"] == pytest.approx(176.252) and ds.calib(0)["ndisp"] == 64
    # root may also be the MiddEval3 folder itself
    assert len(Middlebury2014(tmp_path / "MiddEval3", resolution="Q")) == 2
    test = Middlebury2014(tmp_path, resolution="H", split="test")
    assert len(test) == 1 and "disp" not in test[0]
    with pytest.raises(FileNotFoundError, match="trainingF"):
        Middlebury2014(tmp_path, resolution="F")


def test_middlebury_full_size_scene_folders(tmp_path):
    d = tmp_path / "Motorcycle-perfect"
    _img(str(d / "im0.png"), 1)
    _img(str(d / "im1.png"), 2)
    _pfm(str(d / "disp0.pfm"), 12.0)
    ds = Middlebury2014(tmp_path, resolution="F")
    s = ds[0]
    _check(s, has_noc=False)
    with pytest.raises(ValueError, match="resolution"):
        Middlebury2014(tmp_path, resolution="H")


# ------------------------------------------------------------------ ETH3D


def test_eth3d_official_and_combined_layouts(tmp_path):
    for scene in ("delivery_area_1l", "electro_1l"):
        _middlebury_scene(str(tmp_path / "two_view_training" / scene), 3, with_gt=False)
        gt = tmp_path / "two_view_training_gt" / scene
        _pfm(str(gt / "disp0GT.pfm"), 5.0, inf_at=(slice(None), slice(0, 1)))
        m = np.full((H, W), 255)
        m[-1] = 0
        _mask(str(gt / "mask0nocc.png"), m)
    ds = ETH3D(tmp_path)
    assert len(ds) == 2
    s = ds[0]
    _check(s, has_noc=True)
    assert not s["valid"][:, 0].any() and not s["noc"][-1].any() and s["noc"][:-1, 1:].all()
    assert ds.calib(1)["f"] == pytest.approx(1000)
    # combined: GT beside the images, scene folders directly in root
    comb = tmp_path / "combined"
    _middlebury_scene(str(comb / "playground_1l"), 4)
    s = ETH3D(comb)[0]
    _check(s, has_noc=True)
    with pytest.raises(FileNotFoundError, match="two_view_training"):
        ETH3D(tmp_path / "two_view_training_gt")


# ------------------------------------------------------------------ plain folders


def test_stereo_folder_disp_formats(tmp_path):
    d = np.full((H, W), 7.25, np.float32)
    for i, fmt in enumerate(["pfm", "png", "npy"]):
        stem = f"frame{i}"
        _img(str(tmp_path / "left" / f"{stem}.png"), i)
        _img(str(tmp_path / "right" / f"{stem}.jpg"), i + 10)
        os.makedirs(tmp_path / "disp", exist_ok=True)
        path = tmp_path / "disp" / f"{stem}.{fmt}"
        {"pfm": write_pfm, "png": write_kitti_disparity, "npy": lambda p, a: np.save(p, a)}[fmt](path, d)
    ds = StereoFolder(tmp_path)
    assert len(ds) == 3
    for i in range(3):
        s = ds[i]
        _check(s)
        np.testing.assert_allclose(s["disp"], 7.25) and s["valid"].all()
    _mask(str(tmp_path / "noc" / "frame0.png"), np.full((H, W), 255))
    with pytest.raises(FileNotFoundError, match="frame1.png"):
        StereoFolder(tmp_path)


def test_stereo_folder_without_gt_and_errors(tmp_path):
    _img(str(tmp_path / "left" / "a.png"), 0)
    _img(str(tmp_path / "right" / "a.png"), 1)
    s = StereoFolder(tmp_path)[0]
    assert "disp" not in s and s["name"] == "a"
    _img(str(tmp_path / "left" / "b.png"), 0)
    with pytest.raises(FileNotFoundError, match=os.path.join("right", "b.png")):
        StereoFolder(tmp_path)
    with pytest.raises(FileNotFoundError, match="left"):
        StereoFolder(tmp_path / "right")


def test_transform_is_applied(tmp_path):
    _img(str(tmp_path / "left" / "a.png"), 0)
    _img(str(tmp_path / "right" / "a.png"), 1)

    def t(sample):
        sample["tag"] = sample["left"].shape
        return sample

    assert StereoFolder(tmp_path, transform=t)[0]["tag"] == (H, W, 3)
    with pytest.raises(ValueError, match="transform"):
        StereoFolder(tmp_path, transform=3)


# ------------------------------------------------------------------ factory and the bundled pair


def test_build_dataset_names(tmp_path):
    _kitti_tree(str(tmp_path / "k15"), 2015, n=2)
    _kitti_tree(str(tmp_path / "k12"), 2012, n=2)
    assert isinstance(build_dataset("kitti15", tmp_path / "k15", split="all"), KITTI)
    assert build_dataset("kitti12", tmp_path / "k12", split="all").year == 2012
    with pytest.raises(ValueError, match="unknown dataset"):
        build_dataset("kitti2020", tmp_path)
    with pytest.raises(ValueError, match="root"):
        build_dataset("eth3d")


def test_motorcycle_pair():
    pytest.importorskip("skimage")
    left, right, disp, valid, calib = motorcycle_pair()
    assert left.shape == right.shape == (500, 741, 3) and left.dtype == np.uint8
    assert disp.shape == (500, 741) and disp.dtype == np.float32
    assert 0.05 < (~valid).mean() < 0.1 and np.isinf(disp[~valid]).all()
    assert 7.0 < disp[valid].min() < 7.5 and 59.0 < disp[valid].max() < 60.5
    assert calib["f"] == pytest.approx(994.978) and calib["baseline"] == pytest.approx(193.001)
    assert calib == MOTORCYCLE_CALIB
    s = build_dataset("motorcycle")[0]
    assert s["name"] == "motorcycle" and s["valid"].sum() == valid.sum()


def test_one_bit_noc_mask_reads_like_an_8_bit_one(tmp_path):
    from ghoststereo.data.datasets import _read_mask

    m = np.zeros((3, 4), bool)
    m[1, 1:3] = True
    Image.fromarray(m).convert("1").save(tmp_path / "m1.png")
    Image.fromarray((m * 255).astype(np.uint8)).save(tmp_path / "m8.png")
    assert Image.open(tmp_path / "m1.png").mode == "1"
    for name in ("m1.png", "m8.png"):
        np.testing.assert_array_equal(_read_mask(str(tmp_path / name), positive=255), m)
        np.testing.assert_array_equal(_read_mask(str(tmp_path / name)), m)

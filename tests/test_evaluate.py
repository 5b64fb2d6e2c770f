"""Evaluation on fake trees written here, with a known predictor: metric values computed by hand."""

import csv
import math
import os

import numpy as np
import pytest
from PIL import Image

from ghoststereo import metrics
from ghoststereo.data.datasets import build_dataset
from ghoststereo.data.io import read_kitti_disparity, read_pfm, write_kitti_disparity, write_pfm
from ghoststereo.evaluate import evaluate, halve_resolution, main, save_prediction

H, W = 4, 8


def _png(path, array):
    os.makedirs(os.path.dirname(path), exist_ok=True)
    Image.fromarray(array).save(path)


def _image(value):
    # The left image's first pixel identifies the pair for the lookup predictor.
    img = np.full((H, W, 3), 50, np.uint8)
    img[0, 0] = value
    return img


class LookupPredictor:
    """Returns a fixed disparity per pair, chosen by the left image's first pixel."""

    def __init__(self, table):
        self.table = table
        self.calls = 0

    def __call__(self, left, right):
        assert left.dtype == np.uint8 and left.shape == (H, W, 3) and right.shape == (H, W, 3)
        self.calls += 1
        return self.table[int(left[0, 0, 0])].copy()


def _case():
    """Two images. a: 30 valid px, EPE 34/30, D1 8/30. b: 31 valid px under gt < 192, EPE 36/31, D1 2/31."""
    gt_a = np.full((H, W), 10.0, np.float32)
    gt_a[0, 0] = np.inf  # unknown
    gt_a[0, 1] = 0.0  # unknown
    pred_a = np.full((H, W), 10.0, np.float32)
    pred_a[0, :2] = 99.0  # on unknown pixels: never scored
    pred_a[1, :] = 14.0  # 8 px, error 4: > 3 px and > 5 % of 10 -> D1 errors, bad-3 errors
    pred_a[2, 0] = 12.0  # error 2: bad-1 only

    gt_b = np.full((H, W), 100.0, np.float32)
    gt_b[3, 7] = 195.0  # outside 0 < gt < 192 (the SceneFlow rule), inside KITTI's no-bound rule
    pred_b = np.full((H, W), 100.0, np.float32)
    pred_b[0, :4] = 104.0  # error 4: > 3 px but < 5 % of 100 -> not D1, but bad-3
    pred_b[1, :2] = 110.0  # error 10: D1
    pred_b[3, 7] = 0.0  # error 195 if counted
    return {1: pred_a, 2: pred_b}, {1: gt_a, 2: gt_b}


def _folder_tree(root):
    preds, gts = _case()
    for key, stem in ((1, "a"), (2, "b")):
        _png(os.path.join(root, "left", stem + ".png"), _image(key))
        _png(os.path.join(root, "right", stem + ".png"), _image(key))
        os.makedirs(os.path.join(root, "disp"), exist_ok=True)
        write_pfm(os.path.join(root, "disp", stem + ".pfm"), gts[key])
    return LookupPredictor(preds)


def test_folder_per_image_hand_values(tmp_path):
    predictor = _folder_tree(tmp_path / "tree")
    ds = build_dataset("folder", str(tmp_path / "tree"))
    proto = metrics.get_protocol("folder")  # SceneFlow rule: 0 < gt < 192, all pixels, per-image mean
    csv_path = tmp_path / "rows.csv"
    res = evaluate(
        predictor, ds, proto, save_predictions=str(tmp_path / "pred"), save_format="pfm", csv_path=str(csv_path)
    )
    a, b = res.rows
    assert (a["name"], b["name"]) == ("a", "b")
    assert (a["pixels"], b["pixels"]) == (30, 31)
    assert a["epe"] == pytest.approx(34 / 30) and b["epe"] == pytest.approx(36 / 31)
    assert a["d1"] == pytest.approx(800 / 30) and b["d1"] == pytest.approx(200 / 31)
    assert a["bad1.0"] == pytest.approx(900 / 30) and b["bad3.0"] == pytest.approx(600 / 31)
    assert res.summary["epe"] == pytest.approx((34 / 30 + 36 / 31) / 2)
    assert res.summary["d1"] == pytest.approx((800 / 30 + 200 / 31) / 2)
    assert res.summary["images"] == 2 and predictor.calls == 2
    assert all(s >= 0 for s in res.seconds)
    assert "0 < gt < 192" in res.report() and "per-image mean" in res.report()

    with open(csv_path) as f:
        rows = list(csv.DictReader(f))
    assert [r["name"] for r in rows] == ["a", "b"]
    assert float(rows[0]["epe"]) == a["epe"] and float(rows[1]["d1"]) == b["d1"]
    assert int(rows[1]["pixels"]) == 31 and float(rows[0]["seconds"]) >= 0

    preds, _ = _case()
    np.testing.assert_array_equal(read_pfm(tmp_path / "pred" / "a.pfm"), preds[1])
    np.testing.assert_array_equal(read_pfm(tmp_path / "pred" / "b.pfm"), preds[2])


class ConfidentLookup:
    """A model-like predictor: ``infer`` gives the lookup disparity and, on request, a confidence map."""

    def __init__(self, table, confidence):
        self.lookup, self.confidence = LookupPredictor(table), confidence

    def infer(self, left, right, return_confidence=False):
        disp = self.lookup(left, right)
        return (disp, self.confidence[int(left[0, 0, 0])].copy()) if return_confidence else disp


def test_confidence_rows_score_only_the_confident_pixels(tmp_path):
    _folder_tree(tmp_path / "tree")
    preds, _ = _case()
    conf_a = np.full((H, W), 0.9, np.float32)
    conf_a[1, :] = 0.2  # the 8 D1 errors of image a
    conf_b = np.full((H, W), 0.9, np.float32)
    conf_b[1, :2] = 0.4  # the two error-10 pixels of b
    model = ConfidentLookup(preds, {1: conf_a, 2: conf_b})
    ds = build_dataset("folder", str(tmp_path / "tree"))
    proto = metrics.get_protocol("folder")
    res = evaluate(model, ds, proto, confidence=(0.0, 0.5, 1.0))
    # the rows and the summary stay those of every pixel
    assert res.summary["epe"] == pytest.approx((34 / 30 + 36 / 31) / 2)
    everything, half, none = res.confidence
    assert everything["coverage"] == pytest.approx(100.0) and everything["epe"] == pytest.approx(res.summary["epe"])
    # C = 0.5: a keeps 22 px (one error of 2), b 29 px (four errors of 4)
    assert half["min_confidence"] == 0.5 and half["pixels"] == 51
    assert half["coverage"] == pytest.approx(100 * 51 / 61)
    assert half["epe"] == pytest.approx((2 / 22 + 16 / 29) / 2)
    assert half["d1"] == pytest.approx(0.0) and half["bad3.0"] == pytest.approx((0 + 400 / 29) / 2)
    assert none["coverage"] == 0.0 and none["images"] == 0 and half["images"] == 2
    text = res.report()
    assert "by confidence" in text and "83.61%" in text
    with pytest.raises(ValueError, match="confidence: needs a GhostStereo model"):
        evaluate(LookupPredictor(preds), ds, proto, confidence=(0.5,))
    for bad in ((1.5,), ("0.5",), 0.5, (True,), (float("nan"),)):
        with pytest.raises(ValueError, match="confidence: expected a sequence of thresholds in"):
            evaluate(model, ds, proto, confidence=bad)
    model.confidence = {k: v[:2] for k, v in model.confidence.items()}
    with pytest.raises(ValueError, match="predictor: returned confidence shape"):
        evaluate(model, ds, proto, confidence=(0.5,))


def test_pooled_and_unbounded_rules(tmp_path):
    predictor = _folder_tree(tmp_path / "tree")
    ds = build_dataset("folder", str(tmp_path / "tree"))
    pooled = evaluate(predictor, ds, metrics.get_protocol("folder", averaging="pooled"))
    assert pooled.summary["epe"] == pytest.approx(70 / 61)
    assert pooled.summary["d1"] == pytest.approx(1000 / 61)
    # No upper bound (KITTI/Middlebury rule): gt 195 counts with an error of 195.
    unbounded = evaluate(predictor, ds, metrics.get_protocol("folder", max_disp=None))
    assert unbounded.rows[1]["pixels"] == 32
    assert unbounded.rows[1]["epe"] == pytest.approx((36 + 195) / 32)
    limited = evaluate(predictor, ds, metrics.get_protocol("folder"), limit=1)
    assert len(limited.rows) == 1


def _kitti_tree(root):
    """KITTI 2015 layout, two frames; disp_occ quantised to 1/256 px as on disk."""
    preds, gts = _case()
    sub = os.path.join(root, "training")
    for key, frame in ((1, "000000_10"), (2, "000001_10")):
        for folder in ("image_2", "image_3"):
            _png(os.path.join(sub, folder, frame + ".png"), _image(key))
        gt = np.where(np.isfinite(gts[key]), gts[key], 0.0).astype(np.float32)
        for folder in ("disp_occ_0", "disp_noc_0"):
            os.makedirs(os.path.join(sub, folder), exist_ok=True)
            write_kitti_disparity(os.path.join(sub, folder, frame + ".png"), gt)
    # Sub-pixel predictions to check the 16-bit write: 1/256 steps survive, finer values round.
    preds = {k: v + np.float32(0.3) for k, v in preds.items()}
    return LookupPredictor(preds), preds


def test_kitti_pooled_d1_and_submission_folder(tmp_path):
    predictor, preds = _kitti_tree(tmp_path / "kitti")
    ds = build_dataset("kitti15", str(tmp_path / "kitti"), split="all")
    proto = metrics.get_protocol("kitti15")  # every pixel with gt, pooled over the set
    out = tmp_path / "submission"
    res = evaluate(predictor, ds, proto, save_predictions=str(out), save_format="kitti")
    # With the +0.3 shift: image a has 30 px with gt (gt 0 and inf->0 are unknown): errors 0.3 x21, 2.3, 4.3 x8;
    # image b has all 32 px: errors 0.3 x25, 4.3 x4 (< 5 % of 100), 10.3 x2 -> D1, |0.3 - 195| -> D1.
    assert res.rows[0]["pixels"] == 30 and res.rows[1]["pixels"] == 32
    assert res.summary["d1"] == pytest.approx(100 * (8 + 3) / 62)
    expected_epe = (21 * 0.3 + 2.3 + 8 * 4.3 + 25 * 0.3 + 4 * 4.3 + 2 * 10.3 + 194.7) / 62
    assert res.summary["epe"] == pytest.approx(expected_epe, rel=1e-5)
    assert "pooled" in proto.describe()
    for key, frame in ((1, "000000_10"), (2, "000001_10")):
        path = out / "disp_0" / f"{frame}.png"
        with Image.open(path) as im:
            assert np.array(im).dtype == np.uint16
        disp, valid = read_kitti_disparity(path)
        expected = np.round(preds[key].astype(np.float64) * 256) / 256
        np.testing.assert_allclose(disp[valid], expected[valid], atol=1e-6)
        assert valid.sum() == np.count_nonzero(np.round(preds[key] * 256) > 0)


def test_kitti2012_out_noc_per_image_and_submission_layout(tmp_path):
    # KITTI 2012 devkit: |error| > 3 px with no 5 % rule, over disp_noc, each image's rate then the
    # mean over images; the submission holds the PNGs at its top level.
    sub = tmp_path / "kitti12" / "training"
    gt_a = np.full((H, W), 10.0, np.float32)
    noc_a = gt_a.copy()
    noc_a[:, 7] = 0.0  # last column occluded: outside Out-Noc
    pred_a = gt_a.copy()
    pred_a[1, :4] = 13.5  # 4 noc px, error 3.5
    pred_a[:, 7] = 60.0  # occluded, never scored
    gt_b = np.full((H, W), 100.0, np.float32)
    pred_b = gt_b.copy()
    pred_b[0, :] = 104.0  # 8 px, error 4 (4 % of gt: not a D1 error, a bad-3 error)
    pred_b[2, :2] = 103.0  # error exactly 3: not > 3
    for key, frame, gt, noc in ((1, "000000_10", gt_a, noc_a), (2, "000001_10", gt_b, gt_b)):
        for folder in ("colored_0", "colored_1"):
            _png(str(sub / folder / f"{frame}.png"), _image(key))
        for folder, d in (("disp_occ", gt), ("disp_noc", noc)):
            os.makedirs(sub / folder, exist_ok=True)
            write_kitti_disparity(str(sub / folder / f"{frame}.png"), d)
    ds = build_dataset("kitti12", str(tmp_path / "kitti12"), split="all")
    proto = metrics.get_protocol("kitti12")
    assert proto.primary == "bad3.0" and proto.pixels == "noc" and proto.averaging == "per_image"
    out = tmp_path / "submission"
    res = evaluate(LookupPredictor({1: pred_a, 2: pred_b}), ds, proto, save_predictions=str(out), save_format="kitti12")
    assert [r["pixels"] for r in res.rows] == [28, 32]
    assert res.summary["bad3.0"] == pytest.approx(100 * (4 / 28 + 8 / 32) / 2)
    assert metrics.get_protocol("kitti2012").primary == "bad3.0"
    assert (out / "000000_10.png").is_file() and (out / "000001_10.png").is_file() and not (out / "disp_0").exists()


def _middlebury_tree(root):
    """MiddEval3/trainingH/Scene with a noc mask that hides the large errors."""
    preds, gts = _case()
    d = os.path.join(root, "MiddEval3", "trainingH", "Scene")
    _png(os.path.join(d, "im0.png"), _image(1))
    _png(os.path.join(d, "im1.png"), _image(1))
    write_pfm(os.path.join(d, "disp0GT.pfm"), gts[1])
    noc = np.full((H, W), 255, np.uint8)
    noc[1, :4] = 128  # occluded: 4 of the 8 pixels with error 4
    _png(os.path.join(d, "mask0nocc.png"), noc)
    with open(os.path.join(d, "calib.txt"), "w") as f:
        f.write(
            "cam0=[100 0 4; 0 100 2; 0 0 1]\ncam1=[100 0 4; 0 100 2; 0 0 1]\ndoffs=0\nbaseline=100\n"
            f"width={W}\nheight={H}\nndisp=16\n"
        )
    return LookupPredictor(preds)


def test_middlebury_noc_bad2_and_pfm_layout(tmp_path):
    predictor = _middlebury_tree(tmp_path / "mb")
    ds = build_dataset("middlebury", str(tmp_path / "mb"), resolution="H")
    proto = metrics.get_protocol("middlebury")  # bad-2.0, non-occluded, half resolution
    res = evaluate(
        predictor, ds, proto, save_predictions=str(tmp_path / "out"), save_format="middlebury", method="Test"
    )
    # 30 known px, 4 occluded -> 26 scored; errors > 2 px: the 4 visible pixels with error 4 (error 2 is not > 2)
    row = res.rows[0]
    assert row["pixels"] == 26
    assert row["bad2.0"] == pytest.approx(400 / 26)
    assert row["bad1.0"] == pytest.approx(500 / 26)
    assert "pixels=noc" in proto.describe() and "half" in proto.describe()
    np.testing.assert_array_equal(read_pfm(tmp_path / "out" / "Scene" / "disp0Test.pfm"), _case()[0][1])
    assert float((tmp_path / "out" / "Scene" / "timeTest.txt").read_text()) >= 0


def test_halve_resolution_by_hand():
    left = np.zeros((4, 6, 3), np.uint8)
    left[:2, :2] = [[[0, 0, 0], [100, 100, 100]], [[100, 100, 100], [200, 200, 200]]]
    disp = np.arange(24, dtype=np.float32).reshape(4, 6)
    disp[0, 2] = np.inf
    item = {"left": left, "right": left, "disp": disp, "valid": np.isfinite(disp), "name": "x"}
    half = halve_resolution(item)
    assert half["left"].shape == (2, 3, 3) and half["left"][0, 0, 0] == 100
    # each half-res pixel is the mean of its 2x2 block's disparities / 2, like the box-averaged images
    assert half["disp"][0, 0] == pytest.approx((0 + 1 + 6 + 7) / 4 / 2)
    assert half["disp"][1, 2] == pytest.approx((16 + 17 + 22 + 23) / 4 / 2)
    assert np.isinf(half["disp"][0, 1]) and not half["valid"][0, 1]  # the block holds the +inf at (0, 2)
    assert half["valid"].sum() == 5


def test_synthetic_max_disp_is_separate_from_the_scoring_bound():
    from ghoststereo.evaluate import _build_eval_set, build_parser

    args = build_parser().parse_args(
        [
            "--dataset",
            "synthetic",
            "--max-disp",
            "8",
            "--synthetic-max-disp",
            "24",
            "--limit",
            "2",
            "--size",
            "32",
            "64",
        ]
    )
    ds = _build_eval_set(args)
    gt = np.concatenate([np.asarray(ds[i]["disp"])[np.asarray(ds[i]["valid"])] for i in range(2)])
    assert gt.max() > 8 and gt.max() <= 24  # the scenes use the generator's range, not the mask bound
    assert "--synthetic-max-disp" in build_parser().format_help()


def test_eth3d_runtime_file_and_bad_input(tmp_path):
    path = save_prediction(str(tmp_path), "delivery_area_1l", np.ones((2, 3), np.float32), "eth3d", seconds=0.25)
    assert path.endswith("delivery_area_1l.pfm")
    assert (tmp_path / "delivery_area_1l.txt").read_text().strip() == "runtime 0.250000"
    with pytest.raises(ValueError, match="fmt"):
        save_prediction(str(tmp_path), "x", np.ones((2, 2)), "jpeg")
    with pytest.raises(ValueError, match="name"):
        save_prediction(str(tmp_path), "../..", np.ones((2, 2)), "pfm")

    predictor = LookupPredictor({1: np.zeros((2, 2), np.float32), 2: np.zeros((2, 2), np.float32)})
    root = tmp_path / "tree"
    _folder_tree(root)
    ds = build_dataset("folder", str(root))
    with pytest.raises(ValueError, match="predictor"):
        evaluate(predictor, ds, metrics.get_protocol("folder"))
    with pytest.raises(ValueError, match="protocol"):
        evaluate(predictor, ds, "sceneflow")


def test_main_with_checkpoint_and_untrained_warning(tmp_path, capsys, monkeypatch):
    from ghoststereo.models import pretrained

    # the untrained path is what is tested, whether or not this installation ships weights
    monkeypatch.setattr(pretrained, "SHIPPED_WEIGHTS", tmp_path / "no_shipped.safetensors")
    torch = pytest.importorskip("torch")
    from ghoststereo.models import GhostStereo, GhostStereoConfig, save_model

    root = tmp_path / "tree"
    rng = np.random.default_rng(0)
    for stem in ("p0", "p1"):
        img = rng.integers(0, 255, (64, 96, 3), dtype=np.uint8)
        _png(str(root / "left" / f"{stem}.png"), img)
        _png(str(root / "right" / f"{stem}.png"), np.roll(img, -4, axis=1))
        os.makedirs(root / "disp", exist_ok=True)
        write_pfm(str(root / "disp" / f"{stem}.pfm"), np.full((64, 96), 4.0, np.float32))
    torch.manual_seed(0)
    ckpt = tmp_path / "model.safetensors"
    save_model(GhostStereo(GhostStereoConfig(max_disp=64)), str(ckpt))

    rc = main(
        [
            "--dataset",
            "folder",
            "--root",
            str(root),
            "--checkpoint",
            str(ckpt),
            "--csv",
            str(tmp_path / "r.csv"),
            "--save-predictions",
            str(tmp_path / "pred"),
            "--threads",
            "1",
            "--limit",
            "1",
            "--warmup",
            "0",
            "--no-progress",
        ]
    )
    out = capsys.readouterr()
    assert rc == 0
    assert "protocol: folder: pixels=all, mask 0 < gt < 192" in out.out
    assert "1 thread(s)" in out.out and "time per image" in out.out
    assert "UNTRAINED" not in out.err
    with open(tmp_path / "r.csv") as f:
        rows = list(csv.DictReader(f))
    assert [r["name"] for r in rows] == ["p0"]
    pred = read_pfm(tmp_path / "pred" / "p0.pfm")
    assert pred.shape == (64, 96) and np.isfinite(pred).all()
    assert float(rows[0]["epe"]) == pytest.approx(float(np.abs(pred - 4.0).mean()), rel=1e-5)

    rc = main(
        [
            "--dataset",
            "folder",
            "--root",
            str(root),
            "--checkpoint",
            str(ckpt),
            "--limit",
            "1",
            "--warmup",
            "0",
            "--no-progress",
            "--threads",
            "1",
            "--confidence",
            "0",
            "0.99",
        ]
    )
    out = capsys.readouterr()
    assert rc == 0 and "by confidence" in out.out
    rows = out.out.splitlines()
    at_zero = next(l for l in rows if l.split()[:2] == ["0", "100.00%"])
    summary_values = rows[rows.index(next(l for l in rows if l.startswith("summary"))) + 2].split()
    assert at_zero.split()[2:-1] == summary_values  # C = 0 keeps every pixel: the summary again

    rc = main(
        ["--dataset", "folder", "--root", str(root), "--limit", "1", "--warmup", "0", "--no-progress", "--threads", "1"]
    )
    out = capsys.readouterr()
    assert rc == 0 and "UNTRAINED" in out.err
    with pytest.raises((ValueError, FileNotFoundError), match="missing"):
        main(["--dataset", "kitti15", "--root", str(tmp_path / "missing"), "--no-progress"])


def test_kitti_test_split_writes_a_submission_without_scoring(tmp_path):
    preds, _ = _case()
    sub = tmp_path / "kitti" / "testing"
    for key, frame in ((1, "000000_10"), (2, "000001_10")):
        for folder in ("image_2", "image_3"):
            _png(str(sub / folder / f"{frame}.png"), _image(key))
    ds = build_dataset("kitti15", str(tmp_path / "kitti"), split="test")
    res = evaluate(
        LookupPredictor(preds),
        ds,
        metrics.get_protocol("kitti15"),
        save_predictions=str(tmp_path / "sub"),
        save_format="kitti",
    )
    assert [r["pixels"] for r in res.rows] == [0, 0] and res.summary["images"] == 0
    assert all(math.isnan(r["d1"]) for r in res.rows)
    disp, valid = read_kitti_disparity(tmp_path / "sub" / "disp_0" / "000001_10.png")
    np.testing.assert_allclose(disp, preds[2], atol=1 / 512)


def test_method_sgbm_scores_sgbm_with_the_same_protocol_and_fills_holes(tmp_path, capsys, monkeypatch):
    pytest.importorskip("cv2")
    from ghoststereo import classical, predict

    monkeypatch.setattr(predict, "build_model", lambda *a, **k: pytest.fail("--method sgbm must not load the network"))
    root = tmp_path / "tree"
    base = np.random.default_rng(5).integers(0, 256, (48, 166, 3), dtype=np.uint8)
    left, right = base[:, :160].copy(), base[:, 6:].copy()  # left x matches right x - 6
    _png(str(root / "left" / "p.png"), left)
    _png(str(root / "right" / "p.png"), right)
    os.makedirs(root / "disp")
    write_pfm(str(root / "disp" / "p.pfm"), np.full((48, 160), 6.0, np.float32))
    raw = classical.sgbm(left, right, max_disp=32, block_size=5, mode="3way")
    assert 0 < np.isinf(raw).mean() < 0.5  # holes to fill
    for extra, expected in (([], raw), (["--fill-holes"], classical.fill_holes(raw))):
        out = tmp_path / ("filled" if extra else "raw")
        rc = main(
            [
                "--dataset",
                "folder",
                "--root",
                str(root),
                "--method",
                "sgbm",
                "--search-max-disp",
                "32",
                "--save-predictions",
                str(out),
                "--csv",
                str(out / "r.csv"),
                "--warmup",
                "0",
                "--no-progress",
                *extra,
            ]
        )
        captured = capsys.readouterr()
        assert rc == 0, captured.err
        assert "UNTRAINED" not in captured.err and "SGBM (3way, block 5): numDisparities 32" in captured.err
        np.testing.assert_array_equal(read_pfm(out / "p.pfm"), expected)  # what was scored is SGBM's map
        with open(out / "r.csv") as f:
            row = next(csv.DictReader(f))
        valid = np.ones((48, 160), bool)
        assert float(row["epe"]) == metrics.epe(expected, np.full((48, 160), 6.0, np.float32), valid)
        assert math.isfinite(float(row["epe"])) is bool(extra)  # holes count as errors, as for the network

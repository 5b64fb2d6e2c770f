"""``ghoststereo demo`` on the real Motorcycle pair, downscaled to keep CI fast."""

import json

import numpy as np
import pytest
from PIL import Image

pytest.importorskip("cv2", reason="the demo's SGBM baseline needs opencv-python-headless (extra 'demo')")
pytest.importorskip("skimage", reason="the demo pair ships with scikit-image (extra 'demo')")

from ghoststereo import cli, demo  # noqa: E402
from ghoststereo.data.transforms import downscale_disparity  # noqa: E402


def test_load_motorcycle_downscales_gt_and_calibration():
    left, right, gt, calib, s = demo.load_motorcycle(200)
    # 741 px wide -> the smallest integer factor that fits 200 px is 4: 185 x 125
    assert left.shape == right.shape == (125, 185, 3) and gt.shape == (125, 185)
    assert s == 0.25
    np.testing.assert_array_equal(gt, downscale_disparity(demo._motorcycle()[2], 4))
    valid = np.isfinite(gt)
    assert 0.85 < valid.mean() < 0.97
    assert 7.2 * s - 0.1 < gt[valid].min() and gt[valid].max() < 59.9 * s + 0.1
    assert calib.fx == pytest.approx(994.978 * s) and calib.doffs == pytest.approx(31.086 * s)
    # 4 x 4 block means from pixel 0: the full image's centre (740 / 2) lands at (370 + 0.5) / 4 - 0.5
    assert calib.cx == pytest.approx((370 + 0.5) / 4 - 0.5) and calib.cy == pytest.approx((249.5 + 0.5) / 4 - 0.5)
    full = demo.load_motorcycle(None)
    assert full[0].shape == (500, 741, 3) and full[4] == 1.0


def test_demo_cli_writes_pictures_and_scores(tmp_path, capsys, monkeypatch):
    from ghoststereo.models import pretrained

    # the untrained path is what is tested, whether or not this installation ships weights
    monkeypatch.setattr(pretrained, "SHIPPED_WEIGHTS", tmp_path / "no_shipped.safetensors")
    out = tmp_path / "demo"
    rc = cli.main(["demo", "-o", str(out), "--max-size", "192", "--json"])
    captured = capsys.readouterr()
    assert rc == 0, captured.err
    assert "UNTRAINED" in captured.err and "No trained GhostStereo checkpoint" in captured.err
    summary = json.loads(captured.out)
    assert summary == json.loads((out / "scores.json").read_text())
    assert (summary["width"], summary["height"]) == (185, 125)
    res = summary["results"]
    assert set(res) == {"ghoststereo", "sgbm", "sgbm_filled"}
    for r in res.values():
        assert {"bad2.0_percent", "epe_px", "coverage_percent", "seconds"} <= set(r)
        assert 0 <= r["bad2.0_percent"] <= 100 and r["seconds"] > 0
    assert res["ghoststereo"]["trained"] is False and res["ghoststereo"]["coverage_percent"] == 100
    # SGBM: holes count as errors in the raw score, so hole filling can only help it here
    assert res["sgbm"]["coverage_percent"] < 95
    assert not np.isfinite(res["sgbm"]["epe_px"])  # missing estimates make EPE infinite, by the metrics contract
    assert res["sgbm_filled"]["bad2.0_percent"] < res["sgbm"]["bad2.0_percent"] < 35
    assert res["sgbm"]["bad2.0_estimated_percent"] < 15
    for name in (
        "panel.png",
        "ghoststereo_color.png",
        "ghoststereo_error.png",
        "sgbm_color.png",
        "sgbm_error.png",
        "sgbm_filled_color.png",
        "sgbm_filled_error.png",
        "gt_color.png",
    ):
        with Image.open(out / name) as im:
            assert im.mode == "RGB"
            if name != "panel.png":
                assert im.size == (185, 125)
    with Image.open(out / "panel.png") as im:
        assert im.width >= 3 * 185 and im.height >= 3 * 125


def test_demo_bf16_flag_reaches_the_network(tmp_path, capsys, monkeypatch):
    from ghoststereo import predict

    seen = []
    real = predict.ghoststereo_method
    monkeypatch.setattr(predict, "ghoststereo_method", lambda model, **kw: seen.append(kw) or real(model, **kw))
    rc = cli.main(["demo", "-o", str(tmp_path / "demo"), "--max-size", "96", "--json", "--bf16"])
    captured = capsys.readouterr()
    assert rc == 0, captured.err
    assert [kw["bf16"] for kw in seen] == [True]
    summary = json.loads(captured.out)
    assert summary["bf16_autocast"] is True and summary["results"]["ghoststereo"]["bf16_autocast"] is True
    assert "bfloat16 autocast" in captured.err


def test_demo_score_counts_missing_predictions():
    gt = np.array([[1.0, 2.0, 3.0, np.inf]])
    pred = np.array([[1.5, np.inf, 9.0, 0.0]])
    s = demo.score(pred, gt)
    assert s["bad2.0_percent"] == pytest.approx(200 / 3)  # the hole and the 6 px error, of 3 valid
    assert s["coverage_percent"] == pytest.approx(200 / 3)
    assert s["epe_estimated_px"] == pytest.approx((0.5 + 6.0) / 2)
    assert s["bad2.0_estimated_percent"] == pytest.approx(50.0)


def test_demo_output_that_is_a_file_is_an_input_error(tmp_path, capsys):
    target = tmp_path / "taken"
    target.write_text("not a folder")
    assert cli.main(["demo", "-o", str(target)]) == cli.EXIT_INPUT
    assert "output: " in capsys.readouterr().err and target.read_text() == "not a folder"


def test_demo_too_small_for_sgbm_fails_before_the_network(tmp_path, capsys, monkeypatch):
    from ghoststereo import predict

    monkeypatch.setattr(predict, "build_model", lambda *a, **k: pytest.fail("the network must not be built"))
    assert cli.main(["demo", "-o", str(tmp_path / "o"), "--max-size", "12"]) == cli.EXIT_INPUT
    assert "max_size: the SGBM baseline needs an image at least 17 px wide" in capsys.readouterr().err


def test_predict_with_the_demos_flags_reproduces_its_sgbm_rows_bit_for_bit(tmp_path, capsys):
    from ghoststereo.data import io

    out = tmp_path / "demo"
    rc = cli.main(["demo", "-o", str(out), "--max-size", "256", "--json", "--sgbm-p2", "3000"])
    captured = capsys.readouterr()
    assert rc == 0, captured.err
    res = json.loads(captured.out)["results"]
    assert res["sgbm"]["predict_flags"] == [
        "--method",
        "sgbm",
        "--max-disp",
        "32",
        "--sgbm-block",
        "5",
        "--sgbm-mode",
        "3way",
        "--sgbm-p2",
        "3000",
    ]
    assert res["sgbm_filled"]["predict_flags"] == res["sgbm"]["predict_flags"] + ["--fill-holes"]
    assert "the SGBM rows again: ghoststereo predict" in captured.err
    left, right = demo.load_motorcycle(256)[:2]
    np.testing.assert_array_equal(io.read_image(out / "left.png"), left)
    np.testing.assert_array_equal(io.read_image(out / "right.png"), right)
    for row in ("sgbm", "sgbm_filled"):
        rc = cli.main(
            [
                "predict",
                str(out / "left.png"),
                str(out / "right.png"),
                "-o",
                str(tmp_path / row),
                "--format",
                "pfm",
                *res[row]["predict_flags"],
            ]
        )
        assert rc == 0, capsys.readouterr().err
        mine, demos = io.read_pfm(tmp_path / row / "left.pfm"), io.read_pfm(out / f"{row}.pfm")
        assert mine.tobytes() == demos.tobytes()
        gt = demo.load_motorcycle(256)[2]
        assert demo.score(mine, gt)["bad2.0_percent"] == pytest.approx(res[row]["bad2.0_percent"], abs=0)

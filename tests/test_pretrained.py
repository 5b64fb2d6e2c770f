"""The shipped weights, their loader, the default-checkpoint wiring and the export step."""

import json

import numpy as np
import pytest
import torch

from ghoststereo.models import GhostStereo, GhostStereoConfig, load_model, load_pretrained, pretrained

from helpers import load_tool


def _small_model(seed=0):
    torch.manual_seed(seed)
    model = GhostStereo(GhostStereoConfig(max_disp=64))
    # non-trivial BN statistics, so the buffers' round trip is checked too
    with torch.no_grad():
        for _name, b in model.named_buffers():
            if b.is_floating_point():
                b.copy_(torch.rand_like(b) + 0.5)
    return model.eval()


@pytest.fixture
def no_shipped(monkeypatch, tmp_path):
    monkeypatch.setattr(pretrained, "SHIPPED_WEIGHTS", tmp_path / "absent" / "ghoststereo_synthetic.safetensors")


def test_float16_on_disk_float32_after_load(tmp_path):
    from safetensors import safe_open

    model = _small_model()
    path = pretrained.save_pretrained(model, tmp_path / "w.safetensors", extra_metadata={"step": "7"})
    params = {n for n, _ in model.named_parameters()}
    with safe_open(str(path), framework="pt") as f:
        meta = f.metadata()
        dtypes = {k: f.get_tensor(k).dtype for k in f.keys()}
    assert meta["step"] == "7" and meta[pretrained.DTYPE_METADATA_KEY] == "float16"
    assert all(dtypes[n] == torch.float16 for n in params)
    assert all(dtypes[n] in (torch.float32, torch.int64) for n in dtypes if n not in params)
    assert (path.stat().st_mode & 0o044) == 0o044  # readable by everyone once installed

    loaded = load_pretrained(path)
    assert isinstance(loaded, GhostStereo) and not loaded.training
    assert loaded.config.to_dict() == model.config.to_dict()
    own = model.state_dict()
    for name, t in loaded.state_dict().items():
        if t.is_floating_point():
            assert t.dtype == torch.float32, name
            expected = own[name].half().float() if name in params else own[name]
            assert torch.equal(t, expected), name
        else:
            assert torch.equal(t, own[name]), name
    # the generic loader reads the same file into the same network
    generic = load_model(path).state_dict()
    assert all(torch.equal(generic[k], v) for k, v in loaded.state_dict().items())


def test_missing_and_foreign_files(tmp_path, no_shipped):
    from safetensors.torch import save_file

    assert pretrained.shipped_checkpoint_path() is None
    with pytest.raises(FileNotFoundError, match="no pretrained weights ship"):
        load_pretrained()
    missing = tmp_path / "nope.safetensors"
    with pytest.raises(FileNotFoundError, match="nope.safetensors"):
        load_pretrained(missing)
    foreign = tmp_path / "foreign.safetensors"
    save_file({"x": torch.zeros(2)}, str(foreign))
    with pytest.raises(ValueError, match="ghoststereo_config"):
        load_pretrained(foreign)
    garbage = tmp_path / "garbage.safetensors"
    garbage.write_bytes(b"not a safetensors file")
    with pytest.raises(ValueError, match="not a readable safetensors"):
        load_pretrained(garbage)
    with pytest.raises(ValueError, match=".safetensors"):
        load_pretrained(__file__)

    key = pretrained.CONFIG_METADATA_KEY
    bad_json = tmp_path / "bad_json.safetensors"
    save_file({"x": torch.zeros(2)}, str(bad_json), metadata={key: "{not json"})
    with pytest.raises(ValueError, match=f"bad_json.safetensors' as a ghoststereo model \\(it has an unusable '{key}'"):
        load_pretrained(bad_json)
    cfg = GhostStereoConfig(max_disp=64)
    state = {k: v.clone() for k, v in GhostStereo(cfg).state_dict().items()}
    name = next(k for k, v in state.items() if v.dim() == 4)
    state[name] = torch.zeros(1, *state[name].shape[1:])
    wrong = tmp_path / "wrong_shape.safetensors"
    save_file(state, str(wrong), metadata={key: json.dumps(cfg.to_dict())})
    with pytest.raises(ValueError, match=f"tensors of another shape, e.g. {name}"):
        load_pretrained(wrong)


def test_defaults_follow_the_shipped_file(tmp_path, monkeypatch, capsys, no_shipped):
    from ghoststereo import evaluate, predict

    spec = predict.MethodSpec(checkpoint=None, device="cpu")
    assert predict.default_checkpoint_path() is None
    predict.build_model(None, warn=lambda m: print(m))
    evaluate._load_predictor(spec)
    out = capsys.readouterr()
    assert "UNTRAINED" in out.out and "UNTRAINED" in out.err

    model = _small_model(seed=3)
    path = pretrained.save_pretrained(model, tmp_path / "shipped.safetensors")
    monkeypatch.setattr(pretrained, "SHIPPED_WEIGHTS", path)
    assert predict.default_checkpoint_path() == path
    from_predict = predict.build_model(None, warn=lambda m: print(m))
    from_evaluate = evaluate._load_predictor(spec)
    out = capsys.readouterr()
    assert "UNTRAINED" not in out.out + out.err
    ref = load_pretrained()
    assert from_predict.config.max_disp == 64
    for (name, a), b in zip(from_predict.state_dict().items(), ref.state_dict().values()):
        assert torch.equal(a, b), name
    # evaluate runs what predict runs on the same weights (the inference rewrite's parity with the
    # trained layout is tests/test_inference_opt.py's subject)
    img = np.random.default_rng(0).integers(0, 256, (64, 96, 3), dtype=np.uint8)
    pair = (img, np.roll(img, -3, axis=1))
    np.testing.assert_array_equal(from_evaluate.fn(*pair), predict.ghoststereo_method(ref).fn(*pair))


def test_export_writes_weights_and_provenance(tmp_path):
    release_weights = load_tool("release_weights")
    from ghoststereo.train import CHECKPOINT_FORMAT, TrainConfig

    model = _small_model(seed=5)
    run = tmp_path / "run"
    run.mkdir()
    cfg = TrainConfig(
        max_disp=64,
        batch_size=3,
        synthetic_length=20,
        val_length=4,
        synthetic_size=[64, 128],
        crop=[64, 96],
        seed=11,
        checkpoint_dir=str(run),
    )
    history = [
        {"step": 0, "epoch": 0, "epe": 9.0, "d1": 80.0, "images": 4},
        {"step": 5, "epoch": 1, "epe": 4.0, "d1": 40.0, "images": 4},
    ]
    torch.save(
        {
            "format": CHECKPOINT_FORMAT,
            "model": model.state_dict(),
            "config": model.config.to_dict(),
            "step": 5,
            "epoch": 1,
            "train_config": cfg.to_dict(),
            "best_val_epe": 4.0,
            "best_step": 5,
            "history": history,
            "world_size": 2,
        },
        run / "best.pt",
    )
    (run / "log.jsonl").write_text("".join(json.dumps(h) + "\n" for h in history))
    phase = tmp_path / "phase.json"
    phase.write_text(json.dumps({"seed": 12, "val_options": {"range_scale": [0.5, 1.0]}}))
    (run / "launches.jsonl").write_text(
        json.dumps(
            {
                "command": "python -m ghoststereo train --seed 11",
                "started_utc": "2000-01-01T00:00:00+00:00",
                "log": str(run / "missing.log"),
            }
        )
        + "\n"
        + json.dumps(
            {"command": f"python -m ghoststereo train --config {phase}", "started_utc": "2000-01-01T01:00:00+00:00"}
        )
        + "\n"
    )
    out = tmp_path / "weights"
    rc = release_weights.main(["export", str(run), "--out-dir", str(out), "--no-evaluate"])
    assert rc == 0
    prov = json.loads((out / "ghoststereo_synthetic.json").read_text())
    loaded = load_pretrained(out / "ghoststereo_synthetic.safetensors")
    assert loaded.config.max_disp == 64
    assert prov["training"]["steps"] == 5 and prov["training"]["images_seen"] == 5 * 3 * 2
    assert prov["training"]["commands"][0]["command"] == "python -m ghoststereo train --seed 11"
    assert prov["training"]["wall_time_s"] > 0
    assert prov["data"]["train"]["seed"] == 11 and prov["data"]["validation"]["seed"] != 11
    assert prov["validation_curve"] == history
    from ghoststereo.train import val_set_id

    assert prov["data"]["validation"]["val_set"] == val_set_id(cfg.to_dict())
    assert prov["data"]["validation"]["options"] == {} and prov["data"]["train"]["options"] == {}
    first, second = prov["data"]["validation_set_by_launch"]
    assert first["val_set"] == val_set_id({"seed": 11}) and first["settings"]["seed"] == 11  # from the flags
    assert second["val_set"] == val_set_id({"seed": 12, "val_options": {"range_scale": [0.5, 1.0]}})
    assert second["val_set"] != first["val_set"] and second["settings"]["val_options"]["range_scale"] == [0.5, 1.0]
    assert prov["source"]["best_step"] == 5 and "motorcycle" not in prov
    assert prov["weights"]["parameters"] == sum(p.numel() for p in model.parameters())
    assert prov["hardware"]["torch"] == torch.__version__ and prov["software"]["ghoststereo"]
    assert release_weights.main(["export", str(tmp_path / "nothing")]) == 2


def test_export_of_a_run_started_from_shipped_weights_chains_their_provenance(tmp_path):
    release_weights = load_tool("release_weights")
    from ghoststereo.train import CHECKPOINT_FORMAT, TrainConfig

    weights = tmp_path / "weights"
    weights.mkdir()
    start = pretrained.save_pretrained(_small_model(seed=2), weights / "ghoststereo_synthetic.safetensors")
    start_sha = release_weights._sha256(start)
    (weights / "ghoststereo_synthetic.json").write_text(
        json.dumps({"weights": {"sha256": start_sha}, "training": {"steps": 100}, "source": {"checkpoint": "last.pt"}})
    )
    model = _small_model(seed=5)
    run = tmp_path / "run"
    run.mkdir()
    cfg = TrainConfig(
        max_disp=64,
        batch_size=1,
        synthetic_length=4,
        val_length=2,
        synthetic_size=[64, 128],
        crop=[64, 96],
        seed=3,
        checkpoint_dir=str(run),
        init_weights=str(start),
    )
    torch.save(
        {
            "format": CHECKPOINT_FORMAT,
            "model": model.state_dict(),
            "config": model.config.to_dict(),
            "step": 7,
            "epoch": 0,
            "train_config": cfg.to_dict(),
            "best_val_epe": 4.0,
            "best_step": 7,
            "history": [],
        },
        run / "last.pt",
    )
    # the export replaces the very file the run started from: the chain is read before that
    rc = release_weights.main(
        ["export", str(run), "--checkpoint", "last.pt", "--out-dir", str(weights), "--no-evaluate"]
    )
    assert rc == 0
    prov = json.loads((weights / "ghoststereo_synthetic.json").read_text())
    init = prov["training"]["initialised_from"]
    assert init["sha256_at_export"] == start_sha != prov["weights"]["sha256"]
    assert init["provenance"]["training"] == {"steps": 100} and init["steps_total"] == 100
    assert prov["training"]["steps"] == 7 and prov["training"]["steps_including_initialisation"] == 107

    # a later phase resumed with a config that names no init_weights: the launch that started the run does
    start = pretrained.save_pretrained(_small_model(seed=2), weights / "ghoststereo_synthetic.safetensors")
    start_sha = release_weights._sha256(start)
    (weights / "ghoststereo_synthetic.json").write_text(
        json.dumps({"weights": {"sha256": start_sha}, "training": {"steps": 100}, "source": {"checkpoint": "last.pt"}})
    )
    (tmp_path / "phase1.json").write_text(json.dumps({"init_weights": str(start)}))
    (tmp_path / "phase2.json").write_text(json.dumps({}))
    (run / "launches.jsonl").write_text(
        "".join(
            json.dumps(r) + "\n"
            for r in (
                {
                    "command": f"python -m ghoststereo train --config {tmp_path / 'phase1.json'}",
                    "resume": None,
                    "started_utc": "2026-01-01T00:00:00+00:00",
                },
                {
                    "command": f"python -m ghoststereo train --config {tmp_path / 'phase2.json'} --resume x",
                    "resume": "x",
                    "started_utc": "2026-01-01T01:00:00+00:00",
                },
            )
        )
    )
    resumed = {**cfg.to_dict(), "init_weights": None}
    torch.save(
        {
            "format": CHECKPOINT_FORMAT,
            "model": model.state_dict(),
            "config": model.config.to_dict(),
            "step": 9,
            "epoch": 0,
            "train_config": resumed,
            "best_val_epe": 4.0,
            "best_step": 9,
            "history": [],
            "init_weights_sha256": start_sha,
        },
        run / "last.pt",
    )
    assert (
        release_weights.main(
            ["export", str(run), "--checkpoint", "last.pt", "--out-dir", str(weights), "--no-evaluate"]
        )
        == 0
    )
    prov = json.loads((weights / "ghoststereo_synthetic.json").read_text())
    assert prov["training"]["initialised_from"]["file"] == str(start)
    assert prov["training"]["steps_including_initialisation"] == 109
    launches = [
        {"command": "train --init-weights a.safetensors", "resume": None},
        {"command": "train --resume last.pt", "resume": "last.pt"},
    ]
    assert release_weights._started_from(launches) == "a.safetensors"
    assert release_weights._started_from([{"command": "train", "resume": None}]) is None

    # a provenance file that describes another file breaks the chain instead of lending its steps
    (weights / "ghoststereo_synthetic.json").write_text(
        json.dumps({"weights": {"sha256": "0" * 64}, "training": {"steps": 100}})
    )
    chain = release_weights._initialisation(str(weights / "ghoststereo_synthetic.safetensors"), tmp_path)
    assert chain["provenance"] is None and chain["steps_total"] == 0 and "describes another file" in chain["note"]
    assert release_weights._initialisation(None, tmp_path) is None
    gone = release_weights._initialisation("missing.safetensors", tmp_path)
    assert gone["sha256_at_export"] is None and "no longer exists" in gone["note"]
    # a run that recorded another hash than the file's now: the file was replaced after it started
    changed = release_weights._initialisation(
        str(weights / "ghoststereo_synthetic.safetensors"), tmp_path, loaded_sha256="f" * 64
    )
    assert changed["provenance"] is None and "changed after the run loaded it" in changed["note"]


def _motorcycle_bad2(model) -> float:
    from ghoststereo import metrics
    from ghoststereo.data.datasets import motorcycle_pair

    left, right, gt, valid, _ = motorcycle_pair()
    with torch.inference_mode():
        pred = model.infer(left, right)
    return metrics.bad(pred, gt, valid & np.isfinite(gt), 2.0)


@pytest.mark.slow
@pytest.mark.shipped_weights
@pytest.mark.skipif(
    pretrained.shipped_checkpoint_path() is None,
    reason="ghoststereo/weights/ghoststereo_synthetic.safetensors is not shipped in this checkout "
    "(export it with `python tools/release_weights.py export RUN_DIR`)",
)
def test_shipped_weights_far_better_than_untrained():
    untrained_network = load_tool("release_weights").untrained_network

    model = load_pretrained()
    assert not model.training and model.config.max_disp == 192
    assert all(t.dtype == torch.float32 for t in model.state_dict().values() if t.is_floating_point())
    trained = _motorcycle_bad2(model)
    untrained = _motorcycle_bad2(untrained_network(192, seed=0))
    # a guard that file, loader and preprocessing agree; not a quality claim
    assert trained <= untrained - 30.0, (trained, untrained)


def _tiny_run(tmp_path, models, size=(72, 136)):
    from ghoststereo.train import CHECKPOINT_FORMAT, TrainConfig

    run = tmp_path / "run"
    run.mkdir()
    cfg = TrainConfig(
        max_disp=64,
        batch_size=2,
        synthetic_length=20,
        val_length=3,
        synthetic_size=list(size),
        crop=[64, 96],
        seed=11,
        checkpoint_dir=str(run),
    )
    (run / "train_config.json").write_text(json.dumps(cfg.to_dict()))
    for i, (name, model) in enumerate(models.items()):
        torch.save(
            {
                "format": CHECKPOINT_FORMAT,
                "model": model.state_dict(),
                "config": model.config.to_dict(),
                "step": 10 * (i + 1),
                "epoch": 0,
                "train_config": cfg.to_dict(),
                "best_val_epe": 4.0,
                "best_step": 10,
                "history": [],
                "world_size": 1,
            },
            run / name,
        )
    return run, cfg


def _independent_epe(model, scenes, noc=False):
    """Per-scene EPE by hand: pad to 32, run, crop, the sceneflow rule 0 < gt < 64 (and visible)."""
    from ghoststereo import metrics
    from ghoststereo.data.transforms import eval_transform, pad_to_multiple, unpad

    out = []
    for s in scenes:
        item = eval_transform()(s)
        left, pads = pad_to_multiple(item["left"][None], 32)
        right, _ = pad_to_multiple(item["right"][None], 32)
        with torch.inference_mode():
            pred = unpad(model(left, right), pads)[0].numpy()
        gt = s["disp"]
        out.append(metrics.epe(pred, gt, (gt > 0) & (gt < 64) & (s["noc"] if noc else True)))
    return np.array(out)


def test_compare_scores_fresh_validation_scenes_with_paired_errors(tmp_path, capsys, monkeypatch, no_shipped):
    release_weights = load_tool("release_weights")
    from ghoststereo.data.datasets import build_dataset

    a, b = _small_model(seed=1), _small_model(seed=2)
    run, cfg = _tiny_run(tmp_path, {"a.pt": a, "b.pt": b})
    assert (
        release_weights.main(
            ["compare", str(run), "--checkpoints", "a.pt", "b.pt", "--val-length", "4", "--threads", "1"]
        )
        == 0
    )
    assert "lowest mean EPE" in capsys.readouterr().out
    res = json.loads((run / "compare.json").read_text())
    assert [c["label"] for c in res["candidates"]] == ["a.pt", "b.pt"]
    v = res["validation"]
    # the run chose best.pt on its 3 validation scenes: compare scores the next 4 of the same seed
    assert (v["scenes"], v["first_scene"], v["seed"]) == (4, 3, cfg.seed + 1_000_003)
    scenes = [
        build_dataset("synthetic", length=7, size=(72, 136), max_disp=64, seed=cfg.seed + 1_000_003)[i]
        for i in range(3, 7)
    ]
    ea, eb = _independent_epe(a, scenes), _independent_epe(b, scenes)
    first, second = res["candidates"]
    assert first["epe_per_scene"] == pytest.approx(ea, rel=1e-5)
    assert second["epe_per_scene"] == pytest.approx(eb, rel=1e-5)
    assert second["epe_noc"] == pytest.approx(_independent_epe(b, scenes, noc=True).mean(), rel=1e-5)
    assert second["epe_noc"] != pytest.approx(second["epe"], rel=1e-3)  # the scenes do have occlusions
    d = eb - ea
    assert second["epe_minus_first"] == pytest.approx(d.mean(), rel=1e-5, abs=1e-7)
    assert second["epe_minus_first_stderr"] == pytest.approx(d.std(ddof=1) / 2.0, rel=1e-5)
    assert first["epe_minus_first"] == 0.0 and first["epe_minus_first_stderr"] == 0.0
    winner = "a.pt" if ea.mean() < eb.mean() else "b.pt"
    assert res["best"] == winner and (first["step"], second["step"]) == (10, 20)
    assert {c["label"]: c["epe_minus_best"] for c in res["candidates"]}[winner] == 0.0

    # export records the selection, with the rank the comparison gives it
    out = tmp_path / "weights"
    assert (
        release_weights.main(
            [
                "export",
                str(run),
                "--checkpoint",
                "b.pt",
                "--out-dir",
                str(out),
                "--no-evaluate",
                "--comparison",
                str(run / "compare.json"),
            ]
        )
        == 0
    )
    prov = json.loads((out / "ghoststereo_synthetic.json").read_text())
    sel = prov["source"]["selected_by"]
    assert "4 fresh synthetic validation scenes" in sel
    assert ("not the lowest" in sel) == (winner != "b.pt")
    assert prov["source"]["comparison"]["candidates"][1]["sha256"] == prov["source"]["checkpoint_sha256"]

    # the exported file as the shipped candidate: label, step from its provenance, float16 weights score alike
    monkeypatch.setattr(pretrained, "SHIPPED_WEIGHTS", out / "ghoststereo_synthetic.safetensors")
    monkeypatch.setattr(pretrained, "SHIPPED_PROVENANCE", out / "ghoststereo_synthetic.json")
    res2 = release_weights.compare(run, ["a.pt"], shipped=True, val_length=2, out=tmp_path / "two.json")
    assert [c["label"] for c in res2["candidates"]] == ["a.pt", "shipped"]
    assert res2["candidates"][1]["step"] == 20
    assert res2["candidates"][1]["epe_per_scene"] == pytest.approx(eb[:2], rel=0.05)
    # a comparison that did not score the exported file is refused
    assert (
        release_weights.main(
            [
                "export",
                str(run),
                "--checkpoint",
                "b.pt",
                "--out-dir",
                str(tmp_path / "w2"),
                "--no-evaluate",
                "--comparison",
                str(tmp_path / "two.json"),
            ]
        )
        == 2
    )
    assert "does not score" in capsys.readouterr().err

    # a candidate validated on other scenes, duplicate names, bad arguments: errors that name the argument
    # (another seed is fine: its scenes come from other random streams)
    for name, theirs in (
        ("other.pt", dict(cfg.to_dict(), val_options={"range_scale": [0.5, 1.0]})),
        ("seed12.pt", dict(cfg.to_dict(), seed=12)),
        ("trained_on_val.pt", dict(cfg.to_dict(), seed=cfg.seed + 1_000_003)),
        ("val_options_seed.pt", dict(cfg.to_dict(), seed=12, val_options={"seed": cfg.seed + 1_000_003})),
        ("longer_val.pt", dict(cfg.to_dict(), val_length=cfg.val_length + 1)),
    ):
        torch.save(
            {"format": "x", "model": a.state_dict(), "config": a.config.to_dict(), "step": 1, "train_config": theirs},
            run / name,
        )
    assert (
        release_weights.main(
            [
                "compare",
                str(run),
                "--checkpoints",
                "seed12.pt",
                "--val-length",
                "2",
                "--out",
                str(tmp_path / "seed12.json"),
            ]
        )
        == 0
    )
    capsys.readouterr()
    for bad, word in (
        (["--checkpoints", "other.pt"], "val_options="),
        (["--checkpoints", "trained_on_val.pt"], "has seen the scenes"),
        (["--checkpoints", "val_options_seed.pt"], "seed=12"),
        (["--checkpoints", "longer_val.pt"], "more than this run's"),
        (["--checkpoints", "a.pt", "a.pt"], "once"),
        (["--val-length", "1"], "val_length"),
        (["--checkpoints", "missing.pt"], "checkpoints"),
        (["--checkpoints"], "checkpoints"),
        (["--out", str(tmp_path / "no" / "x.json")], "out"),
        (["--checkpoints", "a.pt", "--shipped"], None),
    ):
        monkeypatch.setattr(pretrained, "SHIPPED_PROVENANCE", tmp_path / "absent.json")
        assert release_weights.main(["compare", str(run), *bad]) == 2, bad
        assert (word or "shipped:") in capsys.readouterr().err


def test_package_exports_are_listed():
    import ghoststereo

    assert {"load_pretrained", "reuse_freed_memory", "__version__"} <= set(ghoststereo.__all__)
    assert {"load_pretrained", "reuse_freed_memory"} <= set(dir(ghoststereo))
    assert callable(ghoststereo.load_pretrained) and callable(ghoststereo.reuse_freed_memory)

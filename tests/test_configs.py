"""Training configs: packaged names, paths, ``extends`` inheritance, and the experiment phases' lineage."""

import json
import pathlib
import subprocess
import sys

import pytest

from ghoststereo.train import TrainConfig, config_from_args, config_path, packaged_configs

REPO = pathlib.Path(__file__).resolve().parents[1]
EXPERIMENTS = REPO / "experiments" / "pretrain"
PROVENANCE = REPO / "ghoststereo" / "weights" / "ghoststereo_synthetic.json"


def test_packaged_configs_are_named_and_valid():
    assert {"synthetic", "pretrain_synthetic"} <= set(packaged_configs())
    for name in packaged_configs():
        path = pathlib.Path(config_path(name))
        assert path.parent.name == "configs" and path.parent.parent.name == "ghoststereo"
        assert config_path(name + ".json") == str(path)
        TrainConfig.from_file(name)  # validates every field
    cfg = config_from_args(["--config", "synthetic", "--batch-size", "3"])
    assert cfg.batch_size == 3 and cfg.synthetic_length == 2000 and cfg.checkpoint_dir == "runs/synthetic"


def test_a_path_wins_over_a_packaged_name(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    (tmp_path / "synthetic").write_text(json.dumps({"batch_size": 7}))
    assert config_from_args(["--config", "synthetic"]).batch_size == 7
    (tmp_path / "mine.json").write_text(json.dumps({"batch_size": 5}))
    assert config_from_args(["--config", "mine.json"]).batch_size == 5


def test_an_unknown_config_names_the_packaged_ones(tmp_path):
    with pytest.raises(ValueError, match=r"config: file not found: .*nothing.*packaged: .*pretrain_synthetic"):
        config_from_args(["--config", str(tmp_path / "nothing.json")])
    with pytest.raises(ValueError, match="config: file not found: no_such_config"):
        config_from_args(["--config", "no_such_config"])


def test_extends_inherits_and_overrides(tmp_path):
    (tmp_path / "sub").mkdir()
    (tmp_path / "base.json").write_text(json.dumps({"extends": "synthetic", "batch_size": 2, "lr": 0.5}))
    (tmp_path / "sub" / "child.json").write_text(
        json.dumps({"extends": "../base.json", "lr": 0.25, "model": {"variant": "lite"}})
    )
    cfg = config_from_args(["--config", str(tmp_path / "sub" / "child.json"), "--seed", "4"])
    packaged = TrainConfig.from_file("synthetic")
    assert (cfg.batch_size, cfg.lr, cfg.seed) == (2, 0.25, 4)  # base, child, flag
    assert cfg.model == {"variant": "lite"}  # a key replaces the inherited value, dicts included
    assert cfg.synthetic_length == packaged.synthetic_length and cfg.milestones == packaged.milestones
    assert "extends" not in cfg.to_dict()


def test_extends_refuses_cycles_and_bad_references(tmp_path):
    (tmp_path / "a.json").write_text(json.dumps({"extends": "b.json"}))
    (tmp_path / "b.json").write_text(json.dumps({"extends": "a.json"}))
    with pytest.raises(ValueError, match="extends 'a.json' forms a cycle"):
        TrainConfig.from_file(str(tmp_path / "a.json"))
    (tmp_path / "c.json").write_text(json.dumps({"extends": 3}))
    with pytest.raises(ValueError, match="extends: expected a path or packaged config name, got 3"):
        TrainConfig.from_file(str(tmp_path / "c.json"))
    (tmp_path / "d.json").write_text(json.dumps({"extends": "missing.json"}))
    with pytest.raises(ValueError, match="config: file not found: .*missing.json"):
        TrainConfig.from_file(str(tmp_path / "d.json"))


def _recorded_config_files():
    prov = json.loads(PROVENANCE.read_text())
    files = dict(prov["training"]["config_files_at_export"])
    files.update(prov["training"]["initialised_from"]["provenance"]["training"]["config_files_at_export"])
    return files


@pytest.mark.skipif(not PROVENANCE.is_file(), reason="the shipped provenance is not in this checkout")
def test_experiment_phases_resolve_to_the_recorded_configs():
    """The override files reproduce the full snapshots the shipped weights were trained with."""
    recorded = _recorded_config_files()
    assert len(recorded) == 7
    for old_name, snapshot in recorded.items():
        phase = old_name.removeprefix("configs/pretrain_synthetic").removesuffix(".json").removeprefix("_")
        new = config_path("pretrain_synthetic") if phase == "" else str(EXPERIMENTS / f"{phase}.json")
        assert TrainConfig.from_file(new).to_dict() == TrainConfig.from_dict(snapshot).to_dict(), old_name
    for n in range(2, 12):  # every phase file resolves (5-8 trained nothing that shipped)
        cfg = TrainConfig.from_file(str(EXPERIMENTS / f"phase{n}.json"))
        assert cfg.crop == [256, 512] and cfg.threads == 2


def test_the_cli_accepts_a_packaged_name():
    r = subprocess.run(
        [sys.executable, "-m", "ghoststereo", "train", "--config", "pretrain_synthetic", "--print-config"],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert r.returncode == 0, r.stderr
    assert json.loads(r.stdout)["max_steps"] == 12000


def test_the_release_tool_finds_a_launch_config_by_name_or_path(tmp_path):
    from helpers import load_tool

    release = load_tool("release_weights")
    by_name = {"command": "python -m ghoststereo train --config pretrain_synthetic", "cwd": str(tmp_path)}
    assert release._launch_config_path(by_name) == pathlib.Path(config_path("pretrain_synthetic"))
    assert release._launch_config(by_name)["max_steps"] == 12000
    by_path = {
        "command": "python -m ghoststereo train --config experiments/pretrain/phase11.json --seed 3",
        "cwd": str(REPO),
    }
    assert release._launch_config_path(by_path) == REPO / "experiments" / "pretrain" / "phase11.json"
    resolved = release._launch_config(by_path)
    assert (resolved["cost_loss_weight"], resolved["seed"], resolved["crop"]) == (0.3, 3, [256, 512])
    gone = {"command": "python -m ghoststereo train --config old/phase.json", "cwd": str(tmp_path)}
    assert release._launch_config_path(gone) == tmp_path / "old" / "phase.json"
    assert release._launch_config(gone) is None

"""save_model / load_model round trips and the parameter / MAC counting."""

from __future__ import annotations

import json

import pytest
import torch

from ghoststereo.models import GhostStereo, GhostStereoConfig, load_model, save_model
from ghoststereo.models.counting import PARTS, count_table, mac_counts, parameter_counts
from ghoststereo.models.serialization import CONFIG_METADATA_KEY


def _model(**kw):
    torch.manual_seed(0)
    m = GhostStereo(GhostStereoConfig(**kw))
    g = torch.Generator().manual_seed(1)
    for mod in m.modules():
        if isinstance(mod, (torch.nn.BatchNorm2d, torch.nn.BatchNorm3d)):
            mod.running_mean.copy_(torch.randn(mod.running_mean.shape, generator=g) * 0.1)
            mod.running_var.copy_(torch.rand(mod.running_var.shape, generator=g) + 0.5)
            mod.num_batches_tracked.fill_(7)
    return m.train()


def _pair():
    g = torch.Generator().manual_seed(2)
    return torch.randn(1, 3, 64, 96, generator=g), torch.randn(1, 3, 64, 96, generator=g)


def test_safetensors_round_trip_gives_identical_outputs(tmp_path):
    m = _model(variant="cva", max_disp=96, cve_order="product_first")
    path = tmp_path / "model.safetensors"
    save_model(m, path)
    from safetensors import safe_open

    with safe_open(str(path), framework="pt") as f:
        assert json.loads(f.metadata()[CONFIG_METADATA_KEY]) == m.config.to_dict()
    loaded = load_model(path)
    assert not loaded.training
    assert loaded.config == m.config
    for k, v in m.state_dict().items():
        assert torch.equal(loaded.state_dict()[k], v), k
    left, right = _pair()
    with torch.no_grad():
        assert torch.equal(loaded(left, right), m.eval()(left, right))


def test_training_checkpoint_loads_with_weights_only(tmp_path):
    m = _model()
    path = tmp_path / "ckpt.pt"
    torch.save({"model": m.state_dict(), "config": m.config.to_dict(), "epoch": 3, "optimizer": {"lr": 1e-3}}, path)
    loaded = load_model(path, map_location="cpu")
    left, right = _pair()
    with torch.no_grad():
        assert torch.equal(loaded(left, right), m.eval()(left, right))


def test_load_model_rejects_foreign_files(tmp_path):
    m = _model()
    path = tmp_path / "plain.pt"
    torch.save(m.state_dict(), path)
    with pytest.raises(ValueError, match="'model' and 'config'"):
        load_model(path)
    state = {k: v for k, v in m.state_dict().items() if not k.startswith("head.")}
    torch.save({"model": state, "config": m.config.to_dict()}, path)
    with pytest.raises(ValueError, match="missing keys"):
        load_model(path)
    torch.save({"model": m.state_dict(), "config": {**m.config.to_dict(), "width": 2}}, path)
    with pytest.raises(ValueError, match="unknown GhostStereoConfig keys"):
        load_model(path)
    from safetensors.torch import save_file

    st = tmp_path / "nometa.safetensors"
    save_file({"x": torch.zeros(2)}, str(st))
    with pytest.raises(ValueError, match="metadata"):
        load_model(st)
    with pytest.raises(ValueError, match="existing model file"):
        load_model(tmp_path / "missing.safetensors")


def test_parameter_counts_per_part_sum_to_total():
    m = GhostStereo(GhostStereoConfig())
    counts = parameter_counts(m)
    assert set(counts) == set(PARTS) | {"total"}
    assert counts["total"] == sum(counts[p] for p in PARTS) == sum(p.numel() for p in m.parameters())
    assert counts["encoder"] == pytest.approx(2.52e6, rel=0.01)
    assert counts["cva"] == pytest.approx(0.40e6, rel=0.02)


def test_mac_counts_match_architecture_and_scale_with_area():
    macs = mac_counts(GhostStereoConfig(), 544, 960)
    assert macs["total"] == pytest.approx(38.9e9, rel=0.03)
    assert macs["cva"] == pytest.approx(7.4e9, rel=0.05)
    assert sum(macs[p] for p in PARTS) == macs["total"]
    big, small = mac_counts(GhostStereoConfig(), 512, 960), mac_counts(GhostStereoConfig(), 256, 480)
    assert small["total"] == pytest.approx(big["total"] / 4, rel=0.02)
    # Ghost-CVA is cheaper than the plain hourglass it replaces
    assert mac_counts(GhostStereoConfig(variant="cve"))["cva"] > macs["cva"]
    assert "| total | 4.144 M |" in count_table(GhostStereoConfig())


@pytest.mark.parametrize(
    "name, payload", [("bad.safetensors", b"\xff" * 40), ("bad.pt", b"not a pickle"), ("foreign.pt", None)]
)
def test_unreadable_or_foreign_file_is_one_value_error(tmp_path, name, payload):
    path = tmp_path / name
    if payload is None:  # a pickle that needs code execution: refused, and we never advise weights_only=False
        import argparse

        torch.save({"model": argparse.Namespace(x=1), "config": {}}, path)
    else:
        path.write_bytes(payload)
    with pytest.raises(ValueError) as info:
        load_model(path)
    msg = str(info.value)
    assert msg.startswith(f"checkpoint: cannot load '{path}' as a ghoststereo model (")
    assert "\n" not in msg and "weights_only=False" not in msg


def test_config_limits_accept_every_shipped_setting_and_their_bounds():
    from ghoststereo.models import VARIANTS
    from ghoststereo.models.loading import CONFIG_LIMITS, CheckpointError, validate_config

    for variant in VARIANTS:
        assert validate_config(GhostStereoConfig(variant=variant).to_dict()).variant == variant
    top = validate_config(
        {
            "max_disp": 1024,
            "cva_channels": [256, 256, 256],
            "ghost3d_dw_size": 9,
            "cva_down_expansion": 8.0,
            "groups": 48,
            "k": 64,
        }
    )
    assert top.max_disp == CONFIG_LIMITS["max_disp"][1]
    for key, value in (
        ("max_disp", 1056),
        ("cva_channels", [16, 32, 257]),
        ("cva_up_expansion", 8.5),
        ("groups", 0),
        ("k", True),
        ("max_disp", 192.5),
        ("cva_channels", ["16", 32, 48]),
    ):
        with pytest.raises(CheckpointError, match=f"in.safetensors.*config {key}="):
            validate_config({**GhostStereoConfig().to_dict(), key: value}, "in.safetensors")

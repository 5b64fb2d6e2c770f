"""Training: config plumbing, a short run that learns, exact resume, safe checkpoints."""

import json
import math
import warnings

import numpy as np
import pytest
import torch

from ghoststereo import cpu
from ghoststereo.models import load_model
from ghoststereo.train import CHECKPOINT_FORMAT, TrainConfig, config_from_args, load_checkpoint, main, train, val_set_id

# Tiny but real: synthetic scenes, 64 x 128 crops, max_disp 64 (the smallest the hourglass allows).
TINY = dict(
    dataset="synthetic",
    synthetic_length=8,
    synthetic_size=[96, 160],
    crop=[64, 128],
    batch_size=2,
    max_disp=64,
    val_length=4,
    seed=0,
    progress=False,
    threads=2,
)


def test_cli_warns_when_nothing_will_be_saved(monkeypatch, capsys, tmp_path):
    import ghoststereo.train as train_module

    summary = {
        "rank": 0,
        "best_val_epe": None,
        "losses": [1.0],
        "steps": 1,
        "seconds": 0.1,
        "world_size": 1,
        "checkpoints": {},
    }
    seen = []
    monkeypatch.setattr(train_module, "train", lambda cfg: seen.append(cfg.checkpoint_dir) or summary)
    assert main(["--max-steps", "1"]) == 0
    assert "no --checkpoint-dir" in capsys.readouterr().err
    assert main(["--max-steps", "1", "--checkpoint-dir", str(tmp_path)]) == 0
    assert "no --checkpoint-dir" not in capsys.readouterr().err
    assert seen == [None, str(tmp_path)]


def test_config_file_then_flags(tmp_path, capsys):
    path = tmp_path / "cfg.json"
    path.write_text(json.dumps({"batch_size": 3, "crop": [64, 128], "model": {"k": 3}, "lr": 0.01}))
    cfg = config_from_args(
        [
            "--config",
            str(path),
            "--batch-size",
            "5",
            "--model",
            "groups=4",
            "--no-progress",
            "--milestones",
            "2",
            "4",
            "--milestone-unit",
            "step",
        ]
    )
    assert cfg.batch_size == 5 and cfg.lr == 0.01 and cfg.crop == [64, 128]
    assert cfg.model == {"k": 3, "groups": 4}
    assert cfg.progress is False and cfg.milestones == [2, 4] and cfg.milestone_unit == "step"
    defaults = TrainConfig()
    assert (defaults.lr, defaults.betas, defaults.gamma, defaults.loss_weights) == (1e-3, [0.9, 0.999], 0.5, [1.0, 0.3])
    assert defaults.milestones == [10, 14, 16, 18] and defaults.crop == [256, 512]

    assert main(["--config", str(path), "--print-config"]) == 0
    printed = json.loads(capsys.readouterr().out)
    assert printed["batch_size"] == 3 and printed["model"] == {"k": 3}

    path.write_text(json.dumps({"batch_sise": 3}))
    with pytest.raises(ValueError, match="batch_sise"):
        config_from_args(["--config", str(path)])
    with pytest.raises(ValueError, match="crop"):
        TrainConfig.from_dict({"crop": [60, 128]})
    with pytest.raises(ValueError, match="milestone_unit"):
        TrainConfig.from_dict({"milestone_unit": "hour"})
    with pytest.raises(ValueError, match="batch_size"):
        train(TrainConfig.from_dict({**TINY, "batch_size": 16, "max_steps": 1}))
    with pytest.raises(ValueError, match="model"):
        train(TrainConfig.from_dict({**TINY, "model": {"no_such_field": 1}, "max_steps": 1}))
    with pytest.raises(ValueError, match="model: max_disp=128 differs"):
        train(TrainConfig.from_dict({**TINY, "model": {"max_disp": 128}, "max_steps": 1}))


@pytest.mark.parametrize(
    "field, value",
    [
        ("gamma", 0.0),
        ("gamma", -0.5),
        ("weight_decay", -1e-4),
        ("threads", 0),
        ("threads", 1.5),
        ("device", "gpu"),
        ("device", "cuda:x"),
        ("device", 0),
        ("cost_loss_weight", -0.1),
        ("cost_loss_weight", True),
        ("cost_loss_weight", "0.3"),
    ],
)
def test_config_rejects_bad_values_by_field(field, value):
    with pytest.raises(ValueError, match=f"^{field}: expected"):
        TrainConfig.from_dict({field: value})
    for ok in ({"gamma": 0.1}, {"weight_decay": 0.0}, {"threads": 1}, {"threads": None}, {"device": "cuda:1"}):
        TrainConfig.from_dict(ok)  # parses without CUDA; availability is checked when training starts


def test_validation_set_without_ground_truth_fails_before_training(tmp_path):
    from PIL import Image

    for view in ("left", "right"):
        (tmp_path / view).mkdir()
        Image.fromarray(np.zeros((64, 128, 3), np.uint8)).save(tmp_path / view / "0001.png")
    cfg = TrainConfig.from_dict(
        {
            **TINY,
            "max_steps": 1,
            "val_dataset": "folder",
            "val_root": str(tmp_path),
            "checkpoint_dir": str(tmp_path / "run"),
        }
    )
    with pytest.raises(ValueError, match="val_dataset: 'folder' has no ground-truth disparity"):
        train(cfg)
    assert not (tmp_path / "run" / "last.pt").exists()  # nothing trained


@pytest.mark.slow
def test_short_run_lowers_loss_and_validation_epe(tmp_path):
    # Simple scenes (a slanted background and up to two shapes, no photometric differences) so that
    # 30 steps on 2 cores show learning; validation scenes come from another seed. Measured with 2 threads:
    # validation EPE 14.90 px untrained -> 7.68 px; mean loss of the first 10 steps 11.0 -> last 10 9.07.
    easy = {"num_layers": [0, 2], "thin": False, "curved": False, "photometric": False}
    cfg = TrainConfig.from_dict(
        {
            **TINY,
            "synthetic_length": 80,
            "val_length": 8,
            "max_steps": 30,
            "val_every": 30,
            "milestones": [20],
            "milestone_unit": "step",
            "jitter": False,
            "occlusion": False,
            "dataset_options": easy,
            "val_options": easy,
            "checkpoint_dir": str(tmp_path / "run"),
        }
    )
    summary = train(cfg)
    losses = summary["losses"]
    assert len(losses) == 30 and all(math.isfinite(v) for v in losses)
    first, last = sum(losses[:10]) / 10, sum(losses[-10:]) / 10
    assert last < first, (first, last)

    untrained, trained = summary["val"][0], summary["val"][-1]
    assert untrained["step"] == 0 and trained["step"] == 30 and trained["images"] == 8
    assert trained["epe"] < 0.75 * untrained["epe"], summary["val"]
    assert summary["best_val_epe"] == pytest.approx(trained["epe"])

    # best.pt, last.pt and best.safetensors are all loadable by models.load_model (safe loaders only).
    for key in ("best", "last", "best_safetensors"):
        model = load_model(summary["checkpoints"][key])
        assert model.config.max_disp == 64
    ckpt = load_checkpoint(summary["checkpoints"]["last"])
    assert ckpt["format"] == CHECKPOINT_FORMAT and ckpt["step"] == 30
    assert ckpt["train_config"]["max_steps"] == 30 and ckpt["config"]["max_disp"] == 64
    assert ckpt["scheduler"]["last_epoch"] == 30
    assert ckpt["optimizer"]["param_groups"][0]["lr"] == pytest.approx(5e-4)
    log = (tmp_path / "run" / "log.jsonl").read_text().splitlines()
    assert [json.loads(line)["step"] for line in log] == [0, 30]


@pytest.mark.slow
def test_resume_reproduces_the_uninterrupted_run(tmp_path):
    # 3 scenes / batch 1 = 3 steps an epoch: stop mid-epoch (step 2), then cross the epoch boundary
    # and an lr milestone (step 3) after resuming. Jitter and occlusion stay on: their seeding is tested too.
    base = {
        **TINY,
        "synthetic_length": 3,
        "batch_size": 1,
        "crop": [64, 96],
        "val_every": 2,
        "val_length": 1,
        "val_at_start": False,
        "milestones": [3],
        "milestone_unit": "step",
    }
    full = train(TrainConfig.from_dict({**base, "max_steps": 4, "checkpoint_dir": str(tmp_path / "full")}))
    first = train(TrainConfig.from_dict({**base, "max_steps": 2, "checkpoint_dir": str(tmp_path / "part")}))
    assert first["losses"] == full["losses"][:2]
    # A different global RNG state before resuming must not matter: it is restored from the checkpoint.
    torch.manual_seed(1234)
    resumed = train(
        TrainConfig.from_dict(
            {
                **base,
                "max_steps": 4,
                "checkpoint_dir": str(tmp_path / "part"),
                "resume": str(tmp_path / "part" / "last.pt"),
            }
        )
    )
    assert len(resumed["losses"]) == 2 and resumed["losses"] == full["losses"][2:]
    assert resumed["params_sha256"] == full["params_sha256"]
    assert [v["step"] for v in resumed["val"]] == [2, 4]
    assert resumed["val"][-1]["epe"] == full["val"][-1]["epe"]
    ckpt = torch.load(tmp_path / "part" / "last.pt", map_location="cpu", weights_only=True)
    assert ckpt["step"] == 4 and ckpt["epoch"] == 1 and ckpt["step_in_epoch"] == 1
    assert ckpt["optimizer"]["param_groups"][0]["lr"] == pytest.approx(5e-4)
    assert set(ckpt["rng"]) >= {"torch", "numpy", "python"}


def test_init_weights_starts_from_the_file_and_checkpoints_record_its_hash(tmp_path):
    import hashlib

    from ghoststereo.models import GhostStereo, GhostStereoConfig, save_model

    base = {
        **TINY,
        "synthetic_length": 2,
        "batch_size": 1,
        "crop": [64, 96],
        "val_length": 1,
        "val_at_start": False,
        "threads": 1,
        "max_steps": 1,
    }
    torch.manual_seed(7)
    start = tmp_path / "start.safetensors"
    save_model(GhostStereo(GhostStereoConfig(max_disp=64)), start)
    sha = hashlib.sha256(open(start, "rb").read()).hexdigest()
    run = tmp_path / "run"
    a = train(TrainConfig.from_dict({**base, "init_weights": str(start), "checkpoint_dir": str(run)}))
    fresh = train(TrainConfig.from_dict({**base, "checkpoint_dir": str(tmp_path / "fresh")}))
    assert a["losses"][0] != fresh["losses"][0]  # the file's weights, not the seed's initialisation
    assert load_checkpoint(str(run / "last.pt"))["init_weights_sha256"] == sha
    assert load_checkpoint(str(tmp_path / "fresh" / "last.pt"))["init_weights_sha256"] is None
    # a resumed run does not reload the file but keeps the record
    train(
        TrainConfig.from_dict(
            {
                **base,
                "init_weights": str(start),
                "checkpoint_dir": str(run),
                "max_steps": 2,
                "resume": str(run / "last.pt"),
            }
        )
    )
    ckpt = load_checkpoint(str(run / "last.pt"))
    assert ckpt["step"] == 2 and ckpt["init_weights_sha256"] == sha


def test_cost_loss_weight_adds_the_cost_distribution_term():
    base = {
        **TINY,
        "synthetic_length": 2,
        "batch_size": 1,
        "crop": [64, 96],
        "val_length": 1,
        "val_at_start": False,
        "threads": 1,
        "max_steps": 1,
    }
    plain = train(TrainConfig.from_dict(base))["losses"][0]
    with_cost = train(TrainConfig.from_dict({**base, "cost_loss_weight": 0.5}))["losses"][0]
    # same seed, same first batch and weights: the difference is 0.5 x a cross-entropy over 16 bins
    # (positive; the upper bound only guards against a term on another scale, e.g. a sum not a mean)
    assert 0.0 < with_cost - plain < 0.5 * 10


def test_resume_with_a_new_schedule(tmp_path):
    base = {
        **TINY,
        "synthetic_length": 2,
        "batch_size": 1,
        "crop": [64, 96],
        "val_length": 1,
        "val_at_start": False,
        "milestones": [10],
        "milestone_unit": "step",
        "threads": 1,
        "checkpoint_dir": str(tmp_path / "run"),
        "checkpoint_every": 1,
    }
    train(TrainConfig.from_dict({**base, "max_steps": 2}))
    last = str(tmp_path / "run" / "last.pt")
    lr_at = lambda: torch.load(last, map_location="cpu", weights_only=True)["optimizer"]["param_groups"][0]["lr"]
    assert lr_at() == pytest.approx(1e-3)
    # Without reschedule the checkpoint's schedule wins over the config's.
    train(TrainConfig.from_dict({**base, "max_steps": 3, "resume": last, "lr": 0.1, "milestones": [1]}))
    assert lr_at() == pytest.approx(1e-3)
    # With it: two milestones already passed at step 3 (1 and 2), the third (4) is crossed after resuming.
    train(
        TrainConfig.from_dict(
            {
                **base,
                "max_steps": 4,
                "resume": last,
                "reschedule": True,
                "lr": 0.1,
                "milestones": [1, 2, 4],
                "gamma": 0.1,
            }
        )
    )
    assert lr_at() == pytest.approx(1e-4)
    ckpt = torch.load(last, map_location="cpu", weights_only=True)
    assert sorted(ckpt["scheduler"]["milestones"]) == [1, 2, 4] and ckpt["scheduler"]["gamma"] == 0.1
    with pytest.raises(ValueError, match="reschedule"):
        TrainConfig.from_dict({**base, "reschedule": True})


def test_resume_onto_a_new_validation_set_starts_best_again(tmp_path):
    base = {
        **TINY,
        "synthetic_length": 2,
        "batch_size": 1,
        "crop": [64, 96],
        "val_length": 1,
        "val_every": 1,
        "val_at_start": False,
        "threads": 1,
        "checkpoint_dir": str(tmp_path / "run"),
    }
    train(TrainConfig.from_dict({**base, "max_steps": 2}))
    last = str(tmp_path / "run" / "last.pt")
    old = torch.load(last, map_location="cpu", weights_only=True)
    assert old["best_step"] in (1, 2) and math.isfinite(old["best_val_epe"])
    # The same validation: no warning, the best carries over.
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        train(TrainConfig.from_dict({**base, "max_steps": 2, "resume": last}))
    # Other scenes: the resumed weights are scored on them at once and become the new best to beat.
    new_val = {"range_scale": [0.5, 1.0]}
    with pytest.warns(UserWarning, match=r"validation settings changed \(val_options\)"):
        res = train(TrainConfig.from_dict({**base, "max_steps": 2, "resume": last, "val_options": new_val}))
    assert [v["step"] for v in res["val"]] == [1, 2, 2]
    ids = [v["val_set"] for v in res["val"]]
    assert ids[0] == ids[1] != ids[2] and ids[2] == val_set_id({**base, "val_options": new_val})
    assert ids[2] == val_set_id({**base, "val_options": {"range_scale": [0.5, 1]}})  # 1 and 1.0: the same scenes
    # A real validation set ignores the synthetic seed: changing it is not a new validation set.
    real = {"dataset": "folder", "val_dataset": "folder", "root": "x", "val_root": "y"}
    assert val_set_id({**real, "seed": 1}) == val_set_id({**real, "seed": 2})
    assert val_set_id({"seed": 1}) != val_set_id({"seed": 2})
    ckpt = torch.load(tmp_path / "run" / "best.pt", map_location="cpu", weights_only=True)
    assert ckpt["best_step"] == 2 and ckpt["best_val_epe"] == res["val"][-1]["epe"]
    assert ckpt["train_config"]["val_options"] == new_val
    assert all(torch.equal(v, old["model"][k]) for k, v in ckpt["model"].items())  # no step taken


@pytest.mark.slow
def test_worker_count_and_bf16(tmp_path):
    # Augmentation is seeded per (seed, epoch, index), so worker processes give the very same batches.
    base = {
        **TINY,
        "synthetic_length": 2,
        "batch_size": 1,
        "crop": [64, 96],
        "val_length": 1,
        "val_at_start": False,
        "max_steps": 2,
    }
    in_process = train(TrainConfig.from_dict({**base, "num_workers": 0}))
    workers = train(TrainConfig.from_dict({**base, "num_workers": 2}))
    assert workers["losses"] == in_process["losses"]
    assert workers["params_sha256"] == in_process["params_sha256"]
    # bfloat16 autocast: same data, a nearby but not identical loss, finite weights and validation.
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        bf16 = train(TrainConfig.from_dict({**base, "bf16": True}))
    emulated = [w for w in caught if "no hardware bfloat16" in str(w.message)]
    assert len(emulated) == (0 if cpu.native_bf16() else 1)  # a CPU without bf16 kernels is told so
    assert bf16["losses"] != in_process["losses"]
    assert bf16["losses"][0] == pytest.approx(in_process["losses"][0], rel=0.05)
    assert all(math.isfinite(v) for v in bf16["losses"]), bf16["losses"]
    assert math.isfinite(bf16["val"][-1]["epe"]), bf16["val"]


class _ConstantDisparity(torch.nn.Module):
    """Predicts the same disparity everywhere: validation's scoring is then checkable by hand."""

    def __init__(self, value):
        super().__init__()
        self.value = torch.nn.Parameter(torch.tensor(float(value)))

    def forward(self, left, right):
        return self.value.expand(left.shape[0], *left.shape[2:]).clone()


def test_validation_scores_with_the_metrics_protocol_and_shards_add_up(monkeypatch):
    from ghoststereo import metrics
    from ghoststereo.data.datasets import build_dataset
    from ghoststereo.data.transforms import eval_transform
    from ghoststereo.train import distributed, val_protocol, validate

    cfg = TrainConfig.from_dict({**TINY, "max_disp": 48})
    items = list(build_dataset("synthetic", length=3, size=(32, 64), max_disp=48, seed=5))
    items.append({**items[0], "disp": np.zeros_like(items[0]["disp"])})  # no pixel to score: skipped
    model = _ConstantDisparity(7.0)
    proto = val_protocol(cfg)

    def run(dist):
        return validate(model, items, proto, limit=cfg.val_limit, device="cpu", bf16=cfg.bf16, dist=dist)

    res = run(distributed.Dist())
    assert (proto.max_disp, proto.pixels, proto.averaging, proto.metrics) == (48, "all", "per_image", ("epe", "d1"))
    acc = metrics.MetricAccumulator(proto)
    for it in map(eval_transform(), items):
        acc.update(torch.full(it["disp"].shape, 7.0), it["disp"], valid=it["valid"])
    want = acc.summary()
    assert res == {"epe": want["epe"], "d1": want["d1"], "images": 3}
    # by hand, the per-image mean of |7 - gt| over 0 < gt < 48
    by_hand = []
    for it in items[:3]:
        g = it["disp"][(it["disp"] > 0) & (it["disp"] < 48)].astype(np.float64)
        by_hand.append(np.abs(7.0 - g).mean())
    assert res["epe"] == pytest.approx(sum(by_hand) / 3, rel=1e-12)

    # Two ranks: each scores its shard; the element-wise sum of their totals (the all-reduce) gives
    # the single-process result.
    local = {}

    def record(rank):
        def fake_all_sum(values, dist, device):
            local[rank] = list(values)
            return [float(v) for v in values]

        return fake_all_sum

    for rank in (0, 1):
        monkeypatch.setattr(distributed, "all_sum", record(rank))
        run(distributed.Dist(rank=rank, world=2))
    monkeypatch.setattr(
        distributed, "all_sum", lambda values, dist, device: [a + b for a, b in zip(local[0], local[1])]
    )
    sharded = run(distributed.Dist(rank=0, world=2))
    assert sharded["images"] == 3 and sharded["epe"] == pytest.approx(res["epe"], rel=1e-12)
    assert sharded["d1"] == pytest.approx(res["d1"], rel=1e-12)
    # all_mean is all_sum / world: two ranks with 2 and 6 give 4.
    monkeypatch.setattr(distributed, "all_sum", lambda values, dist, device: [v + (v + 4.0) for v in values])
    assert distributed.all_mean([2.0], distributed.Dist(rank=0, world=2), None) == [4.0]


def test_the_optimizer_is_fused_adam_and_stays_fused_after_loading_older_state():
    from ghoststereo.train import load_optimizer_state, make_optimizer

    torch.manual_seed(0)
    cfg = TrainConfig.from_dict({"lr": 0.01})
    a, b = torch.nn.Linear(4, 3), torch.nn.Linear(4, 3)
    b.load_state_dict(a.state_dict())
    fused = make_optimizer(a.parameters(), cfg)
    plain = torch.optim.Adam(b.parameters(), lr=cfg.lr, betas=tuple(cfg.betas), weight_decay=cfg.weight_decay)
    assert fused.param_groups[0]["fused"] is True and plain.param_groups[0]["fused"] is None
    x = torch.randn(8, 4)
    for _ in range(3):  # the same update rule as the plain implementation, up to float rounding
        for m, opt in ((a, fused), (b, plain)):
            opt.zero_grad()
            m(x).square().sum().backward()
            opt.step()
    for p, q in zip(a.parameters(), b.parameters()):
        torch.testing.assert_close(p, q, rtol=1e-5, atol=1e-6)
    # a checkpoint written by an unfused Adam: its state loads, the fused choice stays
    again = make_optimizer(a.parameters(), cfg)
    load_optimizer_state(again, plain.state_dict())
    assert again.param_groups[0]["fused"] is True
    assert int(again.state_dict()["state"][0]["step"]) == 3
    # no parameters at all: Adam's own error
    with pytest.raises(ValueError, match="empty parameter list"):
        make_optimizer([], cfg)


def test_init_weights_of_another_network_is_one_error_naming_the_tensor(tmp_path):
    # a file whose shapes differ is refused by the loader's checks (naming a tensor), not by torch's
    # multi-line load_state_dict error
    from ghoststereo.models import GhostStereo, GhostStereoConfig, save_model
    from ghoststereo.models.loading import CheckpointError
    from ghoststereo.train import load_init_weights

    other = tmp_path / "other.safetensors"
    save_model(GhostStereo(GhostStereoConfig(max_disp=64, cva_channels=(8, 16, 24))), other)
    with pytest.raises(CheckpointError, match=r"does not match this run's network: .* of another shape") as e:
        load_init_weights(GhostStereo(GhostStereoConfig(max_disp=64)), str(other))
    assert "\n" not in str(e.value)


@pytest.mark.slow
def test_trainer_steps_validates_saves_and_resumes_by_hand(tmp_path):
    import dataclasses

    from torch.utils.data import default_collate

    from ghoststereo.train import Trainer, state_sha256

    cfg = TrainConfig.from_dict(
        {**TINY, "max_steps": 2, "val_length": 2, "export_best": False, "checkpoint_dir": str(tmp_path / "a")}
    )
    t = Trainer(cfg)
    assert (t.step, t.epoch, t.in_epoch, t.total_steps, t.history) == (0, 0, 0, 2, [])
    batch = default_collate([t.train_set[(0, i)] for i in range(cfg.batch_size)])
    loss, epe = t.train_step(batch)
    assert t.step == 1 and t.in_epoch == 1 and t.losses == [loss] and t.train_epe == [epe]
    assert math.isfinite(loss) and epe > 0
    res = t.validate()
    assert res["step"] == 1 and res["images"] == 2 and t.history == [res]
    assert (t.best_step, t.best_epe) == (1, res["epe"]) and (tmp_path / "a" / "best.pt").is_file()
    path = t.save("mine.pt")
    ck = load_checkpoint(path)
    assert (ck["step"], ck["step_in_epoch"], ck["best_step"], ck["history"]) == (1, 1, 1, [res])
    # a Trainer built on that checkpoint holds the same state and runs the rest of the schedule
    u = Trainer(dataclasses.replace(cfg, resume=path, checkpoint_dir=str(tmp_path / "b")))
    assert (u.step, u.in_epoch, u.best_step, u.history) == (1, 1, 1, [res])
    assert state_sha256(u.model) == state_sha256(t.model)
    summary = u.run()
    assert summary["steps"] == 2 and len(summary["losses"]) == 1 and summary["val"][0] == res

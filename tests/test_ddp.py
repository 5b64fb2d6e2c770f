"""Two-process CPU data-parallel training through torchrun (gloo): weights stay in sync across ranks."""

import json
import os
import subprocess
import sys
import textwrap

import pytest

pytest.importorskip("torch.distributed")

SCRIPT = textwrap.dedent("""
    import json, os, sys
    from ghoststereo.train import TrainConfig, train

    cfg = TrainConfig.from_dict(json.loads(sys.argv[1]))
    s = train(cfg)
    with open(os.path.join(sys.argv[2], f"rank{s['rank']}.json"), "w") as f:
        json.dump({k: s[k] for k in ("rank", "world_size", "steps", "steps_per_epoch", "losses",
                                     "params_sha256", "val")}, f)
""")


@pytest.mark.slow
def test_two_process_gloo_run_keeps_parameters_in_sync(tmp_path):
    import torch

    from ghoststereo.models import load_model
    from ghoststereo.train import TrainConfig, build_model, state_sha256

    script = tmp_path / "run_train.py"
    script.write_text(SCRIPT)
    out = tmp_path / "out"
    out.mkdir()
    cfg = dict(
        dataset="synthetic",
        synthetic_length=8,
        synthetic_size=[96, 160],
        crop=[64, 96],
        batch_size=2,
        max_disp=64,
        val_length=2,
        max_steps=3,
        seed=0,
        progress=False,
        threads=1,
        checkpoint_dir=str(tmp_path / "ckpt"),
        milestones=[2],
        milestone_unit="step",
    )
    env = dict(
        os.environ,
        OMP_NUM_THREADS="1",
        PYTHONPATH=os.pathsep.join([os.path.dirname(os.path.dirname(os.path.abspath(__file__)))] + sys.path),
    )
    proc = subprocess.run(
        [
            sys.executable,
            "-m",
            "torch.distributed.run",
            "--standalone",
            "--nproc_per_node",
            "2",
            str(script),
            json.dumps(cfg),
            str(out),
        ],
        env=env,
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]

    r0 = json.loads((out / "rank0.json").read_text())
    r1 = json.loads((out / "rank1.json").read_text())
    assert r0["world_size"] == r1["world_size"] == 2
    # 8 scenes, 2 ranks x batch 2: 2 steps an epoch on each rank (the sampler shards the data).
    assert r0["steps_per_epoch"] == r1["steps_per_epoch"] == 2
    assert r0["steps"] == r1["steps"] == 3
    # Bit-identical parameters on both ranks after 3 all-reduced steps.
    assert r0["params_sha256"] == r1["params_sha256"]
    assert r0["losses"] == r1["losses"]  # logged losses are the mean over ranks
    assert r0["val"] == r1["val"] and r0["val"][-1]["images"] == 2

    # Only rank 0 wrote, and what it wrote is those weights.
    ckpt_dir = tmp_path / "ckpt"
    assert (ckpt_dir / "last.pt").is_file() and not list(ckpt_dir.glob("*.tmp"))
    saved = load_model(str(ckpt_dir / "last.pt"))
    assert state_sha256(saved) == r0["params_sha256"]
    ckpt = torch.load(ckpt_dir / "last.pt", map_location="cpu", weights_only=True)
    assert ckpt["world_size"] == 2 and ckpt["step"] == 3
    # ... and training moved them away from the shared initialisation.
    torch.manual_seed(0)
    init, _ = build_model(TrainConfig.from_dict(cfg))
    assert state_sha256(init) != r0["params_sha256"]

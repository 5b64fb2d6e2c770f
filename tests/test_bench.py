"""``ghoststereo bench``: its JSON parses and holds what the README table needs."""

import importlib.util
import json
import pathlib
import warnings

import pytest
import torch

from ghoststereo import allocator, bench, cli, cpu


@pytest.fixture
def keep_threads():
    """--threads sets torch's process-wide thread count: give the next tests theirs back."""
    before = torch.get_num_threads()
    yield
    torch.set_num_threads(before)


def test_time_call_takes_the_median(monkeypatch):
    times = iter([0.0, 1.0, 1.0, 1.5, 1.5, 11.5, 11.5, 11.7])  # timed runs of 1.0, 0.5, 10.0, 0.2 s
    calls = []
    monkeypatch.setattr(bench.time, "perf_counter", lambda: next(times))
    assert bench.time_call(lambda: calls.append(1), repeat=4, warmup=2) == pytest.approx(0.75)
    assert len(calls) == 6


@pytest.mark.parametrize(
    "repeat, warmup, bad", [(0, 1, "repeat"), (-1, 0, "repeat"), (1.5, 0, "repeat"), (1, -1, "warmup")]
)
def test_bad_repeat_or_warmup_is_refused_not_defaulted(repeat, warmup, bad):
    calls = []
    with pytest.raises(ValueError, match=f"^{bad}: expected an integer >= {0 if bad == 'warmup' else 1}"):
        bench.run(quick=True, model=False, repeat=repeat, warmup=warmup, log=lambda m: None)
    for timer in (
        lambda: bench.time_call(lambda: calls.append(1), repeat, warmup),
        lambda: bench.time_interleaved(lambda: calls.append(1), lambda: calls.append(2), repeat, warmup),
    ):
        with pytest.raises(ValueError, match=f"^{bad}: "):
            timer()
    assert calls == []  # refused before anything ran


def test_thp_mode_reads_the_bracketed_choice(tmp_path):
    f = tmp_path / "enabled"
    f.write_text("always [madvise] never\n")
    assert bench.thp_mode(str(f)) == "madvise"
    assert bench.thp_mode(str(tmp_path / "missing")) is None


def test_time_interleaved_alternates_the_two_paths():
    order = []
    a, b = bench.time_interleaved(lambda: order.append("a"), lambda: order.append("b"), repeat=3, warmup=1)
    assert order == ["a", "b"] * 4 and a >= 0 and b >= 0


def test_ops_only_json(capsys, monkeypatch):
    monkeypatch.setenv("THP_MEM_ALLOC_ENABLE", "1")
    res = bench.run(quick=True, model=False, log=lambda m: None)
    assert res["model"] == [] and res["train"] == [] and res["dtype"] == "float32" and res["statistic"] == "median"
    assert res["speedup"] == "reference median / fused median"
    assert res["thp"] == bench.thp_mode() and res["thp_mem_alloc_enable"] == "1"
    assert all(r["speedup"] == pytest.approx(r["reference_s"] / r["fused_s"]) for r in res["ops"])
    assert {r["op"] for r in res["ops"]} == {"gwc_volume", "topk_regression", "context_upsample"}
    assert all(r["fused_s"] > 0 and r["reference_s"] > 0 for r in res["ops"])
    table = bench.format_table(res)
    assert "gwc_volume" in table and "threads" in table


def test_bench_cli_json_quick(capsys, keep_threads):
    rc = cli.main(["bench", "--json", "--quick", "--threads", "1"])
    out, err = capsys.readouterr()
    assert rc == 0, err
    res = json.loads(out)  # exactly one JSON object on stdout; progress went to stderr
    assert "whole model" in err
    assert {"threads", "dtype", "torch", "fused_ops_available", "warmup", "repeat", "model", "ops", "cpu"} <= set(res)
    assert res["threads"] == 1 and res["quick"] is True
    # the command ran with (and says) the allocator setting of the process
    assert res["malloc"] == allocator.state()["malloc"] in ("reuse", "default")
    assert [m["name"] for m in res["model"]] == [n for n, *_ in bench.QUICK_RESOLUTIONS]
    for m in res["model"]:
        assert {"height", "width", "fused_s", "reference_s", "speedup", "paper_rtx3090_s"} <= set(m)
        assert m["fused_s"] > 0 and m["reference_s"] > 0
    assert len(res["ops"]) == 3 * len(bench.QUICK_RESOLUTIONS)
    # the full run labels the paper's GPU figures at the paper's sizes
    assert [(n, h, w, p) for n, h, w, p in bench.RESOLUTIONS] == [
        ("SceneFlow", 544, 960, 0.04),
        ("KITTI", 384, 1248, 0.037),
    ]


def test_bench_bf16_times_the_model_under_autocast(capsys, keep_threads):
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        rc = cli.main(["bench", "--json", "--quick", "--threads", "1", "--bf16"])
    slow = [w for w in caught if "no hardware bfloat16" in str(w.message)]
    out, err = capsys.readouterr()
    assert rc == 0, err
    res = json.loads(out)
    assert res["model_dtype"] == "bfloat16 autocast" and res["dtype"] == "float32"  # the op rows stay float32
    assert res["model"] and all(m["dtype"] == "bfloat16 autocast" and m["fused_s"] > 0 for m in res["model"])
    assert "bfloat16 autocast" in bench.format_table(res)
    assert res["bf16_support"] == cpu.bf16_support()
    assert len(slow) == (0 if res["bf16_support"] == "native" else 1)


def test_train_steps_start_from_the_same_weights_and_data(keep_threads):
    # the fused and reference ops agree to float rounding, so the first losses must too
    torch.set_num_threads(1)  # as the CLI tests do: more threads than free cores make the steps crawl
    h, w, b = 64, 64, 1
    fused, ref = bench.make_train_step(True, h, w, b), bench.make_train_step(False, h, w, b)
    first = fused(), ref()
    assert first[0] > 0 and first[0] == pytest.approx(first[1], rel=1e-4)
    assert fused() != first[0]  # the Adam step changed the weights


def test_bench_cli_train_quick_json(capsys, keep_threads):
    rc = cli.main(["bench", "--json", "--quick", "--threads", "1", "--no-model", "--train"])
    out, err = capsys.readouterr()
    assert rc == 0, err
    res = json.loads(out)
    assert "training step" in err and res["model"] == [] and res["threads"] == 1
    h, w, b = bench.QUICK_TRAIN_SIZE
    assert bench.TRAIN_SIZE == (256, 512, 2) and (h, w, b) == (64, 128, 1)
    [row] = res["train"]
    assert (row["height"], row["width"], row["batch"], row["dtype"], row["optimizer"]) == (h, w, b, "float32", "Adam")
    assert row["fused_s"] > 0 and row["reference_s"] > 0
    assert row["speedup"] == pytest.approx(row["reference_s"] / row["fused_s"])
    assert "training step" in bench.format_table(res)


def test_bench_max_disp_sets_the_model_rows_only(capsys, keep_threads):
    rc = cli.main(["bench", "--json", "--quick", "--threads", "1", "--max-disp", "64"])
    out, err = capsys.readouterr()
    assert rc == 0, err
    res = json.loads(out)
    assert res["model"] and all(m["max_disp"] == 64 for m in res["model"])
    assert "whole model at max_disp 64" in bench.format_table(res)
    # the op rows keep their fixed 192 / 4 = 48 bins
    assert all("x48x" in r["shapes"] for r in res["ops"] if r["op"] == "topk_regression")
    with pytest.raises(ValueError, match="max_disp: expected a positive multiple of 32, got 48"):
        bench.run(quick=True, model=False, max_disp=48)


def test_the_suites_and_the_command_share_one_definition_of_shapes():
    from helpers import REPO

    suites = {}
    for name in ("bench_ops", "bench_model"):
        spec = importlib.util.spec_from_file_location(f"_{name}_shapes", REPO / "benchmarks" / f"{name}.py")
        suites[name] = importlib.util.module_from_spec(spec)
        spec.loader.exec_module(suites[name])
    ops_suite, model_suite = suites["bench_ops"], suites["bench_model"]
    assert bench.op_sizes() == {"sceneflow": (136, 240), "kitti": (96, 312)}
    assert ops_suite.SIZES == bench.op_sizes(quick=ops_suite.QUICK)
    assert (ops_suite.C, ops_suite.G, ops_suite.D, ops_suite.K, ops_suite.S) == (48, 8, 48, 2, 4)
    sizes = [(h, w) for _, h, w, _ in (bench.QUICK_RESOLUTIONS[:1] if model_suite.QUICK else bench.RESOLUTIONS)]
    assert model_suite.INFER_SIZES == sizes
    train = bench.QUICK_TRAIN_SIZE if model_suite.QUICK else bench.TRAIN_SIZE
    assert (*model_suite.TRAIN_SIZE, model_suite.TRAIN_BATCH) == train


def test_report_prints_the_onednn_ratio_of_the_rows_that_have_one():
    """benchmarks/report.py: a row with a oneDNN side gets its oneDNN / fused ratio; a row without one does not."""
    path = pathlib.Path(__file__).resolve().parents[1] / "benchmarks" / "report.py"
    spec = importlib.util.spec_from_file_location("_bench_report_for_test", path)
    report = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(report)

    def row(impl, op, size, seconds):
        info = dict(impl=impl, op=op, mode="fwd", size=size)
        return {"extra_info": info, "stats": {"median": seconds, "min": seconds, "rounds": 5}}

    data = {
        "machine_info": {},
        "benchmarks": [
            row("fused", "narrow_conv3d", "a", 0.010),
            row("onednn", "narrow_conv3d", "a", 0.015),
            row("reference", "narrow_conv3d", "a", 0.040),
            row("fused", "topk_regression", "b", 0.001),
            row("reference", "topk_regression", "b", 0.004),
        ],
    }
    text = report.table(data, "median")
    before, onednn_table = text.split("| oneDNN ms |")
    assert onednn_table.splitlines()[2] == "| narrow_conv3d | a | forward | 15.00 | 10.00 | 5 / 5 | 1.50x |"
    assert "topk_regression" not in onednn_table
    # the reference / fused table keeps both ops
    assert "| narrow_conv3d | a | float32 | forward | 40.00 | 10.00 | 5 / 5 | 4.0x |" in before
    assert "| topk_regression | b | float32 | forward | 4.00 | 1.00 | 5 / 5 | 4.0x |" in before

"""int8 inference copy (ghoststereo.models.quantize): accuracy against float32, purity, determinism, errors."""

import copy

import numpy as np
import pytest
import torch

from ghoststereo import ops, reference
from ghoststereo.models import optimize_for_inference, quantize
from ghoststereo.models.ghost_stereo import GhostStereo, GhostStereoConfig
from ghoststereo.models.pretrained import WEIGHTS_DIR, load_pretrained
from ghoststereo.models.quantize import (
    DEFAULT_KINDS,
    Int8Conv,
    calibration_pairs,
    count_int8,
    int8_available,
    quantize_int8,
)

pytestmark = pytest.mark.skipif(not int8_available(), reason="this torch build has no oneDNN int8 convolution")

SIZE = (128, 256)
SHIPPED = WEIGHTS_DIR / "ghoststereo_synthetic.safetensors"


@pytest.fixture(scope="module")
def trained():
    if not SHIPPED.is_file():
        pytest.skip("no shipped weights")
    return load_pretrained(SHIPPED).eval()


@pytest.fixture(scope="module")
def fp32(trained):
    return optimize_for_inference(trained)


@pytest.fixture(scope="module")
def int8(fp32):
    return quantize_int8(fp32, calibration_pairs(2, size=SIZE))


@pytest.fixture(scope="module")
def test_pair():
    return calibration_pairs(1, seed=9, size=SIZE)[0]  # not a calibration scene (those are seed 2401)


def test_quantizes_the_default_kinds(int8, fp32):
    n = count_int8(int8)
    assert n > 0
    assert count_int8(fp32) == 0
    kinds = [m.kind for m in int8.modules() if isinstance(m, Int8Conv)]
    # without the extension no deconv is routed to Winograd, so there are no phase convs to quantise
    assert set(kinds) == set(DEFAULT_KINDS) - (set() if ops.has_fused() else {"phase2d"})
    # corr_stem, Ghost-CVE's 1x5x5 agg and the two 1x5x5 convs of each of the three CGFs
    assert kinds.count("dense3d") == 8
    if not ops.has_fused():
        return
    # the phase convs of the head's 64 -> 9 and the decoder's 80 -> 24 deconvs, pixel-shuffled back
    assert kinds.count("phase2d") == 2
    names = {n for n, m in int8.named_modules() if isinstance(m, Int8Conv) and m.kind == "phase2d"}
    assert names == {"head.spx", "decoder.up8_4.up.conv"}


@pytest.mark.skipif(not ops.has_fused(), reason="the phase convs exist where the extension routes deconvs to Winograd")
def test_phase_convs_stand_for_their_deconvs(int8, fp32):
    """A phase2d Int8Conv is the 2x deconv it replaces (its 3x3 phase conv, pixel-shuffled back) up to
    the int8 rounding, on inputs inside its calibrated range."""
    gen = torch.Generator().manual_seed(2)
    qm, fm = dict(int8.named_modules()), dict(fp32.named_modules())
    for name in ("head.spx", "decoder.up8_4.up.conv"):
        q, f = qm[name], fm[name]
        lo, hi = -q.x_scale * q.x_zp, q.x_scale * (255 - q.x_zp)
        x = lo + (hi - lo) * torch.rand(1, q.in_channels, 9, 14, generator=gen)
        x = x.contiguous(memory_format=torch.channels_last)
        with torch.no_grad():
            got, want = q(x), f(x)
        assert got.shape == want.shape == (1, q.out_channels // 4, 18, 28), name
        err = (got - want).abs().max().item()
        assert 0 < err < 0.03 * want.abs().max().item(), (name, err)


def test_close_to_float32(int8, fp32, test_pair):
    # Measured on this pair with the default kinds: mean |int8 - float32| 0.17 px, 4.5 % of pixels
    # over 1 px (dense3d alone: 0.075 px, 2.1 %); input noise of std 0.01 (half a grey level) moves
    # the float32 output itself by 0.038 px mean, 0.5 % over 1 px. Bounds: 2x the measurement.
    with torch.no_grad():
        a = fp32(*test_pair)
        b = int8(*test_pair)
    d = (a - b).abs()
    assert torch.isfinite(b).all()
    assert d.mean().item() < 0.35
    assert (d > 1).float().mean().item() < 0.09
    assert not torch.equal(a, b)  # the int8 path did run


def test_input_model_untouched(trained, fp32):
    before_t = {k: v.clone() for k, v in trained.state_dict().items()}
    before_f = {k: v.clone() for k, v in fp32.state_dict().items()}
    q = quantize_int8(trained, calibration_pairs(1, size=(64, 128)))
    assert count_int8(q) > 0
    assert count_int8(trained) == 0 and count_int8(fp32) == 0
    for ref, m in ((before_t, trained), (before_f, fp32)):
        now = m.state_dict()
        assert now.keys() == ref.keys()
        assert all(torch.equal(now[k], ref[k]) for k in ref)
    assert not trained.training


def test_deterministic_and_copyable(int8, test_pair):
    with torch.no_grad():
        a = int8(*test_pair)
        b = int8(*test_pair)
        c = copy.deepcopy(int8)(*test_pair)
    assert torch.equal(a, b)
    assert torch.equal(a, c)


def test_int8_conv_same_bits_any_thread_count(same_bits_across_thread_counts):
    gen = torch.Generator().manual_seed(0)
    conv = torch.nn.Conv3d(8, 8, 3, padding=1).eval()
    x = torch.randn(1, 8, 12, 24, 40, generator=gen).contiguous(memory_format=torch.channels_last_3d)
    q = Int8Conv(conv, "leaky_relu", [0.01], *quantize._act_scale(float(x.min()), float(x.max())))
    with torch.no_grad():
        ref = torch.nn.functional.leaky_relu(conv(x), 0.01)
        same_bits_across_thread_counts(lambda: [q(x)])
        err = (q(x) - ref).abs().max().item()
    assert 0 < err < 0.05 * ref.abs().max().item()


def test_int8_conv_input_is_pytorchs_quantisation(monkeypatch):
    """Int8Conv quantises its input with ops.quantize_u8 (one pass); its output is bitwise the one that
    PyTorch's quantize_per_tensor(...).int_repr() input gives, in 2D and 3D."""
    gen = torch.Generator().manual_seed(1)
    cases = (
        (torch.nn.Conv3d(8, 8, (1, 5, 5), padding=(0, 2, 2)), (1, 8, 5, 12, 33), torch.channels_last_3d),
        (torch.nn.Conv2d(16, 24, 3, padding=1), (2, 16, 13, 21), torch.channels_last),
    )
    real = quantize.ops.quantize_u8
    for conv, shape, fmt in cases:
        x = torch.randn(*shape, generator=gen).contiguous(memory_format=fmt)
        q = Int8Conv(conv.eval(), "relu", [], *quantize._act_scale(float(x.min()), float(x.max())))
        calls = []
        monkeypatch.setattr(quantize.ops, "quantize_u8", lambda *a, calls=calls: calls.append(a) or real(*a))
        with torch.no_grad():
            got = q(x)
            monkeypatch.setattr(quantize.ops, "quantize_u8", reference.quantize_u8)
            want = q(x)
        assert len(calls) == 1 and torch.equal(got, want)


def test_odd_size_through_infer(int8, fp32):
    from ghoststereo.data.synthetic import SyntheticStereo

    scene = SyntheticStereo(1, size=(101, 203), max_disp=64, seed=5)[0]  # padded to 128 x 224 inside
    # measured: mean |int8 - float32| 0.10 px
    a = fp32.infer(scene["left"], scene["right"])
    b = int8.infer(scene["left"], scene["right"])
    assert b.shape == (101, 203) and b.dtype == np.float32
    assert np.isfinite(b).all()
    assert np.abs(a - b).mean() < 0.3


def test_bad_arguments(fp32):
    pairs = calibration_pairs(1, size=(64, 128))
    with pytest.raises(ValueError, match="kinds"):
        quantize_int8(fp32, pairs, kinds=("dense4d",))
    with pytest.raises(ValueError, match="kinds"):
        quantize_int8(fp32, pairs, kinds="dense3d")
    with pytest.raises(ValueError, match="pairs"):
        quantize_int8(fp32, [])
    with pytest.raises(ValueError, match="pairs"):
        quantize_int8(fp32, [(pairs[0][0], pairs[0][1][..., :32])])
    with pytest.raises(ValueError, match="model"):
        quantize_int8(GhostStereo(GhostStereoConfig()).train(), pairs)
    with pytest.raises(ValueError, match="size"):
        calibration_pairs(1, size=(70, 128))
    with pytest.raises(ValueError, match="n"):
        calibration_pairs(0)


def test_int8_conv_rejects_other_inputs():
    q = Int8Conv(torch.nn.Conv2d(4, 4, 3, padding=1), "none", [], 0.1, 0)
    with pytest.raises(ValueError, match="float32"):
        q(torch.zeros(1, 4, 8, 8, dtype=torch.float64))
    with pytest.raises(ValueError, match="dims"):
        q(torch.zeros(1, 4, 8, 8, 8))


def test_keep_float(fp32):
    pairs = calibration_pairs(1, size=(64, 128))
    all3d = quantize_int8(fp32, pairs, kinds=("dense3d",))
    kept = quantize_int8(fp32, pairs, kinds=("dense3d",), keep_float=("cve",))
    names = {n for n, m in kept.named_modules() if isinstance(m, Int8Conv)}
    assert names and not any(n.startswith("cve.") for n in names)
    assert count_int8(all3d) == count_int8(kept) + 2  # Ghost-CVE's corr_stem and agg


def test_clear_error_without_the_engine(fp32, monkeypatch):
    monkeypatch.setattr(quantize, "int8_available", lambda: False)
    with pytest.raises(RuntimeError, match="oneDNN"):
        quantize_int8(fp32, calibration_pairs(1, size=(64, 128)))


# ---- the command line: predict / evaluate / bench --int8 ------------------------------------------


def _cli(argv, capsys):
    from ghoststereo import cli

    rc = cli.main([str(a) for a in argv])
    out, err = capsys.readouterr()
    return rc, out, err


@pytest.fixture
def quick_calibration(monkeypatch):
    # one small scene instead of eight at 256 x 512: these tests check the wiring, not the calibration
    monkeypatch.setattr(quantize, "calibration_pairs", lambda *a, **k: calibration_pairs(1, size=(64, 128)))


@pytest.mark.shipped_weights
def test_predict_int8_writes_a_map_close_to_float32(tmp_path, capsys, quick_calibration):
    from PIL import Image

    from ghoststereo.data.synthetic import SyntheticStereo

    s = SyntheticStereo(1, size=(96, 160), max_disp=40, seed=5)[0]
    lp, rp = tmp_path / "l.png", tmp_path / "r.png"
    Image.fromarray(s["left"]).save(lp)
    Image.fromarray(s["right"]).save(rp)
    maps = {}
    for name, extra in (("f32", []), ("int8", ["--int8"])):
        rc, _, err = _cli(["predict", lp, rp, "-o", tmp_path / name, "--format", "npy", *extra], capsys)
        assert rc == 0, err
        maps[name] = np.load(tmp_path / name / "l.npy")
        if extra:
            assert "int8:" in err
    assert maps["int8"].shape == (96, 160) and np.isfinite(maps["int8"]).all()
    assert float(np.median(np.abs(maps["int8"] - maps["f32"]))) < 0.5


def test_bench_int8_adds_a_same_run_int8_column(capsys, quick_calibration):
    import json

    rc, out, err = _cli(["bench", "--quick", "--int8", "--json", "--threads", "1"], capsys)
    assert rc == 0, err
    rows = json.loads(out)["model"]
    assert rows and all(r["int8_s"] > 0 and r["float32_s"] > 0 and r["int8_speedup"] > 0 for r in rows)


@pytest.mark.parametrize(
    "argv",
    [
        ["predict", "l.png", "r.png", "--int8", "--bf16"],
        ["predict", "l.png", "r.png", "--int8", "--method", "sgbm"],
        ["bench", "--int8", "--no-model"],
    ],
)
def test_int8_usage_errors_are_one_line(argv, capsys):
    rc, _, err = _cli(argv, capsys)
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert rc == 2 and len(lines) == 1 and lines[0].startswith("error:") and "int8" in lines[0], err

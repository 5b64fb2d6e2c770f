"""GhostStereo.infer's inputs: read-only arrays (np.asarray of a PIL image) are accepted silently, and
a pair narrower than the search range says so."""

import warnings

import numpy as np
import pytest
import torch
from PIL import Image

from ghoststereo.models import GhostStereo, GhostStereoConfig


@pytest.fixture(scope="module")
def model():
    before = torch.get_num_threads()
    torch.set_num_threads(1)  # a small network: one thread is quicker than two on a shared CPU
    torch.manual_seed(0)
    yield GhostStereo(GhostStereoConfig(max_disp=64)).eval()
    torch.set_num_threads(before)


def _pair(h, w):
    rng = np.random.default_rng(0)
    left = rng.integers(0, 256, (h, w, 3), dtype=np.uint8)
    return left, np.roll(left, -3, axis=1)


def test_read_only_arrays_give_no_warning_and_the_same_disparity(model):
    left, right = _pair(40, 70)
    ro_left, ro_right = np.asarray(Image.fromarray(left)), np.asarray(Image.fromarray(right))
    assert not ro_left.flags.writeable and not ro_right.flags.writeable
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # PyTorch's "The given NumPy array is not writable" would raise
        got = model.infer(ro_left, ro_right)
    assert got.shape == (40, 70)
    np.testing.assert_array_equal(got, model.infer(left, right))
    assert not ro_left.flags.writeable  # the caller's array is left as it was


def test_a_pair_narrower_than_the_search_range_warns_once_in_one_sentence(model):
    left, right = _pair(31, 31)
    with pytest.warns(UserWarning) as record:
        model.infer(left, right)
    messages = [str(w.message) for w in record if "search range" in str(w.message)]
    assert len(messages) == 1
    assert "(0-64 px) exceeds the image width (31 px)" in messages[0] and "\n" not in messages[0]
    assert record[0].filename == __file__  # points at the caller's line, not into the package
    wide_l, wide_r = _pair(32, 64)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        model.infer(wide_l, wide_r)  # a range equal to the width: no warning


def test_resize_and_adapt_take_read_only_arrays_without_the_pytorch_warning():
    # PyTorch warns once per process, so a fresh interpreter is the only place where its absence shows
    code = (
        "import warnings, numpy as np, torch\n"
        "warnings.simplefilter('error')\n"
        "from ghoststereo.adapt import AdaptConfig, adapt\n"
        "from ghoststereo.data.transforms import resize_image\n"
        "from ghoststereo.models import GhostStereo, GhostStereoConfig\n"
        "a = np.random.default_rng(0).integers(0, 256, (64, 96, 3), dtype=np.uint8)\n"
        "a.flags.writeable = False\n"
        "assert resize_image(a, (32, 48)).shape == (32, 48, 3)\n"
        "torch.manual_seed(0)\n"
        "m = GhostStereo(GhostStereoConfig(max_disp=32)).eval()\n"
        "adapt(m, [(a, np.ascontiguousarray(a[:, ::-1]))], AdaptConfig(steps=1, proxy='none', eval_every=0))\n"
        "print('ok')\n"
    )
    import subprocess
    import sys

    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
    assert done.returncode == 0 and done.stdout.strip() == "ok", done.stderr[-2000:]

import os

import pytest
import torch

from ghoststereo.models import pretrained

# In-process CLI tests would otherwise switch the whole pytest process to malloc reuse, which
# cannot be undone; tests/test_allocator.py checks both settings in fresh interpreters.
os.environ.setdefault("GHOSTSTEREO_MALLOC", "default")


@pytest.fixture(autouse=True)
def _hermetic_weights(request, monkeypatch, tmp_path_factory):
    """Run every test as if no weights shipped, unless it is marked ``shipped_weights``.

    Tests of the untrained path and of seeded random outputs must not change meaning when a
    checkpoint is added to ghoststereo/weights/; the tests about the shipped file opt in.
    """
    if request.node.get_closest_marker("shipped_weights") is None:
        absent = tmp_path_factory.mktemp("no-weights") / "ghoststereo_synthetic.safetensors"
        monkeypatch.setattr(pretrained, "SHIPPED_WEIGHTS", absent)


@pytest.fixture
def same_bits_across_thread_counts():
    """check(run): run() (a list of tensors) gives bitwise-equal results at 1, 2 and 3 threads."""

    def check(run, counts=(1, 2, 3)):
        saved = torch.get_num_threads()
        runs = []
        try:
            for n in counts:
                torch.set_num_threads(n)
                runs.append(list(run()))
        finally:
            torch.set_num_threads(saved)
        for other in runs[1:]:
            assert len(other) == len(runs[0])
            for a, b in zip(runs[0], other):
                assert torch.equal(a, b)

    return check

import os

import pytest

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

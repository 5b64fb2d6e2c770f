"""ghoststereo.allocator: the malloc setting the command line runs with.

Checks that compare the two settings run each in a fresh interpreter: once applied, the setting
stays for the life of the process.
"""

import json
import os
import subprocess
import sys

import pytest

from ghoststereo import allocator

_GLIBC = allocator._glibc() is not None

# Page faults of passes 3-12 of a fixed pipeline of 40 MB tensors: above the 32 MiB up to which glibc's
# own threshold adapts, so by default every pass maps (and faults in) fresh memory.
_FAULTS = r"""
import json, resource, torch
from ghoststereo import allocator
st = allocator.apply_from_env(default="default")
torch.set_num_threads(1)
faults = []
for _ in range(12):
    f0 = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
    a = torch.ones(10 * 2 ** 20); b = a * 2; c = b + a; c.mul_(0.5); s = float(c.sum()); del a, b, c
    faults.append(resource.getrusage(resource.RUSAGE_SELF).ru_minflt - f0)
print(json.dumps({"state": st, "faults": faults[2:]}))
"""


def _run(code, **env):
    full = {**os.environ, **env}
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=full, check=True)
    return json.loads(out.stdout.strip().splitlines()[-1])


def _thp_always() -> bool:
    try:
        with open("/sys/kernel/mm/transparent_hugepage/enabled") as f:
            return "[always]" in f.read()
    except OSError:
        return False


@pytest.mark.skipif(not _GLIBC, reason="the setting exists only in glibc")
@pytest.mark.skipif(_thp_always(), reason="transparent huge pages for every mapping: few faults either way")
def test_reuse_removes_the_page_faults_of_repeated_passes():
    # PyTorch's own huge-page allocation would also remove most faults: off for both runs
    default = _run(_FAULTS, GHOSTSTEREO_MALLOC="default", THP_MEM_ALLOC_ENABLE="0")
    reuse = _run(_FAULTS, GHOSTSTEREO_MALLOC="reuse", THP_MEM_ALLOC_ENABLE="0")
    assert default["state"]["malloc"] == "default" and not default["state"]["applied"]
    assert reuse["state"] == {
        "malloc": "reuse",
        "applied": True,
        "reason": "mallopt(M_MMAP_MAX=0, M_TRIM_THRESHOLD=2^31-1)",
    }
    # by default: 3 x 40 MB / 4 KiB = 30720 faults per pass
    assert min(default["faults"]) > 25000
    assert sum(reuse["faults"]) < sum(default["faults"]) / 4


def test_bad_env_value_names_the_variable(monkeypatch):
    monkeypatch.setenv("GHOSTSTEREO_MALLOC", "jemalloc")
    with pytest.raises(ValueError, match="GHOSTSTEREO_MALLOC: expected one of reuse, default, got 'jemalloc'"):
        allocator.apply_from_env()


def test_cli_rejects_a_bad_env_value_with_a_usage_error():
    out = subprocess.run(
        [sys.executable, "-m", "ghoststereo", "bench", "--help"],
        capture_output=True,
        text=True,
        env={**os.environ, "GHOSTSTEREO_MALLOC": "nope"},
    )
    assert out.returncode == 2
    assert out.stderr.strip().startswith("error: GHOSTSTEREO_MALLOC: expected one of reuse, default")


@pytest.mark.skipif(not _GLIBC, reason="the setting exists only in glibc")
def test_cli_applies_it_except_for_train():
    code = r"""
import json, sys
from ghoststereo import allocator, cli
cmd = sys.argv[1]
try:
    cli._dispatch([cmd, "--help"])
except SystemExit:
    pass
print(json.dumps(allocator.state()))
"""
    states = {}
    for cmd in ("bench", "train"):
        out = subprocess.run(
            [sys.executable, "-c", code, cmd],
            capture_output=True,
            text=True,
            check=True,
            env={k: v for k, v in os.environ.items() if k != "GHOSTSTEREO_MALLOC"},
        )
        states[cmd] = json.loads(out.stdout.strip().splitlines()[-1])
    assert states["bench"]["malloc"] == "reuse"
    assert states["train"]["malloc"] == "default"


def test_bad_default_argument_names_it():
    with pytest.raises(ValueError, match="default: expected one of reuse, default, got 'on'"):
        allocator.apply_from_env(default="on")


def test_preloaded_allocator_is_not_reported_as_reuse(monkeypatch):
    monkeypatch.setattr(allocator, "_malloc_interposed", lambda libc: True)
    monkeypatch.setattr(allocator, "_state", {"malloc": "default", "applied": False, "reason": "not requested"})
    if not _GLIBC:
        pytest.skip("the check runs only where glibc is found")
    assert allocator.reuse_freed_memory() is False
    assert allocator.state()["malloc"] == "default" and "not glibc's" in allocator.state()["reason"]


def test_not_glibc_changes_nothing(monkeypatch):
    monkeypatch.setattr(allocator, "_glibc", lambda: None)
    monkeypatch.setattr(allocator, "_state", {"malloc": "default", "applied": False, "reason": "not requested"})
    assert allocator.reuse_freed_memory() is False
    assert allocator.state() == {"malloc": "default", "applied": False, "reason": "not glibc: setting unavailable"}

"""dscrl.memory.keep_freed_memory: freed tensors' memory is reused instead of page-faulting."""

from __future__ import annotations

import os
import platform
import subprocess
import sys

import pytest

from dscrl.memory import keep_freed_memory

GLIBC = platform.system() == "Linux" and platform.libc_ver()[0] == "glibc"

# Ten exact robustness steps (forward + backward) of the Loop benchmark's spec on 1,024 paths, after
# one warm-up step, and the minor page faults they took: many [1024, 101] tensors of 400 KB.
FAULTS = """
import resource, torch
from dscrl.memory import keep_freed_memory
from dscrl.stl import CirclePredicate, parse
keep_freed_memory()
circles = {"A": ((-0.5, 0.4), 0.25), "B": ((0.5, 0.4), 0.25), "C": ((0.0, -0.45), 0.25),
           "O1": ((0.0, 0.25), 0.15), "O2": ((0.6, -0.4), 0.15)}
phi = parse("G[0,50](F[0,50] A & F[0,50] B & F[0,50] C) & G[0,100] ~O1 & G[0,100] ~O2",
            predicates={n: CirclePredicate(c, r) for n, (c, r) in circles.items()})
paths = torch.randn(1024, 101, 2, generator=torch.Generator().manual_seed(0)).cumsum(1) * 0.05
def step():
    path = paths.clone().requires_grad_(True)
    phi.robustness(path, semantics="exact").sum().backward()
step()
before = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
for _ in range(10):
    step()
print(resource.getrusage(resource.RUSAGE_SELF).ru_minflt - before)
"""


def _faults(keep: bool) -> int:
    env = {**os.environ, "DSCRL_KEEP_FREED_MEMORY": "1" if keep else "0", "OMP_NUM_THREADS": "1"}
    out = subprocess.run([sys.executable, "-c", FAULTS], env=env, capture_output=True, text=True, check=True)
    return int(out.stdout.strip().splitlines()[-1])


@pytest.mark.skipif(not GLIBC, reason="mallopt is glibc's")
def test_freed_tensors_are_reused_without_page_faults():
    # Three tries each. glibc's defaults fault thousands of pages over the ten steps in most tries
    # (its trims and fresh mmaps), but its dynamic mmap threshold can settle early and leave a try
    # with a few hundred; with the setting every try stays low, a few hundred at most on a loaded
    # machine. So: some default try above 100 a step, and no try with the setting above it.
    default = []
    while len(default) < 3 and max(default, default=0) <= 10 * 100:  # one try above is all it asks
        default.append(_faults(keep=False))
    kept = [_faults(keep=True) for _ in range(3)]
    assert max(default) > 10 * 100, default
    assert max(kept) < 10 * 100, kept


def test_bad_thresholds_are_refused_with_their_name():
    with pytest.raises(ValueError, match="trim_threshold"):
        keep_freed_memory(trim_threshold=0)
    with pytest.raises(ValueError, match="mmap_threshold"):
        keep_freed_memory(mmap_threshold=2**40)
    with pytest.raises(ValueError, match="mmap_threshold"):
        keep_freed_memory(mmap_threshold=True)


def test_the_environment_can_switch_it_off(monkeypatch):
    monkeypatch.setenv("DSCRL_KEEP_FREED_MEMORY", "0")
    assert keep_freed_memory() is False

"""Process-wide runtime settings: the allocator keeps freed memory for reuse."""
from __future__ import annotations

import os
import subprocess
import sys

import pytest

# Frees and reallocates a 64 MiB tensor, and prints the minor page faults of ten cycles after twenty (the heap settles
# over the first few). 64 MiB is above glibc's largest dynamic mmap threshold (32 MiB), so by default every such
# block is unmapped on free.
_CYCLES = """
import resource, torch
from robustreach.runtime import keep_freed_memory
took = keep_freed_memory()
def cycle():
    t = torch.empty(16 << 20, dtype=torch.float32)
    t.fill_(1.0)
    del t
for _ in range(20):
    cycle()
before = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
for _ in range(10):
    cycle()
print(took, resource.getrusage(resource.RUSAGE_SELF).ru_minflt - before)
"""
PAGES_PER_CYCLE = (64 << 20) // os.sysconf("SC_PAGE_SIZE")


def _faults(malloc: str | None) -> tuple[bool, int]:
    env = {k: v for k, v in os.environ.items() if k != "ROBUSTREACH_MALLOC"}
    if malloc is not None:
        env["ROBUSTREACH_MALLOC"] = malloc
    out = subprocess.run([sys.executable, "-c", _CYCLES], env=env, capture_output=True, text=True, check=True)
    took, faults = out.stdout.split()
    return took == "True", int(faults)


def test_kept_memory_is_reused_without_page_faults_and_the_default_faults_every_cycle():
    took, kept = _faults(None)
    if not took:
        pytest.skip("not glibc: mallopt is not available, the allocator is left alone")
    left_alone, default = _faults("default")
    assert not left_alone
    assert kept < 0.05 * PAGES_PER_CYCLE  # the settled cycles reuse the pages they freed
    assert default > 9 * PAGES_PER_CYCLE  # glibc's default maps fresh zeroed pages every cycle

"""Shared test set-up: offline logging, thread counts, and the crafted-checkpoint payload."""
import contextlib
import os
from pathlib import Path

import pytest
import torch

os.environ.setdefault("WANDB_MODE", "offline")
os.environ.setdefault("WANDB_SILENT", "true")
torch.set_num_threads(min(2, os.cpu_count() or 1))


@contextlib.contextmanager
def torch_threads(count: int):
    """Run with ``count`` torch threads, then restore: tiny problems are dominated by per-op overhead, and a
    second thread on a shared 2-core machine only adds contention (measured 20-40x slower at times)."""
    before = torch.get_num_threads()
    torch.set_num_threads(count)
    try:
        yield
    finally:
        torch.set_num_threads(before)


@pytest.fixture
def one_thread():
    """One torch thread for one test."""
    with torch_threads(1):
        yield


@pytest.fixture(scope="module")
def one_thread_module():
    """One torch thread for a whole module (module-scoped fixtures can depend on it)."""
    with torch_threads(1):
        yield


class CodePayload:
    """Unpickling it writes ``marker``: what an attacker's checkpoint would do (loaders must never run it)."""

    def __init__(self, marker: Path) -> None:
        self.marker = str(marker)

    def __reduce__(self):
        return (exec, (f"open({self.marker!r}, 'w').write('ran')",))


@pytest.fixture
def code_payload():
    """The :class:`CodePayload` class, for tests that craft malicious checkpoints."""
    return CodePayload

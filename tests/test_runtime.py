"""Process-wide runtime settings: the allocator keeps freed memory for reuse; a compiled helper falls back to eager."""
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


def test_a_helper_whose_compilation_fails_runs_eagerly_with_a_warning(monkeypatch):
    import torch

    from robustreach.runtime import compiled_or_eager

    calls = []

    def broken_compile(fn, **kw):
        def compiled(*args):
            calls.append("compiled")
            raise RuntimeError("inductor cannot lower this")
        return compiled

    monkeypatch.setattr(torch, "compile", broken_compile)
    double = compiled_or_eager(lambda x: 2 * x, "doubler")
    with pytest.warns(UserWarning, match="doubler failed"):
        assert double(torch.tensor(3.0)) == 6.0
    assert double(torch.tensor(4.0)) == 8.0 and calls == ["compiled"]  # the compiled form is not tried again


def test_a_helper_that_compiles_keeps_running_compiled(monkeypatch):
    import torch

    from robustreach.runtime import compiled_or_eager

    calls = []

    def counting_compile(fn, **kw):
        def compiled(*args):
            calls.append("compiled")
            return fn(*args)
        return compiled

    monkeypatch.setattr(torch, "compile", counting_compile)
    f = compiled_or_eager(lambda x: torch.sin(x) * 2, "sine")
    x = torch.linspace(0, 1, 5)
    assert torch.allclose(f(x), torch.sin(x) * 2) and torch.allclose(f(x + 1), torch.sin(x + 1) * 2)
    assert calls == ["compiled", "compiled"]


def test_persistent_inductor_cache_respects_the_users_choice_and_serves_every_compiled_helper(monkeypatch, tmp_path):
    import torch

    from robustreach.runtime import compiled_or_eager, use_persistent_inductor_cache

    monkeypatch.setenv("TORCHINDUCTOR_CACHE_DIR", str(tmp_path / "mine"))
    assert use_persistent_inductor_cache() == str(tmp_path / "mine")
    monkeypatch.delenv("TORCHINDUCTOR_CACHE_DIR")
    monkeypatch.setenv("ROBUSTREACH_CACHE_DIR", str(tmp_path / "rr"))
    assert use_persistent_inductor_cache() == str(tmp_path / "rr" / "inductor")
    monkeypatch.delenv("TORCHINDUCTOR_CACHE_DIR")
    monkeypatch.setattr(torch, "compile", lambda fn, **kw: fn)
    compiled_or_eager(lambda x: x, "identity")  # a neural loss or rollout step, not only a grid step
    assert os.environ["TORCHINDUCTOR_CACHE_DIR"] == str(tmp_path / "rr" / "inductor")


# Takes the matmul choice, then prints it, whether a second call agrees, the precision flag, and the relative errors
# against float64 of an odd-shaped product and of a linear layer's weight gradient.
_MATMUL = """
import torch
from robustreach.runtime import fast_fp32_matmul
on = fast_fp32_matmul()
g = torch.Generator().manual_seed(1)
a, w = torch.randn(300, 77, generator=g), torch.randn(77, 130, generator=g)
def rel(x, y):
    return float((x.double() - y).norm() / y.norm())
wf = w.clone().requires_grad_(True)
wd = w.double().requires_grad_(True)
torch.tanh(a @ wf).sum().backward()
torch.tanh(a.double() @ wd).sum().backward()
print(on, fast_fp32_matmul() == on, torch.backends.mkldnn.matmul.fp32_precision, rel(a @ w, a.double() @ w.double()),
      rel(wf.grad, wd.grad))
"""


@pytest.mark.parametrize("mode", ["auto", "blas"])
def test_the_onednn_matmul_is_taken_only_where_float32_exact_and_the_blas_when_asked(mode):
    env = {**os.environ, "ROBUSTREACH_FP32_MATMUL": mode}
    out = subprocess.run([sys.executable, "-c", _MATMUL], env=env, capture_output=True, text=True, check=True)
    on, same, precision, product_error, gradient_error = out.stdout.split()
    assert same == "True" and float(product_error) < 1e-5 and float(gradient_error) < 1e-5
    assert (on == "True") == (precision == "bf16")  # the flag that sends float32 matmuls to oneDNN
    if mode == "blas":
        assert on == "False" and precision != "bf16"

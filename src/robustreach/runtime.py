"""Process-wide runtime helpers for the commands and studies: torch threads, Lightning loggers and Trainer
arguments. The config sections themselves live in :mod:`robustreach.config` (plain dataclasses, light to
import); this module imports torch and Lightning only inside the function that needs them.

It imports nothing from robustreach (the config sections are described by the protocols below), so the
config module can re-export these names without an import circle.
"""
from __future__ import annotations

import functools
import os
from pathlib import Path
from typing import Any, Protocol


class LoggerSettings(Protocol):
    """What :func:`make_logger` reads (``robustreach.config.LoggerConfig``)."""

    kind: str
    project: str
    save_dir: str
    name: str | None
    offline: bool


class TrainerSettings(Protocol):
    """What :func:`trainer_kwargs` reads (``robustreach.config.TrainerConfig``)."""

    accelerator: str
    devices: int | str
    strategy: str
    num_nodes: int
    precision: str
    progress_bar: bool
    default_root_dir: str
    deterministic: bool


def make_logger(cfg: LoggerSettings, run_name: str) -> Any:
    """A Lightning logger that never needs the network (wandb offline unless the user opts in).

    Returns ``False`` for ``kind: none`` (Lightning's "no logger").
    """
    name = cfg.name or run_name
    if cfg.kind == "none":
        return False
    Path(cfg.save_dir).mkdir(parents=True, exist_ok=True)
    if cfg.kind == "csv":
        from lightning.pytorch.loggers import CSVLogger
        return CSVLogger(cfg.save_dir, name=name)
    if cfg.kind == "tensorboard":
        from lightning.pytorch.loggers import TensorBoardLogger
        return TensorBoardLogger(cfg.save_dir, name=name)
    if cfg.kind != "wandb":
        raise ValueError(f"logger.kind: unknown logger {cfg.kind!r}; known: wandb, csv, tensorboard, none")
    from lightning.pytorch.loggers import WandbLogger
    if cfg.offline:  # set before wandb starts: it reads the mode from the environment
        os.environ.setdefault("WANDB_MODE", "offline")
    os.environ.setdefault("WANDB_SILENT", "true")
    return WandbLogger(project=cfg.project, name=name, save_dir=cfg.save_dir, offline=cfg.offline)


def trainer_kwargs(cfg: TrainerSettings, logger_cfg: LoggerSettings, run_name: str) -> dict[str, Any]:
    """Keyword arguments for ``lightning.pytorch.Trainer`` from the two config sections."""
    return dict(accelerator=cfg.accelerator, devices=cfg.devices, strategy=cfg.strategy, num_nodes=cfg.num_nodes,
                precision=cfg.precision, enable_progress_bar=cfg.progress_bar, default_root_dir=cfg.default_root_dir,
                deterministic=cfg.deterministic, logger=make_logger(logger_cfg, run_name), enable_model_summary=False)


def quiet_lightning() -> None:
    """Silence Lightning's per-fit banners (GPU/TPU availability, tips) in loops of many small fits."""
    import logging
    import warnings

    for name in ("lightning.pytorch", "lightning.fabric", "pytorch_lightning"):
        logging.getLogger(name).setLevel(logging.WARNING)
    warnings.filterwarnings("ignore", message=r".*LeafSpec.*")
    warnings.filterwarnings("ignore", message=r".*does not have many workers.*")


# glibc's mallopt parameters (malloc.h)
_M_TRIM_THRESHOLD, _M_TOP_PAD, _M_MMAP_THRESHOLD = -1, -2, -3


def keep_freed_memory(mmap_threshold_mib: int = 256, trim_threshold_mib: int = 512, top_pad_mib: int = 64) -> bool:
    """Make glibc's malloc keep freed blocks for reuse instead of handing them back to the kernel.

    By default glibc serves blocks above a few MiB with ``mmap`` and unmaps them on ``free``, and trims the heap's
    free top. A training step's temporaries (a few MiB each, torch's CPU allocator does not cache) then fault in
    fresh zeroed pages at every step: on the TurtleBot fit 8.3 million page faults and 22 s of system time in 600
    steps (``scripts/bench_turtlebot.py --steps 600``). With blocks up to ``mmap_threshold_mib`` taken from the heap
    and up to ``trim_threshold_mib`` of free top kept, freed memory is reused (the same 600 steps: 0.76 million
    faults, 2.6 s; the whole 4,000-step fit 13% faster). The cost is resident memory, since freed blocks stay
    mapped: up to 0.6 GiB more peak in the runs measured (README, Benchmarks). Returns whether the settings took
    (glibc only; elsewhere nothing changes). ``ROBUSTREACH_MALLOC=default`` in the environment leaves the
    allocator alone.
    """
    if os.environ.get("ROBUSTREACH_MALLOC", "").lower() == "default":
        return False
    import ctypes

    try:
        mallopt = ctypes.CDLL(None).mallopt
    except (AttributeError, OSError):  # not glibc (macOS, musl without mallopt, Windows)
        return False
    mallopt.argtypes, mallopt.restype = [ctypes.c_int, ctypes.c_int], ctypes.c_int
    settings = ((_M_MMAP_THRESHOLD, mmap_threshold_mib), (_M_TRIM_THRESHOLD, trim_threshold_mib),
                (_M_TOP_PAD, top_pad_mib))
    return all(mallopt(param, mib << 20) == 1 for param, mib in settings)


def set_threads(threads: int | None = None) -> int:
    """Use every core for intra-op work and one inter-op thread, keep freed memory for reuse
    (:func:`keep_freed_memory`) and take the faster float32 matmul (:func:`fast_fp32_matmul`); returns the
    thread count.

    ``threads`` wins, then the ``ROBUSTREACH_THREADS`` environment variable, then ``os.cpu_count()``.
    """
    import torch

    keep_freed_memory()

    n = threads or int(os.environ.get("ROBUSTREACH_THREADS", 0) or 0) or (os.cpu_count() or 1)
    torch.set_num_threads(n)
    try:
        torch.set_num_interop_threads(1)
    except RuntimeError:  # already set once in this process
        pass
    fast_fp32_matmul()
    return n


@functools.cache
def fast_fp32_matmul() -> bool:
    """Run float32 CPU matmuls through oneDNN where that is float32-exact and faster than the default BLAS;
    returns whether it does. Once a process (later calls return the first answer).

    torch sends a float32 CPU matmul to oneDNN only when ``torch.backends.mkldnn.matmul.fp32_precision`` is
    ``"bf16"``; oneDNN may then compute in bfloat16 (CPUs with AMX do), or keep float32 (this project's AMD
    EPYC, avx512_bf16 without AMX: relative error 2.0e-7 both ways). So the switch is probed, not assumed: it
    is kept only if probe products of a network's shapes stay within 1e-5 of float64 (bfloat16 is off by ~3e-3)
    and the hidden layer's runs at least 10% faster than the BLAS one. Measured on that EPYC, two threads: a
    4,096 x 128 by 128 x 128 product 1.23 ms with MKL against 0.56 ms with oneDNN; a 4 x 128 MLP step with its input gradient and the double
    backward 45.7 against 29.4 ms, gradients equal to 8e-7. ``ROBUSTREACH_FP32_MATMUL=blas`` keeps the BLAS.
    """
    import time

    import torch

    backend = getattr(torch.backends, "mkldnn", None)
    if (os.environ.get("ROBUSTREACH_FP32_MATMUL", "auto") == "blas" or backend is None
            or not backend.is_available() or not hasattr(backend, "matmul")):
        return False
    g = torch.Generator().manual_seed(0)
    a, w = torch.randn(2048, 128, generator=g), torch.randn(128, 128, generator=g)
    # The error is checked on a network's shapes (hidden, a narrow input layer, a weight gradient's long sum).
    shapes = [(a, w), (torch.randn(512, 7, generator=g), torch.randn(7, 128, generator=g)), (a.t(), a[:, :64])]
    probes = [(x, y, x.double() @ y.double()) for x, y in shapes]  # each float64 product once

    def error_and_time() -> tuple[float, float]:
        error = max(float(((x @ y).double() - exact).norm() / exact.norm()) for x, y, exact in probes)
        best = float("inf")
        for _ in range(5):
            start = time.perf_counter()
            for _ in range(8):
                a @ w
            best = min(best, time.perf_counter() - start)
        return error, best

    before = backend.matmul.fp32_precision
    _, blas_s = error_and_time()
    try:
        backend.matmul.fp32_precision = "bf16"
        error, onednn_s = error_and_time()
    except (RuntimeError, ValueError):  # a build or CPU that refuses the mode
        backend.matmul.fp32_precision = before
        return False
    if not (error < 1e-5 and onednn_s < 0.9 * blas_s):
        backend.matmul.fp32_precision = before
        return False
    return True


def cache_dir() -> Path:
    """robustreach's per-user cache directory (compiled kernels, the inductor cache): ``ROBUSTREACH_CACHE_DIR``,
    else ``$XDG_CACHE_HOME/robustreach``, else ``~/.cache/robustreach``."""
    if os.environ.get("ROBUSTREACH_CACHE_DIR"):
        return Path(os.environ["ROBUSTREACH_CACHE_DIR"])
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return Path(base) / "robustreach"


def use_persistent_inductor_cache() -> str:
    """Point inductor's cache at ``<robustreach cache>/inductor`` unless the user chose one (the default
    lives in /tmp, which a reboot empties: every boot would pay the cold compile again). Every compile in
    robustreach (grid steps, the neural losses and rollouts) goes through here."""
    if "TORCHINDUCTOR_CACHE_DIR" not in os.environ:
        os.environ["TORCHINDUCTOR_CACHE_DIR"] = str(cache_dir() / "inductor")
    return os.environ["TORCHINDUCTOR_CACHE_DIR"]


def compiled_or_eager(fn: Any, what: str) -> Any:
    """``torch.compile(fn)``, falling back to ``fn`` itself (with a warning) if its first call fails to compile.

    For helpers whose compiled form is only a speed-up: a user's failure function or model that dynamo or inductor
    cannot handle then costs time, not the run.
    """
    import warnings

    import torch

    use_persistent_inductor_cache()
    compiled = torch.compile(fn)
    state = {"fn": None}

    def call(*args: Any) -> Any:
        if state["fn"] is not None:
            return state["fn"](*args)
        try:
            out = compiled(*args)
        except Exception as err:  # noqa: BLE001  (dynamo and inductor raise many types)
            warnings.warn(f"torch.compile of the {what} failed ({type(err).__name__}: {err}); running it eagerly")
            state["fn"] = fn
            return fn(*args)
        state["fn"] = compiled
        return out

    return call


__all__ = ["LoggerSettings", "TrainerSettings", "make_logger", "trainer_kwargs", "quiet_lightning", "keep_freed_memory",
           "compiled_or_eager", "cache_dir", "use_persistent_inductor_cache", "fast_fp32_matmul",
           "set_threads"]

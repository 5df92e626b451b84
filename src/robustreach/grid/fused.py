"""The fused CPU step: a small C kernel (:mod:`.fused_source`) built once with the system C compiler.

Why: on a CPU the eager torch step launches some 100 small kernels per Runge-Kutta stage, and
``torch.compile`` costs seconds per process even with a warm cache (dynamo traces the step every time).
This kernel computes a whole stage in two passes over the grid, needs no torch at all, compiles in
about a second (no C++ headers) and is cached on disk, so a later process only loads it (milliseconds).

Cache: ``$ROBUSTREACH_CACHE_DIR``, else ``$XDG_CACHE_HOME/robustreach``, else ``~/.cache/robustreach``;
the file name hashes the source, the flags, the compiler and the CPU (``-march=native`` code must not run
on another CPU sharing the home directory). The build writes to a temporary name and renames it, so
concurrent processes never load a half-written library.
"""
from __future__ import annotations

import ctypes
import hashlib
import os
import platform
import shutil
import subprocess
import threading
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Sequence

import torch
from torch import Tensor

from ..runtime import cache_dir
from .fused_source import source

SCHEME_IDS = {"first_order": 0, "eno2": 1, "eno3": 2, "weno3": 3, "weno5": 4}
BOUNDARY_IDS = {"linear": 0, "constant": 1, "away": 2}  # fused_source.map_diff
# -ffp-contract=off: no fused multiply-adds, so the kernel rounds as torch does. GCC: -O2 with the dynamic
# vectoriser cost model runs as fast as -O3 here and builds in a third of the time (0.5 s against 1.6 s).
COMMON_FLAGS = ("-march=native", "-std=c11", "-ffp-contract=off", "-fPIC", "-shared")
GCC_FLAGS = ("-O2", "-fvect-cost-model=dynamic")
OTHER_FLAGS = ("-O3",)
BUILD_VERSION = "2"  # part of the cache key: bump when the flags change
SUFFIX = {"float32": "f32", "float64": "f64"}
MAX_DIMS = 16
POINTS_PER_THREAD = 50_000
_LOCK = threading.Lock()
_LOADED: dict[str, ctypes.CDLL] = {}


def _compiler() -> str | None:
    return os.environ.get("CC") or shutil.which("cc") or shutil.which("gcc") or shutil.which("clang")


def _cpu_tag() -> str:
    """What ``-march=native`` depends on: the CPU model and its feature flags (Linux), else the platform."""
    try:
        with open("/proc/cpuinfo") as fh:
            lines = [ln for ln in fh if ln.startswith(("model name", "flags"))][:2]
        return "".join(lines)
    except OSError:
        return platform.processor() + platform.machine()


def _flags(cc: str) -> tuple[str, ...]:
    try:
        banner = subprocess.run([cc, "--version"], capture_output=True, text=True, timeout=30).stdout
    except (OSError, subprocess.SubprocessError):
        banner = ""
    gcc = ("gcc" in banner.lower() or "free software foundation" in banner.lower()) and "clang" not in banner.lower()
    return (*(GCC_FLAGS if gcc else OTHER_FLAGS), *COMMON_FLAGS)


def library_path(dtype: str = "float32") -> Path | None:
    """Where the kernel for this precision, CPU and compiler lives (None: no C compiler)."""
    cc = _compiler()
    if cc is None:
        return None
    key = hashlib.sha256("\0".join([source(dtype), BUILD_VERSION, cc, _cpu_tag()]).encode()).hexdigest()[:20]
    return cache_dir() / "fused" / f"rr_fused_{dtype}_{key}.so"


def is_cached(dtype: str = "float32") -> bool:
    """Whether a later :func:`load` only loads (no build)."""
    path = library_path(dtype)
    return path is not None and (str(path) in _LOADED or path.exists())


def load(dtype: str = "float32", build: bool = True) -> ctypes.CDLL:
    """The kernel library for ``dtype``, built first if needed (and allowed); RuntimeError when it cannot be."""
    path = library_path(dtype)
    if path is None:
        raise RuntimeError("no C compiler found (set CC, or install cc/gcc/clang)")
    with _LOCK:
        if str(path) in _LOADED:
            return _LOADED[str(path)]
        if not path.exists():
            if not build:
                raise RuntimeError(f"the fused kernel is not built yet ({path})")
            _build(path, dtype)
        lib = ctypes.CDLL(str(path))
        suffix = SUFFIX[dtype]
        derivs, update = getattr(lib, f"rr_derivs_{suffix}"), getattr(lib, f"rr_update_{suffix}")
        derivs.argtypes = [ctypes.c_void_p, ctypes.c_void_p, ctypes.c_void_p, ctypes.c_int64, ctypes.c_int64]
        update.argtypes = derivs.argtypes + [ctypes.c_void_p]
        derivs.restype = update.restype = ctypes.c_int
        _LOADED[str(path)] = lib
        return lib


def _build(path: Path, dtype: str) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f"{path.stem}.{os.getpid()}.{threading.get_ident()}.tmp.so")
    cc = _compiler()
    cmd = [cc, *_flags(cc), "-x", "c", "-", "-o", str(tmp), "-lm"]
    try:
        proc = subprocess.run(cmd, input=source(dtype), capture_output=True, text=True)
        if proc.returncode != 0:
            raise RuntimeError(f"building the fused kernel failed: {' '.join(cmd)}\n{proc.stderr.strip()[-2000:]}")
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)


class FusedStep:
    """One TVD-RK step ``V -> min(RK(V), l)`` on a CPU grid through the C kernel.

    Inputs are the solver's: fields on the nodes ``(N, n[, m])``, ``alpha`` broadcastable to
    ``(n, *shape)`` (global: ``(n, 1, ...)``), the failure values ``l`` (grid shape). Buffers are
    allocated once; :meth:`__call__` returns one of them, so a caller keeping a value across steps clones it.
    """

    def __init__(self, shape: Sequence[int], spacing: Sequence[float], periodic: Sequence[bool], f1: Tensor,
                 f2: Tensor, D1: Tensor, D2: Tensor, alpha: Tensor, u_lo: Tensor, u_hi: Tensor, failure: Tensor,
                 upwind: str, boundary: str, weights: Sequence[float], tube: bool, threads: int = 1) -> None:
        n, m, N = len(shape), f2.shape[-1], int(failure.numel())
        if n > MAX_DIMS or m > MAX_DIMS:
            raise ValueError(f"the fused step supports up to {MAX_DIMS} state and control dimensions")
        dtype = failure.dtype
        name = {torch.float32: "float32", torch.float64: "float64"}[dtype]
        lib = load(name)
        self._derivs = getattr(lib, f"rr_derivs_{SUFFIX[name]}")
        self._update = getattr(lib, f"rr_update_{SUFFIX[name]}")
        self.shape, self.weights = tuple(shape), tuple(weights)
        # Structure-of-arrays copies: component-major, so every inner loop runs over contiguous nodes.
        self.f1, self.D1 = f1.T.contiguous(), D1.T.contiguous()
        self.f2, self.D2 = f2.permute(1, 2, 0).contiguous(), D2.permute(1, 2, 0).contiguous()
        local = alpha.numel() > n
        self.alpha = alpha.reshape(n, N).contiguous() if local else None
        self.failure = failure.contiguous()
        nz = lambda t: [int(bool(x)) for x in (t != 0).flatten(1).any(1).tolist()]  # noqa: E731
        ints = [n, m, SCHEME_IDS[upwind], BOUNDARY_IDS[boundary], int(tube), int(local), *shape,
                *[int(p) for p in periodic], *nz(self.f1), *nz(self.D1), *nz(self.f2.reshape(n * m, N)),
                *nz(self.D2.reshape(n * m, N))]
        self._ints = (ctypes.c_int64 * len(ints))(*ints)
        alpha_g = alpha.reshape(-1).tolist() if not local else [0.0] * n
        doubles = [1.0, 0.0, *[1.0 / h for h in spacing], *u_lo.tolist(), *u_hi.tolist(), *alpha_g]
        self._doubles = (ctypes.c_double * len(doubles))(*doubles)
        self._buffers = [torch.empty(N, dtype=dtype) for _ in range(3)]
        self.pm, self.pp = torch.empty(n * N, dtype=dtype), torch.empty(n * N, dtype=dtype)
        fixed = [self.pm, self.pp, self.f1, self.f2, self.D1, self.D2]
        self._fixed = [t.data_ptr() for t in fixed] + [self.alpha.data_ptr() if local else None]
        self._ptrs = (ctypes.c_void_p * 11)()
        # Threads split each pass by the coordinate along axis 0 (a 1-D grid runs on one thread); below
        # ~50k nodes a stage is too short to repay waking the workers twice.
        count = max(1, min(int(threads), shape[0] if n > 1 else 1, N // POINTS_PER_THREAD))
        edges = [round(k * shape[0] / count) for k in range(count + 1)] if n > 1 else [0, 1]
        self._ranges = [(a, b) for a, b in zip(edges[:-1], edges[1:]) if b > a]
        self._pool = ThreadPoolExecutor(len(self._ranges) - 1) if len(self._ranges) > 1 else None
        self._diag = [(ctypes.c_double * 2)() for _ in self._ranges]

    def _run(self, fn, last: bool) -> None:
        args = (self._ints, self._doubles, self._ptrs)
        if self._pool is None:
            a, b = self._ranges[0]
            status = [fn(*args, a, b, *((self._diag[0],) if fn is self._update else ()))]
        else:
            jobs = [self._pool.submit(fn, *args, a, b, *((d,) if fn is self._update else ()))
                    for (a, b), d in zip(self._ranges[1:], self._diag[1:])]
            a, b = self._ranges[0]
            status = [fn(*args, a, b, *((self._diag[0],) if fn is self._update else ()))] + [j.result() for j in jobs]
        if any(status):
            raise MemoryError("the fused kernel could not allocate its work buffer")

    def __call__(self, v: Tensor, h: float) -> tuple[Tensor, float, float]:
        """One step of ``h`` from ``v`` (flat or grid-shaped, contiguous): ``(new V, max rise, max |change|)``."""
        v = v.reshape(-1)
        scratch = [b for b in self._buffers if b.data_ptr() != v.data_ptr()][:2]
        self._doubles[1] = h
        w = v
        for k, b in enumerate(self.weights):
            out = scratch[k % 2]
            last = k == len(self.weights) - 1
            self._doubles[0] = b
            self._ptrs[0], self._ptrs[1], self._ptrs[2] = w.data_ptr(), v.data_ptr(), out.data_ptr()
            for j, p in enumerate(self._fixed):
                self._ptrs[3 + j] = p
            self._ptrs[10] = self.failure.data_ptr() if last else None
            self._run(self._derivs, last)
            self._run(self._update, last)
            w = out
        rise = max(d[0] for d in self._diag)
        change = max(d[1] for d in self._diag)
        return w.reshape(self.shape), rise, change

    def close(self) -> None:
        if self._pool is not None:
            self._pool.shutdown()

"""The control-affine system abstraction every stage of the pipeline shares."""
from __future__ import annotations

import dataclasses
import math
from abc import ABC, abstractmethod
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Sequence

import numpy as np

from ..integrators import rk4_step
from .failure import FailureSet

HOLD_SUBSTEP = 0.01  # s: the longest sub-step of ControlAffineSystem.hold (the authors' simulator step)

if TYPE_CHECKING:
    import torch
    from torch import Tensor


def _as_tuple(values: Sequence[float] | float, length: int | None = None) -> tuple[float, ...]:
    if isinstance(values, (int, float)):
        if length is None:
            raise ValueError("a scalar bound needs a known dimension")
        return (float(values),) * length
    return tuple(float(v) for v in values)


def _box_tensors(lo: tuple[float, ...], hi: tuple[float, ...], device: torch.device | str | None,
                 dtype: torch.dtype | None) -> tuple[Tensor, Tensor]:
    import torch  # here, not at module level: the grid filter's start-up never needs torch

    dtype = torch.float32 if dtype is None else dtype
    return torch.tensor(lo, device=device, dtype=dtype), torch.tensor(hi, device=device, dtype=dtype)


@dataclass(frozen=True)
class ControlBox:
    """The box ``[lo, hi]`` of admissible controls; it must contain 0 (the closed-form game needs it)."""

    lo: tuple[float, ...]
    hi: tuple[float, ...]

    def __post_init__(self) -> None:
        object.__setattr__(self, "lo", _as_tuple(self.lo))
        object.__setattr__(self, "hi", _as_tuple(self.hi))
        if len(self.lo) != len(self.hi):
            raise ValueError(f"control bounds differ in length: lo={self.lo}, hi={self.hi}")
        for j, (a, b) in enumerate(zip(self.lo, self.hi)):
            if not a <= 0.0 <= b:
                raise ValueError(f"control box must contain 0: component {j} is [{a}, {b}]")

    @property
    def dim(self) -> int:
        return len(self.lo)

    def tensors(self, device: torch.device | str | None = None, dtype: torch.dtype | None = None) -> tuple[Tensor, Tensor]:
        """``(lo, hi)`` as tensors of shape ``(m,)`` (``dtype`` defaults to float32)."""
        return _box_tensors(self.lo, self.hi, device, dtype)

    def sample(self, count: int, generator: torch.Generator | None = None) -> Tensor:
        """Uniform random controls, shape ``(count, m)``."""
        import torch

        lo, hi = self.tensors()
        return lo + (hi - lo) * torch.rand(count, self.dim, generator=generator)


@dataclass(frozen=True)
class StateDomain:
    """An axis-aligned state box; periodic dimensions wrap to ``[lo, hi)``."""

    lo: tuple[float, ...]
    hi: tuple[float, ...]
    periodic: tuple[bool, ...] = field(default=())
    names: tuple[str, ...] = field(default=())

    def __post_init__(self) -> None:
        lo, hi = _as_tuple(self.lo), _as_tuple(self.hi)
        object.__setattr__(self, "lo", lo)
        object.__setattr__(self, "hi", hi)
        periodic = tuple(bool(p) for p in self.periodic) or (False,) * len(lo)
        object.__setattr__(self, "periodic", periodic)
        names = tuple(self.names) or tuple(f"x{i}" for i in range(len(lo)))
        object.__setattr__(self, "names", names)
        if not len(lo) == len(hi) == len(periodic) == len(names):
            raise ValueError("domain lo, hi, periodic and names must have one entry per state dimension")
        for i, (a, b) in enumerate(zip(lo, hi)):
            if not b > a:
                raise ValueError(f"domain dimension {i} ({names[i]}) is empty: [{a}, {b}]")

    @property
    def dim(self) -> int:
        return len(self.lo)

    def tensors(self, device: torch.device | str | None = None, dtype: torch.dtype | None = None) -> tuple[Tensor, Tensor]:
        """``(lo, hi)`` as tensors of shape ``(n,)`` (``dtype`` defaults to float32)."""
        return _box_tensors(self.lo, self.hi, device, dtype)

    def wrap(self, x: Tensor) -> Tensor:
        """Map periodic coordinates into ``[lo, hi)``; other coordinates are left alone."""
        if not any(self.periodic):
            return x
        import torch

        lo, hi = self.tensors(x.device, x.dtype)
        mask = torch.tensor(self.periodic, device=x.device)
        wrapped = lo + torch.remainder(x - lo, hi - lo)
        return torch.where(mask, wrapped, x)

    def wrap_np(self, x: np.ndarray) -> np.ndarray:
        """:meth:`wrap` for a float64 numpy batch ``(B, n)`` (the failure functions' numpy twins use it)."""
        if not any(self.periodic):
            return x
        lo, hi = np.asarray(self.lo), np.asarray(self.hi)
        return np.where(np.asarray(self.periodic), lo + np.remainder(x - lo, hi - lo), x)

    def contains(self, x: Tensor) -> Tensor:
        """Boolean ``(B,)``: inside the box in every non-periodic dimension."""
        import torch

        lo, hi = self.tensors(x.device, x.dtype)
        mask = torch.tensor(self.periodic, device=x.device)
        inside = (x >= lo) & (x <= hi)
        return (inside | mask).all(dim=-1)

    def sample(self, count: int, generator: torch.Generator | None = None) -> Tensor:
        """Uniform random states, shape ``(count, n)``."""
        import torch

        lo, hi = self.tensors()
        return lo + (hi - lo) * torch.rand(count, self.dim, generator=generator)


class ControlAffineSystem(ABC):
    """``xdot = f1(x) + f2(x) u`` with a control box, a state domain and a failure function.

    Subclasses implement :meth:`f1`, :meth:`f2` and :meth:`failure` on batched tensors ``(B, n)``
    (or derive from :class:`FailureSetSystem` and build the failure from primitives).
    ``failure(x) < 0`` exactly on the failure set (a signed distance is best).
    """

    name: str = "system"
    controls: ControlBox
    domain: StateDomain
    known_dynamics: bool = True
    """False for a declared system: ``f1``/``f2`` are unknown, only learned bounds apply (``truth`` is refused)."""

    def kinematic_rows(self) -> dict[int, int]:
        """Rows of ``xdot`` known exactly: ``{i: j}`` means ``xdot_i = x_j`` (no learning, no uncertainty)."""
        return {}

    @property
    def state_dim(self) -> int:
        return self.domain.dim

    @property
    def control_dim(self) -> int:
        return self.controls.dim

    @abstractmethod
    def f1(self, x: Tensor) -> Tensor:
        """Drift, shape ``(B, n)``."""

    @abstractmethod
    def f2(self, x: Tensor) -> Tensor:
        """Control matrix, shape ``(B, n, m)``."""

    @abstractmethod
    def failure(self, x: Tensor) -> Tensor:
        """Failure function ``l(x)``, shape ``(B,)``; negative exactly on the failure set."""

    def failure_np(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``l(x)`` ``(B,)`` and ``grad l(x)`` ``(B, n)`` for a float64 numpy batch ``(B, n)``, without a graph.

        The filter's hot path calls this once a state. This default differentiates :meth:`failure` by
        autograd in float64 (exact, but torch's per-call overhead). :class:`FailureSetSystem` overrides it
        with the closed form of its failure primitives (one formula for torch and numpy), which
        ``tests/test_neural_numpy.py`` checks against this autograd reference on random states. At kinks
        the closed form follows autograd's conventions (``d|t|/dt = 0`` at 0, ties of a minimum share
        the gradient equally).
        """
        import torch

        with torch.enable_grad():
            xt = torch.as_tensor(np.asarray(x, dtype=np.float64)).clone().requires_grad_(True)
            l = self.failure(xt)
            grad = torch.autograd.grad(l.sum(), xt)[0] if l.requires_grad else torch.zeros_like(xt)
        return l.detach().numpy(), grad.numpy()

    def failure_parts(self, x: Tensor) -> Tensor:
        """The failure function as the parts it is the minimum of, ``(B, K)``: ``l = min_k parts_k``.

        This default is one part, ``l`` itself. Systems whose ``l`` is a minimum of margins (keep-in
        bounds, obstacles, product copies) override it; the neural solver's ``heads="parts"`` gives each
        part its own output (:class:`~robustreach.neural.networks.ValueNetwork`).
        """
        return self.failure(x).unsqueeze(-1)

    def failure_parts_np(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """:meth:`failure_parts` ``(B, K)`` and their gradients ``(B, K, n)`` for a float64 numpy batch."""
        l, g = self.failure_np(x)
        return l[:, None], g[:, None, :]

    def dynamics(self, x: Tensor, u: Tensor) -> Tensor:
        """``f1(x) + f2(x) u``, shape ``(B, n)``."""
        import torch

        return self.f1(x) + torch.einsum("bnm,bm->bn", self.f2(x), u)

    def step(self, x: Tensor, u: Tensor, dt: float, generator: torch.Generator | None = None) -> Tensor:
        """One simulator step (forward Euler, as the authors' data collection); periodic dims wrapped."""
        return self.domain.wrap(x + dt * self.dynamics(x, u))

    def hold(self, x: Tensor, u: Tensor, dt: float, generator: torch.Generator | None = None,
             max_step: float = HOLD_SUBSTEP) -> Tensor:
        """The state after holding ``u`` for ``dt`` (zero-order hold: a plant sampled every ``dt``).

        RK4 sub-steps of at most ``max_step`` on :meth:`dynamics`. A system with its own simulator (one that
        overrides :meth:`step`: process noise, a lag) is held with sub-steps of that simulator instead. Not
        :meth:`step` itself at ``dt``: forward Euler over a whole hold of 0.05-0.1 s is a different plant.
        """
        if not (dt > 0 and max_step > 0):
            raise ValueError(f"need dt > 0 and max_step > 0, got dt={dt}, max_step={max_step}")
        count = max(1, math.ceil(dt / max_step - 1e-9))
        h = dt / count
        own = type(self).step is not ControlAffineSystem.step
        for _ in range(count):
            x = self.step(x, u, h, generator) if own else self.domain.wrap(rk4_step(lambda z: self.dynamics(z, u), x, h))
        return x

    def describe(self) -> dict:
        """A JSON-able identity of the system, stored in checkpoints to catch mismatches and to rebuild it
        (:func:`robustreach.systems.rebuild_system`). A class from outside robustreach also records its
        import path (``"import": "pkg.module:Class"``)."""
        desc = {"name": self.name, "state_dim": self.state_dim, "control_dim": self.control_dim,
                "controls": {"lo": list(self.controls.lo), "hi": list(self.controls.hi)},
                "domain": {"lo": list(self.domain.lo), "hi": list(self.domain.hi),
                           "periodic": list(self.domain.periodic), "names": list(self.domain.names)},
                "params": self.params()}
        cls = type(self)
        if not cls.__module__.startswith("robustreach."):
            desc["import"] = f"{cls.__module__}:{cls.__qualname__}"
        return desc

    def params(self) -> dict:
        """The constructor constants (``make_system(name, **params)`` rebuilds the system)."""
        if dataclasses.is_dataclass(self):
            return {f.name: getattr(self, f.name) for f in dataclasses.fields(self) if f.init}
        return {}



class FailureSetSystem(ControlAffineSystem):
    """A system whose failure function is a :class:`~robustreach.systems.failure.FailureSet`.

    ``failure`` (torch) and ``failure_np`` (closed-form float64 value and gradient) both come from the
    one definition in :attr:`failure_set`; subclasses set it (in ``__post_init__`` or ``__init__``).
    """

    failure_set: FailureSet

    def failure(self, x: Tensor) -> Tensor:
        return self.failure_set(x)

    def failure_np(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        return self.failure_set.numpy(x)

    def failure_parts(self, x: Tensor) -> Tensor:
        """One part per keep-in or keep-out primitive."""
        return self.failure_set.parts(x)[0]

    def failure_parts_np(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        return self.failure_set.parts(np.asarray(x, dtype=np.float64), grad=True)

    def keep_set(self, keep_in: list | tuple = (), keep_out: list | tuple = ()) -> FailureSet:
        """A failure set on this system's domain (periodic states are wrapped before the margins)."""
        return FailureSet(keep_in, keep_out, self.domain.lo, self.domain.hi, self.domain.periodic)

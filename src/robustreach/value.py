"""The one interface every consumer of a solved value function uses, whatever solver produced it."""
from __future__ import annotations

from abc import ABC, abstractmethod
from pathlib import Path
from typing import NamedTuple

import numpy as np
import torch
from torch import Tensor

from .systems.base import ControlBox, StateDomain
from .uncertainty.model import ModelFields


class PointQuery(NamedTuple):
    """Everything a controller needs at a batch of states, as numpy arrays (float64)."""

    value: np.ndarray     # (B,)
    gradient: np.ndarray  # (B, n)
    f1: np.ndarray        # (B, n)
    f2: np.ndarray        # (B, n, m)
    D1: np.ndarray        # (B, n)
    D2: np.ndarray        # (B, n, m)


class ValueFunction(ABC):
    """A solved robust value function ``V(x)`` at the start of the horizon (``V > 0``: robustly safe).

    Implementations: :class:`robustreach.grid.GridValue` and :class:`robustreach.neural.NeuralValue`.
    Besides ``V`` and its gradient, a value function carries the uncertain model it was solved for
    (``fields``), so the safety controller and the filter need nothing else.
    """

    controls: ControlBox
    domain: StateDomain
    system: dict  # ``ControlAffineSystem.describe()`` of the system the value was solved for
    level: float = 0.0  # the safe set is ``{V > level}`` (certification may raise it)

    @property
    def state_dim(self) -> int:
        return self.domain.dim

    @abstractmethod
    def value(self, x: Tensor) -> Tensor:
        """``V(x)``, shape ``(B,)``, for states ``(B, n)``."""

    @abstractmethod
    def gradient(self, x: Tensor) -> Tensor:
        """``grad V(x)``, shape ``(B, n)``."""

    @abstractmethod
    def fields(self, x: Tensor) -> ModelFields:
        """Nominal dynamics and uncertainty half-widths the value was solved with, at ``x``."""

    @abstractmethod
    def save(self, path: str | Path) -> Path:
        """Write a checkpoint that :func:`load_value` reads back."""

    def query_np(self, x: np.ndarray) -> PointQuery:
        """Value, gradient and model fields at states ``x (B, n)`` in one call, as numpy.

        The filter's hot path. This default goes through the torch methods; a value function that can
        answer in one pass (the grid: one interpolation of a stacked array) overrides it.
        """
        t = torch.as_tensor(np.asarray(x), dtype=torch.float32)
        f = self.fields(t)
        as_np = lambda a: a.detach().cpu().numpy().astype(np.float64)  # noqa: E731
        return PointQuery(as_np(self.value(t)), as_np(self.gradient(t)), as_np(f.f1), as_np(f.f2),
                          as_np(f.D1), as_np(f.D2))

    def safe_control(self, x: Tensor) -> Tensor:
        """The robust safety controller ``u*(x) = argmax_u min_d <grad V, f>``, shape ``(B, m)``."""
        return self.fields(x).game(self.gradient(x), self.controls).u

    def is_safe(self, x: Tensor) -> Tensor:
        """Boolean ``(B,)``: inside the (possibly certified) safe set ``{V > level}``."""
        return self.value(x) > self.level


def load_value(path: str | Path) -> ValueFunction:
    """Load a grid (``.npz``) or neural (``.ckpt``) value function checkpoint."""
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"no value-function checkpoint at {path}")
    if path.suffix == ".npz":
        from .grid.value import GridValue
        return GridValue.load(path)
    if path.suffix in (".ckpt", ".pt"):
        from .neural.value import NeuralValue
        return NeuralValue.load(path)
    raise ValueError(f"{path}: unknown checkpoint type {path.suffix!r}; expected a grid .npz or a neural .ckpt")


def as_tensor_states(x, dim: int, dtype: torch.dtype = torch.float32) -> tuple[Tensor, bool]:
    """Accept ``(n,)`` or ``(B, n)`` numpy/torch/list; return ``(B, n)`` tensor and whether it was a single state."""
    t = torch.as_tensor(x, dtype=dtype)
    single = t.ndim == 1
    if single:
        t = t.unsqueeze(0)
    if t.ndim != 2 or t.shape[-1] != dim:
        raise ValueError(f"expected a state of shape ({dim},) or a batch ({'B'}, {dim}), got {tuple(t.shape)}")
    return t, single

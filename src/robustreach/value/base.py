"""The one interface every consumer of a solved value function uses, whatever solver produced it."""
from __future__ import annotations

from abc import ABC, abstractmethod
from pathlib import Path
from typing import TYPE_CHECKING, Any, ClassVar, NamedTuple

import numpy as np

from ..systems.base import ControlBox, StateDomain
from ..uncertainty.model import ModelFields

if TYPE_CHECKING:
    from torch import Tensor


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

    Implementations: :class:`robustreach.grid.GridValue`, :class:`robustreach.neural.NeuralValue`,
    :class:`~robustreach.value.LiftedValue` and others. Besides ``V`` and its gradient, a value function
    carries the uncertain model it was solved for (``fields``), so the safety controller and the filter
    need nothing else. A class that has its own checkpoint file sets ``format`` (the in-file tag) and
    implements ``from_payload``; :mod:`robustreach.checkpoints` dispatches on the tag.
    """

    format: ClassVar[str | None] = None  # the in-file format tag of this class's checkpoints

    controls: ControlBox
    domain: StateDomain
    system: dict  # ``ControlAffineSystem.describe()`` of the system the value was solved for
    level: float = 0.0  # the safe set is ``{V > level}`` (certification may raise it)
    horizon: float | None = None  # seconds solved for (None: to convergence, or unknown)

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
        """Write a checkpoint (atomically) that :func:`robustreach.checkpoints.load_value` reads back."""

    @classmethod
    def from_payload(cls, payload: dict[str, Any]) -> "ValueFunction":
        """Rebuild from the raw contents of a checkpoint file (a dict of arrays/tensors/plain values).

        Called by :func:`robustreach.checkpoints.load_value` after it read the file and matched ``format``;
        raise ``KeyError``/``ValueError``/``TypeError`` for a damaged payload (the loader names the file).
        """
        raise NotImplementedError(f"{cls.__name__} has no checkpoint format of its own")

    def solved_box(self) -> tuple[np.ndarray, np.ndarray]:
        """``(lo, hi)`` float64 ``(n,)``: where the value is known (a grid may cover less than the domain)."""
        return np.asarray(self.domain.lo, np.float64), np.asarray(self.domain.hi, np.float64)

    def stored_arrays(self) -> dict[str, np.ndarray]:
        """Named arrays this value was rebuilt from, for load-time checks: all must be finite, and the
        uncertainty half-widths (names starting ``D1``/``D2``) non-negative. None by default."""
        return {}

    def value_np(self, x: np.ndarray) -> np.ndarray:
        """``V(x)`` of states ``(B, n)`` as float64 numpy ``(B,)``. This default goes through :meth:`value`;
        the grid's override interpolates without torch."""
        import torch

        return self.value(torch.as_tensor(np.asarray(x), dtype=torch.float32)).detach().cpu().numpy().astype(np.float64)

    def query_np(self, x: np.ndarray) -> PointQuery:
        """Value, gradient and model fields at states ``x (B, n)`` in one call, as numpy.

        The filter's hot path. This default goes through the torch methods; a value function that can
        answer in one pass (the grid: one interpolation of a stacked array) overrides it.
        """
        import torch  # only this default needs torch; the grid's override does not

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

"""A value function of the leading state components, lifted to a larger state (e.g. Dubins3D on a 4-D vehicle)."""
from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from ..systems.base import StateDomain
from ..uncertainty.model import ModelFields
from .base import PointQuery, ValueFunction

if TYPE_CHECKING:
    from torch import Tensor


class LiftedValue(ValueFunction):
    """A value function of the leading ``k`` state components, acting on a larger state.

    ``V(x) = base(x[:k])``; the gradient and the model fields are zero in the other components, so the
    safety controller and the filter play exactly the base model's game. Used to filter the 4-D vehicle
    with the 3-D Dubins3D value: the Dubins model has no yaw-rate state.
    """

    def __init__(self, base: ValueFunction, domain: StateDomain) -> None:
        k = base.state_dim
        if domain.dim < k or tuple(domain.periodic[:k]) != tuple(base.domain.periodic):
            raise ValueError(f"the base value's {k} dims must lead the {domain.dim}-D domain with the same periodicity")
        self.base, self.domain, self.controls = base, domain, base.controls
        self.system, self.level = dict(base.system), base.level
        self._k, self._extra = k, domain.dim - k

    def _pad(self, a: Tensor) -> Tensor:
        """Append zero rows along the state axis (axis 1) for the components the base ignores."""
        shape = list(a.shape)
        shape[1] = self._extra
        import torch

        return torch.cat([a, a.new_zeros(shape)], dim=1)

    def value(self, x: Tensor) -> Tensor:
        return self.base.value(x[:, : self._k])

    def gradient(self, x: Tensor) -> Tensor:
        return self._pad(self.base.gradient(x[:, : self._k]))

    def fields(self, x: Tensor) -> ModelFields:
        return self.base.fields(x[:, : self._k]).map(self._pad)

    def query_np(self, x: np.ndarray) -> PointQuery:
        q = self.base.query_np(np.asarray(x)[:, : self._k])

        def pad(a: np.ndarray) -> np.ndarray:
            width = [(0, 0)] * a.ndim
            width[1] = (0, self._extra)
            return np.pad(a, width)

        return PointQuery(q.value, pad(q.gradient), pad(q.f1), pad(q.f2), pad(q.D1), pad(q.D2))

    def solved_box(self) -> tuple[np.ndarray, np.ndarray]:
        lo, hi = super().solved_box()
        base_lo, base_hi = self.base.solved_box()
        lo[: self._k], hi[: self._k] = base_lo, base_hi
        return lo, hi

    def save(self, path: str | Path) -> Path:
        """Saves the base value (a lifted value is rebuilt from it with :class:`LiftedValue`)."""
        return self.base.save(path)

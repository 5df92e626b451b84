"""The double integrator, a test problem whose infinite-horizon safe set is known in closed form."""
from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

from .base import ControlBox, FailureSetSystem, StateDomain
from .failure import Bound

if TYPE_CHECKING:
    from torch import Tensor


@dataclass
class DoubleIntegrator(FailureSetSystem):
    """``x1' = x2, x2' = u, |u| <= max_accel``, failure ``|x1| > bound``.

    Safe set: ``x1 + x2 |x2| / (2 a) <= bound`` and its mirror ``x1 + x2 |x2| / (2 a) >= -bound``.
    """

    max_accel: float = 1.0
    bound: float = 1.0
    extent: float = 2.0

    def __post_init__(self) -> None:
        self.name = "double_integrator"
        self.controls = ControlBox((-self.max_accel,), (self.max_accel,))
        self.domain = StateDomain((-self.extent, -self.extent), (self.extent, self.extent), (False, False), ("x1", "x2"))
        self.failure_set = self.keep_set([Bound(0, "abs_le", self.bound)])

    def f1(self, x: Tensor) -> Tensor:
        import torch  # torch only when the dynamics are evaluated (a filter's start-up never does)

        return torch.stack([x[..., 1], torch.zeros_like(x[..., 1])], -1)

    def f2(self, x: Tensor) -> Tensor:
        import torch

        col = torch.zeros(*x.shape[:-1], 2, 1, dtype=x.dtype, device=x.device)
        col[..., 1, 0] = 1.0
        return col

    def analytic_safe(self, x: Tensor) -> Tensor:
        """Boolean: inside the infinite-horizon safe set."""
        stop = x[..., 1] * x[..., 1].abs() / (2 * self.max_accel)
        return ((x[..., 0] + stop) <= self.bound) & ((x[..., 0] + stop) >= -self.bound) & (x[..., 0].abs() <= self.bound)

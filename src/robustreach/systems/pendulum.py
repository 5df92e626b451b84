"""The inverted pendulum of the paper's first study, with the authors' constants."""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import TYPE_CHECKING

from .base import ControlBox, FailureSetSystem, StateDomain
from .failure import Bound

if TYPE_CHECKING:
    from torch import Tensor


@dataclass
class InvertedPendulum(FailureSetSystem):
    """``x = [theta, thetadot]``, ``thetaddot = (-b thetadot + m g l sin(theta) / 2 - u) / (m l^2 / 3)``.

    theta = 0 is upright. Failure: ``|theta| > failure_angle`` with ``l(x) = failure_angle - |theta|``.
    """

    mass: float = 0.5
    length: float = 1.0
    friction: float = 0.1
    gravity: float = 9.8
    max_torque: float = 0.25
    failure_angle: float = 0.6 * math.pi
    max_speed: float = 10.0

    def __post_init__(self) -> None:
        self.name = "inverted_pendulum"
        self.controls = ControlBox((-self.max_torque,), (self.max_torque,))
        self.domain = StateDomain((-math.pi, -self.max_speed), (math.pi, self.max_speed), (True, False),
                                  ("theta [rad]", "thetadot [rad/s]"))
        self.failure_set = self.keep_set([Bound(0, "abs_le", self.failure_angle)])

    @property
    def inertia(self) -> float:
        return self.mass * self.length**2 / 3.0

    def f1(self, x: Tensor) -> Tensor:
        import torch  # torch only when the dynamics are evaluated (a filter's start-up never does)

        theta, thetadot = x[..., 0], x[..., 1]
        accel = (-self.friction * thetadot + 0.5 * self.mass * self.gravity * self.length * torch.sin(theta)) / self.inertia
        return torch.stack([thetadot, accel], dim=-1)

    def f2(self, x: Tensor) -> Tensor:
        import torch

        col = torch.zeros(*x.shape[:-1], 2, 1, dtype=x.dtype, device=x.device)
        col[..., 1, 0] = -1.0 / self.inertia
        return col

"""Ground vehicles of the TurtleBot study: the nominal Dubins3D model and a simulated payload-carrying TurtleBot.

Constants follow the TurtleBot 4's published limits (Clearpath/iRobot Create 3 base): top linear speed
0.31 m/s in safe mode, top angular speed 1.9 rad/s. We drive at a constant 0.25 m/s and command
angular-velocity set points within +-1.0 rad/s, well inside both limits, in a 2 m x 2 m arena.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import TYPE_CHECKING

from .base import ControlBox, FailureSetSystem, StateDomain
from .failure import Bound

if TYPE_CHECKING:
    import torch
    from torch import Tensor


def arena_keep_in(arena_x: float, arena_y: float) -> list[Bound]:
    """Stay in the rectangle ``|px| <= arena_x/2, |py| <= arena_y/2`` (states 0 and 1)."""
    return [Bound(0, "abs_le", arena_x / 2), Bound(1, "abs_le", arena_y / 2)]


@dataclass
class Dubins3D(FailureSetSystem):
    """``[px, py, theta]' = [V cos theta, V sin theta, u]``: the nominal model a roboticist would write down."""

    speed: float = 0.25
    max_turn_rate: float = 1.0
    arena_x: float = 2.0
    arena_y: float = 2.0
    margin: float = 0.3

    def __post_init__(self) -> None:
        self.name = "dubins3d"
        self.controls = ControlBox((-self.max_turn_rate,), (self.max_turn_rate,))
        hx, hy = self.arena_x / 2 + self.margin, self.arena_y / 2 + self.margin
        self.domain = StateDomain((-hx, -hy, -math.pi), (hx, hy, math.pi), (False, False, True),
                                  ("px [m]", "py [m]", "theta [rad]"))
        self.failure_set = self.keep_set(arena_keep_in(self.arena_x, self.arena_y))

    def f1(self, x: Tensor) -> Tensor:
        import torch  # torch only when the dynamics are evaluated (a filter's start-up never does)

        theta = x[..., 2]
        return torch.stack([self.speed * torch.cos(theta), self.speed * torch.sin(theta), torch.zeros_like(theta)], -1)

    def f2(self, x: Tensor) -> Tensor:
        import torch

        col = torch.zeros(*x.shape[:-1], 3, 1, dtype=x.dtype, device=x.device)
        col[..., 2, 0] = 1.0
        return col


@dataclass
class PayloadTurtleBot(FailureSetSystem):
    """The simulated "real vehicle" ``[px, py, theta, omega]`` carrying a payload.

    ``u`` is an angular-velocity set point. The payload adds what a Dubins model misses:
    a first-order lag of the yaw rate (``lag`` s), a turn gain below one (``gain``), a constant yaw
    bias (``yaw_bias`` rad/s, e.g. an off-centre load), a forward speed that differs from the nominal
    one (``speed``), and process noise on the yaw rate (``noise_std`` rad/s/sqrt(s)) in :meth:`step`.

        px' = v cos theta,  py' = v sin theta,  theta' = omega + bias,  omega' = (gain * u - omega) / lag
    """

    speed: float = 0.27
    max_turn_rate: float = 1.0
    lag: float = 0.35
    gain: float = 0.75
    yaw_bias: float = 0.06
    noise_std: float = 0.02
    arena_x: float = 2.0
    arena_y: float = 2.0
    margin: float = 0.3
    max_omega: float = 1.2

    def __post_init__(self) -> None:
        self.name = "payload_turtlebot"
        self.controls = ControlBox((-self.max_turn_rate,), (self.max_turn_rate,))
        hx, hy = self.arena_x / 2 + self.margin, self.arena_y / 2 + self.margin
        self.domain = StateDomain((-hx, -hy, -math.pi, -self.max_omega), (hx, hy, math.pi, self.max_omega),
                                  (False, False, True, False), ("px [m]", "py [m]", "theta [rad]", "omega [rad/s]"))
        self.failure_set = self.keep_set(arena_keep_in(self.arena_x, self.arena_y))

    def f1(self, x: Tensor) -> Tensor:
        import torch  # torch only when the dynamics are evaluated (a filter's start-up never does)

        theta, omega = x[..., 2], x[..., 3]
        return torch.stack([self.speed * torch.cos(theta), self.speed * torch.sin(theta),
                            omega + self.yaw_bias, -omega / self.lag], -1)

    def f2(self, x: Tensor) -> Tensor:
        import torch

        col = torch.zeros(*x.shape[:-1], 4, 1, dtype=x.dtype, device=x.device)
        col[..., 3, 0] = self.gain / self.lag
        return col

    def step(self, x: Tensor, u: Tensor, dt: float, generator: torch.Generator | None = None) -> Tensor:
        """Euler step plus yaw-rate process noise (Euler-Maruyama)."""
        nxt = x + dt * self.dynamics(x, u)
        if self.noise_std > 0:
            import torch

            noise = torch.randn(x.shape[:-1], generator=generator, dtype=x.dtype).to(x.device)
            nxt[..., 3] = nxt[..., 3] + self.noise_std * math.sqrt(dt) * noise
        return self.domain.wrap(nxt)

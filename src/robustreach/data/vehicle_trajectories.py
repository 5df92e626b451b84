"""Recorded runs of a planar vehicle ``(px, py, theta, omega)`` under random held set points.

Unlike :func:`robustreach.data.collect_rollouts` (which keeps a random subset of samples of many
rollouts) this keeps whole runs, so the dataset is what ``trajectories`` recordings give: finite
differences of noisy poses. A run is cut where the vehicle leaves the arena (the failure set), as an
operator would stop it there. The TurtleBot study records its data with it.
"""
from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np
import torch

from ..errors import ConfigError
from ..systems.base import ControlAffineSystem
from .dataset import TransitionDataset
from .trajectories import finite_difference_transitions


@dataclass
class VehicleTrajectoryConfig:
    """How the vehicle's data is recorded (the paper: 120 random-control runs of about 5 s, ~100 samples each).

    Args:
        trajectories: recorded runs.
        duration: seconds per run (a run ends early if the vehicle reaches a wall).
        dt: pose sampling period [s] (100 samples in 5 s at 0.05 s).
        hold_steps: samples a random set point is held for (1: a new set point every sample). The
            payload's 0.35 s yaw-rate lag low-passes set points that change every 0.05 s to
            ``|omega| < 0.3``, far below the ~0.75 rad/s at which the vehicle turns under a full set point
            (and at which every safety controller drives it), so by default each set point is held
            for 0.5 s. With ``hold_steps = 1`` the ensemble never sees hard turns and our robust set
            shrinks to nothing (measured, 3 x 128 ensemble: 0% of a 25 x 25 x 20 x 9 grid safe by 20 s
            time-to-go, still 19% at 8 s; with the 0.5 s hold it converges at 37% by 8 s).
        state_noise_std: std of the pose measurement noise [m, rad, rad/s]; labels are finite
            differences of the noisy samples, as on hardware.
        label_window: samples each side of a central-difference label within one held set point (1: the
            midpoint forward difference of consecutive samples; see
            :func:`~robustreach.data.trajectories.finite_difference_transitions`). At 0.002 pose noise
            every 0.05 s a forward label carries 0.057 m/s of noise, a window of 2 carries 0.014.
        start_box: runs start with ``|px|, |py| <= start_box`` [m] (near the middle of the 2 m arena,
            so that few runs reach a wall early: 83 samples a run on average), any heading.
        start_omega: initial yaw rates uniform in ``[-start_omega, start_omega]`` (0: at rest).
        seed: random seed.
    """

    trajectories: int = 120
    duration: float = 5.0
    dt: float = 0.05
    hold_steps: int = 10
    state_noise_std: float = 0.002
    label_window: int = 1
    start_box: float = 0.3
    start_omega: float = 0.0
    seed: int = 0


def collect_trajectories(system: ControlAffineSystem, cfg: VehicleTrajectoryConfig) -> TransitionDataset:
    """Record ``cfg.trajectories`` runs under random held set points; finite-difference labels of noisy poses.

    ``system`` has states ``(px, py, theta, omega)`` (positions first, yaw rate fourth). ``cfg`` may be
    any dataclass with :class:`VehicleTrajectoryConfig`'s fields. Runs keep the samples up to the first
    one inside the failure set; a run with fewer than 3 such samples is skipped.
    """
    if cfg.trajectories < 1 or cfg.hold_steps < 1 or cfg.dt <= 0 or cfg.duration <= 0:
        raise ConfigError("data: trajectories, hold_steps, dt and duration must be positive, got "
                          f"{cfg.trajectories}, {cfg.hold_steps}, {cfg.dt}, {cfg.duration}")
    window = int(getattr(cfg, "label_window", 1))
    if not 1 <= window <= max(1, cfg.hold_steps // 2):
        raise ConfigError(f"data.label_window must lie in [1, hold_steps // 2] (a central label needs one held set "
                          f"point over 2 x window samples), got {window} with hold_steps {cfg.hold_steps}")
    if system.state_dim < 4:
        raise ValueError(f"collect_trajectories needs a vehicle state (px, py, theta, omega, ...), "
                         f"{system.name} has {system.state_dim} states")
    gen = torch.Generator().manual_seed(cfg.seed)
    steps = int(round(cfg.duration / cfg.dt))
    B = cfg.trajectories
    x = system.domain.sample(B, gen)
    x[:, :2] = cfg.start_box * (2 * torch.rand(B, 2, generator=gen) - 1)
    x[:, 3] = cfg.start_omega * (2 * torch.rand(B, generator=gen) - 1)
    states, controls = [x], []
    alive = torch.ones(B, steps + 1, dtype=torch.bool)
    u = system.controls.sample(B, gen)
    for k in range(steps):
        if k % cfg.hold_steps == 0:
            u = system.controls.sample(B, gen)
        x = system.step(x, u, cfg.dt, gen)
        states.append(x)
        controls.append(u)
        alive[:, k + 1] = alive[:, k] & (system.failure(x) >= 0)
    S = torch.stack(states, 1).double()
    U = torch.stack(controls, 1).double().numpy()
    S = (S + cfg.state_noise_std * torch.randn(S.shape, generator=gen, dtype=torch.float64)).numpy()
    times = cfg.dt * np.arange(steps + 1)
    parts = []
    for b in range(B):
        keep = int(alive[b].sum())  # alive is a prefix of the run
        if keep >= 3:
            parts.append(finite_difference_transitions(times[:keep], S[b, :keep], U[b, :keep - 1],
                                                       periodic=system.domain.periodic, domain=system.domain,
                                                       window=window))
    if not parts:
        raise ConfigError("no run stayed inside the arena for 3 samples; shorten dt or start further inside")
    data = TransitionDataset.concatenate(parts)
    data.meta.update({"system": system.describe(), "source": "simulation", "trajectories": len(parts),
                      "collection": asdict(cfg)})
    return data

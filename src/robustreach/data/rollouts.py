"""Data collection in simulation: rollouts under uniformly random controls, as in the paper."""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal

import numpy as np
import torch

from ..errors import ConfigError
from ..systems.base import ControlAffineSystem
from .dataset import TransitionDataset
from .trajectories import finite_difference_transitions


@dataclass
class RolloutConfig:
    """How to collect data.

    Args:
        num_samples: transitions to collect (the paper's M).
        dt: simulator step [s].
        max_steps: longest rollout, in steps.
        labels: ``exact`` (the true derivative, simulation only) or ``finite_difference``
            (central differences of sampled, possibly noisy states: what hardware gives).
        state_noise_std: std of measurement noise added to sampled states (finite-difference labels).
        seed: random seed.
        start_box_lo / start_box_hi: optional sub-box of the domain for the initial states.
    """

    num_samples: int = 300
    dt: float = 0.01
    max_steps: int = 100
    labels: Literal["exact", "finite_difference"] = "exact"
    state_noise_std: float = 0.0
    seed: int = 0
    start_box_lo: list[float] | None = None
    start_box_hi: list[float] | None = None


def check_rollout_config(config: RolloutConfig, system: ControlAffineSystem) -> None:
    """Raise :class:`~robustreach.errors.ConfigError` naming the first bad setting of ``config``."""
    def bad(key: str, why: str) -> ConfigError:
        return ConfigError(f"data.{key}: {why}, got {getattr(config, key)!r}")

    for key in ("num_samples", "max_steps"):
        v = getattr(config, key)
        if isinstance(v, bool) or not isinstance(v, int) or v < 1:
            raise bad(key, "must be a positive integer")
    if config.labels not in ("exact", "finite_difference"):
        raise bad("labels", "must be exact or finite_difference")
    if config.labels == "finite_difference" and config.max_steps < 2:
        raise bad("max_steps", "must be at least 2 for finite_difference labels (3 samples a rollout)")
    if not (math.isfinite(config.dt) and config.dt > 0):
        raise bad("dt", "must be a finite positive number of seconds")
    if not (math.isfinite(config.state_noise_std) and config.state_noise_std >= 0):
        raise bad("state_noise_std", "must be a finite number >= 0")
    for key in ("start_box_lo", "start_box_hi"):
        v = getattr(config, key)
        if v is not None and (len(v) != system.state_dim or not all(math.isfinite(float(a)) for a in v)):
            raise bad(key, f"must list {system.state_dim} finite numbers (one a state)")
    lo = config.start_box_lo if config.start_box_lo is not None else system.domain.lo
    hi = config.start_box_hi if config.start_box_hi is not None else system.domain.hi
    if any(float(a) > float(b) for a, b in zip(lo, hi)):
        raise ConfigError(f"data.start_box_lo {list(lo)} exceeds data.start_box_hi {list(hi)} in some state")


def collect_rollouts(system: ControlAffineSystem, config: RolloutConfig) -> TransitionDataset:
    """Roll the plant out from uniform random states with a fresh uniform random control each step.

    A rollout ends after ``max_steps`` or when the state leaves the domain (non-periodic bounds).
    Rollouts run in parallel batches until at least ``num_samples`` transitions exist; a seeded random
    subset of exactly ``num_samples`` of them is returned.
    """
    check_rollout_config(config, system)
    gen = torch.Generator().manual_seed(config.seed)
    lo, hi = system.domain.tensors()
    if config.start_box_lo is not None:
        lo = torch.tensor(config.start_box_lo, dtype=torch.float32)
    if config.start_box_hi is not None:
        hi = torch.tensor(config.start_box_hi, dtype=torch.float32)
    parts: list[TransitionDataset] = []
    collected = 0
    batch = max(8, min(1024, config.num_samples // 4 + 1))
    while collected < config.num_samples:
        x = lo + (hi - lo) * torch.rand(batch, system.state_dim, generator=gen)
        states, controls, alive = [x], [], [torch.ones(batch, dtype=torch.bool)]
        for _ in range(config.max_steps):
            u = system.controls.sample(batch, gen)
            x = system.step(x, u, config.dt, gen)
            controls.append(u)
            states.append(x)
            alive.append(alive[-1] & system.domain.contains(x))
        S, U, A = torch.stack(states, 1), torch.stack(controls, 1), torch.stack(alive, 1)
        part = _transitions(system, S, U, A, config, gen)
        parts.append(part)
        collected += len(part)
    data = TransitionDataset.concatenate(parts)
    # A random subset over all rollouts, so M samples are not just the first few trajectories.
    pick = torch.randperm(len(data), generator=gen)[: config.num_samples].numpy()
    data = data.subset(np.sort(pick))
    data.meta.update({"system": system.describe(), "collection": config.__dict__, "source": "simulation"})
    return data


def _transitions(system: ControlAffineSystem, S: torch.Tensor, U: torch.Tensor, A: torch.Tensor,
                 config: RolloutConfig, gen: torch.Generator) -> TransitionDataset:
    """Turn batched rollouts ``S (B, T+1, n)``, ``U (B, T, m)`` into transitions of live steps."""
    if config.labels == "exact":
        x, u = S[:, :-1], U
        keep = A[:, 1:]  # the transition's end state is still inside the domain
        xdot = system.dynamics(x.reshape(-1, x.shape[-1]), u.reshape(-1, u.shape[-1])).reshape(x.shape)
        if config.state_noise_std > 0:
            x = x + config.state_noise_std * torch.randn(x.shape, generator=gen)
        if not bool(keep.any()):
            raise ConfigError("no rollout stayed inside the domain for one step; shorten data.dt or move "
                              "data.start_box_lo/hi inside the domain")
        return TransitionDataset(x[keep].numpy(), u[keep].numpy(), xdot[keep].numpy())
    parts = []
    for b in range(S.shape[0]):
        steps = int(A[b].sum())  # alive is monotone: a prefix of the rollout
        if steps < 3:
            continue
        traj = S[b, :steps].numpy()
        if config.state_noise_std > 0:
            traj = traj + config.state_noise_std * torch.randn(traj.shape, generator=gen).numpy()
        times = np.arange(steps) * config.dt
        parts.append(finite_difference_transitions(times, traj, U[b, :steps - 1].numpy(),
                                                   periodic=system.domain.periodic, domain=system.domain))
    if not parts:
        raise ConfigError("no rollout stayed inside the domain for 3 steps; shorten data.dt or move "
                          "data.start_box_lo/hi inside the domain")
    return TransitionDataset.concatenate(parts)

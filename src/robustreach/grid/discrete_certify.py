"""A sample-and-hold margin for any value function: raise the level until held-control worst-case
rollouts on the learned model stay inside.

:func:`certify_sample_and_hold` is empirical, not a proof: it tests finitely many starts against
finitely many adversaries. What it checks, per start ``x0`` with ``V(x0) > level``: for ``steps`` holds of
``dt``, the control ``u = policy(x)`` chosen at each sample instant and held, the uncertain model
``xdot = f1 + d1 + (f2 + d2) u`` (the model's own bounds, ``|d1| <= D1``, ``|d2| <= D2``), integrated with
``substeps`` RK4 sub-steps per hold, against each adversary:

- ``gradient``: the sign rule at the value's gradient, ``d1 = -D1 sign(p)``, ``d2 = -D2 sign(p u^T)``,
  ``p = grad V`` at each sub-step's start (the disturbance that lowers ``V`` fastest), re-chosen every sub-step;
- ``corners``: a random corner of the uncertainty box, re-drawn every sub-step (``corner_rollouts`` of them).

``require="set"``: every sample state stays in ``{V > level}``; ``"failure"``: no sub-step state enters
the failure set ``{l < 0}``. Leaving the domain through a non-periodic edge always refutes. The level
returned is the lowest tested level that no rollout refuted.

``time_varying``: a value of a finite-horizon problem promises, from ``V(x0, T) > 0``, a strategy that reads
the value at the time-to-go left, ``V(., T - k dt)`` at hold ``k``. Read at ``T`` throughout instead, a set that
still shrinks with the horizon is not invariant, and the check refutes even the rigorous grid value: the quick
cart-pole run's 75-hold discrete-time grid, under its own box-enclosing best control, had 28 of 50 starts
uniform in its set refuted at level 0 (session 29). With ``time_varying`` the policy is called as
``policy(x, tau_next)`` with the time-to-go at the next sample, the gradient adversary reads ``grad V(., tau)``
at the sub-step's own time-to-go, and ``require="set"`` checks ``V(x_k, T - k dt)``. It needs a value with a
time-to-go argument (a :class:`~robustreach.neural.value.NeuralValue`). Past the horizon the time-to-go stays 0.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Callable, Literal, Sequence

import torch
from torch import Tensor

from ..integrators import rk4_step
from ..systems import rebuild_system
from ..uncertainty.model import UncertainModel
from ..value import ValueFunction

ADVERSARIES = ("gradient", "corners")


@dataclass
class HoldCertificate:
    """The outcome of :func:`certify_sample_and_hold`.

    level: the lowest tested level with no refuted start (the highest tested if every level was
    refuted; then ``certified`` is False). levels: the tested levels (ascending); starts_above: how many
    starts had ``V > level`` at each; refuted: how many of those some rollout refuted.
    """

    level: float
    certified: bool
    levels: list[float]
    starts_above: list[int]
    refuted: list[int]
    dt: float
    substeps: int
    steps: int
    require: str
    adversaries: tuple[str, ...]
    rollouts_per_start: int
    info: dict = field(default_factory=dict)
    time_varying: bool = False

    def describe(self) -> str:
        policy = ", the policy reading the value at the time-to-go left" if self.time_varying else ""
        return (f"sample-and-hold level {self.level:.4g} ({'certified' if self.certified else 'NOT certified'}): "
                f"{self.rollouts_per_start} worst-case rollouts a start ({', '.join(self.adversaries)}), "
                f"{self.steps} holds of {self.dt:g} s ({self.substeps} RK4 sub-steps each), require={self.require}"
                f"{policy}")


def _failure_of(value: ValueFunction) -> Callable[[Tensor], Tensor]:
    own = getattr(value, "failure", None)
    if callable(own):
        return own
    try:
        return rebuild_system(value.system or {}).failure
    except (KeyError, TypeError, ValueError) as err:
        raise ValueError(f"cannot rebuild the failure function of system {(value.system or {}).get('name')!r}; "
                         "pass failure=") from err


def _default_policy(value: ValueFunction) -> Callable[[Tensor], Tensor]:
    """The discrete solver's best held control where there is one, else the value's safety controller."""
    held = getattr(value, "held_step", None)
    if callable(held):
        step = held()
        return lambda x: torch.as_tensor(step.best(x.double().numpy())[0])
    return lambda x: value.safe_control(x.float())


@torch.no_grad()
def certify_sample_and_hold(value: ValueFunction, model: UncertainModel | None, dt: float, samples: Tensor | int,
                            steps: int = 50, substeps: int = 4, levels: Sequence[float] | int = 21,
                            require: Literal["set", "failure"] = "set",
                            failure: Callable[[Tensor], Tensor] | None = None,
                            policy: Callable[[Tensor], Tensor] | None = None,
                            adversaries: Sequence[str] = ADVERSARIES, corner_rollouts: int = 2,
                            seed: int = 0, time_varying: bool = False) -> HoldCertificate:
    """Raise ``value``'s level until worst-case held-control rollouts on ``model`` stay inside (module docstring).

    model: the learned uncertain model (None: the value's own ``fields``). samples: start states ``(B, n)``
    or a count drawn uniformly from the solved box. levels: explicit levels, or a count (``value.level``
    and quantiles of ``V`` over the starts above it). policy: the held control at a sample state (default:
    the discrete solver's best control for a discrete grid value, else ``value.safe_control``; with
    ``time_varying``, required, and called as ``policy(x, tau_next)``: module docstring).
    Returns a :class:`HoldCertificate`; it does not change ``value.level`` (set it from ``.level``).
    """
    if not (dt > 0 and steps >= 1 and substeps >= 1):
        raise ValueError(f"need dt > 0, steps >= 1 and substeps >= 1, got {dt}, {steps}, {substeps}")
    if require not in ("set", "failure"):
        raise ValueError(f"require must be 'set' or 'failure', got {require!r}")
    bad = [a for a in adversaries if a not in ADVERSARIES]
    if bad or not adversaries:
        raise ValueError(f"adversaries must be a non-empty selection of {ADVERSARIES}, got {tuple(adversaries)}")
    if time_varying and (policy is None or getattr(value, "horizon", None) is None):
        raise ValueError("a time-varying certificate needs a policy(x, tau_next) and a value with a horizon "
                         "and a time-to-go argument (a NeuralValue)")
    gen = torch.Generator().manual_seed(seed)
    domain, n = value.domain, value.state_dim
    lo, hi = (torch.as_tensor(b, dtype=torch.float64) for b in value.solved_box())
    if isinstance(samples, int):
        x0 = lo + (hi - lo) * torch.rand(samples, n, generator=gen, dtype=torch.float64)
    else:
        x0 = torch.as_tensor(samples, dtype=torch.float64).reshape(-1, n)
    fail = failure or (_failure_of(value) if require == "failure" else None)
    act = policy or _default_policy(value)
    fields_at = (lambda z: model.fields(z.float())) if model is not None else (lambda z: value.fields(z.float()))
    v0 = value.value(x0.float()).double()
    if isinstance(levels, int):
        above = v0[v0 > value.level]
        qs = torch.quantile(above, torch.linspace(0, 1, levels + 1, dtype=torch.float64)[:-1]) if above.numel() else above
        cand = sorted({float(value.level), *qs.tolist()})
    else:
        cand = sorted(float(v) for v in levels)
    # Only starts above the lowest tested level count for any level: roll out those alone (at a set of a
    # few % of the box, the other starts were over 90% of the work).
    counted = v0 > cand[0]
    x0, v0 = x0[counted], v0[counted]

    kinds = [a for a in adversaries for _ in range(corner_rollouts if a == "corners" else 1)]
    R = len(kinds)
    x = x0.repeat(R, 1)
    corner = torch.tensor([k == "corners" for k in kinds]).repeat_interleave(x0.shape[0])
    bounded = ~torch.tensor(domain.periodic)

    def clamp(z: Tensor) -> Tensor:
        return torch.where(bounded, torch.minimum(torch.maximum(z, lo), hi), z)

    worst = torch.full((x.shape[0],), float("inf"), dtype=torch.float64)  # min V (set) or min l (failure)
    left = torch.zeros(x.shape[0], dtype=torch.bool)
    h = dt / substeps
    horizon = float(getattr(value, "horizon", 0.0) or 0.0)

    def left_at(t: float) -> float:  # the time-to-go after t seconds of the rollout
        return max(horizon - t, 0.0)

    def grad(z: Tensor, t: float) -> Tensor:
        return (value.gradient(z, left_at(t)) if time_varying else value.gradient(z)).double()

    for k in range(steps if x.shape[0] else 0):  # no start above the lowest level: nothing to roll out
        xs = clamp(x).float()
        u = (act(xs, left_at((k + 1) * dt)) if time_varying else act(xs)).double().reshape(x.shape[0], -1)
        for j in range(substeps):
            p = grad(clamp(x).float(), k * dt + j * h)
            s1 = torch.where(corner[:, None], torch.randint(0, 2, p.shape, generator=gen).double() * 2 - 1, -torch.sign(p))
            pu = p[:, :, None] * u[:, None, :]
            s2 = torch.where(corner[:, None, None], torch.randint(0, 2, pu.shape, generator=gen).double() * 2 - 1,
                             -torch.sign(pu))

            def rate(z: Tensor, s1: Tensor = s1, s2: Tensor = s2, u: Tensor = u) -> Tensor:
                return fields_at(clamp(z)).map(lambda t: t.double()).rate(u, s1, s2)

            x = domain.wrap(rk4_step(rate, x, h))
            left |= ~domain.contains(x)
            if require == "failure":
                worst = torch.minimum(worst, fail(clamp(x).float()).double())
        if require == "set":
            z = clamp(x).float()
            v_next = value.value(z, left_at((k + 1) * dt)) if time_varying else value.value(z)
            worst = torch.minimum(worst, v_next.double())
    worst = torch.where(left, torch.full_like(worst, -float("inf")), worst).reshape(R, -1).amin(0)

    counts, refuted = [], []
    for lam in cand:
        inside = v0 > lam
        limit = lam if require == "set" else 0.0
        counts.append(int(inside.sum()))
        refuted.append(int((inside & ~(worst > limit)).sum()))
    ok = [i for i, (c, r) in enumerate(zip(counts, refuted)) if c > 0 and r == 0]
    pick = ok[0] if ok else len(cand) - 1
    return HoldCertificate(level=cand[pick], certified=bool(ok), levels=cand, starts_above=counts, refuted=refuted,
                           dt=float(dt), substeps=int(substeps), steps=int(steps), require=require,
                           adversaries=tuple(adversaries), rollouts_per_start=R, time_varying=time_varying)


__all__ = ["certify_sample_and_hold", "HoldCertificate", "ADVERSARIES"]

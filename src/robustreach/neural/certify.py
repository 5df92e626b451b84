"""Certification of a learnt safe set by worst-case rollouts and a scenario-optimisation bound.

Following Lin & Bansal (2023, "Generating formal safety assurances for high-dimensional reachability"):
states the value calls safe (``V > delta``) are sampled uniformly and simulated over the horizon with
the value's robust safety controller ``u*(x)`` against the worst-case uncertainty within the model's
bounds, ``d1 = -D1 sign(p)``, ``d2 = -D2 sign(p u*)`` at the value's gradient ``p`` (the saddle strategies
of :meth:`ModelFields.game`; rollouts by :func:`robustreach.neural.rollouts.controller_rollout` on
:mod:`robustreach.simulation`); optionally also on a true plant. A state fails if ``l(x(t)) < 0`` at some
step, with ``l`` the value's own failure function (conservative edges folded in: leaving the box fails).

Two stages keep the bound honest: a tuning sample (half uniform over ``{V > delta}``, half from the
thin shell just above ``delta``, where failures concentrate) raises ``delta`` to the largest value among its
failing states (so ``{V > delta}`` holds none of them), and fresh shells above the raised ``delta`` are
tuned on until one holds no failing state; then ``tune_narrowing`` (default 0) shells, each a quarter as wide
as the one before (as many states, so four times as dense just above the level), must hold none either (a failure
raises ``delta`` and starts the widths again; at most ``max_tune_rounds`` shells; with ``tune_proposals``, each round
also tunes on states of the set proposed near those it has seen, which finds the failing states of a set too small
for uniform draws to land on often; with ``tune_falsify``, also on states proposed near the hardest states tested so
far, the failing ones and those whose rollouts came closest to failing (smallest ``min_t l(x(t))``), which finds
failing states where a network's errors put them in a few thin patches); a fresh verification sample from
``{V > delta}`` then gives ``k`` failures out of ``N``. With ``k`` failures, the violation level
``epsilon`` is the smallest ``eps`` with ``P(Binomial(N, eps) <= k) <= 1 - beta``, i.e. the
Clopper-Pearson upper bound ``epsilon = BetaInv(beta; k + 1, N - k)``; for ``k = 0`` this is
``1 - (1 - beta)^(1/N)``, the solution of ``(1 - eps)^N = 1 - beta``. With confidence ``beta``, a
uniformly drawn state of ``{V > delta}`` is unsafe (under the simulated model) with probability at most
``epsilon``. If verification finds more than ``max_failures`` failures, ``delta`` is raised again and
a fresh verification sample is drawn (at most ``max_rounds`` times).
"""
from __future__ import annotations

import math
from dataclasses import asdict, dataclass

import torch
from torch import Tensor

from ..systems.base import ControlAffineSystem
from ..uncertainty.model import UncertainModel
from .rollouts import rollout_failures, rollout_outcomes
from .value import NeuralValue


@dataclass(frozen=True)
class CertificationConfig:
    """Sample sizes, confidence, integration step and the allowed failures of the verification sample."""

    tune_samples: int = 10_000
    tune_band: float = 0.05     # half the tuning sample lies in the thin shell delta < V < delta + band
    samples: int = 10_000
    beta: float = 1 - 1e-6
    max_failures: int = 0
    max_rounds: int = 5
    # clean shells of width band / 4, band / 16, ... required after the first clean one (0 = none). Measured with 2
    # (bench_highdim.py --load, 10,000 + 10,000 states): 4-D product, false-safe near-boundary states above the level
    # 5 -> 1 (level 0.054 -> 0.067, certified IoU 0.848 -> 0.816, 11 tuning rounds instead of 3, 6x the time); 6-D,
    # 1 -> 1 (level 0.1547 -> 0.1590, 9 rounds instead of 4). Every one of those states fails the certificate's own
    # rollouts: the misses are of sampling, so more tuning states also help.
    tune_narrowing: int = 0
    max_tune_rounds: int = 12
    # each tuning round also tunes on this many states of {V > delta} proposed by Gaussian steps (tune_proposal_scale x
    # each domain width) from the states of the set found so far (0 = none): a set of a tiny share of its box is
    # sampled densely where its states are. Not uniform, which tuning may be (it is not part of the bound).
    tune_proposals: int = 0
    tune_proposal_scale: float = 0.02
    # each tuning round also tunes on this many states of {V > delta} proposed (same steps) near the hardest states
    # tested so far (0 = none): every failing one and the tune_hard_share of the rest with the smallest rollout
    # margin min_t l(x(t)). Failing states cluster where the network over-values; uniform and shell draws rarely
    # land in such a patch (6-D, session 22: 2 of the 90 near-boundary states kept by a certified level failed the
    # certificate's own rollouts, while 20,000 shell states of the last tuning round held none).
    tune_falsify: int = 0
    tune_hard_share: float = 0.01
    dt: float = 0.005
    time_varying: bool = True   # controller uses grad V(x, T - t) (finite horizon) instead of grad V(x, T)
    batch: int = 20_000
    max_drawn: int = 250_000_000  # box states drawn at most for one sample (20,000 from a set of 0.008% of its box)
    seed: int = 0

    def __post_init__(self) -> None:
        if self.tune_falsify < 0 or not 0 < self.tune_hard_share <= 1:
            raise ValueError(f"need tune_falsify >= 0 and 0 < tune_hard_share <= 1, got {self.tune_falsify}, "
                             f"{self.tune_hard_share}")
        if self.tune_proposals < 0 or not self.tune_proposal_scale > 0:
            raise ValueError(f"need tune_proposals >= 0 and tune_proposal_scale > 0, got {self.tune_proposals}, "
                             f"{self.tune_proposal_scale}")
        if self.tune_narrowing < 0 or self.max_tune_rounds < 1 or self.max_rounds < 1:
            raise ValueError(f"need tune_narrowing >= 0, max_tune_rounds >= 1 and max_rounds >= 1, got "
                             f"{self.tune_narrowing}, {self.max_tune_rounds}, {self.max_rounds}")


@dataclass(frozen=True)
class CertificationResult:
    """The certified level and its scenario bound (``epsilon`` at confidence ``beta``)."""

    delta: float
    epsilon: float
    beta: float
    samples: int
    failures: int
    tune_failures: int
    rounds: int
    left_domain: int
    on_plant: bool
    tune_rounds: int = 1  # shell samples tuned on (the last 1 + tune_narrowing found no failing state, unless max_tune_rounds ran out)

    def to_dict(self) -> dict:
        return asdict(self)


def violation_bound(samples: int, failures: int, beta: float) -> float:
    """Upper bound ``epsilon`` on the violation probability from ``failures`` of ``samples`` at confidence ``beta``."""
    if samples <= 0:
        return 1.0
    if failures >= samples:
        return 1.0
    from scipy import stats  # imported here: loading a checkpoint should not pay for scipy

    return float(stats.beta.ppf(beta, failures + 1, samples - failures))


@torch.no_grad()
def _value_ceiling(value: NeuralValue, x: Tensor) -> Tensor:
    """An upper bound on ``V`` that needs no network: the clamp ``V <= min_k l_k`` (floored, if the
    network has a value floor), ``(B,)``."""
    l = value.failure_values(x)
    l = l.amin(-1) if l.ndim == 2 else l
    floor = value.net.floor
    return l if floor is None else l.clamp(min=-floor)


def sample_safe_states(value: NeuralValue, count: int, level: float, generator: torch.Generator,
                       batch: int = 20_000, max_drawn: int = 250_000_000, upper: float = float("inf")) -> tuple[Tensor, Tensor]:
    """``count`` uniform states with ``level < V < upper`` (rejection sampling) and their values.

    ``V <= l`` (the value is clamped by its failure function), so box states with ``l <= level`` are
    rejected before the network is evaluated (:func:`_value_ceiling`); rejection on ``V`` after that is
    still uniform over ``{V > level}``, and the same draws give the same states as without the shortcut.
    Draws go on until ``count`` states are found or ``max_drawn`` box states were drawn: a 6-D set of
    0.01% of its box needs 2 * 10^8 draws for 20,000 states (the former cap of 4 * 10^6 draws left such a
    certificate with a few hundred, and a bound about 50 times weaker).
    """
    xs, vs, have, drawn = [], [], 0, 0
    while have < count and drawn < max_drawn:
        x, v = _above_level(value, value.domain.sample(batch, generator=generator), level, upper)
        drawn += batch
        xs.append(x)
        vs.append(v)
        have += int(x.shape[0])
    if have == 0:
        return value.domain.sample(0, generator=generator), torch.zeros(0)
    return torch.cat(xs)[:count], torch.cat(vs)[:count]


@torch.no_grad()
def _above_level(value: NeuralValue, x: Tensor, level: float, upper: float = float("inf")) -> tuple[Tensor, Tensor]:
    """The states of ``x`` with ``level < V < upper`` and their values; the network runs only on the states whose
    ceiling :func:`_value_ceiling` lets them above the level."""
    x = x[_value_ceiling(value, x) > level]
    if not x.shape[0]:
        return x, x.new_zeros(0)
    v = value.value(x)
    keep = (v > level) & (v < upper)
    return x[keep], v[keep]


@torch.no_grad()
def propose_safe_states(value: NeuralValue, seeds: Tensor, count: int, level: float, scale: float,
                        generator: torch.Generator, tries: int = 20) -> tuple[Tensor, Tensor]:
    """Up to ``count`` states with ``V > level`` near ``seeds`` ``(S, n)``: Gaussian steps of ``scale`` times each
    domain width from random seeds, wrapped, kept inside the box and above the level (at most ``tries`` batches)."""
    lo, hi = value.domain.tensors()
    xs, vs, have = [], [], 0
    for _ in range(tries if seeds.shape[0] else 0):
        if have >= count:
            break
        pick = torch.randint(0, seeds.shape[0], (count,), generator=generator)
        x = value.domain.wrap(seeds[pick] + scale * (hi - lo) * torch.randn(count, seeds.shape[1], generator=generator))
        x, v = _above_level(value, x[value.domain.contains(x)], level)
        xs.append(x)
        vs.append(v)
        have += int(x.shape[0])
    if not xs:
        return seeds[:0], torch.zeros(0)
    return torch.cat(xs)[:count], torch.cat(vs)[:count]


def _without_margin(*args) -> tuple[Tensor, Tensor, Tensor]:
    """:func:`rollout_failures` with zero margins, for rollouts whose margins nobody reads."""
    failed, left = rollout_failures(*args)
    return failed, left, torch.zeros(failed.shape[0])


def _hardest(x: Tensor, failed: Tensor, margin: Tensor, share: float) -> Tensor:
    """The failing states of ``x`` and the ``share`` of the others with the smallest rollout margin."""
    rest = (~failed).nonzero().squeeze(1)
    closest = rest[margin[rest].argsort()[:math.ceil(share * rest.numel())]]
    return torch.cat([x[failed], x[closest]])


def certify(value: NeuralValue, model: UncertainModel | None = None, plant: ControlAffineSystem | None = None,
            config: CertificationConfig | None = None) -> CertificationResult:
    """Raise the level until sampled safe states survive worst-case rollouts; return the level and its bound.

    The value is not changed; set ``value.level = result.delta`` to use the certified set ``{V > delta}``.
    With ``plant``, a state fails if it fails under the uncertain model *or* on the plant.
    """
    cfg = config or CertificationConfig()
    gen = torch.Generator().manual_seed(cfg.seed)

    def fails(x: Tensor, with_margin: bool = False) -> tuple[Tensor, Tensor, Tensor]:
        """``(failed, left_domain, margin)`` of each state's rollouts (on the model, and on the plant if given); the
        margins only ``with_margin`` (zeros otherwise: verification needs none)."""
        rollout = rollout_outcomes if with_margin else _without_margin
        out, left, margins = [], [], []
        for i in range(0, x.shape[0], cfg.batch):
            xb = x[i:i + cfg.batch]
            f, lft, m = rollout(value, xb, model, None, cfg.dt, cfg.time_varying)
            if plant is not None:
                fp, lp, mp = rollout(value, xb, model, plant, cfg.dt, cfg.time_varying)
                f, lft, m = f | fp, lft | lp, torch.minimum(m, mp)
            out.append(f)
            left.append(lft)
            margins.append(m)
        if not out:
            return torch.zeros(0, dtype=torch.bool), torch.zeros(0, dtype=torch.bool), torch.zeros(0)
        return torch.cat(out), torch.cat(left), torch.cat(margins)

    delta = float(value.level)
    # Tuning may sample as it likes (it is not part of the bound): half near the boundary, where
    # the failures are, half uniform over the safe set. Failures concentrate just above whatever level
    # is current, so once a round has raised the level, the shell above the new level is sampled again,
    # until a shell holds no failing state (a uniform verification sample rarely sees that shell).
    xs, vs = sample_safe_states(value, cfg.tune_samples - cfg.tune_samples // 2, delta, gen, cfg.batch, cfg.max_drawn)
    tune_failures, tune_rounds, clean = 0, 0, 0
    known, known_v = xs[:0], vs[:0]  # states of the set tuned on before, with their values: the proposals' seeds
    hard = xs[:0]  # the failing and closest-to-failing states tested so far: the falsifying proposals' seeds
    while tune_rounds < cfg.max_tune_rounds and clean <= cfg.tune_narrowing:
        tune_rounds += 1
        band = cfg.tune_band / 4 ** clean
        xb, vb = sample_safe_states(value, cfg.tune_samples // 2, delta, gen, cfg.batch, cfg.max_drawn,
                                    upper=delta + band)
        x, v = torch.cat([xs, xb]), torch.cat([vs, vb])
        xs, vs = xs[:0], vs[:0]  # the uniform half is tuned on once
        if cfg.tune_proposals:
            seeds, seed_v = torch.cat([known, x]), torch.cat([known_v, v])
            xp, vp = propose_safe_states(value, seeds[seed_v > delta], cfg.tune_proposals, delta,
                                         cfg.tune_proposal_scale, gen)
            x, v = torch.cat([x, xp]), torch.cat([v, vp])
            keep = 4 * cfg.tune_proposals  # the latest seeds
            known, known_v = torch.cat([known, x])[-keep:], torch.cat([known_v, v])[-keep:]
        if cfg.tune_falsify:
            xf, vf = propose_safe_states(value, hard, cfg.tune_falsify, delta, cfg.tune_proposal_scale, gen)
            x, v = torch.cat([x, xf]), torch.cat([v, vf])
        failed, _, margin = fails(x, with_margin=True)
        if cfg.tune_falsify:
            hard = torch.cat([hard, _hardest(x, failed, margin, cfg.tune_hard_share)])[-cfg.tune_falsify:]
        tune_failures += int(failed.sum())
        if bool(failed.any()):
            delta, clean = max(delta, float(v[failed].max())), 0
        else:
            clean += 1

    rounds = 0
    while True:
        rounds += 1
        x, v = sample_safe_states(value, cfg.samples, delta, gen, cfg.batch, cfg.max_drawn)
        failed, left, _ = fails(x)  # no margins: verification only counts failures
        n, k, left_count = x.shape[0], int(failed.sum()), int(left.sum())
        if k <= cfg.max_failures or rounds >= cfg.max_rounds:
            break  # the reported (n, k) always belong to the returned delta
        delta = max(delta, float(v[failed].max()))
    return CertificationResult(delta=delta, epsilon=violation_bound(n, k, cfg.beta), beta=cfg.beta, samples=n,
                               failures=k, tune_failures=tune_failures, rounds=rounds, left_domain=left_count,
                               on_plant=plant is not None, tune_rounds=tune_rounds)

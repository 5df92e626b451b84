"""Calibrated bounds: the ensemble's state-dependent spread, scaled by split-conformal multipliers.

Scores. For a held-out sample ``(x, u, xdot)`` with realised error ``e = xdot - f1bar(x) - f2bar(x) u``,
the score of state component ``j`` is

    S_j = |e_j| / (sigma1_j(x) + sum_k sigma2_jk(x) |u_k| + floor_j)

(``sigma``: the ensemble std, as ``ours`` uses). ``kappa_j`` is the split-conformal quantile of the
``n`` scores, the ``ceil((n + 1)(1 - eps))``-th smallest, and the bounds are

    D1_j = kappa_j (sigma1_j + floor_j),   D2_jk = kappa_j sigma2_jk,

so ``|e_j| <= D1_j + sum_k D2_jk |u_k|`` exactly when ``S_j <= kappa_j``.

Floor. ``floor_j`` keeps a score finite where the members agree by chance. It is fixed before any
calibration label is seen (from the ensemble alone), so the scores of calibration and test samples
are exchangeable and the guarantee is exact: ``floor_j = floor_fraction x`` the median, over seeded
uniform states and controls of the domain, of ``sigma1_j + sum_k sigma2_jk |u_k|``; a row whose
members agree exactly everywhere gets ``1e-6 (1 + median |f1bar_j|)`` instead of 0.

Floor chosen from data (``floor_rule="width"``). The calibration set is split at random (seeded) into
a tuning part (``tune_share``) and the rest. On the tuning part, for each component and each fraction
``f`` of ``FLOOR_FRACTIONS``, ``kappa_j(f)`` is computed as above and the fraction with the narrowest mean
half-width ``kappa_j(f) (spread_j + f median spread_j)`` over the floor rule's uniform domain states and
controls is kept; ``kappa`` is then taken on the rest alone. The floor is a function of the tuning part
only, so the rest's scores stay exchangeable with a test sample's and the guarantee is exact with
``n`` = the rest's size. A larger floor makes the bound less state-dependent (the limit is a constant
box on the realised error); the rule lets the data say how far the error follows the spread.

Joint coverage. Per component the level is ``1 - eps``. With ``joint=True`` every learned component is
calibrated at ``1 - eps / k`` (``k`` learned rows) and the union bound gives all of them at once with
probability ``>= 1 - eps``. A union bound rather than one max-score multiplier: the components'
error-to-spread ratios differ (on the pendulum by more than 3x), and a single multiplier would widen
the well-calibrated rows to the worst row's scale; per-row multipliers keep each row's own shape.
"""
from __future__ import annotations

import math
from dataclasses import asdict, dataclass

import torch
from torch import Tensor

from ..data.dataset import TransitionDataset
from ..systems.base import ControlAffineSystem
from .bounds import EnsembleLike, _input_dims, _moments, conformal_quantile
from .heldout import check_disjoint
from .kinematic import kinematic_rows, with_kinematic_rows
from .model import ModelFields, UncertainModel
from .registry import register_bounds


@dataclass(frozen=True)
class CalibrationRecord:
    """What a calibrated model was calibrated on; kept in ``UncertainModel.info["calibration"]``.

    ``kappa``/``floor`` have one entry per state component (``None`` on kinematic rows, which are
    exact and not calibrated); ``component_level`` is the level each ``kappa_j`` was taken at.
    """

    level: float
    joint: bool
    component_level: float
    kappa: list[float | None]
    floor: list[float | None]
    samples: int
    rows: list[int]
    names: list[str]
    description: str
    overlap_check: str
    guarantee: str
    floor_rule: str = "fixed"
    floor_fraction: list[float | None] | None = None
    tune_samples: int = 0

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> "CalibrationRecord":
        return cls(**d)


def guarantee_text(level: float, joint: bool, rows: int, samples: int) -> str:
    """The coverage statement of a calibration, in words (README and the calibration record)."""
    eps = 1.0 - level
    exact = "(and below that plus 1/(n+1) when scores have no ties)"
    if joint:
        return (f"For a new sample drawn from the calibration distribution independently of the n = {samples} "
                f"calibration samples, the realised error lies inside the box in all {rows} learned components "
                f"at once with probability >= {level:g} (each component at >= {1 - eps / rows:g}, union bound), "
                "marginally over the calibration draw and the new sample.")
    joint_part = ("" if rows == 1 else f"; all {rows} learned components at once with probability >= "
                  f"{max(0.0, 1 - rows * eps):g} (union bound)")
    return (f"For a new sample drawn from the calibration distribution independently of the n = {samples} "
            f"calibration samples, the realised error of each learned component lies inside its bound with "
            f"probability >= {level:g} {exact}, marginally over the calibration draw and the new sample{joint_part}.")


def spread_scale(ensemble: EnsembleLike, x: Tensor, u: Tensor) -> Tensor:
    """``sigma1_j(x) + sum_k sigma2_jk(x) |u_k|``, shape ``(B, n)``."""
    _, _, s1, s2 = _moments(ensemble, x)
    return s1 + torch.einsum("bnm,bm->bn", s2, u.abs().to(s2))


@torch.no_grad()
def spread_floor(ensemble: EnsembleLike, system: ControlAffineSystem, fraction: float = 0.1,
                 samples: int = 4096, seed: int = 0) -> Tensor:
    """``floor_j``: ``fraction`` x the median spread over seeded uniform domain states and controls.

    It depends on the ensemble only (no labels), which keeps the conformal guarantee exact. A row whose
    median spread is 0 gets ``1e-6 (1 + median |f1bar_j|)`` so that its scores stay finite.
    """
    if fraction < 0:
        raise ValueError(f"floor_fraction must be >= 0, got {fraction}")
    gen = torch.Generator().manual_seed(seed)
    x = system.domain.sample(samples, gen)
    u = system.controls.sample(samples, gen)
    f1, _, _, _ = _moments(ensemble, x)
    spread = spread_scale(ensemble, x, u).median(0).values
    tiny = 1e-6 * (1 + f1.abs().median(0).values)
    return torch.maximum(fraction * spread, tiny)


@torch.no_grad()
def calibration_scores(ensemble: EnsembleLike, data: TransitionDataset, floor: Tensor) -> Tensor:
    """Scores ``|e_j| / (sigma1_j + sum_k sigma2_jk |u_k| + floor_j)`` of every sample, ``(N, n)``."""
    x, u = torch.as_tensor(data.states), torch.as_tensor(data.controls)
    f1, f2, s1, s2 = _moments(ensemble, x)
    err = torch.as_tensor(data.derivatives).to(f1) - f1 - torch.einsum("bnm,bm->bn", f2, u.to(f2))
    return err.abs() / (s1 + torch.einsum("bnm,bm->bn", s2, u.abs().to(s2)) + floor.to(s1))


FLOOR_FRACTIONS = (0.01, 0.03, 0.1, 0.3, 1.0, 3.0, 10.0)
FLOOR_RULES = ("fixed", "width")


@torch.no_grad()
def width_floor(ensemble: EnsembleLike, system: ControlAffineSystem, tune: TransitionDataset, level: float,
                fractions: tuple[float, ...] = FLOOR_FRACTIONS, samples: int = 4096,
                seed: int = 0) -> tuple[Tensor, Tensor]:
    """``floor_j`` from ``tune`` samples: of ``f x`` the median spread (``f`` in ``fractions``), the one whose
    calibrated half-width ``kappa_j(f) (spread_j + floor_j)`` is narrowest on average over seeded uniform
    domain states and controls. Returns ``(floor, chosen f)``, one entry a component."""
    if not fractions or min(fractions) <= 0:
        raise ValueError(f"floor fractions must be positive, got {fractions}")
    gen = torch.Generator().manual_seed(seed)
    x = system.domain.sample(samples, gen)
    u = system.controls.sample(samples, gen)
    spread = spread_scale(ensemble, x, u)
    base, tiny = (spread_floor(ensemble, system, f, samples, seed) for f in (1.0, 0.0))
    best = torch.full((system.state_dim,), math.inf, dtype=spread.dtype)
    floor, chosen = base.clone(), torch.zeros_like(base)
    for f in fractions:
        candidate = torch.maximum(f * base, tiny)
        kappa = conformal_quantile(calibration_scores(ensemble, tune, candidate), level)
        width = kappa * (spread + candidate.to(spread)).mean(0)
        better = width < best
        best, floor, chosen = (torch.where(better, width, best), torch.where(better, candidate, floor),
                               torch.where(better, torch.full_like(chosen, f), chosen))
    return floor, chosen


def min_calibration_samples(level: float) -> int:
    """The fewest samples for which the conformal rank ``ceil((n + 1) level)`` is at most ``n``.

    Counted with the same float arithmetic as :func:`conformal_quantile`, so the two always agree.
    """
    n = max(1, math.floor(level / (1 - level)) - 1)
    while math.ceil((n + 1) * level) > n:
        n += 1
    return n


def calibrated_bounds(ensemble: EnsembleLike, system: ControlAffineSystem, calibration: TransitionDataset,
                      level: float = 0.99, *, joint: bool = False, floor: Tensor | None = None,
                      floor_fraction: float = 0.1, floor_seed: int = 0, training: TransitionDataset | None = None,
                      description: str | None = None, training_description: str | None = None,
                      floor_rule: str = "fixed", tune_share: float = 0.5) -> UncertainModel:
    """Calibrated bounds of ``ensemble`` for ``system`` from held-out ``calibration`` samples.

    Args:
        ensemble: the learned ensemble (``nominal``/``std`` or ``moments``, physical units).
        system: the plant (controls, domain, kinematic rows); its dynamics are not used.
        calibration: held-out samples ``(x, u, xdot)`` the ensemble was not trained on.
        level: ``1 - eps``, per component (or jointly with ``joint``).
        joint: calibrate each learned component at ``1 - eps / k`` so all hold at once at ``level``.
        floor: ``floor_j`` per component (default: :func:`spread_floor` with ``floor_fraction``, ``floor_seed``).
        floor_rule: ``fixed`` (``floor_fraction`` x the median spread) or ``width`` (chosen by
            :func:`width_floor` on a ``tune_share`` of ``calibration``; ``kappa`` from the rest).
        training: the ensemble's training data, if known: an overlap is refused.
        description: how the calibration set is described in the record (default: its source).
        training_description: what ``training`` is (or, without it, why the overlap was not checked).

    Returns:
        An :class:`UncertainModel` named ``calibrated`` whose ``info["calibration"]`` is a
        :class:`CalibrationRecord` as a dict.
    """
    if not 0 < level < 1:
        raise ValueError(f"calibration level must lie in (0, 1), got {level}")
    if calibration.state_dim != system.state_dim or calibration.control_dim != system.control_dim:
        raise ValueError(f"calibration data has {calibration.state_dim} states / {calibration.control_dim} controls; "
                         f"system {system.name} has {system.state_dim} / {system.control_dim}")
    overlap = (check_disjoint(calibration, training, training_description or "training data") if training is not None
               else f"not checked: {training_description or 'training data unknown'}")
    exact = kinematic_rows(system)
    rows = [j for j in range(system.state_dim) if j not in exact]
    if not rows:
        raise ValueError(f"system {system.name}: every row is kinematic, nothing to calibrate")
    component_level = 1 - (1 - level) / len(rows) if joint else level
    if floor_rule not in FLOOR_RULES:
        raise ValueError(f"floor rule must be one of {FLOOR_RULES}, got {floor_rule!r}")
    if floor_rule == "width" and floor is not None:
        raise ValueError("floor_rule 'width' chooses the floor: do not pass one")
    if not 0 < tune_share < 1:
        raise ValueError(f"tune_share must lie in (0, 1), got {tune_share}")
    tune_count = int(round(tune_share * len(calibration))) if floor_rule == "width" else 0
    need = min_calibration_samples(component_level)
    if len(calibration) - tune_count < need or (floor_rule == "width" and tune_count < need):
        raise ValueError(f"{len(calibration)} calibration samples are too few for level {component_level:g} "
                         f"(the conformal rank ceil((n+1) level) must be <= n: at least {need} samples"
                         + (", in both the tuning part and the rest" if tune_count else "") + ")")
    fractions = None
    if floor_rule == "width":
        order = torch.randperm(len(calibration), generator=torch.Generator().manual_seed(floor_seed)).numpy()
        tune, calibration = calibration.subset(order[:tune_count]), calibration.subset(order[tune_count:])
        floor, chosen = width_floor(ensemble, system, tune, component_level, seed=floor_seed)
        fractions = [float(chosen[j]) if j in rows else None for j in range(system.state_dim)]
    elif floor is None:
        floor = spread_floor(ensemble, system, floor_fraction, seed=floor_seed)
        fractions = [float(floor_fraction) if j in rows else None for j in range(system.state_dim)]
    floor = torch.as_tensor(floor, dtype=torch.float32).reshape(system.state_dim)
    if not torch.all(floor > 0):
        raise ValueError(f"floor must be positive in every component, got {floor.tolist()}")
    scores = calibration_scores(ensemble, calibration, floor)[:, rows]
    kappa = torch.zeros(system.state_dim, dtype=scores.dtype)
    kappa[rows] = conformal_quantile(scores, component_level)
    floor = floor.to(scores.dtype)

    def fields(x: Tensor) -> ModelFields:
        f1, f2, s1, s2 = _moments(ensemble, x)
        k = kappa.to(s1)
        return ModelFields(f1, f2, k * (s1 + floor.to(s1)), k[:, None] * s2)

    names = list(system.domain.names)
    record = CalibrationRecord(
        level=float(level), joint=bool(joint), component_level=float(component_level),
        kappa=[float(kappa[j]) if j in rows else None for j in range(system.state_dim)],
        floor=[float(floor[j]) if j in rows else None for j in range(system.state_dim)],
        samples=len(calibration), rows=rows, names=names,
        description=description or f"{calibration.meta.get('source', '<memory>')} ({len(calibration)} samples)",
        overlap_check=overlap, guarantee=guarantee_text(level, joint, len(rows), len(calibration)),
        floor_rule=floor_rule, floor_fraction=fractions, tune_samples=tune_count)
    model = UncertainModel(fields, system.controls, system.domain, "calibrated",
                           {"calibration": record.to_dict()}, _input_dims(ensemble))
    return with_kinematic_rows(model, system)


@register_bounds("calibrated", help="ensemble mean; the ensemble spread x split-conformal multipliers from "
                                    "held-out samples (model.level, model.calibration_data)")
def build_calibrated(system: ControlAffineSystem, cfg, ensemble) -> UncertainModel:
    """The ``calibrated`` kind from a :class:`BoundsConfig` (calibration data located by :func:`held_out_data`)."""
    from .heldout import held_out_data

    held = held_out_data(cfg.calibration_data, cfg.ensemble, cfg.training_data)
    return calibrated_bounds(ensemble, system, held.calibration, cfg.level, joint=cfg.joint,
                             floor_fraction=cfg.floor_fraction, floor_seed=cfg.seed, training=held.training,
                             floor_rule=cfg.floor_rule,
                             description=held.description, training_description=held.training_description)

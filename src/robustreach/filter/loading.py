"""``load_filter``: a checkpoint's own filter, the one its guarantee is stated for.

A continuous-time value (grid or neural) gets a :class:`~robustreach.filter.SafetyFilter`; a discrete-time
(sample-and-hold) value, grid or neural, gets a :class:`~robustreach.filter.DiscreteSafetyFilter`, which looks
one held step ahead with the value's own ``dt`` (a grid value: on the model's worst-case box, with its own
candidates). ``evaluate`` and the gymnasium wrapper load checkpoints through it.
"""
from __future__ import annotations

from pathlib import Path
from typing import Any, Union

from ..checkpoints import check_system, load_value
from ..grid.discrete_boxes import candidate_controls
from ..grid.discrete_value import DiscreteGridValue
from .discrete import DiscreteSafetyFilter
from .safety_filter import SafetyFilter, held_dt

AnyFilter = Union[SafetyFilter, DiscreteSafetyFilter]


def filter_for(value: Any, **options: Any) -> AnyFilter:
    """The filter of ``value``'s guarantee with ``options`` (its constructor's arguments).

    A value solved for a hold (:func:`held_dt`) gets the one-hold look-ahead :class:`DiscreteSafetyFilter`: a
    grid value with its own candidates and boxes; a neural one with ``dt`` its hold and the candidates and sub-steps
    its level was certified under (recorded by :func:`~robustreach.filter.neural_hold_level.certify_held_neural`;
    the filter's defaults otherwise): an estimate of the worst next value, not an enclosure. ``mode="switch"`` is
    accepted (it is what that filter does); ``mode="smooth"`` and ``margin`` are refused, naming why.
    """
    dt = held_dt(value)
    if dt is None:
        return SafetyFilter(value, **options)
    mode = options.pop("mode", "switch")
    if mode != "switch" or "margin" in options:
        raise ValueError(f"this checkpoint is a discrete-time value (holds of {dt:g} s): its filter checks each held "
                         "step (switch only); mode='smooth' and margin apply to continuous-time values")
    if isinstance(value, DiscreteGridValue):
        return DiscreteSafetyFilter(value, **options)
    held = value.info["sample_and_hold"]  # the filter its level was certified under, where recorded
    if "filter_controls_per_axis" in held and "candidates" not in options:
        options["candidates"] = candidate_controls(value.controls, int(held["filter_controls_per_axis"])).numpy()
    if "filter_substeps" in held:
        options.setdefault("substeps", int(held["filter_substeps"]))
    return DiscreteSafetyFilter(value, dt=dt, **options)


def load_filter(path: str | Path, system: Any = None, **options: Any) -> AnyFilter:
    """:func:`filter_for` the checkpoint at ``path``; ``system`` as in :meth:`SafetyFilter.from_checkpoint`."""
    value = load_value(path)
    if system is not None:
        check_system(value, system, str(path))
    return filter_for(value, **options)


def filter_hold(safety_filter: Any) -> float | None:
    """The hold ``dt`` a filter's decisions assume (None: continuous time)."""
    return float(safety_filter.dt) if isinstance(safety_filter, DiscreteSafetyFilter) else None


def check_hold(safety_filter: Any, plant_dt: float, where: str) -> None:
    """Refuse a sample-and-hold filter on a plant that holds its actions for another time."""
    hold = filter_hold(safety_filter)
    if hold is not None and abs(hold - float(plant_dt)) > 1e-9 * max(1.0, hold):
        raise ValueError(f"the checkpoint was solved for holds of {hold:g} s, but {where} holds each action for "
                         f"{plant_dt:g} s; its guarantee is for its own hold only (solve again for {plant_dt:g} s: "
                         "solve-grid --grid.hold, or fit-value --value.hold)")


__all__ = ["AnyFilter", "check_hold", "filter_for", "filter_hold", "held_dt", "load_filter"]

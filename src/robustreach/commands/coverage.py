"""``robustreach coverage``: how often the realised model error lies inside the bounds.

Reports per-component and joint coverage, with Clopper-Pearson intervals, on one or two held-out
datasets (``--data`` and ``--data-off``: coverage is promised only on the calibration distribution, so
a second set from another distribution shows what happens off it).
"""
from __future__ import annotations

from typing import Optional

from ..config import SystemConfig
from ..uncertainty.config import BoundsConfig
from .registry import command


@command("coverage", "Report how often the realised model error lies inside the uncertainty bounds.",
         {"system": SystemConfig, "model": BoundsConfig},
         {"data": (str, "results/pendulum/heldout.npz", "held-out dataset (.npz)"),
          "data-off": (Optional[str], None, "a second held-out dataset, e.g. off the training distribution"),
          "kinds": (str, "", "comma-separated bound kinds, or 'all' (default: model.kind)"),
          "out": (Optional[str], None, "also write the coverage table as JSON to this path")})
def coverage(system: SystemConfig, model: BoundsConfig, data: str, data_off: str | None, kinds: str,
             out: str | None, resolved_config: dict) -> None:
    from dataclasses import replace

    from ..data import TransitionDataset
    from ..files import write_json
    from ..uncertainty import build_uncertain_model, coverage_table, format_coverage_table
    from ..uncertainty.build import bounds_kind, known_kinds

    plant = system.build()
    names = known_kinds() if kinds.strip() == "all" else [k.strip() for k in kinds.split(",") if k.strip()] or [model.kind]
    for k in names:
        bounds_kind(k)  # an unknown kind fails before anything is loaded
    datasets = {data: TransitionDataset.load(data)}
    if data_off:
        datasets[data_off] = TransitionDataset.load(data_off)
    for label, d in datasets.items():
        if d.state_dim != plant.state_dim or d.control_dim != plant.control_dim:
            raise ValueError(f"{label} data {d.meta.get('source')} has {d.state_dim} states / {d.control_dim} controls; "
                             f"system {plant.name} has {plant.state_dim} / {plant.control_dim}")
    ensemble = None
    if any(bounds_kind(k).learned for k in names) and model.ensemble:
        from ..ensemble import load_ensemble
        ensemble = load_ensemble(model.ensemble)
    models, skipped = {}, {}
    for k in names:
        try:
            models[k] = build_uncertain_model(plant, replace(model, kind=k), ensemble)
        except ValueError as exc:  # a kind that does not apply here (truth on a declared system, no calibration data)
            if len(names) == 1:
                raise
            skipped[k] = str(exc)
    if "calibrated" in models:
        _warn_calibration_reuse(model, datasets)
    table = coverage_table(models, datasets)
    print(format_coverage_table(table))
    for k, why in skipped.items():
        print(f"skipped {k}: {why}")
    if out:
        print(f"wrote {write_json(out, {'coverage': table, 'skipped': skipped, 'config': resolved_config})}")


def _warn_calibration_reuse(model: BoundsConfig, datasets: dict) -> None:
    """Coverage measured on the calibration samples themselves says nothing about new samples."""
    from ..uncertainty.heldout import held_out_data, overlap_count

    calibration = held_out_data(model.calibration_data, model.ensemble, model.training_data).calibration
    for label, d in datasets.items():
        shared = overlap_count(d, calibration)
        if shared:
            print(f"warning: {shared} of {len(d)} {label} samples are calibration samples of 'calibrated'; "
                  "its coverage there is not a held-out figure")

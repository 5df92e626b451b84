"""``robustreach coverage``: how often the realised model error lies inside the bounds."""
from __future__ import annotations

from ..config import SystemConfig
from ..uncertainty.build import BoundsConfig
from .registry import command


@command("coverage", "Report how often the realised model error lies inside the uncertainty bounds.",
         {"system": SystemConfig, "model": BoundsConfig},
         {"data": (str, "results/pendulum/heldout.npz", "held-out dataset")})
def coverage(system: SystemConfig, model: BoundsConfig, data: str, resolved_config: dict) -> None:
    from ..data import TransitionDataset
    from ..uncertainty import build_uncertain_model, coverage_report

    print(coverage_report(build_uncertain_model(system.build(), model), TransitionDataset.load(data)))

"""The sample-and-hold level of a neural value: starts uniform in its set, rollouts under its own held filter.

Where no grid can go, a neural value of the discrete-time recursion (``ValueTrainingConfig.hold``) has no
enclosure behind it; its level is raised until worst-case held-control rollouts on the learned model, under the
one-hold look-ahead filter's own best control, avoid failure from every tested start above it
(:func:`~robustreach.grid.discrete_certify.certify_sample_and_hold`; empirical, stated as such). The starts are
uniform states of the fitted set (:func:`starts_in_set`). ``fit-value --value.hold DT --certify N`` and the no-grid
gymnasium study both level their values here.
"""
from __future__ import annotations

from typing import Any, Callable

import numpy as np
import torch
from torch import Tensor

from ..grid.discrete_boxes import candidate_controls
from ..grid.discrete_certify import HoldCertificate, certify_sample_and_hold
from ..uncertainty.model import UncertainModel
from .discrete import DiscreteSafetyFilter
from .invariance import set_invariance, starts_in_set


def held_filter(value: Any, model: UncertainModel | None, dt: float, controls_per_axis: int = 9,
                substeps: int = 4) -> DiscreteSafetyFilter:
    """The one-hold look-ahead filter on a neural value (``model``: the uncertain model it steps)."""
    candidates = candidate_controls(value.controls, controls_per_axis).numpy()
    return DiscreteSafetyFilter(value, outside="safe", dt=dt, candidates=candidates, substeps=substeps, model=model)


def certify_held_neural(value: Any, model: UncertainModel | None, dt: float, failure: Callable[[Tensor], Tensor],
                        starts: int, holds: int, seed: int = 0, controls_per_axis: int = 9,
                        substeps: int = 4, time_varying: bool = False, invariance_states: int = 2000
                        ) -> tuple[HoldCertificate, DiscreteSafetyFilter, dict]:
    """``(certificate, filter, record)``: the level at which ``holds`` worst-case held-control rollouts on
    ``model`` under the filter's best control avoid ``failure`` from ``starts`` states uniform in the set.

    ``time_varying``: the rollouts' control is the same look-ahead read at the time-to-go left (``V(., T - (k + 1)
    dt)`` after hold ``k``), the strategy a finite-horizon value promises
    (:func:`~robustreach.grid.discrete_certify.certify_sample_and_hold`); the filter itself reads ``V(., T)``.

    Sets ``value.level`` to the certificate's level and adds the certificate, with the filter it was checked under
    (``filter_controls_per_axis``, ``filter_substeps``: what :func:`~robustreach.filter.load_filter` rebuilds), to
    ``value.info["sample_and_hold"]`` (kept beside what the fit recorded of the hold). ``record``: the
    certificate's figures for a report, with ``one_step_violations`` (:func:`~.invariance.set_invariance` on
    ``invariance_states`` states uniform in the certified set; 0 = not measured): whether the filter, read at ``V(., T)``
    as deployed, can keep the set beyond the certified holds.
    """
    filt = held_filter(value, model, dt, controls_per_axis, substeps)
    def policy(x: Tensor, tau_next: float | None = None) -> Tensor:
        return torch.as_tensor(filt.step.best(x.double().numpy(), tau_next)[0])

    xs, proposals = starts_in_set(value, starts, seed)
    cert = certify_sample_and_hold(value, model, dt, xs, steps=holds, substeps=substeps, require="failure",
                                   failure=failure, policy=policy, seed=seed, time_varying=time_varying)
    value.level = cert.level
    violations, found = set_invariance(filt, invariance_states, seed + 1) if invariance_states > 0 else (None, 0)
    value.info["sample_and_hold"] = {**value.info.get("sample_and_hold", {}), "dt": dt,
                                     "certificate": cert.describe(), "certified": cert.certified,
                                     "filter_controls_per_axis": controls_per_axis, "filter_substeps": substeps,
                                     "one_step_violations": violations}
    record = {"certificate": cert.describe(), "level": cert.level, "certified": cert.certified,
              "levels": cert.levels, "starts_above": cert.starts_above, "refuted": cert.refuted,
              "certify_starts": int(xs.shape[0]), "certify_proposals": proposals, "holds": holds,
              "time_varying": time_varying, "one_step_violations": violations,
              "invariance_states": found,
              "controls": int(np.asarray(filt.step.candidates).shape[0])}
    return cert, filt, record


__all__ = ["certify_held_neural", "held_filter", "starts_in_set"]

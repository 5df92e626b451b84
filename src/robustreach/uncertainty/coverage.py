"""Does the realised model error lie inside the bounds? (the premise of the paper's safety lemma).

A coverage share is a binomial proportion, so each comes with its Clopper-Pearson interval: the exact
(conservative) two-sided interval for the true coverage on the distribution the samples came from.
"""
from __future__ import annotations

from dataclasses import dataclass

import torch

from ..data.dataset import TransitionDataset
from .model import UncertainModel


def clopper_pearson(covered: int, samples: int, confidence: float = 0.95) -> tuple[float, float]:
    """Exact two-sided binomial interval for a proportion ``covered / samples``."""
    from scipy.stats import beta

    if samples < 1 or not 0 <= covered <= samples:
        raise ValueError(f"need 0 <= covered <= samples and samples >= 1, got {covered} of {samples}")
    a = 1 - confidence
    lo = 0.0 if covered == 0 else float(beta.ppf(a / 2, covered, samples - covered + 1))
    hi = 1.0 if covered == samples else float(beta.ppf(1 - a / 2, covered + 1, samples - covered))
    return lo, hi


@dataclass(frozen=True)
class CoverageReport:
    """Shares of samples whose error ``xdot - f1bar - f2bar u`` lies within ``D1 + D2 |u|``.

    ``per_component[i]`` is component i's share; ``all_components`` the share covered in every learned
    component at once (rows the system declares exact, ``exact_rows``, are reported but not counted
    there: their labels, not the model, carry any error). ``names`` label the components.
    """

    per_component: list[float]
    all_components: float
    samples: int
    model: str
    names: tuple[str, ...] = ()
    covered: tuple[int, ...] = ()
    all_covered: int = 0
    exact_rows: tuple[int, ...] = ()
    nominal: float | None = None
    confidence: float = 0.95

    def label(self, i: int) -> str:
        return self.names[i] if i < len(self.names) else f"x{i}"

    def intervals(self) -> list[tuple[float, float]]:
        """Clopper-Pearson interval of each component's coverage."""
        return [clopper_pearson(k, self.samples, self.confidence) for k in self.covered]

    def joint_interval(self) -> tuple[float, float]:
        return clopper_pearson(self.all_covered, self.samples, self.confidence)

    def to_dict(self) -> dict:
        """Per-component and joint coverage with intervals, keyed by state name."""
        comps = {self.label(i): {"coverage": c, "covered": k, "interval": list(iv),
                                 **({"declared_exact": True} if i in self.exact_rows else {})}
                 for i, (c, k, iv) in enumerate(zip(self.per_component, self.covered, self.intervals()))}
        return {"model": self.model, "samples": self.samples, "nominal": self.nominal, "confidence": self.confidence,
                "per_component": comps,
                "joint": {"coverage": self.all_components, "covered": self.all_covered,
                          "interval": list(self.joint_interval())}}

    def __str__(self) -> str:
        comps = ", ".join(f"{self.label(i)}: {c:.1%}" for i, c in enumerate(self.per_component))
        return f"coverage of {self.model!r} bounds on {self.samples} samples: {comps}; all at once: {self.all_components:.1%}"


def nominal_level(model: UncertainModel) -> float | None:
    """The coverage a model promises for the realised error (calibrated bounds), else ``None``."""
    record = (model.info or {}).get("calibration")
    if not record:
        return None
    return float(record["component_level"] if not record.get("joint") else record["level"])


@torch.no_grad()
def coverage_report(model: UncertainModel, data: TransitionDataset, rtol: float = 1e-5,
                    confidence: float = 0.95) -> CoverageReport:
    """Per state component, the share of held-out samples whose realised error is inside the bounds.

    The reachable error of the uncertain model at ``(x, u)`` is the box ``|e_i| <= D1_i + sum_j D2_ij |u_j|``;
    ``rtol`` (relative to ``|xdot|``) absorbs float rounding, so exact labels of an exact model count as covered.
    """
    x = torch.as_tensor(data.states)
    u = torch.as_tensor(data.controls)
    f = model.fields(x)
    err = torch.as_tensor(data.derivatives) - f.f1 - torch.einsum("bnm,bm->bn", f.f2, u)
    width = f.D1 + torch.einsum("bnm,bm->bn", f.D2, u.abs()) + rtol * (1 + torch.as_tensor(data.derivatives).abs())
    inside = err.abs() <= width
    exact = tuple(sorted(int(i) for i in (model.info or {}).get("kinematic_rows", {})))
    learned = [i for i in range(inside.shape[1]) if i not in exact] or list(range(inside.shape[1]))
    joint = inside[:, learned].all(1)
    covered, n = tuple(int(k) for k in inside.sum(0)), len(data)
    return CoverageReport([k / n for k in covered], int(joint.sum()) / n, n, model.name, tuple(model.domain.names),
                          covered, int(joint.sum()), exact, nominal_level(model), confidence)


def coverage_table(models: dict[str, UncertainModel], datasets: dict[str, TransitionDataset],
                   confidence: float = 0.95) -> dict:
    """Coverage of every model on every dataset: ``{dataset: {"samples", "source", "models": {name: report}}}``.

    Each report is :meth:`CoverageReport.to_dict` (per-component and joint coverage with Clopper-Pearson
    intervals, keyed by state name). Name the datasets by what they are (``"in-distribution"``,
    ``"trajectories"``): coverage is promised only on the calibration distribution.
    """
    table: dict = {}
    for dname, data in datasets.items():
        reports = {mname: coverage_report(m, data, confidence=confidence).to_dict() for mname, m in models.items()}
        table[dname] = {"samples": len(data), "source": str(data.meta.get("source", "<memory>")), "models": reports}
    return table


def format_coverage_table(table: dict) -> str:
    """A plain-text rendering of :func:`coverage_table`: one block a dataset, one line a model."""
    lines: list[str] = []
    for dname, entry in table.items():
        lines.append(f"{dname}: {entry['samples']} samples ({entry['source']})")
        for mname, rep in entry["models"].items():
            level = f" (nominal {rep['nominal']:g})" if rep.get("nominal") is not None else ""
            cells = [f"{name} {c['coverage']:.1%} [{c['interval'][0]:.1%}, {c['interval'][1]:.1%}]"
                     + (" (declared exact)" if c.get("declared_exact") else "")
                     for name, c in rep["per_component"].items()]
            j = rep["joint"]
            cells.append(f"joint {j['coverage']:.1%} [{j['interval'][0]:.1%}, {j['interval'][1]:.1%}]")
            lines.append(f"  {mname:>12}{level}: " + "; ".join(cells))
    conf = next((r["confidence"] for e in table.values() for r in e["models"].values()), 0.95)
    lines.append(f"[lo, hi]: {conf:.0%} Clopper-Pearson interval of the coverage on that dataset's distribution")
    return "\n".join(lines)

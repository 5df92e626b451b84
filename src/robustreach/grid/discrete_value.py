"""A discrete-time (sample-and-hold) grid value as a :class:`~robustreach.value.ValueFunction`, its
checkpoint, and the one-step look-ahead a filter needs (:class:`HeldStep`).

Checkpoint ``robustreach-discrete-grid-v1`` (``.npz``, no pickles): every entry of
``robustreach-grid-v1`` (:mod:`.value`; ``horizon`` is ``steps * dt``, NaN at a fixed point) plus
``dt`` (seconds a control is held), ``candidates`` ``(C, m)`` (the held controls the solver maximised
over), ``substeps``, ``interpolation``, ``edges``, ``edge_value`` (the value that a hold leaving the
grid is charged, before subtracting how far it left), ``steps`` and ``final_change`` (NaN if none).
The stored fields are exactly the tabulated model the boxes were computed from.
"""
from __future__ import annotations

import copy
import math
from typing import Any

import numpy as np
import torch
from torch import Tensor

from .discrete import EDGES, DiscreteSolution
from .discrete_boxes import FieldTable, hold_boxes, hold_matrices
from .discrete_minimum import MODES, box_minimum, index_boxes
from .grid import Grid
from .value import GridValue

FORMAT = "robustreach-discrete-grid-v1"


class HeldStep:
    """Worst-case next values of a grid value under held controls: ``min over Box(x, u) of V``.

    value: any :class:`GridValue` (its node fields are the tabulated model). With a
    :class:`DiscreteGridValue` the settings are the solver's own; with a continuous-time ``GridValue``
    this is a one-step look-ahead on it (``dt`` and the rest must be given).
    """

    def __init__(self, value: GridValue, dt: float, candidates: np.ndarray, substeps: int = 4,
                 interpolation: str = "separable", edges: str = "conservative", edge_value: float | None = None) -> None:
        if not (math.isfinite(dt) and dt > 0) or substeps < 1:
            raise ValueError(f"need a finite dt > 0 and substeps >= 1, got dt={dt}, substeps={substeps}")
        if interpolation not in MODES or edges not in EDGES:
            raise ValueError(f"interpolation must be one of {MODES} and edges one of {EDGES}")
        self.grid, self.dt, self.substeps = value.grid, float(dt), int(substeps)
        self.interpolation, self.edges = interpolation, edges
        self.table = FieldTable(value.grid, value.fields_grid_flat())
        self.v_flat = torch.from_numpy(np.ascontiguousarray(value.value_grid, dtype=np.float64).reshape(-1))
        self.edge_value = float(min(self.v_flat.min().item(), 0.0) if edge_value is None else edge_value)
        self.candidates = torch.as_tensor(np.asarray(candidates, np.float64)).reshape(-1, self.table.m)
        h = self.dt / self.substeps
        # Local bounds (the global ones where those do not verify) for any held control in the box.
        u_max = torch.maximum(torch.as_tensor(np.abs(value.controls.lo), dtype=torch.float64),
                              torch.as_tensor(np.abs(value.controls.hi), dtype=torch.float64))
        self.local = self.table.local_lipschitz(h, u_max)
        self._cand_matrices = hold_matrices(self.table, self.candidates.abs(), h, strict=False)
        self._size = torch.tensor(self.grid.shape)
        self._periodic = torch.tensor(self.grid.periodic)

    def worst_next(self, x: np.ndarray | Tensor, u: np.ndarray | Tensor,
                   matrices: tuple[Tensor, Tensor] | None = None) -> np.ndarray:
        """``(B,)``: the lowest ``V`` over every state reachable from ``x`` ``(B, n)`` with ``u`` ``(B, m)`` held
        for ``dt`` (a hold that leaves a non-periodic edge is charged ``edge_value - excess``)."""
        x = torch.as_tensor(np.asarray(x, np.float64)) if not isinstance(x, Tensor) else x.double()
        u = torch.as_tensor(np.asarray(u, np.float64)) if not isinstance(u, Tensor) else u.double()
        box = hold_boxes(self.table, x, u, self.dt, self.substeps, matrices=matrices, local=self.local)
        s_lo, s_hi = index_boxes(box.lo, box.hi, self.table.lo, self.table.h, self._size, self._periodic)
        low = box_minimum(self.v_flat, self.grid.shape, self.grid.periodic, s_lo, s_hi, self.interpolation)
        charged = (box.excess > 0) if self.edges == "conservative" else ~box.enclosed
        low = torch.where(charged, self.edge_value - box.excess, low)
        return low.numpy()

    def on(self, value_grid: np.ndarray) -> "HeldStep":
        """The same look-ahead (boxes, bounds, candidates) on another value over the same grid: an earlier
        snapshot ``V_k`` of the recursion (a reserve of :class:`DiscreteGridValue`)."""
        if tuple(np.shape(value_grid)) != tuple(self.grid.shape):
            raise ValueError(f"value has shape {np.shape(value_grid)}; the grid has {tuple(self.grid.shape)}")
        other = copy.copy(self)
        other.v_flat = torch.from_numpy(np.ascontiguousarray(value_grid, dtype=np.float64).reshape(-1))
        return other

    def candidate_values(self, x: np.ndarray) -> np.ndarray:
        """``(B, C)``: :meth:`worst_next` of every candidate control at every state."""
        B, C = x.shape[0], self.candidates.shape[0]
        xs = np.repeat(np.asarray(x, np.float64), C, axis=0)
        us = self.candidates.repeat(B, 1)
        M, Ainv = self._cand_matrices
        return self.worst_next(xs, us, (M.repeat(B, 1, 1), Ainv.repeat(B, 1, 1))).reshape(B, C)

    def best(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``(u (B, m), worst next value (B,))``: the candidate that maximises the worst-case next value."""
        vals = self.candidate_values(x)
        k = vals.argmax(1)
        return self.candidates.numpy()[k], vals[np.arange(len(k)), k]


class DiscreteGridValue(GridValue):
    """``V_K`` of the discrete-time robust recursion on a grid (:func:`~robustreach.grid.discrete.solve_discrete`).

    Everything :class:`GridValue` has (``query_np``, snapshots, the continuous filter works on it), plus
    ``dt``, the ``candidates`` and box settings the value was solved with, and :meth:`held_step`.
    ``{V > level}``: from every node there, some candidate held for ``dt`` keeps all next states of
    the tabulated model where the interpolated previous-step value is above it (see the module
    docstring of :mod:`.discrete` for the exact statement).
    """

    format = FORMAT

    def __init__(self, value: np.ndarray | Tensor, grid: Grid, fields: Any, system: dict, controls: Any, domain: Any,
                 config: dict | None = None, horizon: float | None = None, values: Any = None, times: Any = None,
                 level: float = 0.0, outside: str = "raise", *, dt: float, candidates: Any, substeps: int = 4,
                 interpolation: str = "separable", edges: str = "conservative", edge_value: float = 0.0,
                 steps: int | None = None, final_change: float | None = None) -> None:
        super().__init__(value, grid, fields, system, controls, domain, config, horizon, values, times, level, outside)
        self._set_discrete(dt, candidates, substeps, interpolation, edges, edge_value, steps, final_change)

    def _set_discrete(self, dt: float, candidates: Any, substeps: int, interpolation: str, edges: str,
                      edge_value: float, steps: int | None, final_change: float | None) -> None:
        dt = float(dt)
        if not (math.isfinite(dt) and dt > 0):
            raise ValueError(f"dt must be a finite positive number of seconds, got {dt!r}")
        cand = np.asarray(candidates.detach().cpu().numpy() if isinstance(candidates, Tensor) else candidates,
                          dtype=np.float64)
        m = self.control_dim
        if cand.ndim != 2 or cand.shape[1] != m or cand.shape[0] < 1:
            raise ValueError(f"candidates must have shape (C, {m}), got {cand.shape}")
        lo, hi = np.asarray(self.controls.lo), np.asarray(self.controls.hi)
        if not (np.isfinite(cand).all() and (cand >= lo - 1e-9).all() and (cand <= hi + 1e-9).all()):
            raise ValueError("candidates must be finite controls inside the control box")
        if int(substeps) < 1 or interpolation not in MODES or edges not in EDGES:
            raise ValueError(f"substeps must be >= 1, interpolation one of {MODES}, edges one of {EDGES}")
        self.dt, self.candidates, self.substeps = dt, cand, int(substeps)
        self.interpolation, self.edges, self.edge_value = str(interpolation), str(edges), float(edge_value)
        self.steps, self.final_change = steps, final_change
        self._held: HeldStep | None = None

    @classmethod
    def from_solution(cls, solution: DiscreteSolution, grid: Grid, system: dict, controls: Any, domain: Any,
                      config: dict | None = None, **kwargs: Any) -> "DiscreteGridValue":
        """Wrap a :func:`solve_discrete` result (its node fields: the model the boxes were computed from)."""
        s = solution.settings
        cfg = {"discrete": s.to_dict(), **(config or {})}
        if s.caveats():
            cfg["caveats"] = s.caveats()
        final = solution.changes[-1] if solution.changes else None
        return cls(solution.value, grid, solution.fields, system, controls, domain, cfg, horizon=solution.horizon,
                   values=solution.values, times=solution.times, dt=s.dt, candidates=solution.candidates,
                   substeps=s.substeps, interpolation=s.interpolation, edges=s.edges, edge_value=solution.edge_value,
                   steps=solution.steps, final_change=final, **kwargs)

    def held_step(self) -> HeldStep:
        """The one-step look-ahead with this value's own dt, candidates and box settings (built once)."""
        if self._held is None:
            self._held = HeldStep(self, self.dt, self.candidates, self.substeps, self.interpolation, self.edges,
                                  self.edge_value)
        return self._held

    def reserve_steps(self) -> list[tuple[float, HeldStep]]:
        """``(horizon, look-ahead)`` on each stored snapshot ``V_k`` with ``0 < k dt < horizon``, longest first.

        ``{V_k > level}`` grows as ``k`` falls (the recursion is monotone), and from a node there some
        candidate keeps the next box in ``{V_(k-1) > level}``: a filter that can no longer certify a hold on
        ``V_K`` can still certify one on a shorter horizon (:class:`~robustreach.filter.discrete.
        DiscreteSafetyFilter`'s reserves), which only guarantees fewer holds.
        """
        if self.times is None or self.horizon is None:
            return []
        main = self.held_step()
        keep = [i for i, t in enumerate(self.times) if 0 < t < self.horizon - 1e-9]
        return [(float(self.times[i]), main.on(self.values_grid[i])) for i in sorted(keep, key=lambda i: -self.times[i])]

    def stored_arrays(self) -> dict[str, np.ndarray]:
        return {**super().stored_arrays(), "candidates": self.candidates, "dt": np.array(self.dt),
                "edge_value": np.array(self.edge_value)}

    def to_payload(self) -> dict[str, np.ndarray]:
        """The ``robustreach-discrete-grid-v1`` arrays described in this module's docstring."""
        payload = super().to_payload()
        payload.update({
            "format": np.array(FORMAT), "dt": np.array(self.dt), "candidates": self.candidates,
            "substeps": np.array(self.substeps), "interpolation": np.array(self.interpolation),
            "edges": np.array(self.edges), "edge_value": np.array(self.edge_value),
            "steps": np.array(-1 if self.steps is None else int(self.steps)),
            "final_change": np.array(math.nan if self.final_change is None else float(self.final_change)),
        })
        return payload

    @classmethod
    def from_payload(cls, a: dict[str, Any], outside: str = "raise") -> "DiscreteGridValue":
        """Rebuild from a checkpoint's arrays (``KeyError``/``ValueError`` name what is damaged)."""
        missing = [k for k in ("dt", "candidates", "substeps", "interpolation", "edges", "edge_value") if k not in a]
        if missing:
            raise ValueError(f"discrete grid checkpoint lacks {', '.join(missing)}")
        base = GridValue.from_payload(a, outside=outside)  # the grid part, parsed and checked once
        value = cls.__new__(cls)
        value.__dict__.update(base.__dict__)
        steps = int(a["steps"]) if "steps" in a else -1
        final = float(a["final_change"]) if "final_change" in a else math.nan
        value._set_discrete(float(a["dt"]), np.asarray(a["candidates"]), int(a["substeps"]), str(a["interpolation"]),
                            str(a["edges"]), float(a["edge_value"]), None if steps < 0 else steps,
                            None if math.isnan(final) else final)
        return value


__all__ = ["DiscreteGridValue", "HeldStep", "FORMAT"]

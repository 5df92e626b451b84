"""A solved grid value function as a :class:`ValueFunction`, and its ``.npz`` checkpoint format.

Everything a consumer needs is stored on the grid: ``V``, its central-difference gradient and the
uncertain model's fields (``f1, f2, D1, D2``), so the safety controller and filter need no ensemble.
Queries interpolate multilinearly in numpy; the ``*_np`` methods skip torch entirely (single-state
latency of a few microseconds, for filters on a robot).

Checkpoint ``robustreach-grid-v1`` (``.npz``, no pickles): ``format``; ``value`` (grid shape, V at the
start of the horizon); optional ``values`` ``(T, *shape)`` with ``times`` (time-to-go, ascending);
``axis_0`` ... ``axis_{d-1}`` (node coordinates); ``periodic``; ``horizon`` (NaN: solved to
convergence); ``f1, D1`` ``(*shape, n)`` and ``f2, D2`` ``(*shape, n, m)``; ``controls_lo/hi``;
``domain_lo/hi``, ``domain_names``; ``level``; ``system`` and ``config`` (JSON strings).
"""
from __future__ import annotations

import json
import math
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from ..arrays import is_tensor
from ..files import save_npz
from ..systems.base import ControlBox, StateDomain
from ..uncertainty.model import ModelFields
from ..value import PointQuery, ValueFunction
from .grid import Grid
from ..interpolation import OUTSIDE_MODES, Interpolator, central_gradient

if TYPE_CHECKING:  # loading and querying a grid value never imports torch (a robot's start-up)
    from torch import Tensor

    from .solver import GridSolution

FORMAT = "robustreach-grid-v1"
_REQUIRED = ("format", "value", "periodic", "horizon", "f1", "f2", "D1", "D2", "controls_lo", "controls_hi",
             "domain_lo", "domain_hi", "system", "config")


_FIELDS = ("f1", "f2", "D1", "D2")


def _node_fields(fields: ModelFields | dict, num: int, n: int) -> dict[str, np.ndarray]:
    """The four fields as ``(N, n)`` / ``(N, n, m)`` numpy arrays, shape-checked."""
    raw = {k: getattr(fields, k) for k in _FIELDS} if isinstance(fields, ModelFields) else fields
    f = {k: _np(raw[k]) for k in _FIELDS}
    f = {"f1": f["f1"].reshape(num, n), "D1": f["D1"].reshape(num, n),
         "f2": f["f2"].reshape(num, n, -1), "D2": f["D2"].reshape(num, n, -1)}
    if f["D2"].shape != f["f2"].shape:
        raise ValueError(f"f2 {f['f2'].shape} and D2 {f['D2'].shape} differ on the grid")
    return f


def _np(t: Tensor | np.ndarray) -> np.ndarray:
    return t.detach().cpu().numpy() if is_tensor(t) else np.asarray(t)


class GridValue(ValueFunction):
    """``V(x)`` (and optionally ``V(x, tau)``) on a grid, with the model it was solved for.

    value: ``V`` at the start of the horizon, grid shape. fields: ``f1, f2, D1, D2`` on the nodes, as
    ``(N, ...)`` (C order) or grid-shaped leading axes. values, times: optional snapshots (time-to-go).
    horizon: None for a converged (infinite-horizon) solve. outside: ``raise`` or ``clip`` for states
    beyond a non-periodic bound.
    """

    format = FORMAT

    def __init__(self, value: np.ndarray | Tensor, grid: Grid, fields: ModelFields | dict, system: dict,
                 controls: ControlBox, domain: StateDomain, config: dict | None = None,
                 horizon: float | None = None, values: np.ndarray | Tensor | None = None,
                 times: np.ndarray | Tensor | None = None, level: float = 0.0, outside: str = "raise") -> None:
        if outside not in OUTSIDE_MODES:
            raise ValueError(f"outside must be one of {OUTSIDE_MODES}, got {outside!r}")
        self.grid, self.system, self.controls, self.domain = grid, dict(system), controls, domain
        self.config = dict(config or {})
        self.horizon, self.level, self.outside = horizon, float(level), outside
        self.value_grid = np.ascontiguousarray(_np(value))
        if self.value_grid.shape != grid.shape:
            raise ValueError(f"value has shape {self.value_grid.shape}, the grid {grid.shape}")
        n, num = grid.ndim, grid.num_points
        f = _node_fields(fields, num, n)
        self.control_dim = f["f2"].shape[-1]
        self.fields_grid = {k: v.reshape(*grid.shape, *v.shape[1:]) for k, v in f.items()}
        self._interp = Interpolator(grid, domain.names)
        # One node table [V, grad V, f1, f2, D1, D2] so a query gathers each corner once.
        grad = central_gradient(self.value_grid.astype(np.float64), grid).reshape(num, n)
        cols = [self.value_grid.reshape(num, 1), grad] + [f[k].reshape(num, -1) for k in _FIELDS]
        dtype = self.value_grid.dtype if self.value_grid.dtype in (np.float32, np.float64) else np.float64
        self._table = np.ascontiguousarray(np.concatenate(cols, axis=1), dtype=dtype)
        self._value_flat = np.ascontiguousarray(self._table[:, 0])
        self._grad_table = np.ascontiguousarray(self._table[:, 1:1 + n])
        bounds = np.cumsum([1 + n] + [c.shape[1] for c in cols[2:]])
        self._slices = {k: (int(a), int(b)) for k, a, b in zip(_FIELDS, bounds[:-1], bounds[1:])}
        self.times = None if times is None else np.asarray(_np(times), dtype=np.float64)
        self.values_grid = None if values is None else np.ascontiguousarray(_np(values))
        if (self.times is None) != (self.values_grid is None):
            raise ValueError("values and times come together")
        if self.values_grid is not None and self.values_grid.shape != (len(self.times), *grid.shape):
            raise ValueError(f"values has shape {self.values_grid.shape}; expected {(len(self.times), *grid.shape)}")
        self._values_flat = None if values is None else self.values_grid.reshape(len(self.times), num)
        self._grads_flat: np.ndarray | None = None  # gradients of every snapshot, built on first use

    @classmethod
    def from_solution(cls, solution: GridSolution, grid: Grid, system: dict, controls: ControlBox,
                      domain: StateDomain, config: dict | None = None, fields: ModelFields | None = None,
                      **kwargs: Any) -> "GridValue":
        """Wrap a :func:`solve_brt` result (its fields unless ``fields`` is given)."""
        diagnostics = solution.diagnostics() if hasattr(solution, "diagnostics") else {}
        config = {"solve": diagnostics, **(config or {})} if diagnostics else config
        return cls(solution.value, grid, fields if fields is not None else solution.fields, system, controls, domain,
                   config, horizon=solution.horizon, values=solution.values, times=solution.times, **kwargs)

    def fields_grid_flat(self) -> dict[str, np.ndarray]:
        """The stored fields as ``(N, n)`` / ``(N, n, m)`` node arrays (C order), as the constructor takes them."""
        return {k: v.reshape(self.grid.num_points, *v.shape[self.grid.ndim:]) for k, v in self.fields_grid.items()}

    # ---- numpy queries (no torch; the filter's fast path) -------------------------------------------
    def _states(self, x) -> tuple[np.ndarray, bool]:
        x = np.asarray(x, dtype=np.float64)
        single = x.ndim == 1
        x = x.reshape(1, -1) if single else x
        if x.ndim != 2 or x.shape[1] != self.grid.ndim:
            raise ValueError(f"expected a state ({self.grid.ndim},) or a batch (B, {self.grid.ndim}), got {x.shape}")
        return x, single

    def value_np(self, x) -> np.ndarray | float:
        """``V`` at ``(n,)`` (a float) or ``(B, n)`` states (``(B,)``)."""
        x, single = self._states(x)
        out = self._interp.interpolate(self._value_flat, x, self.outside)
        return float(out[0]) if single else out

    def gradient_np(self, x) -> np.ndarray:
        """Interpolated central-difference ``grad V``: ``(n,)`` or ``(B, n)``."""
        x, single = self._states(x)
        out = self._interp.interpolate(self._grad_table, x, self.outside)
        return out[0] if single else out

    def query_np(self, x) -> PointQuery:
        """Value, gradient and all four fields from a single gather (batched; a single state gets B = 1)."""
        x, _ = self._states(x)
        rows = self._interp.interpolate(self._table, x, self.outside)
        b, n, m = rows.shape[0], self.grid.ndim, self.control_dim
        get = lambda k: rows[:, slice(*self._slices[k])]  # noqa: E731
        return PointQuery(rows[:, 0], rows[:, 1:1 + n], get("f1"), get("f2").reshape(b, n, m), get("D1"),
                         get("D2").reshape(b, n, m))

    def _time_weights(self, tau, count: int) -> tuple[np.ndarray, np.ndarray]:
        if self.times is None:
            raise ValueError("this grid value holds no snapshots; solve with save_times to use V(x, tau)")
        tau = np.broadcast_to(np.asarray(tau, dtype=np.float64), (count,))
        lo, hi = self.times[0], self.times[-1]
        tol = 1e-6 * max(1.0, abs(hi))  # float32 round-off of a time given exactly
        if ((tau < lo - tol) | (tau > hi + tol)).any():
            raise ValueError(f"time-to-go outside the saved range [{lo}, {hi}]")
        tau = np.clip(tau, lo, hi)
        k = np.clip(np.searchsorted(self.times, tau, side="right") - 1, 0, len(self.times) - 2)
        w = (tau - self.times[k]) / (self.times[k + 1] - self.times[k])
        return k, w

    def value_at_time_np(self, x, tau) -> np.ndarray | float:
        """``V(x, tau)`` with ``tau`` seconds to go (scalar or per state), linear between snapshots."""
        x, single = self._states(x)
        k, w = self._time_weights(tau, x.shape[0])
        flat, cw = self._interp.locate(x, self.outside)
        a = (self._values_flat[k[:, None], flat] * cw).sum(-1)
        b = (self._values_flat[k[:, None] + 1, flat] * cw).sum(-1)
        out = (1 - w) * a + w * b
        return float(out[0]) if single else out

    def gradient_at_time_np(self, x, tau) -> np.ndarray:
        """``grad V(x, tau)`` from the snapshots' central-difference gradients."""
        x, single = self._states(x)
        if self._grads_flat is None and self.times is not None:
            n = self.grid.ndim
            self._grads_flat = np.stack([central_gradient(v.astype(np.float64), self.grid).reshape(-1, n)
                                         for v in self.values_grid])
        k, w = self._time_weights(tau, x.shape[0])
        flat, cw = self._interp.locate(x, self.outside)
        a = np.einsum("bk,bkn->bn", cw, self._grads_flat[k[:, None], flat])
        b = np.einsum("bk,bkn->bn", cw, self._grads_flat[k[:, None] + 1, flat])
        out = (1 - w)[:, None] * a + w[:, None] * b
        return out[0] if single else out

    # ---- the ValueFunction interface (torch in, torch out, on the input's device and dtype) ---------
    @staticmethod
    def _back(a: np.ndarray, like: Tensor) -> Tensor:
        import torch  # ``like`` is a tensor, so torch is already loaded

        return torch.from_numpy(np.ascontiguousarray(a)).to(device=like.device, dtype=like.dtype)

    def value(self, x: Tensor) -> Tensor:
        return self._back(np.atleast_1d(self.value_np(_np(x).reshape(-1, self.grid.ndim))), x)

    def gradient(self, x: Tensor) -> Tensor:
        return self._back(self.gradient_np(_np(x).reshape(-1, self.grid.ndim)), x)

    def fields(self, x: Tensor) -> ModelFields:
        q = self.query_np(_np(x).reshape(-1, self.grid.ndim))
        return ModelFields(*(self._back(a, x) for a in (q.f1, q.f2, q.D1, q.D2)))

    def value_at_time(self, x: Tensor, tau: float | Tensor) -> Tensor:
        """``V(x, tau)`` at states ``(B, n)``; ``tau``: time-to-go, scalar or ``(B,)``."""
        return self._back(np.atleast_1d(self.value_at_time_np(_np(x).reshape(-1, self.grid.ndim), _np(tau))), x)

    def gradient_at_time(self, x: Tensor, tau: float | Tensor) -> Tensor:
        return self._back(self.gradient_at_time_np(_np(x).reshape(-1, self.grid.ndim), _np(tau)), x)

    # ---- checkpoints (read through robustreach.checkpoints.load_value) -------------------------------
    def solved_box(self) -> tuple[np.ndarray, np.ndarray]:
        """The domain, narrowed to the grid in non-periodic dims (a grid may cover less than the domain)."""
        lo, hi = super().solved_box()
        bounded = ~np.asarray(self.domain.periodic, bool)
        lo = np.where(bounded, np.maximum(lo, np.asarray(self.grid.lo, np.float64)), lo)
        hi = np.where(bounded, np.minimum(hi, np.asarray(self.grid.hi, np.float64)), hi)
        return lo, hi

    def stored_arrays(self) -> dict[str, np.ndarray]:
        arrays = {"value": self.value_grid, **self.fields_grid}
        if self.values_grid is not None:
            arrays["values"], arrays["times"] = self.values_grid, self.times
        return arrays

    def to_payload(self) -> dict[str, np.ndarray]:
        """The ``robustreach-grid-v1`` arrays described in this module's docstring."""
        arrays: dict[str, np.ndarray] = {
            "format": np.array(FORMAT), "value": self.value_grid,
            "periodic": np.asarray(self.grid.periodic, dtype=bool),
            "horizon": np.array(math.nan if self.horizon is None else float(self.horizon)),
            "controls_lo": np.asarray(self.controls.lo), "controls_hi": np.asarray(self.controls.hi),
            "domain_lo": np.asarray(self.domain.lo), "domain_hi": np.asarray(self.domain.hi),
            "domain_names": np.asarray(self.domain.names), "level": np.array(self.level),
            "system": np.array(json.dumps(self.system)), "config": np.array(json.dumps(self.config)),
            **{k: v for k, v in self.fields_grid.items()},
        }
        for i, axis in enumerate(self.grid.axes_np()):
            arrays[f"axis_{i}"] = axis
        if self.times is not None:
            arrays["values"], arrays["times"] = self.values_grid, self.times
        return arrays

    def save(self, path: str | Path) -> Path:
        """Write the ``robustreach-grid-v1`` ``.npz`` atomically (a kill mid-save keeps the old file)."""
        path = Path(path)
        if path.suffix != ".npz":
            path = path.with_suffix(".npz")
        return save_npz(path, **self.to_payload())

    @classmethod
    def from_payload(cls, a: dict[str, Any], outside: str = "raise") -> "GridValue":
        """Rebuild from the arrays of a checkpoint (``KeyError``/``ValueError`` name what is damaged)."""
        missing = [k for k in _REQUIRED if k not in a]
        ndim = len(a["periodic"]) if "periodic" in a else 0
        missing += [f"axis_{i}" for i in range(ndim) if f"axis_{i}" not in a]
        if missing:
            raise ValueError(f"grid checkpoint lacks {', '.join(missing)}")
        periodic = tuple(bool(p) for p in a["periodic"])
        axes = [np.asarray(a[f"axis_{i}"], dtype=np.float64) for i in range(len(periodic))]
        shape = tuple(len(ax) for ax in axes)
        if a["value"].shape != shape:
            raise ValueError(f"value has shape {a['value'].shape} but the axes give {shape}")
        lo, hi = [], []
        for ax, p in zip(axes, periodic):
            if len(ax) < 2 or not np.isfinite(ax).all() or not (np.diff(ax) > 0).all():
                raise ValueError("grid axes must be finite and increasing")
            h = (ax[-1] - ax[0]) / (len(ax) - 1)
            lo.append(float(ax[0]))
            hi.append(float(ax[0] + h * len(ax)) if p else float(ax[-1]))
        grid = Grid(tuple(lo), tuple(hi), shape, periodic)
        n = len(shape)
        m = len(a["controls_lo"])
        expect = {"f1": (*shape, n), "D1": (*shape, n), "f2": (*shape, n, m), "D2": (*shape, n, m)}
        for k, s in expect.items():
            if a[k].shape != s:
                raise ValueError(f"{k} has shape {a[k].shape}, expected {s}")
        names = tuple(str(s) for s in a["domain_names"]) if "domain_names" in a else ()
        domain = StateDomain(tuple(a["domain_lo"]), tuple(a["domain_hi"]), periodic, names)
        controls = ControlBox(tuple(a["controls_lo"]), tuple(a["controls_hi"]))
        try:
            system, config = json.loads(str(a["system"])), json.loads(str(a["config"]))
        except json.JSONDecodeError as err:
            raise ValueError(f"system/config entries are not JSON ({err})") from err
        horizon = float(a["horizon"])
        values, times = (a["values"], a["times"]) if "values" in a and "times" in a else (None, None)
        level = float(a["level"]) if "level" in a else 0.0
        fields = {k: a[k].reshape(grid.num_points, *a[k].shape[n:]) for k in expect}
        return cls(a["value"], grid, fields, system, controls, domain, config,
                   horizon=None if math.isnan(horizon) else horizon, values=values, times=times,
                   level=level, outside=outside)

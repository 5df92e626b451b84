"""Typed objects handed from the uncertainty stage to the solvers: nominal dynamics plus box half-widths."""
from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING, Callable

from ..hamiltonian import (GameSolution, control_gains, drift_term, dynamics_magnitude, hamiltonian_value,
                           robust_hamiltonian)
from ..systems.base import ControlAffineSystem, ControlBox, StateDomain

if TYPE_CHECKING:  # torch is imported where fields are computed: a grid filter's start-up never loads it
    from torch import Tensor


@dataclass(frozen=True)
class ModelFields:
    """Nominal dynamics and uncertainty half-widths at a batch of states, in physical units.

    ``f1, D1: (B, n)``; ``f2, D2: (B, n, m)``. The uncertain model is
    ``xdot = f1 + d1 + (f2 + d2) u`` with ``|d1| <= D1``, ``|d2| <= D2`` elementwise.
    """

    f1: Tensor
    f2: Tensor
    D1: Tensor
    D2: Tensor

    def __post_init__(self) -> None:
        if self.f1.shape != self.D1.shape or self.f2.shape != self.D2.shape:
            raise ValueError(f"fields disagree in shape: f1 {tuple(self.f1.shape)}, D1 {tuple(self.D1.shape)}, "
                             f"f2 {tuple(self.f2.shape)}, D2 {tuple(self.D2.shape)}")
        if self.f2.shape[:-1] != self.f1.shape:
            raise ValueError(f"f2 {tuple(self.f2.shape)} must be f1's shape {tuple(self.f1.shape)} plus a control axis")

    def map(self, fn: Callable[[Tensor], Tensor]) -> "ModelFields":
        """Apply ``fn`` to every field (``.to(device)``, indexing, reshaping)."""
        return ModelFields(fn(self.f1), fn(self.f2), fn(self.D1), fn(self.D2))

    def game(self, p: Tensor, controls: ControlBox) -> GameSolution:
        """The robust Hamiltonian and saddle strategies at co-states ``p`` (same batch shape)."""
        lo, hi = controls.tensors(p.device, p.dtype)
        return robust_hamiltonian(p, self.f1, self.f2, self.D1, self.D2, lo, hi)

    def played(self, sol: GameSolution) -> Tensor:
        """``xdot = f1 + d1 + (f2 + d2) u`` with both players' inputs of ``sol`` (possibly solved at other fields:
        a held input over an integration step), ``(B, n)``."""
        return self.f1 + sol.d1 + ((self.f2 + sol.d2) @ sol.u.unsqueeze(-1)).squeeze(-1)

    def hamiltonian(self, p: Tensor, controls: ControlBox) -> Tensor:
        """Only ``H = max_u min_d <p, f>`` (no strategies): the solvers' lean path, ``(B,)``."""
        lo, hi = controls.tensors(p.device, p.dtype)
        return hamiltonian_value(p, self.f1, self.f2, self.D1, self.D2, lo, hi)

    def drift(self, p: Tensor) -> Tensor:
        """The control-free part of the worst-case rate, ``p . f1 - sum_i |p_i| D1_i``, ``(B,)``."""
        return drift_term(p, self.f1, self.D1)

    def gains(self, p: Tensor) -> tuple[Tensor, Tensor]:
        """Per control: nominal gain ``a_j = p . f2_j`` and uncertainty ``s_j = sum_i |p_i| D2_ij``, ``(B, m)``."""
        return control_gains(p, self.f2, self.D2)

    def rate(self, u: Tensor, s1: Tensor | None = None, s2: Tensor | None = None) -> Tensor:
        """``xdot = f1 + d1 + (f2 + d2) u`` at controls ``u`` ``(B, m)`` with the disturbance ``d1 = s1 D1``,
        ``d2 = s2 D2`` (``s1`` ``(B, n)``, ``s2`` ``(B, n, m)`` in ``[-1, 1]``; None: the nominal rate), ``(B, n)``."""
        f1, f2 = self.f1, self.f2
        if s1 is not None:
            f1, f2 = f1 + s1 * self.D1, f2 + s2 * self.D2
        return f1 + (f2 @ u.unsqueeze(-1)).squeeze(-1)

    def magnitude(self, controls: ControlBox) -> Tensor:
        """Per-component ``max |f_i|`` over controls and uncertainty (Lax-Friedrichs coefficients)."""
        lo, hi = controls.tensors(self.f1.device, self.f1.dtype)
        return dynamics_magnitude(self.f1, self.f2, self.D1, self.D2, lo, hi)


FieldFunction = Callable[["Tensor"], ModelFields]


@dataclass
class UncertainModel:
    """``xdot = f1bar(x) + d1 + (f2bar(x) + d2) u`` with state-dependent boxes, ready for any solver.

    ``fields(x)`` evaluates everything a solver needs at a batch of states ``(B, n)``. ``name`` says
    where the bounds came from (``ours``, ``mean``, ``conformal``, ``partial``, ``truth``).
    ``input_dims``: the state dims the fields depend on (``None``: all). A grid repeats each combination
    of those dims many times (a vehicle's 51 x 51 positions for every heading and yaw rate), so
    :meth:`fields` evaluates ``fields_fn`` once per distinct combination and broadcasts.
    ``dedupe``: whether :meth:`fields` looks for repeated keys at all; a table look-up (``tabulated_model``)
    costs less than the search (``torch.unique`` sorts every row: 5% of a TurtleBot fit, whose rollouts
    evaluate 1,024 distinct states at a time).
    ``origin``: what rebuilds exactly these fields without a table, for a model that
    :func:`~robustreach.uncertainty.build_uncertain_model` made from an ensemble (the ensemble module, the
    bounds config as a dict, the system's description); a neural checkpoint above 4 field dims keeps it
    (:mod:`robustreach.neural.ensemble_fields`). Any other model (and :meth:`with_fields`) has none.
    """

    fields_fn: FieldFunction
    controls: ControlBox
    domain: StateDomain
    name: str = "model"
    info: dict | None = None
    input_dims: tuple[int, ...] | None = None
    origin: dict | None = None
    dedupe: bool = True

    @property
    def state_dim(self) -> int:
        return self.domain.dim

    @property
    def control_dim(self) -> int:
        return self.controls.dim

    def fields(self, x: Tensor, chunk: int = 65536) -> ModelFields:
        """Fields at states ``x`` (B, n), evaluated in chunks so large grids fit in memory (no autograd)."""
        import torch

        with torch.no_grad():
            return self._fields(x, chunk)

    def _fields(self, x: Tensor, chunk: int) -> ModelFields:
        import torch

        if x.ndim != 2 or x.shape[-1] != self.state_dim:
            raise ValueError(f"states must have shape (B, {self.state_dim}), got {tuple(x.shape)}")
        dims = self.input_dims
        if self.dedupe and dims is not None and len(dims) < self.state_dim and x.shape[0] > 1:
            keys, inverse = torch.unique(x[:, list(dims)], dim=0, return_inverse=True)
            if keys.shape[0] < x.shape[0] // 2:  # worth it: on random states every row is distinct
                # One representative state per distinct key (the other dims do not matter).
                first = torch.full((keys.shape[0],), x.shape[0], dtype=torch.long, device=x.device)
                first.scatter_reduce_(0, inverse, torch.arange(x.shape[0], device=x.device), "amin")
                return self._fields_chunked(x[first], chunk).map(lambda t: t[inverse])
        return self._fields_chunked(x, chunk)

    def _fields_chunked(self, x: Tensor, chunk: int) -> ModelFields:
        if x.shape[0] <= chunk:
            return self.fields_fn(x)
        import torch

        parts = [self.fields_fn(x[i:i + chunk]) for i in range(0, x.shape[0], chunk)]
        return ModelFields(*(torch.cat([getattr(p, k) for p in parts]) for k in ("f1", "f2", "D1", "D2")))

    def with_fields(self, fields_fn: FieldFunction, name: str, info: dict | None = None) -> "UncertainModel":
        """The same controls, domain and input dims with other fields (e.g. a transform of these)."""
        return UncertainModel(fields_fn, self.controls, self.domain, name, info, self.input_dims)


def system_model(system: ControlAffineSystem, name: str = "truth") -> UncertainModel:
    """The known dynamics of a system with zero uncertainty (ground truth, or an analytic nominal model)."""
    def fields(x: Tensor) -> ModelFields:
        import torch

        f1, f2 = system.f1(x), system.f2(x)
        return ModelFields(f1, f2, torch.zeros_like(f1), torch.zeros_like(f2))

    return UncertainModel(fields, system.controls, system.domain, name, {"system": system.describe()})

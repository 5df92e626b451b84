"""Everything the filter checks about its inputs before it decides: one class, one path for any batch size.

A state is never guessed at: NaN/inf or a wrong shape always raises. A finite state beyond the solved
box raises with ``outside="raise"``; with ``outside="safe"`` it is moved to the nearest point of the box,
and the filter applies ``u*`` there and flags it. A bad nominal control value (NaN, inf, outside the
control box) raises with ``on_invalid="raise"`` or is replaced by ``u*`` and flagged with ``"safe"``.
"""
from __future__ import annotations

import sys
from typing import Any, NamedTuple

import numpy as np

from ..arrays import is_tensor
from ..value import ValueFunction

# Slack on box and domain checks, relative to the box width: a float32 nominal controller that
# outputs exactly ``u_hi`` reads back as ``u_hi * (1 + 1e-8)``, which is not a bad control.
RELATIVE_SLACK = 1e-6
OUTSIDE_POLICIES = ("raise", "safe")
_HUGE = np.finfo(np.float64).max


class FilterInputError(ValueError):
    """A state, nominal control or value function the filter cannot safely act on; the message says which."""


class InputKind(NamedTuple):
    """How the caller's state arrived, so answers go back in the same form."""

    torch: bool
    single: bool
    dtype: Any
    device: Any

    def out(self, a: np.ndarray, boolean: bool = False) -> Any:
        if self.single:
            a = a[0]
        if self.torch:  # from_numpy + .to is the cheapest route; the arrays here are never reused
            import torch  # a tensor came in, so torch is loaded already (numpy callers never import it)

            return torch.from_numpy(np.asarray(a)).to(device=self.device, dtype=torch.bool if boolean else self.dtype)
        if boolean:
            return bool(a) if self.single else a
        a = a.astype(self.dtype, copy=False)
        return a.item() if self.single and a.ndim == 0 else a


def to_numpy(x: Any) -> tuple[np.ndarray, bool, Any, Any]:
    """``(array float64, is_torch, dtype, device)``; dtype is what answers are returned in."""
    if is_tensor(x):
        dtype = x.dtype if x.is_floating_point() else sys.modules["torch"].float32
        return x.numpy(force=True).astype(np.float64, copy=False), True, dtype, x.device
    try:
        a = np.asarray(x)
    except ValueError as err:  # ragged nested lists
        raise FilterInputError(f"could not read {type(x).__name__} as an array: {err}") from err
    if a.dtype.kind not in "fiub":
        raise FilterInputError(f"expected a numeric array or tensor, got {a.dtype} ({type(x).__name__})")
    dtype = a.dtype if a.dtype.kind == "f" else np.dtype(np.float64)
    return a.astype(np.float64, copy=False), False, dtype, None


def _rows(mask: np.ndarray, single: bool) -> str:
    if single:
        return "the state"
    idx = np.flatnonzero(mask)
    shown = ", ".join(str(i) for i in idx[:5]) + (", ..." if idx.size > 5 else "")
    return f"{idx.size} of {mask.size} states (rows {shown})"


class InputChecker:
    """States and nominal controls for one value function, checked and normalised (periodic dims wrapped)."""

    def __init__(self, value: ValueFunction, outside: str = "raise", on_invalid: str = "raise") -> None:
        if outside not in OUTSIDE_POLICIES:
            raise ValueError(f"outside must be one of {OUTSIDE_POLICIES}, got {outside!r}")
        if on_invalid not in ("raise", "safe"):
            raise ValueError(f"on_invalid must be 'raise' or 'safe', got {on_invalid!r}")
        self.outside, self.on_invalid = outside, on_invalid
        dom, box = value.domain, value.controls
        self.n, self.m, self.names = dom.dim, box.dim, dom.names
        self.u_lo, self.u_hi = np.asarray(box.lo, np.float64), np.asarray(box.hi, np.float64)
        u_slack = RELATIVE_SLACK * np.maximum(self.u_hi - self.u_lo, 1.0)
        self.u_lo_ok, self.u_hi_ok = self.u_lo - u_slack, self.u_hi + u_slack
        periodic = np.asarray(dom.periodic, bool)
        lo, hi = value.solved_box()
        x_slack = RELATIVE_SLACK * (hi - lo)
        # Periodic dimensions accept any finite number (they are wrapped); +-max keeps inf/NaN out.
        self.x_lo_ok = np.where(periodic, -_HUGE, lo - x_slack)
        self.x_hi_ok = np.where(periodic, _HUGE, hi + x_slack)
        self.x_lo, self.x_hi = np.where(periodic, -_HUGE, lo), np.where(periodic, _HUGE, hi)
        self.cols = np.flatnonzero(periodic)
        self.base, self.width = lo[self.cols], (hi - lo)[self.cols]
        # The common case in one comparison: inside the box and periodic coordinates already in [lo, hi).
        self.fast_lo = np.where(periodic, lo, self.x_lo_ok)
        self.fast_hi = np.where(periodic, np.nextafter(hi, -np.inf), self.x_hi_ok)

    # ---- states ------------------------------------------------------------------------------------
    def states(self, x: Any) -> tuple[np.ndarray, InputKind, np.ndarray | None]:
        """``(states (B, n), kind, outside)``: ``outside`` is ``None`` or the mask of states that were beyond
        the solved box and moved to its nearest point (only with ``outside="safe"``)."""
        xs, is_torch, dtype, device = to_numpy(x)
        single = xs.ndim == 1
        if single:
            xs = xs[None]
        if xs.ndim != 2 or xs.shape[1] != self.n:
            raise FilterInputError(f"expected a state of shape ({self.n},) or a batch (B, {self.n}) "
                                   f"({', '.join(self.names)}), got shape {tuple(np.shape(x))}")
        kind = InputKind(is_torch, single, dtype, device)
        beyond = None
        # One pass catches NaN, inf, leaving the box and periodic coordinates to wrap; the rest is rare.
        if not ((xs >= self.fast_lo) & (xs <= self.fast_hi)).all():
            if not ((xs >= self.x_lo_ok) & (xs <= self.x_hi_ok)).all():
                xs, beyond = self._outside(xs, single)
            if self.cols.size:
                xs = self._wrap(xs)
        return xs, kind, beyond

    def _outside(self, xs: np.ndarray, single: bool) -> tuple[np.ndarray, np.ndarray]:
        bad = ~np.isfinite(xs)
        if bad.any():
            r, c = np.argwhere(bad)[0]
            raise FilterInputError(f"NaN or inf in {_rows(bad.any(1), single)} (first: {self.names[c]} = {xs[r, c]}); "
                                   "a non-finite state always raises: there is no safe control for an unknown state")
        out = (xs < self.x_lo_ok) | (xs > self.x_hi_ok)
        if self.outside == "raise":
            r, c = np.argwhere(out)[0]
            raise FilterInputError(
                f"{_rows(out.any(1), single)}: outside the solved domain (first: {self.names[c]} = {xs[r, c]:.6g} "
                f"not in [{self.x_lo[c]:.6g}, {self.x_hi[c]:.6g}]); the value function is unknown there "
                "(outside='safe' applies the safety control at the nearest solved state instead)")
        return np.clip(xs, self.x_lo, self.x_hi), out.any(1)

    def _wrap(self, xs: np.ndarray) -> np.ndarray:
        """Periodic coordinates into ``[lo, hi)``; only copies when some state needs it (usually none)."""
        p = xs[:, self.cols]
        if ((p >= self.base) & (p < self.base + self.width)).all():
            return xs
        xs = xs.copy()
        xs[:, self.cols] = self.base + np.mod(p - self.base, self.width)
        return xs

    # ---- nominal controls ---------------------------------------------------------------------------
    def nominal(self, u: Any, batch: int, single: bool) -> np.ndarray:
        """Nominal controls ``(B, m)``; one ``(m,)`` control is broadcast to every state."""
        un = to_numpy(u)[0]
        if single and un.ndim == 0 and self.m == 1:
            un = un.reshape(1)
        if single:
            if un.shape != (self.m,):
                raise FilterInputError(f"expected a nominal control of shape ({self.m},) for one state, got {un.shape}")
            return un[None]
        if un.shape == (self.m,):
            return np.broadcast_to(un, (batch, self.m))
        if un.shape != (batch, self.m):
            raise FilterInputError(f"expected nominal controls of shape ({batch}, {self.m}) (or ({self.m},)) "
                                   f"for {batch} states, got {un.shape}")
        return un

    def invalid_nominal(self, un: np.ndarray, single: bool) -> np.ndarray:
        """Mask ``(B,)`` of NaN/inf/out-of-box nominal controls; raises on any with ``on_invalid="raise"``."""
        ok = (un >= self.u_lo_ok) & (un <= self.u_hi_ok)  # False for NaN too
        invalid = ~ok.all(1)
        if self.on_invalid == "raise" and invalid.any():
            r, c = np.argwhere(~ok)[0]
            raise FilterInputError(
                f"nominal control NaN, inf or outside the control box for {_rows(invalid, single)} "
                f"(first: u[{c}] = {un[r, c]} not in [{self.u_lo[c]}, {self.u_hi[c]}]); "
                "pass on_invalid='safe' to apply the safety control instead")
        return invalid


__all__ = ["FilterInputError", "InputChecker", "InputKind", "to_numpy", "OUTSIDE_POLICIES", "RELATIVE_SLACK"]

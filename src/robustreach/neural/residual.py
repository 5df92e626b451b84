"""The HJI variational-inequality residual of the robust BRT in time-to-go form.

With ``t`` the forward time and the VI ``min{ D_t V + H(x, grad V), l(x) - V } = 0``, ``V(x, T) = l(x)``,
substitute time-to-go ``tau = T - t`` (so ``D_t V = -D_tau V``) to get

    min{ H(x, grad_x V) - D_tau V,  l(x) - V } = 0,   V(x, 0) = l(x).

Where the constraint ``V <= l`` is slack, ``D_tau V = H``; where it binds, ``V = l`` and ``D_tau V <= H``.
(Equivalently ``D_tau V = min(0, H)`` in the tube form the grid solver uses.) ``H`` is the one robust
Hamiltonian, :func:`robustreach.hamiltonian.hamiltonian_value`, on the uncertain model's fields. A batch of a
network with heads carries the failure function's parts ``(B, K)``; ``l`` is their minimum.
"""
from __future__ import annotations

import torch
from torch import Tensor

from ..hamiltonian import hamiltonian_value
from .networks import ValueNetwork, floored
from .sampling import PointBatch


def hji_residual(net: ValueNetwork, batch: PointBatch, u_lo: Tensor, u_hi: Tensor) -> tuple[Tensor, Tensor]:
    """``(residual, V)`` at a batch, both ``(B,)``; the residual is differentiable in the network weights."""
    v, grad_x, dv_dtau = net.value_and_derivatives(batch.x, batch.tau, batch.l, batch.grad_l)
    f = batch.fields
    H = hamiltonian_value(grad_x, f.f1, f.f2, f.D1, f.D2, u_lo, u_hi)
    l = floored(batch.l, None, net.floor)[0]  # the VI of the failure function the network solves
    if l.ndim == 2:  # the parts of l (a network with heads): l is their minimum
        l = l.amin(-1)
    return torch.minimum(H - dv_dtau, l - v), v

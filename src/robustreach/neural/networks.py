"""Value networks: input embedding, SIREN and plain MLP, and the exact-boundary-condition value form.

Every network here can return its scalar output together with its gradient with respect to its inputs
(``forward_with_input_gradient``): the input gradient is back-propagated by hand, one matmul a layer,
and the embedding's Jacobian (``InputEmbedding.forward_with_tangents``) maps it to ``(x, tau)``. The
result is an ordinary differentiable function of the weights, so a training step needs a single
backward pass instead of autograd's ``create_graph=True`` double backward, and ``torch.compile`` can
fuse it (measured: 116 vs 137 ms a step eager at 8192 points, 24 ms compiled at 4096, one thread).
``tests/test_neural.py`` checks these derivatives against autograd.
"""
from __future__ import annotations

import math
from dataclasses import asdict, dataclass
from typing import Callable

import torch
from torch import Tensor, nn

from ..systems.base import StateDomain
from .activations import activation_and_slope
from .trunks import TRUNK_KINDS, TrunkLayers



@dataclass(frozen=True)
class NetworkConfig:
    """Architecture of the value network (stored in checkpoints to rebuild it).

    ``kind``: ``siren`` (sine activations, SIREN initialisation, ``first_omega`` on the first layer) or
    ``mlp`` (``activation`` in tanh / relu / softplus, Xavier initialisation). ``heads``: outputs, one per
    part of the failure function (:class:`ValueNetwork`); 1 is the plain form. ``trunks``: ``shared`` (one hidden
    stack feeds every head) or ``per_head`` (:class:`~robustreach.neural.trunks.TrunkLayers`: a stack of
    ``hidden`` for each head; with one head it is the plain form).
    """

    kind: str = "siren"
    hidden: tuple[int, ...] = (128, 128, 128)
    activation: str = "tanh"
    first_omega: float = 10.0
    hidden_omega: float = 30.0
    heads: int = 1
    trunks: str = "shared"

    def __post_init__(self) -> None:
        object.__setattr__(self, "hidden", tuple(int(h) for h in self.hidden))
        object.__setattr__(self, "heads", int(self.heads))
        if self.heads < 1:
            raise ValueError(f"heads must be at least 1, got {self.heads}")
        if self.trunks not in TRUNK_KINDS:
            raise ValueError(f"trunks must be one of {', '.join(TRUNK_KINDS)}, got {self.trunks!r}")
        if self.kind not in ("siren", "mlp"):
            raise ValueError(f"network kind must be 'siren' or 'mlp', got {self.kind!r}")
        if self.kind == "mlp" and self.activation not in ("tanh", "relu", "softplus"):
            raise ValueError(f"mlp activation must be tanh, relu or softplus, got {self.activation!r}")
        if not self.hidden or min(self.hidden) < 1:
            raise ValueError(f"hidden sizes must be positive, got {self.hidden}")

    def to_dict(self) -> dict:
        d = asdict(self)
        d["hidden"] = list(self.hidden)
        return d


class InputEmbedding(nn.Module):
    """Map ``(x, tau)`` to network features: periodic dims as ``(sin, cos)``, the rest and ``tau`` to [-1, 1].

    Non-periodic dim ``i``: ``2 (x_i - lo_i) / (hi_i - lo_i) - 1``. Periodic dim: angle
    ``2 pi (x_i - lo_i) / (hi_i - lo_i)`` as its sine and cosine, which makes the network exactly periodic.
    Time: ``2 tau / horizon - 1``.
    """

    def __init__(self, domain: StateDomain, horizon: float) -> None:
        super().__init__()
        lo, hi = domain.tensors()
        self.register_buffer("lo", lo, persistent=False)
        self.register_buffer("width", hi - lo, persistent=False)
        self.periodic = tuple(domain.periodic)
        self.horizon = float(horizon)
        self.n = domain.dim
        self.out_features = self.n + int(sum(domain.periodic)) + 1

    def forward(self, x: Tensor, tau: Tensor) -> Tensor:
        return self.forward_with_tangents(x, tau, tangents=False)[0]

    def forward_with_tangents(self, x: Tensor, tau: Tensor, tangents: bool = True) -> tuple[Tensor, Tensor | None]:
        """Features ``(B, F)`` and, if asked, their derivatives ``(n + 1, B, F)`` w.r.t. ``(x_1..x_n, tau)``."""
        unit = (x - self.lo) / self.width  # (B, n) in [0, 1] inside the domain
        feats, jac_cols = [], []  # jac_cols: for each feature, (input index, d feature / d input) pairs
        for i in range(self.n):
            if self.periodic[i]:
                angle = 2 * math.pi * unit[:, i]
                scale = 2 * math.pi / self.width[i]
                feats += [torch.sin(angle), torch.cos(angle)]
                jac_cols += [(i, scale * torch.cos(angle)), (i, -scale * torch.sin(angle))]
            else:
                feats.append(2 * unit[:, i] - 1)
                jac_cols.append((i, 2.0 / self.width[i]))
        feats.append(2 * tau / self.horizon - 1)
        jac_cols.append((self.n, 2.0 / self.horizon))
        h = torch.stack(feats, dim=-1)
        if not tangents:
            return h, None
        dh = h.new_zeros(self.n + 1, *h.shape)
        for f, (i, d) in enumerate(jac_cols):
            dh[i, :, f] = d
        return h, dh


class _Layers(nn.Module):
    """A stack of linear layers with one activation, each optionally scaled by an ``omega`` (SIREN)."""

    def __init__(self, sizes: list[int], act: str, omegas: list[float]) -> None:
        super().__init__()
        self.linears = nn.ModuleList(nn.Linear(a, b) for a, b in zip(sizes[:-1], sizes[1:]))
        self.act = act
        self.omegas = omegas  # per hidden layer; the output layer is plain linear
        # Hidden-to-hidden matmuls may run in bfloat16 (AMX CPUs, GPUs); the input layer, whose
        # pre-activations are scaled by a large omega, and the output layer stay in float32.
        self.hidden_dtype: torch.dtype | None = None

    def _linear(self, j: int, h: Tensor) -> Tensor:
        lin = self.linears[j]
        if self.hidden_dtype is None or j == 0 or j == len(self.linears) - 1:
            return lin(h)
        dt = self.hidden_dtype
        return nn.functional.linear(h.to(dt), lin.weight.to(dt), lin.bias.to(dt)).to(h.dtype)

    def _back(self, j: int, g: Tensor) -> Tensor:
        """``g @ W_j``: the input-gradient step through linear layer ``j``."""
        w = self.linears[j].weight
        if self.hidden_dtype is None or j == 0:
            return g @ w
        return (g.to(self.hidden_dtype) @ w.to(self.hidden_dtype)).to(g.dtype)

    def _act(self, z: Tensor, omega: float) -> tuple[Tensor, Tensor]:
        """Activation value and its derivative w.r.t. ``z``."""
        return activation_and_slope(self.act, z, omega)

    def forward(self, h: Tensor) -> Tensor:
        for k, lin in enumerate(self.linears[:-1]):
            h = self._act(lin(h), self.omegas[k])[0]
        return self.linears[-1](h)

    def forward_with_input_gradient(self, h: Tensor, choose: Callable[[Tensor], Tensor] | None = None
                                    ) -> tuple[Tensor, Tensor, Tensor | None]:
        """One output ``(B,)``, its gradient w.r.t. the input features ``(B, in)`` and which output it is.

        With one output that is it (the index is None); with several, ``choose`` maps all outputs ``(B, K)``
        to the index ``(B,)`` of the one to differentiate. The input gradient is back-propagated by hand
        (one matmul a layer), so the result stays an ordinary differentiable function of the weights: the
        training step needs one backward pass.
        """
        slopes = []
        for j in range(len(self.linears) - 1):
            h, da = self._act(self._linear(j, h), self.omegas[j])
            slopes.append(da)
        last = self.linears[-1]
        outs = last(h)
        if outs.shape[-1] == 1:
            k, out = None, outs.squeeze(-1)
            g = last.weight.expand(h.shape[0], -1)  # d out / d h_L, (B, H_L)
        else:
            if choose is None:
                raise ValueError("a network with several outputs needs choose() to pick the one to differentiate")
            k = choose(outs.detach())
            out = outs.gather(1, k.unsqueeze(1)).squeeze(1)
            g = last.weight[k]
        for j in range(len(slopes) - 1, -1, -1):
            g = self._back(j, g * slopes[j])
        return out, g, k


def _siren_init(layers: _Layers, first_omega: float, hidden_omega: float) -> None:
    """SIREN initialisation (Sitzmann et al. 2020): first layer U(-1/in, 1/in), later U(+-sqrt(6/in)/omega)."""
    with torch.no_grad():
        for j, lin in enumerate(layers.linears):
            fan_in = lin.weight.shape[1]
            bound = 1.0 / fan_in if j == 0 else math.sqrt(6.0 / fan_in) / hidden_omega
            lin.weight.uniform_(-bound, bound)
            lin.bias.uniform_(-bound, bound)


def build_layers(config: NetworkConfig, in_features: int) -> _Layers | TrunkLayers:
    """The hidden stack ``in_features -> hidden... -> heads`` for a :class:`NetworkConfig` (with
    ``trunks="per_head"``, one such stack of ``hidden`` per head)."""
    siren = config.kind == "siren"
    act = "sine" if siren else config.activation
    omegas = [config.first_omega] + [config.hidden_omega] * (len(config.hidden) - 1) if siren else [1.0] * len(config.hidden)
    if config.trunks == "per_head" and config.heads > 1:
        trunks = TrunkLayers(in_features, config.hidden, config.heads, act, omegas)
        if siren:
            trunks.init_siren(config.first_omega, config.hidden_omega)
        else:
            trunks.init_xavier()
        return trunks
    layers = _Layers([in_features, *config.hidden, config.heads], act, omegas)
    if siren:
        _siren_init(layers, config.first_omega, config.hidden_omega)
    else:
        for lin in layers.linears:
            nn.init.xavier_uniform_(lin.weight)
            nn.init.zeros_(lin.bias)
    return layers


def floored(l: Tensor, grad_l: Tensor | None, floor: float | None) -> tuple[Tensor, Tensor | None]:
    """``max(l, -floor)`` and its gradient (zero below the floor); unchanged if ``floor`` is None.

    Why this is exact: the BRT value is a max-min over strategies of ``min_t l(x(t))``, and the
    nondecreasing map ``max(., -c)`` commutes with every min and max in it, so the value of the floored
    failure function is ``max(V, -c)``: the same sign everywhere, the same zero level set, but flat at
    ``-c`` over the failure set's interior and deep inside the BRT, which the network then need not
    learn (at 6-D that is 99.8% of the box).
    """
    if floor is None:
        return l, grad_l
    lf = torch.clamp(l, min=-floor)
    return lf, None if grad_l is None else torch.where((l > -floor).unsqueeze(-1), grad_l, torch.zeros_like(grad_l))


class ValueNetwork(nn.Module):
    """``V(x, tau) = l(x) + (tau / T) * scale * NN(x, tau)``: the boundary condition ``V(x, 0) = l(x)`` is exact.

    ``tau`` is time-to-go in ``[0, T]``. ``l(x)`` (and its gradient) are supplied by the caller, so the
    network does not need to know the failure function; :meth:`value` and :meth:`value_and_derivatives`
    take them as arguments. ``scale`` sets the size of the learnt correction (about the range of ``l``).
    ``floor`` (``c > 0``, or None): the network represents ``max(V, -c)``, the value of the floored
    failure function ``max(l, -c)`` (:func:`floored`), so ``l`` is floored on the way in.

    Heads (``config.heads = K > 1``): the caller passes the parts ``l_k`` ``(B, K)`` of a failure function
    ``l = min_k l_k`` (keep-in bounds, obstacles, domain edges, product copies) and the network is
    ``V = min_k (l_k + (tau / T) * scale * NN_k)``, one output per part. The boundary condition stays
    exact (``min_k l_k = l`` at ``tau = 0``) and every function ``V <= l`` is still representable
    (``NN_k = (V - l_k) T / (tau scale)``), but a value that is a minimum of per-part values, exactly so
    for independent copies and nearly so where constraints barely interact, needs no kink inside one
    smooth output: each head learns its own part's value, and only where it is the smallest.
    """

    def __init__(self, config: NetworkConfig, domain: StateDomain, horizon: float, scale: float = 1.0,
                 floor: float | None = None) -> None:
        super().__init__()
        if horizon <= 0:
            raise ValueError(f"horizon must be positive, got {horizon}")
        if floor is not None and not floor > 0:
            raise ValueError(f"the value floor must be positive (or None), got {floor}")
        self.config = config
        self.domain = domain
        self.horizon = float(horizon)
        self.scale = float(scale)
        self.floor = None if floor is None else float(floor)
        self.heads = config.heads
        self.embed = InputEmbedding(domain, horizon)
        self.layers = build_layers(config, self.embed.out_features)

    def _parts(self, l: Tensor) -> Tensor:
        """The failure values as ``(B, K)`` parts (a plain ``(B,)`` ``l`` is one part)."""
        parts = l.unsqueeze(-1) if l.ndim == 1 else l
        if parts.shape[-1] != self.heads:
            raise ValueError(f"this network has {self.heads} head(s) and needs that many failure parts, got "
                             f"{parts.shape[-1]}")
        return parts

    def correction(self, x: Tensor, tau: Tensor) -> Tensor:
        """``NN(x, tau)``, shape ``(B,)``, or ``(B, K)`` with several heads."""
        out = self.layers(self.embed(x, tau))
        return out.squeeze(-1) if self.heads == 1 else out

    def head_values(self, x: Tensor, tau: Tensor, l: Tensor, clamp: bool = False) -> Tensor:
        """Each head's value ``l_k + (tau / T) NN_k(x, tau)``, ``(B, K)`` (``(B, 1)`` for one head), each clamped to
        its own part with ``clamp``; :meth:`value` is their minimum. With a product's parts, the heads of one
        copy's parts estimate that copy's value (``scripts/highdim_heads.py``)."""
        parts = floored(self._parts(l), None, self.floor)[0]
        w = (tau / self.horizon * self.scale).unsqueeze(-1)
        heads = parts + w * self.layers(self.embed(x, tau))
        return torch.minimum(heads, parts) if clamp else heads

    def value(self, x: Tensor, tau: Tensor, l: Tensor, clamp: bool = True) -> Tensor:
        """``V(x, tau)`` from the precomputed failure values ``l = l(x)`` (``(B, K)`` parts with heads), ``(B,)``.

        ``clamp``: return ``min(V, l)``. The true value never exceeds ``l`` (the state has not failed
        yet), so clamping can only move the network closer to it, pointwise; training uses the raw form,
        whose residual term ``l - V`` already penalises ``V > l`` and keeps a gradient there. (Clamping each
        head to its part and then taking the minimum is the same: ``min_k min(h_k, l_k) = min(V, min_k l_k)``.)
        """
        return self.head_values(x, tau, l, clamp).amin(-1)

    def value_and_derivatives(self, x: Tensor, tau: Tensor, l: Tensor, grad_l: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        """``V``, ``grad_x V`` ``(B, n)`` and ``dV/dtau`` ``(B,)`` by forward tangents (differentiable in the weights).

        With heads, ``l`` ``(B, K)`` and ``grad_l`` ``(B, K, n)`` are the parts and their gradients; the
        derivatives are those of the smallest head (a subgradient where two tie)."""
        if self.heads > 1:
            l = self._parts(l)
        elif l.ndim == 2:  # one part given as (B, 1), (B, 1, n): l itself
            l, grad_l = self._parts(l)[:, 0], grad_l[:, 0]
        l, grad_l = floored(l, grad_l, self.floor)
        h, dh = self.embed.forward_with_tangents(x, tau)
        w = self.scale / self.horizon
        if self.heads == 1:
            nn_val, gh, _ = self.layers.forward_with_input_gradient(h)
        else:
            wt = (w * tau).unsqueeze(-1)
            nn_val, gh, k = self.layers.forward_with_input_gradient(h, lambda out: (l + wt * out).argmin(-1))
            l = l.gather(1, k.unsqueeze(1)).squeeze(1)
            grad_l = grad_l.gather(1, k.view(-1, 1, 1).expand(-1, 1, grad_l.shape[-1])).squeeze(1)
        dnn = torch.einsum("kbf,bf->kb", dh, gh)  # d NN / d (x, tau), (n + 1, B)
        v = l + w * tau * nn_val
        grad_x = grad_l + (w * tau).unsqueeze(-1) * dnn[:-1].T
        dv_dtau = w * (nn_val + tau * dnn[-1])
        return v, grad_x, dv_dtau


def smallest_part(parts: Tensor, grads: Tensor) -> tuple[Tensor, Tensor]:
    """``min_k l_k`` ``(B,)`` and the gradient of the part that attains it ``(B, n)``, from parts ``(B, K)`` and
    their gradients ``(B, K, n)`` (the first of tied parts)."""
    k = parts.argmin(-1)
    rows = torch.arange(k.numel(), device=k.device)
    return parts[rows, k], grads[rows, k]


def parts_with_gradient(parts: Callable[[Tensor], Tensor], x: Tensor) -> tuple[Tensor, Tensor]:
    """Failure parts ``(B, K)`` and their gradients ``(B, K, n)`` by autograd (one backward pass a part)."""
    with torch.enable_grad():
        xg = x.detach().requires_grad_(True)
        values = parts(xg)
        grads = []
        for k in range(values.shape[-1]):
            col = values[:, k]
            if not col.requires_grad:
                if col.numel() and bool((col != col.reshape(-1)[0]).any()):
                    raise ValueError("a failure part varies with the state but has no autograd graph")
                grads.append(torch.zeros_like(xg))
                continue
            (g,) = torch.autograd.grad(col.sum(), xg, retain_graph=k + 1 < values.shape[-1])
            grads.append(g)
    return values.detach(), torch.stack(grads, 1).detach()


def failure_with_gradient(failure: Callable[[Tensor], Tensor], x: Tensor) -> tuple[Tensor, Tensor]:
    """``l(x)`` and ``grad l(x)`` by autograd (the failure function has no parameters; no graph is kept).
    A constant failure function (no graph) has a zero gradient; a varying one without a graph (computed
    through numpy or ``detach``) is an error, not a silent zero gradient."""
    with torch.enable_grad():
        xg = x.detach().requires_grad_(True)
        l = failure(xg)
        if not l.requires_grad:
            if l.numel() and bool((l != l.reshape(-1)[0]).any()):
                raise ValueError("the failure function varies with the state but has no autograd graph "
                                 "(computed through numpy or detach?); write it with torch operations")
            return l.detach(), torch.zeros_like(xg)
        (g,) = torch.autograd.grad(l.sum(), xg)
    return l.detach(), g.detach()

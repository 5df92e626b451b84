"""One hidden stack per head: ``K`` SIREN or MLP trunks side by side, evaluated as batched matmuls.

With a shared trunk every head reads the same hidden features, so features one head needs leak into the
others unless the output weights cancel them exactly. For a failure function ``l = min_k l_k`` whose parts
are nearly independent (the copies of a product, far-apart obstacles) each head's value depends on its own
coordinates, and that leak is error: session 18 measured it at 6-D as a head moving by 0.010-0.014 when
only another copy's coordinates move (``scripts/highdim_heads.py``). Separate trunks remove the shared
features; each still sees every input, so the heads can still couple where the dynamics do.

:class:`TrunkLayers` has the interface of ``networks._Layers`` (``forward``, ``forward_with_input_gradient``,
``act``, ``omegas``, ``hidden_dtype``), so :class:`~robustreach.neural.networks.ValueNetwork` takes either.
"""
from __future__ import annotations

import math
from typing import Callable

import torch
from torch import Tensor, nn

from .activations import activation_and_slope

TRUNK_KINDS = ("shared", "per_head")  # one hidden stack for every head, or one each (this module)


class TrunkLayers(nn.Module):
    """``heads`` stacks ``in_features -> hidden... -> 1``, one per head; outputs ``(B, heads)``.

    The first layer is one dense matmul (all trunks read the same input); the later ones are batched over
    the trunks (weights ``(K, out, in)``).
    """

    def __init__(self, in_features: int, hidden: tuple[int, ...], heads: int, act: str, omegas: list[float]) -> None:
        super().__init__()
        if heads < 2:
            raise ValueError(f"separate trunks need at least 2 heads, got {heads}")
        self.heads, self.hidden, self.act, self.omegas = heads, tuple(hidden), act, omegas
        self.hidden_dtype: torch.dtype | None = None  # kept for the _Layers interface; always float32 here
        self.first = nn.Linear(in_features, heads * hidden[0])
        self.weights = nn.ParameterList(nn.Parameter(torch.empty(heads, b, a)) for a, b in zip(hidden[:-1], hidden[1:]))
        self.biases = nn.ParameterList(nn.Parameter(torch.empty(heads, b)) for b in hidden[1:])
        self.out_weight = nn.Parameter(torch.empty(heads, hidden[-1]))
        self.out_bias = nn.Parameter(torch.empty(heads))

    def init_siren(self, first_omega: float, hidden_omega: float) -> None:
        """SIREN initialisation of every trunk (fan-in is a trunk's own width)."""
        with torch.no_grad():
            bound = 1.0 / self.first.weight.shape[1]
            self.first.weight.uniform_(-bound, bound)
            self.first.bias.uniform_(-bound, bound)
            for w, b in [*zip(self.weights, self.biases), (self.out_weight, self.out_bias)]:
                bound = math.sqrt(6.0 / w.shape[-1]) / hidden_omega
                w.uniform_(-bound, bound)
                b.uniform_(-bound, bound)

    def init_xavier(self) -> None:
        """Xavier-uniform weights and zero biases, per trunk."""
        with torch.no_grad():
            nn.init.xavier_uniform_(self.first.weight)
            nn.init.zeros_(self.first.bias)
            for w, b in [*zip(self.weights, self.biases), (self.out_weight, self.out_bias)]:
                fan_in, fan_out = w.shape[-1], (w.shape[-2] if w.ndim == 3 else 1)
                bound = math.sqrt(6.0 / (fan_in + fan_out))
                w.uniform_(-bound, bound)
                nn.init.zeros_(b)

    def dense_weights(self) -> list[tuple[Tensor, Tensor]]:
        """The same function as one wide dense stack: ``(weight, bias)`` a layer, the later weights
        block-diagonal (trunk ``k`` owns rows and columns ``k H .. (k + 1) H``); for the numpy mirror, whose
        one-state queries cost numpy calls, not flops."""
        layers = [(self.first.weight, self.first.bias)]
        layers += [(torch.block_diag(*w), b.flatten()) for w, b in zip(self.weights, self.biases)]
        layers.append((torch.block_diag(*self.out_weight.unsqueeze(1)), self.out_bias))
        return [(w.detach(), b.detach()) for w, b in layers]

    def _act(self, z: Tensor, omega: float) -> tuple[Tensor, Tensor]:
        return activation_and_slope(self.act, z, omega)

    def _hidden(self, h: Tensor) -> tuple[Tensor, list[Tensor]]:
        """Last hidden features ``(K, B, H_L)`` (trunk-major, so each layer is one ``bmm``) and every layer's
        activation slope."""
        z = self.first(h).unflatten(-1, (self.heads, self.hidden[0])).transpose(0, 1)  # (K, B, H_0)
        h, da = self._act(z, self.omegas[0])
        slopes = [da]
        for j, (w, b) in enumerate(zip(self.weights, self.biases)):
            h, da = self._act(torch.baddbmm(b.unsqueeze(1), h, w.transpose(1, 2)), self.omegas[j + 1])
            slopes.append(da)
        return h, slopes

    def _outputs(self, last: Tensor) -> Tensor:
        """Every head's output ``(B, K)`` from the last hidden features ``(K, B, H_L)``."""
        return torch.bmm(last, self.out_weight.unsqueeze(-1)).squeeze(-1).T + self.out_bias

    def forward(self, h: Tensor) -> Tensor:
        return self._outputs(self._hidden(h)[0])

    def forward_with_input_gradient(self, h: Tensor, choose: Callable[[Tensor], Tensor] | None = None
                                    ) -> tuple[Tensor, Tensor, Tensor]:
        """The chosen head's output ``(B,)``, its gradient w.r.t. the input features ``(B, in)``, the head ``(B,)``.

        As ``_Layers.forward_with_input_gradient`` (``choose`` maps all outputs ``(B, K)`` to the index to
        differentiate). Only the chosen trunk carries a gradient, so the others' are masked to zero on the
        way back (one batched matmul a layer, as the forward pass)."""
        if choose is None:
            raise ValueError("a network with several outputs needs choose() to pick the one to differentiate")
        last, slopes = self._hidden(h)
        outs = self._outputs(last)
        k = choose(outs.detach())
        out = outs.gather(1, k.unsqueeze(1)).squeeze(1)
        mask = nn.functional.one_hot(k, self.heads).to(last.dtype).T.unsqueeze(-1)  # (K, B, 1)
        g = mask * self.out_weight.unsqueeze(1)  # d out / d last hidden, (K, B, H_L)
        for j in range(len(slopes) - 1, 0, -1):
            g = torch.bmm(g * slopes[j], self.weights[j - 1])
        g = (g * slopes[0]).transpose(0, 1).flatten(1) @ self.first.weight  # (B, in)
        return out, g, k


__all__ = ["TRUNK_KINDS", "TrunkLayers"]

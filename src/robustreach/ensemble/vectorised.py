"""K control-affine MLP members evaluated as one batched network (one matmul per layer for all members).

Member ``k`` is a pair of ordinary MLPs, ``NN1^k: R^d -> R^n`` and ``NN2^k: R^d -> R^(n*m)``. Their
weights are stacked along a leading axis so a forward and backward pass over all members is a handful
of ``torch.baddbmm`` calls, not a Python loop. The two sub-nets of every member share the hidden-layer
shapes, so their hidden layers are stacked too (``2K`` slices: ``0..K-1`` are the NN1s, ``K..2K-1``
the NN2s) and only the two output heads are separate. Parameters of different slices never meet in
an operation, so each member's gradient depends on its own weights and loss only.
"""
from __future__ import annotations

import math
from typing import Callable, Sequence

import torch
from torch import Tensor, nn

ACTIVATIONS: dict[str, tuple[Callable[[Tensor], Tensor], type[nn.Module]]] = {
    "relu": (torch.relu, nn.ReLU),
    "tanh": (torch.tanh, nn.Tanh),
    "softplus": (nn.functional.softplus, nn.Softplus),
    "silu": (nn.functional.silu, nn.SiLU),
    "elu": (nn.functional.elu, nn.ELU),
    "gelu": (nn.functional.gelu, nn.GELU),
}


def _uniform(shape: tuple[int, ...], fan_in: int, generator: torch.Generator) -> Tensor:
    # The default nn.Linear initialisation, U(-1/sqrt(fan_in), 1/sqrt(fan_in)), drawn per member.
    bound = 1.0 / math.sqrt(fan_in) if fan_in > 0 else 0.0
    return (torch.rand(shape, generator=generator) * 2.0 - 1.0) * bound


class ControlAffineEnsembleNet(nn.Module):
    """The raw nets of ``num_members`` control-affine members: ``g1 (K, B, n)`` and ``g2 (K, B, n, m)``.

    Works in whatever units its inputs and outputs are given in; the physical-unit conversion lives in
    :class:`robustreach.ensemble.EnsembleModule`.

    Args:
        num_members: ``K``.
        in_dim: input features ``d``.
        state_dim: ``n`` (outputs of NN1; NN2 has ``n * m``).
        control_dim: ``m``.
        hidden: hidden-layer widths, shared by NN1 and NN2 (paper pendulum: 3 x 256).
        activation: one of :data:`ACTIVATIONS`.
        seed: seeds the initialisation; members are successive draws, hence different.
    """

    def __init__(self, num_members: int, in_dim: int, state_dim: int, control_dim: int,
                 hidden: Sequence[int] = (256, 256, 256), activation: str = "relu", seed: int = 0) -> None:
        super().__init__()
        if num_members < 1:
            raise ValueError(f"an ensemble needs at least one member, got num_members={num_members}")
        if activation not in ACTIVATIONS:
            raise ValueError(f"unknown activation {activation!r}; known: {sorted(ACTIVATIONS)}")
        if any(int(h) < 1 for h in hidden):
            raise ValueError(f"hidden widths must be positive, got {list(hidden)}")
        self.num_members, self.in_dim = num_members, in_dim
        self.state_dim, self.control_dim = state_dim, control_dim
        self.hidden = [int(h) for h in hidden]
        self.activation = activation
        self._act = ACTIVATIONS[activation][0]
        gen = torch.Generator().manual_seed(seed)
        K2 = 2 * num_members
        widths = [in_dim, *self.hidden]
        self.weights = nn.ParameterList()
        self.biases = nn.ParameterList()
        for a, b in zip(widths[:-1], widths[1:]):
            self.weights.append(nn.Parameter(_uniform((K2, a, b), a, gen)))
            self.biases.append(nn.Parameter(_uniform((K2, 1, b), a, gen)))
        last = widths[-1]
        n, nm = state_dim, state_dim * control_dim
        self.head1_w = nn.Parameter(_uniform((num_members, last, n), last, gen))
        self.head1_b = nn.Parameter(_uniform((num_members, 1, n), last, gen))
        self.head2_w = nn.Parameter(_uniform((num_members, last, nm), last, gen))
        self.head2_b = nn.Parameter(_uniform((num_members, 1, nm), last, gen))

    def forward(self, features: Tensor) -> tuple[Tensor, Tensor]:
        """``features (B, d)`` -> ``g1 (K, B, n)``, ``g2 (K, B, n, m)``."""
        K, B = self.num_members, features.shape[0]
        h = features.unsqueeze(0).expand(2 * K, B, features.shape[-1])
        for w, b in zip(self.weights, self.biases):
            h = self._act(torch.baddbmm(b, h, w))
        g1 = torch.baddbmm(self.head1_b, h[:K], self.head1_w)
        g2 = torch.baddbmm(self.head2_b, h[K:], self.head2_w)
        return g1, g2.reshape(K, B, self.state_dim, self.control_dim)

    def subnets(self, k: int) -> tuple[nn.Sequential, nn.Sequential]:
        """Member ``k`` as two ordinary ``nn.Sequential`` MLPs (copies): for checks and export."""
        if not 0 <= k < self.num_members:
            raise IndexError(f"member {k} out of range for an ensemble of {self.num_members}")
        act_cls = ACTIVATIONS[self.activation][1]

        def build(slice_: int, head_w: Tensor, head_b: Tensor) -> nn.Sequential:
            layers: list[nn.Module] = []
            for w, b in zip(self.weights, self.biases):
                lin = nn.Linear(w.shape[1], w.shape[2], dtype=w.dtype, device=w.device)
                with torch.no_grad():
                    lin.weight.copy_(w[slice_].T)
                    lin.bias.copy_(b[slice_, 0])
                layers += [lin, act_cls()]
            out = nn.Linear(head_w.shape[0], head_w.shape[1], dtype=head_w.dtype, device=head_w.device)
            with torch.no_grad():
                out.weight.copy_(head_w.T)
                out.bias.copy_(head_b[0])
            layers.append(out)
            return nn.Sequential(*layers)

        K = self.num_members
        return (build(k, self.head1_w[k], self.head1_b[k]), build(K + k, self.head2_w[k], self.head2_b[k]))

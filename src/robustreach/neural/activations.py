"""The value networks' activations, each with its derivative (the hand back-propagated input gradient needs both)."""
from __future__ import annotations

import torch
from torch import Tensor, nn


def activation_and_slope(act: str, z: Tensor, omega: float) -> tuple[Tensor, Tensor]:
    """Activation value and its derivative w.r.t. ``z``: ``sine`` is SIREN's ``sin(omega z)``; ``tanh``,
    ``relu`` and ``softplus`` ignore ``omega``."""
    if act == "sine":
        wz = omega * z
        return torch.sin(wz), omega * torch.cos(wz)
    if act == "tanh":
        t = torch.tanh(z)
        return t, 1 - t * t
    if act == "relu":
        return torch.relu(z), (z > 0).to(z.dtype)
    if act == "softplus":
        return nn.functional.softplus(z), torch.sigmoid(z)
    raise ValueError(f"unknown activation {act!r}")


__all__ = ["activation_and_slope"]

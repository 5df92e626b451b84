"""numpy or torch, decided without importing torch: the grid filter's start-up must not pay for torch.

A torch tensor can only exist once torch is imported, so ``sys.modules`` answers "is this a tensor?"
for free. This module imports nothing from robustreach (every layer may use it).
"""
from __future__ import annotations

import sys
from typing import Any

import numpy as np


def is_tensor(a: Any) -> bool:
    """Whether ``a`` is a ``torch.Tensor`` (never imports torch)."""
    if type(a) is np.ndarray:  # the filter's hot path: one type check
        return False
    torch = sys.modules.get("torch")
    return torch is not None and isinstance(a, torch.Tensor)


def namespace(a: Any) -> Any:
    """The array namespace of ``a``: the ``torch`` module for a tensor, else ``numpy``."""
    return sys.modules["torch"] if is_tensor(a) else np


__all__ = ["is_tensor", "namespace"]

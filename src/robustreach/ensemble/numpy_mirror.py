"""A frozen numpy copy of an :class:`~robustreach.ensemble.EnsembleModule` for a filter's one-state queries.

A neural checkpoint that keeps the ensemble itself (:mod:`robustreach.neural.ensemble_fields`) evaluates
it on every filter call. At one state the members' forward pass is a handful of matrix-vector products,
and through torch its cost is mostly dispatch around them: for 5 members of 3 x 256 on the 6-D double
pendulum the torch fields took 550-620 us against this mirror's 250-280 us. The mirror shares the
module's feature map, unit conversion and member moments (:func:`~.module.raw_features`,
:func:`~.module.physical_units`, :func:`~.module.member_moments`); only the stacked matmuls are its own.
Like torch it runs the members in float32 (the units and moments in float64), so the two agree to
float32 rounding. :meth:`NumpyEnsemble.from_module` returns ``None`` for an activation it does not mirror.
"""
from __future__ import annotations

from typing import Callable

import numpy as np

from .module import EnsembleModule, member_moments, physical_units, raw_features

_ACTIVATIONS: dict[str, Callable[[np.ndarray], np.ndarray]] = {
    "relu": lambda z: np.maximum(z, 0.0),
    "tanh": np.tanh,
    # torch's softplus (beta 1, threshold 20) is the identity above 20; the minimum keeps exp finite.
    "softplus": lambda z: np.where(z > 20.0, z, np.log1p(np.exp(np.minimum(z, 20.0)))),
    "silu": lambda z: z * 0.5 * (1.0 + np.tanh(0.5 * z)),  # z * sigmoid(z) without overflow
    "elu": lambda z: np.where(z > 0, z, np.expm1(np.minimum(z, 0.0))),
}


def _array(t, dtype=np.float64) -> np.ndarray:
    return t.detach().cpu().numpy().astype(dtype)  # astype copies: a snapshot


class NumpyEnsemble:
    """The ensemble's ``members``, ``nominal``, ``std`` and ``moments`` on float64 numpy batches.

    A snapshot: it does not follow later changes to the module's weights (build a new one after them).
    It offers what the bound builders read (:class:`~robustreach.uncertainty.bounds.EnsembleLike`), so
    :func:`~robustreach.uncertainty.build_uncertain_model` builds the same model on numpy arrays.
    """

    def __init__(self, module: EnsembleModule) -> None:
        module._check_fitted()
        net = module.net
        self.state_dim, self.control_dim = module.state_dim, module.control_dim
        self.num_members, self.input_dims = module.num_members, list(module.input_dims)
        self.periodic_inputs, self.std_ddof = list(module.periodic_inputs), int(module.hparams.std_ddof)
        self._act = _ACTIVATIONS[net.activation]
        # The members' weights stay float32, as in torch: at one state the matmuls read them from memory,
        # and float64 copies would double that traffic (measured 1.5-2x slower).
        f32 = np.float32
        self.layers = [(_array(w, f32), _array(b, f32)) for w, b in zip(net.weights, net.biases)]
        self.head1 = (_array(net.head1_w, f32), _array(net.head1_b, f32))
        self.head2 = (_array(net.head2_w, f32), _array(net.head2_b, f32))
        self.feature_mean, self.feature_std = _array(module.feature_mean), _array(module.feature_std)
        self.label_mean, self.label_std = _array(module.label_mean), _array(module.label_std)
        self.control_scale = _array(module.control_scale)

    @classmethod
    def from_module(cls, module: EnsembleModule) -> "NumpyEnsemble | None":
        """The mirror, or ``None`` when the module's activation has no numpy twin here (use torch)."""
        return cls(module) if module.net.activation in _ACTIVATIONS else None

    def members(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Every member's ``f1 (K, B, n)`` and ``f2 (K, B, n, m)`` in physical units."""
        x = np.asarray(x, dtype=np.float64)
        if x.ndim != 2 or x.shape[-1] != self.state_dim:
            raise ValueError(f"states must have shape (B, {self.state_dim}), got {x.shape}")
        z = (raw_features(x, self.input_dims, self.periodic_inputs) - self.feature_mean) / self.feature_std
        # (2K, B, d): the NN1 and NN2 nets of every member see the same features.
        h = np.broadcast_to(z.astype(np.float32), (len(self.layers[0][0]), *z.shape))
        for w, b in self.layers:
            h = self._act(np.matmul(h, w) + b)
        K = self.num_members
        g1 = np.matmul(h[:K], self.head1[0]) + self.head1[1]
        g2 = (np.matmul(h[K:], self.head2[0]) + self.head2[1]).reshape(K, x.shape[0], self.state_dim,
                                                                        self.control_dim)
        return physical_units(g1.astype(np.float64), g2.astype(np.float64), self.label_mean, self.label_std,
                              self.control_scale)

    def nominal(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The ensemble mean ``f1bar (B, n)``, ``f2bar (B, n, m)``."""
        return self.moments(x)[:2]

    def std(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Std across members ``sigma1 (B, n)``, ``sigma2 (B, n, m)`` with the module's ``std_ddof``."""
        return self.moments(x)[2:]

    def moments(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """``(f1bar, f2bar, sigma1, sigma2)`` from one pass over the members."""
        return member_moments(*self.members(x), self.std_ddof)


__all__ = ["NumpyEnsemble"]

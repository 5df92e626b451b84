"""A frozen numpy copy of a :class:`~robustreach.neural.networks.ValueNetwork` for one-state queries.

The safety filter asks for ``V`` and ``grad_x V`` at one state at a time; through torch that costs a
few hundred microseconds of per-op dispatch for a few thousand flops of work. :class:`NumpyValueNetwork`
copies the weights once and evaluates the same function with numpy, following the same steps as
``ValueNetwork.value_and_derivatives``: the embedding's Jacobian (forward tangents of the features), the
hidden stack's input gradient back-propagated by hand (one matrix-vector product a layer; cheaper than
pushing ``n`` forward tangents through the stack), and the exact boundary condition
``V = l + (tau / T) * scale * NN``.

It computes in float64. The weights are float32 and exact in float64, so the result is the network's
function to about 1e-15 (the torch path rounds at float32, ~1e-7 relative before the sine layers
amplify it), the filter consumes float64 anyway, and at one state the cost is the number of numpy calls,
not the width of a float. :meth:`NumpyValueNetwork.from_network` returns ``None`` for any network it
does not mirror exactly (bfloat16 hidden matmuls, an unknown activation), so callers fall back to torch.
"""
from __future__ import annotations

import math
from typing import Callable

import numpy as np

from .networks import ValueNetwork

# Activation value and its derivative w.r.t. the (omega-scaled) pre-activation, as in ``_Layers._act``.
_Activation = Callable[[np.ndarray], tuple[np.ndarray, np.ndarray]]


def _sine(z: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    return np.sin(z), np.cos(z)


def _tanh(z: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    t = np.tanh(z)
    return t, 1.0 - t * t


def _relu(z: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    return np.maximum(z, 0.0), (z > 0).astype(z.dtype)


def _softplus(z: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    # torch's softplus (beta 1, threshold 20) is the identity above 20; the minimum keeps exp finite.
    value = np.where(z > 20.0, z, np.log1p(np.exp(np.minimum(z, 20.0))))
    return value, 0.5 * (1.0 + np.tanh(0.5 * z))  # sigmoid without overflow


_ACTIVATIONS: dict[str, _Activation] = {"sine": _sine, "tanh": _tanh, "relu": _relu, "softplus": _softplus}


class NumpyValueNetwork:
    """``ValueNetwork`` evaluated with numpy in float64, from a snapshot of its weights.

    The snapshot does not follow later changes to the torch module: build a new one (or use
    :meth:`from_network` again) after the weights change.
    """

    def __init__(self, net: ValueNetwork) -> None:
        layers, embed = net.layers, net.embed
        self.act: _Activation = _ACTIVATIONS[layers.act]
        # SIREN: sin(omega (W h + b)) = sin((omega W) h + omega b), and the slope omega cos(.) folds into the
        # same scaled weights on the way back, so omega is applied once here rather than every call.
        self.weights: list[np.ndarray] = []  # (out, in), omega folded in for hidden layers
        self.biases: list[np.ndarray] = []
        # One trunk per head (neural.trunks) is mirrored as its block-diagonal dense equivalent.
        stack = ([(lin.weight, lin.bias) for lin in layers.linears] if hasattr(layers, "linears")
                 else layers.dense_weights())
        for j, (weight, bias) in enumerate(stack):
            omega = float(layers.omegas[j]) if j < len(stack) - 1 else 1.0
            self.weights.append(omega * weight.detach().cpu().double().numpy())
            self.biases.append(omega * bias.detach().cpu().double().numpy())
        self.weights_t = [np.ascontiguousarray(w.T) for w in self.weights[:-1]]  # hidden, (in, out): h @ W^T
        self.heads = int(self.weights[-1].shape[0])
        self.out_row = self.weights[-1][0]  # d NN / d h_L, (H_L,) (one head)
        self.out_bias = float(self.biases[-1][0])
        self.out_t = np.ascontiguousarray(self.weights[-1].T)  # (H_L, K): every head
        # The embedding as one affine map of (x, tau) followed by sin on the periodic columns, with
        # cos(a) = sin(a + pi/2): features = where(wave, sin(arg), arg), arg = [x, tau] @ A + c. Columns
        # in the torch order: per dim (sin, cos) if periodic, else one linear feature; time last.
        dom = net.domain
        self.n, self.horizon, self.scale = dom.dim, float(net.horizon), float(net.scale)
        self.floor = net.floor
        cols: list[tuple[int, float, float, bool]] = []  # (input, slope, offset, wave)
        for i, (lo, hi, periodic) in enumerate(zip(dom.lo, dom.hi, dom.periodic)):
            width = float(hi) - float(lo)
            if periodic:  # angle 2 pi (x - lo) / width
                k = 2 * math.pi / width
                cols += [(i, k, -k * lo, True), (i, k, -k * lo + math.pi / 2, True)]
            else:  # 2 (x - lo) / width - 1
                cols.append((i, 2 / width, -2 * lo / width - 1, False))
        cols.append((self.n, 2 / self.horizon, -1.0, False))  # 2 tau / T - 1
        if len(cols) != embed.out_features:
            raise ValueError("embedding layout disagrees with the torch module's")
        self.embed_map = np.zeros((self.n + 1, len(cols)))
        for f, (i, slope, _, _) in enumerate(cols):
            self.embed_map[i, f] = slope
        self.embed_offset = np.array([c[2] for c in cols])
        self.wave = np.array([c[3] for c in cols])
        self.embed_map_x_t = np.ascontiguousarray(self.embed_map[: self.n].T)  # (F, n): features -> x

    @classmethod
    def from_network(cls, net: ValueNetwork) -> "NumpyValueNetwork | None":
        """The numpy mirror of ``net``, or ``None`` if ``net`` computes something this module does not mirror."""
        layers = net.layers
        if layers.hidden_dtype is not None or layers.act not in _ACTIVATIONS:
            return None  # bfloat16 hidden matmuls would not round alike; an unknown activation has no twin
        return cls(net)

    def value_and_gradient(self, x: np.ndarray, tau: np.ndarray, l: np.ndarray, grad_l: np.ndarray,
                           clamp: bool = True) -> tuple[np.ndarray, np.ndarray]:
        """``V`` ``(B,)`` and ``grad_x V`` ``(B, n)`` at states ``x`` ``(B, n)`` and times-to-go ``tau`` ``(B,)``.

        ``l``, ``grad_l``: the failure function and its gradient at ``x`` (with heads: its parts ``(B, K)``
        and theirs ``(B, K, n)``). ``clamp``: return ``min(V, l)`` with the gradient of whichever side is
        taken (``l``'s where ``V > l``), as ``NeuralValue`` does.
        """
        x = np.asarray(x, dtype=np.float64)
        tau = np.asarray(tau, dtype=np.float64)
        if self.floor is not None:  # as networks.floored
            grad_l = np.where((l > -self.floor)[..., None], grad_l, 0.0)
            l = np.maximum(l, -self.floor)
        arg = np.concatenate((x, tau[:, None]), axis=1) @ self.embed_map
        arg += self.embed_offset
        h = np.where(self.wave, np.sin(arg), arg)
        dh = np.where(self.wave, np.cos(arg), 1.0)  # d feature / d arg
        slopes = []
        for w_t, bias in zip(self.weights_t, self.biases):
            z = h @ w_t
            z += bias
            h, slope = self.act(z)
            slopes.append(slope)
        w = (self.scale / self.horizon) * tau
        rows = np.arange(x.shape[0])
        if self.heads == 1:
            nn_val = h @ self.out_row + self.out_bias
            g = self.out_row * slopes[-1]
        else:  # the smallest head, as ValueNetwork.value_and_derivatives; l and grad l of its part
            if l.ndim != 2 or l.shape[1] != self.heads:
                raise ValueError(f"this network has {self.heads} heads and needs that many failure parts")
            outs = h @ self.out_t + self.biases[-1]
            k = np.argmin(l + w[:, None] * outs, axis=1)
            nn_val = outs[rows, k]
            g = self.weights[-1][k] * slopes[-1]
            l_min, grad_min = l.min(axis=1), grad_l[rows, l.argmin(axis=1)]
            l, grad_l = l[rows, k], grad_l[rows, k]
        for j in range(len(slopes) - 1, 0, -1):
            g = (g @ self.weights[j]) * slopes[j - 1]
        g = g @ self.weights[0]  # d NN / d features, (B, F)
        dnn = (g * dh) @ self.embed_map_x_t  # through the embedding: d NN / d x, (B, n)
        v = l + w * nn_val
        grad = grad_l + w[:, None] * dnn
        if self.heads > 1:
            l, grad_l = l_min, grad_min
        if clamp:
            over = v > l
            v = np.where(over, l, v)
            grad = np.where(over[:, None], grad_l, grad)
        return v, grad

"""The shipped 6-D checkpoint ``checkpoints/highdim/pendulum_x3_neural.ckpt``: three copies of the shipped robust
pendulum, fitted by the neural solver and certified (``python scripts/make_highdim_checkpoints.py``).

Its claim is checked again here on fresh states: the filter loads it at its certified level, the saddle
rollouts on its own tabulated model keep those states safe, and the exact product value of the shipped
201 x 201 grid (``min_i V_i``) calls every one of them safe.
"""
from pathlib import Path

import numpy as np
import torch

from robustreach import SafetyFilter
from robustreach.checkpoints import load_value
from robustreach.neural.certify import sample_safe_states
from robustreach.neural.rollouts import rollout_failures
from robustreach.value.product import ProductValue

ROOT = Path(__file__).resolve().parents[1]
CHECKPOINT = ROOT / "checkpoints" / "highdim" / "pendulum_x3_neural.ckpt"


def test_shipped_6d_value_loads_at_its_certified_level_and_its_states_are_exactly_safe():
    f = SafetyFilter.from_checkpoint(CHECKPOINT)
    value = f.value_function
    cert = value.info["certificate"]
    assert value.state_dim == 6 and value.controls.dim == 3
    assert value.level == cert["delta"] > 0 and cert["failures"] == 0 and cert["samples"] >= 10_000
    x, v = sample_safe_states(value, 60, value.level, torch.Generator().manual_seed(11))
    assert x.shape[0] == 60 and (v > value.level).all()
    failed, _ = rollout_failures(value, x, dt=0.01)
    assert not failed.any()
    grid = load_value(ROOT / "checkpoints" / "pendulum" / "robust_grid.npz")
    exact = ProductValue([grid, grid, grid]).value(x)
    assert (exact > 0).all()
    # One state in, one action out: the filter takes the 6-D state and the three torques.
    u, intervened = f.filter(x[0].numpy(), np.zeros(3))
    assert np.shape(u) == (3,) and np.all(np.abs(u) <= np.asarray(value.controls.hi) + 1e-9)

"""Systems from outside the package through the CLI: a user's own ControlAffineSystem named by an import
path, and a declaration file; one-line errors (exit 2) for bad system inputs."""
from __future__ import annotations

import sys

import numpy as np
import pytest
import yaml

from robustreach.cli import main
from robustreach.filter import SafetyFilter
from robustreach.systems import SYSTEMS, rebuild_system

try:
    from robustreach.checkpoints import load_value
except ImportError:  # before the checkpoints module landed
    from robustreach.value import load_value

USER_MODULE = '''
"""A user's robot, outside robustreach: a cart on a rail between two walls."""
from dataclasses import dataclass

import torch

from robustreach.systems import Bound, ControlBox, FailureSetSystem, StateDomain


@dataclass
class RailCart(FailureSetSystem):
    mass: float = 1.0
    max_force: float = 1.0
    wall: float = 1.0

    def __post_init__(self):
        self.name = "rail_cart"
        self.controls = ControlBox((-self.max_force,), (self.max_force,))
        self.domain = StateDomain((-2.0, -2.0), (2.0, 2.0), (False, False), ("x", "v"))
        self.failure_set = self.keep_set([Bound(0, "abs_le", self.wall)])

    def f1(self, x):
        return torch.stack([x[..., 1], torch.zeros_like(x[..., 1])], -1)

    def f2(self, x):
        col = torch.zeros(*x.shape[:-1], 2, 1, dtype=x.dtype, device=x.device)
        col[..., 1, 0] = 1.0 / self.mass
        return col
'''

GRID = ["--grid.shape=[41, 41]", "--grid.accuracy=medium", "--grid.progress=false", "--solver.compile=false"]


@pytest.fixture
def user_package(tmp_path, monkeypatch):
    """``user_robots.py`` in the current folder, as a user would have it (not installed, not on sys.path)."""
    (tmp_path / "user_robots.py").write_text(USER_MODULE)
    monkeypatch.chdir(tmp_path)
    monkeypatch.setattr(sys, "path", [p for p in sys.path if p not in ("", str(tmp_path))])
    monkeypatch.delitem(sys.modules, "user_robots", raising=False)
    yield tmp_path
    sys.modules.pop("user_robots", None)


def test_an_import_path_system_solves_through_the_cli(user_package):
    out = user_package / "cart_grid.npz"
    main(["solve-grid", "--system.name=user_robots:RailCart", '--system.params={"mass": 2.0}', "--model.kind=truth",
          "--grid.horizon=4.5", *GRID, f"--out={out}"])
    assert "user_robots:RailCart" not in SYSTEMS and "rail_cart" not in SYSTEMS  # nothing registered inside
    value = load_value(out)
    assert value.system["import"] == "user_robots:RailCart" and value.system["params"]["mass"] == 2.0
    cart = rebuild_system(value.system)
    assert type(cart).__name__ == "RailCart" and cart.mass == 2.0
    f = SafetyFilter.from_checkpoint(out, system=cart)
    # Deceleration a = 1 / 2: the infinite-horizon safe set is |x + v|v| / (2 a)| <= 1 (all stops take <= 4 s).
    g = np.random.default_rng(0).uniform(-2, 2, size=(4000, 2))
    reach = g[:, 0] + g[:, 1] * np.abs(g[:, 1])
    margin = np.minimum(1 - np.abs(reach), 1 - np.abs(g[:, 0]))
    safe = np.asarray(f.value(g)) > 0
    clear = np.abs(margin) > 0.2  # two grid cells from the boundary: no discretisation doubt
    assert (safe[clear] == (margin[clear] > 0)).all()
    assert 0.2 < safe.mean() < 0.6


def test_collect_refuses_to_simulate_a_declared_system(user_package, capsys):
    decl = {"states": [{"name": "x", "lo": -2.0, "hi": 2.0}, {"name": "v", "lo": -2.0, "hi": 2.0, "derivative_of": "x"}],
            "controls": {"names": ["force"], "lo": [-1.0], "hi": [1.0]}, "keep_in": [{"state": "x", "abs_le": 1.0}]}
    (user_package / "rail.yaml").write_text(yaml.safe_dump(decl))
    with pytest.raises(SystemExit) as info:  # a declared system has no dynamics of its own to simulate
        main(["collect", "--system.name=rail.yaml", f"--out={user_package / 'data.npz'}"])
    err = capsys.readouterr().err.strip()
    assert info.value.code == 2 and "dynamics are unknown" in err and len(err.splitlines()) == 1


BAD = {
    "import path that does not import": ("--system.name=no_such_package.robots:Robot", "cannot import module"),
    "not a ControlAffineSystem": ("--system.name=user_robots:dataclass", "not a ControlAffineSystem subclass"),
    "missing class": ("--system.name=user_robots:Segway", "has no attribute 'Segway'"),
    "unknown registered name": ("--system.name=segway", "unknown system 'segway'"),
    "declaration file that is missing": ("--system.name=absent.yaml", "does not exist"),
}


@pytest.mark.parametrize("case", sorted(BAD))
def test_bad_systems_exit_2_with_one_line(case, user_package, capsys):
    flag, message = BAD[case]
    with pytest.raises(SystemExit) as info:
        main(["solve-grid", flag, "--model.kind=truth", *GRID, f"--out={user_package / 'v.npz'}"])
    assert info.value.code == 2
    err = capsys.readouterr().err.strip()
    assert message in err and len(err.splitlines()) == 1 and "Traceback" not in err


def test_truth_bounds_on_a_declared_system_exit_2(user_package, capsys):
    decl = {"states": [{"name": "x", "lo": -2.0, "hi": 2.0}, {"name": "v", "lo": -2.0, "hi": 2.0}],
            "controls": {"lo": [-1.0], "hi": [1.0]}, "keep_in": [{"state": "x", "abs_le": 1.0}]}
    (user_package / "rail.yaml").write_text(yaml.safe_dump(decl))
    with pytest.raises(SystemExit) as info:
        main(["solve-grid", "--system.name=rail.yaml", "--model.kind=truth", *GRID, f"--out={user_package / 'v.npz'}"])
    err = capsys.readouterr().err.strip()
    assert info.value.code == 2 and "truth" in err and len(err.splitlines()) == 1

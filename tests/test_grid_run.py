"""How a grid solve runs: settings and presets, the fused C step against torch, the backend rule, and
what ``solve-grid`` records in its checkpoint."""
from __future__ import annotations

import math

import pytest
import torch

from robustreach.checkpoints import load_value
from robustreach.grid import Grid, SolverSettings, solve_brt
from robustreach.grid import fused, steppers
from robustreach.grid import solver as solver_module
from robustreach.systems import ControlBox, InvertedPendulum, StateDomain
from robustreach.uncertainty.model import ModelFields, UncertainModel, system_model

QUIET = dict(progress=False, device="cpu")


def uncertain_3d() -> UncertainModel:
    """A 3-D model with two controls and state-dependent uncertainty in every field, one periodic axis."""
    domain = StateDomain((-1.0, -math.pi, -2.0), (1.0, math.pi, 2.0), (False, True, False))

    def fields(x: torch.Tensor) -> ModelFields:
        a, th, c = x[:, 0], x[:, 1], x[:, 2]
        f1 = torch.stack([c, torch.sin(th) + 0.3 * a, -0.5 * c + torch.cos(th)], -1)
        f2 = torch.stack([torch.stack([0.2 * torch.ones_like(a), 0 * a], -1),
                          torch.stack([0 * a, 1.0 + 0.1 * c], -1),
                          torch.stack([torch.cos(th), 0.5 * a], -1)], 1)
        return ModelFields(f1, f2, 0.1 * f1.abs() + 0.05, 0.2 * f2.abs())

    return UncertainModel(fields, ControlBox((-1.0, -0.5), (1.0, 0.8)), domain, "uncertain3d")


def failure_3d(x: torch.Tensor) -> torch.Tensor:
    return torch.minimum(0.8 - x[:, 0].abs(), 1.5 - x[:, 2].abs()) + 0.2 * torch.cos(x[:, 1])


@pytest.mark.parametrize("upwind", ["first_order", "eno2", "eno3", "weno3", "weno5"])
def test_fused_step_matches_the_torch_step(upwind):
    model = uncertain_3d()
    grid = Grid.from_domain(model.domain, (17, 16, 13))
    if fused.library_path() is None:  # a machine without a C compiler: the fused step says so, auto stays eager
        with pytest.raises(RuntimeError, match="no C compiler"):
            solve_brt(model, failure_3d, grid, SolverSettings(compile="fused"), 0.3, **QUIET)
        assert solve_brt(model, failure_3d, grid, SolverSettings(), 0.3, **QUIET).backend == "eager"
        return
    cases = [dict(), dict(dissipation="local", boundary="constant", integrator="tvd_rk2"),
             dict(dissipation="global", formulation="vi", edges="extrapolate", integrator="tvd_rk1"),
             dict(dtype="float64", boundary="linear")]
    for extra in cases:
        base = SolverSettings(upwind=upwind, **extra)
        ref = solve_brt(model, failure_3d, grid, base.replace(compile=False), 0.3, **QUIET)
        out = solve_brt(model, failure_3d, grid, base.replace(compile="fused"), 0.3, **QUIET)
        assert out.backend == "fused" and ref.backend == "eager" and out.steps == ref.steps
        tol = 1e-11 if base.dtype == "float64" else 2e-5
        assert torch.allclose(out.value, ref.value, atol=tol, rtol=0), (upwind, extra)
        assert out.max_increase == pytest.approx(ref.max_increase, abs=tol)


def test_fused_threads_split_the_grid_without_changing_a_bit(monkeypatch):
    p = InvertedPendulum()
    grid = Grid.from_domain(p.domain, (41, 33))
    settings = SolverSettings(compile="fused")
    if fused.library_path() is None:
        return  # covered by test_fused_step_matches_the_torch_step (it checks the clear error instead)
    one = solve_brt(system_model(p), p.failure, grid, settings, 0.3, **QUIET)
    monkeypatch.setattr(solver_module.torch, "get_num_threads", lambda: 3)
    monkeypatch.setattr(fused, "POINTS_PER_THREAD", 100)  # split even this small grid
    used, run = [], fused.FusedStep._run
    spy = lambda self, fn, last: (used.append(len(self._ranges)), run(self, fn, last))  # noqa: E731
    monkeypatch.setattr(fused.FusedStep, "_run", spy)
    three = solve_brt(system_model(p), p.failure, grid, settings, 0.3, **QUIET)
    assert set(used) == {3} and torch.equal(one.value, three.value)


def test_auto_picks_the_backend_by_device_compiler_and_cost(monkeypatch):
    grid = Grid.from_domain(InvertedPendulum().domain, (21, 21))
    build = lambda stack: (lambda w, dt: w)  # noqa: E731  (never stepped here)
    def pick(compile, steps, device="cpu"):
        return steppers.make_stepper(SolverSettings(compile=compile), grid, torch.device(device), build,
                                     lambda: "kernel", torch.zeros(21, 21), steps)
    assert pick(False, 10).backend == "eager" and pick(False, 10).compile_at == math.inf
    assert pick(True, 10).compile_at == 0
    monkeypatch.setattr(fused, "library_path", lambda dtype="float32": None)  # no C compiler (nor inductor)
    assert isinstance(pick("auto", 10**6), steppers.TorchStep) and pick("auto", 10**6).compile_at == math.inf
    monkeypatch.setattr(fused, "library_path", lambda dtype="float32": "kernel.so")
    monkeypatch.setattr(fused, "is_cached", lambda dtype="float32": False)
    small, big = pick("auto", 10), pick("auto", 10**6)  # not built yet: build only where eager costs more
    assert small.backend == "eager" and small.build_at == math.inf and big.backend == "fused"
    assert 0 < pick("auto", None).build_at < math.inf  # unknown length: the ski-rental point
    with pytest.raises(ValueError, match="CPU only"):
        pick("fused", 10, "cuda")
    assert pick("auto", 10, "cuda").compile_at == math.inf and pick("auto", 10**5, "cuda").compile_at == 0


def test_settings_validate_names_resolve_once_and_presets_never_override_explicit_choices():
    from robustreach.commands.solve_grid import resolve_accuracy
    from robustreach.grid.derivatives import SCHEMES as UPWIND

    assert SolverSettings.preset("very_high").upwind_name == "weno5" and SolverSettings().upwind_name == "weno5"
    assert SolverSettings.preset("medium").integrator_name == "tvd_rk2"
    for bad in (dict(upwind="weno7"), dict(integrator="rk4"), dict(dissipation="none"), dict(cfl=1.5),
                dict(edges="open"), dict(formulation="pde"), dict(compile="sometimes")):
        with pytest.raises(ValueError):
            SolverSettings(**bad)
    with pytest.raises(ValueError, match="accuracy"):
        SolverSettings.preset("ultra")
    s = SolverSettings.preset("low", upwind="weno5")  # explicit upwind wins, the preset fills the integrator
    assert s.schemes is s.schemes and s.schemes.upwind is UPWIND["weno5"] and s.schemes.weights == (1.0,)
    assert s.to_dict()["upwind"] == "weno5" and SolverSettings(**s.to_dict()) == s.replace(integrator="tvd_rk1")
    # grid.accuracy (solve-grid) is the same preset: it fills only what --solver.* left unset.
    cli = resolve_accuracy(SolverSettings(integrator="tvd_rk3"), "medium")
    assert (cli.upwind_name, cli.integrator_name) == ("eno2", "tvd_rk3")
    with pytest.raises(ValueError, match="disagree"):
        resolve_accuracy(SolverSettings(accuracy="high"), "low")


def test_solve_grid_records_edges_monotonicity_and_settling_in_the_checkpoint(tmp_path, capsys):
    from robustreach.commands.solve_grid import GridConfig, solve_grid
    from robustreach.config import SystemConfig
    from robustreach.uncertainty.build import BoundsConfig

    args = dict(system=SystemConfig(), model=BoundsConfig(kind="truth"), resolved_config={"note": 1},
                grid=GridConfig(shape=[31, 31], horizon=0.3, progress=False, accuracy="medium"))
    solve_grid(solver=SolverSettings(), out=str(tmp_path / "a.npz"), **args)
    with pytest.warns(UserWarning, match="edges=extrapolate"):
        solve_grid(solver=SolverSettings(edges="extrapolate"), out=str(tmp_path / "b.npz"), **args)
    assert "settling" in capsys.readouterr().out
    good, loose = load_value(tmp_path / "a.npz").config, load_value(tmp_path / "b.npz").config
    assert good["note"] == 1 and good["solve"]["edges"] == "conservative" and not good["solve"]["caveats"]
    assert good["solve"]["settings"]["upwind"] == "eno2" and good["solve"]["max_increase"] <= 0
    assert 0 <= good["solve"]["late_change"] <= 1 and good["solve"]["late_from"] >= 0.24
    assert loose["solve"]["edges"] == "extrapolate" and loose["solve"]["caveats"]



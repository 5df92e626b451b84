"""robustreach.checkpoints: one loader for every format, and no checkpoint that can turn a filter off.

Tampered files are made from a real grid checkpoint by rewriting one entry; each must be refused with a
CheckpointError naming the file and the field. The filter's own fail-safe rules are checked on values
that go bad after loading.
"""
import math

import numpy as np
import pytest
import torch

from robustreach.checkpoints import FORMATS, CheckpointError, load_value, read_payload
from robustreach.filter import FilterInputError, SafetyFilter
from robustreach.grid import Grid, GridValue, SolverSettings, solve_brt
from robustreach.systems import DoubleIntegrator
from robustreach.uncertainty.model import system_model


@pytest.fixture(scope="module")
def grid_checkpoint(tmp_path_factory):
    system = DoubleIntegrator()
    grid = Grid.from_domain(system.domain, 21)
    sol = solve_brt(system_model(system), system.failure, grid, SolverSettings.preset("low", compile=False), 0.5,
                    device="cpu", progress=False)
    path = tmp_path_factory.mktemp("ckpt") / "di.npz"
    return GridValue.from_solution(sol, grid, system.describe(), system.controls, system.domain).save(path)


def tampered(tmp_path, source, **changes):
    arrays = read_payload(source)
    arrays.update({k: np.asarray(v) for k, v in changes.items()})
    path = tmp_path / f"tampered_{'_'.join(changes)}.npz"
    np.savez(path, **arrays)
    return path


def test_every_registered_format_round_trips_through_the_one_loader(grid_checkpoint):
    value = load_value(grid_checkpoint)
    assert type(value).format in FORMATS and FORMATS[type(value).format] is type(value)
    x = np.array([[0.1, -0.2], [0.5, 0.3]])
    assert np.allclose(load_value(value.save(grid_checkpoint.with_name("again.npz"))).query_np(x).value,
                       value.query_np(x).value)


@pytest.mark.parametrize("level", [math.nan, math.inf, -math.inf])
def test_a_non_finite_level_is_refused_at_load(tmp_path, grid_checkpoint, level):
    path = tampered(tmp_path, grid_checkpoint, level=level)
    with pytest.raises(CheckpointError, match=r"tampered_level\.npz.*'level'"):
        load_value(path)
    with pytest.raises(CheckpointError, match="'level'"):
        SafetyFilter.from_checkpoint(path)


@pytest.mark.parametrize("field,bad", [
    ("controls_lo", [math.nan]), ("controls_hi", [math.inf]), ("controls_lo", [0.5]),  # box must hold 0
    ("domain_hi", [math.inf, 1.0]), ("horizon", -1.0), ("value", "nan"), ("D1", "negative"), ("D2", "negative"),
    ("axis_0", "reversed"),
])
def test_tampered_numbers_the_filter_relies_on_are_refused(tmp_path, grid_checkpoint, field, bad):
    arrays = read_payload(grid_checkpoint)
    if bad == "nan":
        bad = arrays[field].copy()
        bad.flat[3] = np.nan
    elif bad == "negative":
        bad = arrays[field].copy()
        bad.flat[-1] = -0.1
    elif bad == "reversed":
        bad = arrays[field][::-1].copy()
    path = tampered(tmp_path, grid_checkpoint, **{field: bad})
    with pytest.raises(CheckpointError, match=path.name):
        load_value(path)


def test_a_pickled_payload_never_runs(tmp_path, monkeypatch):
    marker = tmp_path / "ran"

    class Payload:
        def __reduce__(self):
            return (open, (str(marker), "w"))

    monkeypatch.setenv("TORCH_FORCE_NO_WEIGHTS_ONLY_LOAD", "1")
    path = tmp_path / "evil.ckpt"
    torch.save({"format": "robustreach-neural-v1", "x": Payload()}, path)
    with pytest.raises(CheckpointError, match="evil.ckpt"):
        load_value(path)
    assert not marker.exists()
    arr = tmp_path / "evil.npz"
    np.savez(arr, format=np.array("robustreach-grid-v1"), value=np.array([Payload()], dtype=object))
    with pytest.raises(CheckpointError, match="evil.npz"):
        load_value(arr)
    assert not marker.exists()


def test_filter_settings_that_are_not_numbers_name_the_argument(grid_checkpoint):
    value = load_value(grid_checkpoint)
    with pytest.raises(TypeError, match="threshold"):
        SafetyFilter(value, threshold="a")
    with pytest.raises(TypeError, match="margin"):
        SafetyFilter(value, mode="smooth", margin="fast")
    with pytest.raises(ValueError, match="outside"):
        SafetyFilter(value, outside="ignore")


def test_a_nan_value_at_a_state_never_passes_the_nominal_control(grid_checkpoint):
    value = load_value(grid_checkpoint)
    value._table[:, 0] = np.nan  # V corrupt after loading; gradient and fields intact
    value._value_flat[:] = np.nan
    f = SafetyFilter(value)
    u_nom = np.array([0.3])
    for x in (np.array([0.0, 0.0]), np.array([[0.0, 0.0], [0.2, 0.1]])):
        u, flagged = f.filter(x, u_nom if x.ndim == 1 else np.tile(u_nom, (2, 1)))
        assert np.all(flagged)
        assert np.allclose(u, f.safe_control(x))


def test_outside_safe_applies_u_star_at_the_nearest_solved_state(grid_checkpoint):
    value = load_value(grid_checkpoint)
    lo, hi = value.solved_box()
    strict = SafetyFilter(value)
    lenient = SafetyFilter(value, outside="safe")
    beyond = np.array([hi[0] + 1.0, 0.0])
    nearest = np.array([hi[0], 0.0])
    with pytest.raises(FilterInputError, match="outside the solved domain"):
        strict.filter(beyond, np.zeros(1))
    d = lenient.decide(beyond, np.zeros(1))
    assert d.outside and d.intervened
    assert np.allclose(d.control, strict.safe_control(nearest))
    assert d.value == pytest.approx(strict.value(nearest))
    assert not lenient.is_safe(beyond)
    inside = np.array([0.0, 0.0])
    assert not lenient.decide(inside, np.zeros(1)).outside
    with pytest.raises(FilterInputError, match="NaN"):
        lenient.filter(np.array([math.nan, 0.0]), np.zeros(1))


def test_atomic_writes_keep_the_usual_file_permissions(tmp_path):
    import os
    import stat

    from robustreach.files import write_text

    umask = os.umask(0o022)
    try:
        path = write_text(tmp_path / "metrics.json", "{}")
        assert stat.S_IMODE(os.stat(path).st_mode) == 0o644
        os.chmod(path, 0o600)
        write_text(path, "{}")  # replacing a file keeps its mode
        assert stat.S_IMODE(os.stat(path).st_mode) == 0o600
    finally:
        os.umask(umask)

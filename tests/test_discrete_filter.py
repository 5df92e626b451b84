"""Discrete-time (sample-and-hold) robust reachability: the checkpoint, the one-step look-ahead filter (held
rollouts of the model stay inside), and the sample-and-hold certificate of any value function."""
from __future__ import annotations

import numpy as np
import pytest
import torch
from discrete_problems import keep_in_q, one_thread, solve_pendulum  # noqa: F401

from robustreach.checkpoints import CheckpointError, load_value
from robustreach.filter import SafetyFilter
from robustreach.filter.discrete import DiscreteSafetyFilter
from robustreach.grid.discrete_boxes import FieldTable
from robustreach.grid.discrete_certify import certify_sample_and_hold
from robustreach.grid.discrete_value import DiscreteGridValue
from robustreach.grid.value import GridValue


# ---- checkpoint and filters ---------------------------------------------------------------------------
def test_checkpoint_round_trips_through_load_value_and_both_filters(tmp_path):
    value, _ = solve_pendulum(steps=5)
    path = value.save(tmp_path / "discrete.npz")
    loaded = load_value(path)
    assert isinstance(loaded, DiscreteGridValue) and loaded.format == "robustreach-discrete-grid-v1"
    assert loaded.dt == value.dt and np.array_equal(loaded.candidates, value.candidates)
    assert np.array_equal(loaded.value_grid, value.value_grid) and loaded.horizon == pytest.approx(0.5)
    x = np.random.default_rng(0).uniform([-1, -3], [1, 3], (64, 2))
    u = np.random.default_rng(1).uniform(-2, 2, (64, 1))
    a, b = DiscreteSafetyFilter(value).decide(x, u), DiscreteSafetyFilter.from_checkpoint(path).decide(x, u)
    assert np.array_equal(a.control, b.control) and np.array_equal(a.next_value, b.next_value)
    with pytest.warns(UserWarning, match="does not check held steps"):  # allowed, with a pointer to load_filter
        q = SafetyFilter.from_checkpoint(path).value(x)
    assert np.allclose(q, value.value_np(x))
    payload = dict(np.load(path))
    for key, bad in (("dt", np.array(-0.1)), ("dt", np.array(np.nan)), ("candidates", np.array([[9.0]]))):
        broken = {**payload, key: bad}
        np.savez(tmp_path / "broken.npz", **broken)
        with pytest.raises(CheckpointError):
            load_value(tmp_path / "broken.npz")
    np.savez(tmp_path / "nodt.npz", **{k: v for k, v in payload.items() if k != "dt"})
    with pytest.raises(CheckpointError, match="dt"):
        load_value(tmp_path / "nodt.npz")


def test_filter_inputs_kinds_and_the_look_ahead_on_a_continuous_grid_value():
    value, _ = solve_pendulum(steps=5)
    filt = DiscreteSafetyFilter(value, outside="safe")
    u, flag = filt.filter(torch.tensor([0.2, 0.1]), torch.tensor([0.5]))
    assert isinstance(u, torch.Tensor) and u.shape == (1,) and isinstance(flag, torch.Tensor)
    d = filt.decide(np.array([5.0, 0.0]), np.array([0.0]))  # beyond the solved box: the best control, flagged
    assert d.outside and d.intervened and np.array_equal(d.control, filt.safe_control(np.array([1.5, 0.0])))
    with pytest.raises(ValueError):
        DiscreteSafetyFilter(value).filter(np.array([np.nan, 0.0]), np.array([0.0]))
    with pytest.raises(ValueError, match="its own dt"):
        DiscreteSafetyFilter(value, dt=0.05)
    plain = GridValue(value.value_grid, value.grid, value.fields_grid_flat(), value.system, value.controls,
                      value.domain)
    with pytest.raises(ValueError, match="dt="):
        DiscreteSafetyFilter(plain)
    ahead = DiscreteSafetyFilter(plain, dt=value.dt, candidates=value.candidates, interpolation=value.interpolation)
    x = np.random.default_rng(3).uniform([-1, -3], [1, 3], (32, 2))
    u = np.random.default_rng(4).uniform(-2, 2, (32, 1))
    a, b = ahead.decide(x, u), filt.decide(x, u)
    assert np.array_equal(a.certified, b.certified) and np.array_equal(a.intervened, b.intervened)
    inside = b.next_value > value.edge_value  # holds that leave the grid are charged from another floor
    assert np.allclose(a.next_value[inside], b.next_value[inside])


def test_filter_keeps_worst_case_held_rollouts_of_the_model_inside_the_set():
    value, _ = solve_pendulum(steps=None, tolerance=1e-3)
    filt = DiscreteSafetyFilter(value)
    table = FieldTable(value.grid, value.fields_grid_flat())
    rng, gen = np.random.default_rng(2), torch.Generator().manual_seed(2)
    x = rng.uniform([-1, -3], [1, 3], (4000, 2))
    x = x[value.value_np(x) > 0][:300]
    dt, fine, uncertified, failures = value.dt, 10, 0, 0
    for step in range(40):
        nominal = rng.uniform(-2, 2, (len(x), 1)) if step % 2 else np.sign(x[:, :1]) * 2.0  # random / push out
        d = filt.decide(x, nominal)
        uncertified += int((~d.certified).sum())
        z = torch.as_tensor(x)
        u = torch.as_tensor(d.control)
        p = torch.as_tensor(value.gradient_np(x))
        h = dt / fine
        for _ in range(fine):  # the adversary: the sign rule at grad V, or random corners for half the starts
            s1 = torch.where(torch.arange(len(x))[:, None] % 2 == 0, -torch.sign(p),
                             torch.randint(0, 2, p.shape, generator=gen).double() * 2 - 1)
            s2 = -torch.sign(p[:, :, None] * u[:, None, :])

            def rate(y, s1=s1, s2=s2, u=u):
                f = table.at(y)
                return f.f1 + s1 * f.D1 + ((f.f2 + s2 * f.D2) @ u[:, :, None]).squeeze(-1)

            k1 = rate(z); k2 = rate(z + h / 2 * k1); k3 = rate(z + h / 2 * k2); k4 = rate(z + h * k3)
            z = z + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
        nxt = z.numpy()
        after = value.value_np(np.clip(nxt, [-1.5, -3], [1.5, 3]))
        # The one-step guarantee: a certified decision keeps the next state in the set, whatever the adversary.
        assert (after[d.certified] > 0).all()
        failures += int((np.abs(nxt[:, 0]) > 1).sum())
        x = nxt
    print(f"uncertified decisions: {uncertified} of {len(x) * 40}")
    assert failures == 0 and uncertified <= 0.01 * 300 * 40


def test_certify_sample_and_hold_finds_a_level_the_rollouts_respect():
    value, model = solve_pendulum(steps=None, tolerance=1e-3)
    cert = certify_sample_and_hold(value, model, value.dt, 300, steps=15, levels=8, require="failure",
                                   failure=keep_in_q)
    assert cert.certified and cert.level >= value.level and cert.refuted[cert.levels.index(cert.level)] == 0
    # Any ValueFunction: a plain grid value of the same numbers (its own safety controller held).
    plain = GridValue(value.value_grid, value.grid, value.fields_grid_flat(), value.system, value.controls,
                      value.domain)
    other = certify_sample_and_hold(plain, model, value.dt, 200, steps=10, levels=4, failure=keep_in_q)
    assert other.levels[0] == plain.level and other.starts_above[0] > 0 and other.rollouts_per_start == 3
    # A hold ten times longer than solved for refutes low levels of the same value.
    slow = certify_sample_and_hold(value, model, 10 * value.dt, 300, steps=5, levels=[0.0], require="failure",
                                   failure=keep_in_q, policy=lambda x: torch.zeros(x.shape[0], 1))
    assert not slow.certified and slow.refuted[0] > 0


def test_reserves_certify_a_hold_on_a_shorter_horizon_where_the_final_value_certifies_none(tmp_path):
    value, _ = solve_pendulum(steps=20, save_every=5)
    value = load_value(value.save(tmp_path / "snapshots.npz"))  # the snapshots travel with the checkpoint
    reserves = value.reserve_steps()
    assert [t for t, _ in reserves] == pytest.approx([1.5, 1.0, 0.5])  # shorter than K dt = 2 s, longest first
    plain, filt = DiscreteSafetyFilter(value), DiscreteSafetyFilter(value, reserves=True)
    x = np.random.default_rng(5).uniform([-1, -3], [1, 3], (3000, 2))
    u = np.random.default_rng(6).uniform(-2, 2, (3000, 1))
    a, b = plain.decide(x, u), filt.decide(x, u)
    # Where V_K certifies a candidate, the reserves change nothing.
    assert np.array_equal(a.certified, b.certified) and np.array_equal(a.control[a.certified], b.control[b.certified])
    assert (b.horizon[b.certified] == pytest.approx(2.0)) and (a.horizon[~a.certified] == 0).all()
    rescued = ~b.certified & (b.horizon > 0)
    assert rescued.sum() > 0, "the sets shrink with the horizon here, so some state needs a reserve"
    for t, step in reserves:
        rows = rescued & (b.horizon == t)
        # The applied control's worst-case next box stays in that snapshot's set, and no longer one certifies.
        assert (step.worst_next(x[rows], b.control[rows]) > 0).all()
        for longer, other in reserves:
            if longer > t and rows.any():
                assert (other.best(x[rows])[1] <= 0).all()


class _ClockedValue:
    """A value of the single integrator with a time-to-go argument that records the times it is read at."""

    def __init__(self, model, horizon: float) -> None:
        self.domain, self.state_dim, self.horizon, self.level = model.domain, 2, horizon, 0.0
        self.grad_taus: list = []

    def solved_box(self):
        return self.domain.lo, self.domain.hi

    def value(self, x, tau=None):
        return 1.0 - x[:, 0].abs()

    def gradient(self, x, tau=None):
        self.grad_taus.append(tau)
        return torch.stack([-torch.sign(x[:, 0]), torch.zeros_like(x[:, 0])], -1)


def test_a_time_varying_certificate_reads_the_value_at_the_time_to_go_left():
    from discrete_problems import single_integrator

    model = single_integrator(d=0.5)  # the control wins: pushing back keeps |x| from growing
    value, seen = _ClockedValue(model, horizon=0.3), []

    def policy(x, tau_next):
        seen.append(tau_next)
        return -torch.sign(x[:, :1])

    starts = torch.tensor([[0.4, 0.0], [-0.6, 0.0]])
    cert = certify_sample_and_hold(value, model, 0.1, starts, steps=5, substeps=2, levels=[0.0], require="failure",
                                   failure=lambda x: 1.0 - x[:, 0].abs(), policy=policy, time_varying=True)
    assert cert.certified and cert.time_varying and "time-to-go left" in cert.describe()
    assert seen == pytest.approx([0.2, 0.1, 0.0, 0.0, 0.0])  # the next sample's time-to-go, 0 past the horizon
    assert value.grad_taus == pytest.approx([0.3, 0.25, 0.2, 0.15, 0.1, 0.05] + [0.0] * 4)  # each sub-step's own
    # Read at the horizon throughout (the default), the policy takes the state alone and the gradient no time.
    value.grad_taus.clear()
    plain = certify_sample_and_hold(value, model, 0.1, starts, steps=5, substeps=2, levels=[0.0], require="failure",
                                    failure=lambda x: 1.0 - x[:, 0].abs(), policy=lambda x: -torch.sign(x[:, :1]))
    assert plain.certified and not plain.time_varying and set(value.grad_taus) == {None}
    with pytest.raises(ValueError, match="time-varying"):
        certify_sample_and_hold(value, model, 0.1, starts, steps=5, time_varying=True)


def test_one_step_violations_find_the_short_horizon_set_not_invariant_and_the_converged_one_invariant():
    from robustreach.filter.invariance import one_step_violations

    rng = np.random.default_rng(5)
    shares = {}
    for name, steps in (("converged", None), ("two holds", 2)):
        value, _ = solve_pendulum(steps=steps, tolerance=1e-3)
        filt = DiscreteSafetyFilter(value)
        x = rng.uniform([-1.5, -3], [1.5, 3], (6000, 2))
        x = x[value.value_np(x) > filt.level][:1500]
        shares[name] = one_step_violations(filt, torch.as_tensor(x), batch=700)
        # The same count, state by state: no candidate's worst next value stays above the level.
        best = filt.step.best(x)[1]
        assert shares[name] == pytest.approx(float(np.mean(best <= filt.level)))
    # States that survive two holds but not more sit inside the two-hold set: it is not invariant.
    assert shares["two holds"] > 0.05
    assert shares["converged"] <= 0.01
    assert one_step_violations(filt, torch.zeros(0, 2)) is None

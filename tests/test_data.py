"""Data collection, users' trajectory files and their error messages."""
import numpy as np
import pytest
import torch

from robustreach.data import (DataError, RolloutConfig, TrajectoryFileConfig, TransitionDataset, collect_rollouts,
                              finite_difference_transitions, load_trajectories)
from robustreach.systems import InvertedPendulum, PayloadTurtleBot


def test_rollouts_have_exact_labels_and_requested_size():
    s = InvertedPendulum()
    d = collect_rollouts(s, RolloutConfig(num_samples=300, seed=1))
    assert len(d) == 300 and d.state_dim == 2 and d.control_dim == 1
    x, u = torch.tensor(d.states), torch.tensor(d.controls)
    np.testing.assert_allclose(s.dynamics(x, u).numpy(), d.derivatives, rtol=1e-5, atol=1e-5)
    assert (np.abs(d.controls) <= 0.25 + 1e-7).all()
    assert len(np.unique(np.round(d.states[:, 0], 3))) > 250  # drawn from many rollouts, not a few


def test_finite_difference_labels_converge_to_the_derivative():
    s = InvertedPendulum()
    errors = []
    for dt in (0.02, 0.005):
        d = collect_rollouts(s, RolloutConfig(num_samples=500, dt=dt, labels="finite_difference", seed=0))
        truth = s.dynamics(torch.tensor(d.states), torch.tensor(d.controls)).numpy()
        errors.append(np.abs(truth - d.derivatives).mean())
    assert errors[1] < errors[0] / 2


def test_heading_crossing_pi_gives_the_right_rate():
    t = np.arange(5) * 0.1
    theta = np.array([3.0, 3.1, -3.1 + 0.0168, -3.0 + 0.0168, -2.9 + 0.0168])  # turning at ~1 rad/s across +-pi
    states = np.stack([np.zeros(5), np.zeros(5), theta, np.ones(5)], 1)
    dom = PayloadTurtleBot().domain
    d = finite_difference_transitions(t, states, np.zeros((5, 1)), dom.periodic, dom)
    assert np.allclose(d.derivatives[:, 2], 1.0, atol=0.02)
    assert (np.abs(d.states[:, 2]) <= np.pi).all()


def test_dataset_save_load_split(tmp_path):
    s = InvertedPendulum()
    d = collect_rollouts(s, RolloutConfig(num_samples=100))
    back = TransitionDataset.load(d.save(tmp_path / "d.npz"))
    np.testing.assert_array_equal(back.states, d.states)
    a, b = back.split([0.8, 0.2], seed=3)
    assert len(a) == 80 and len(b) == 20
    assert not set(map(tuple, a.states)) & set(map(tuple, b.states))
    a2, _ = back.split([0.8, 0.2], seed=3)
    np.testing.assert_array_equal(a.states, a2.states)


def write_csv(path, rows, header="t,theta,thetadot,u"):
    path.write_text(header + "\n" + "\n".join(",".join(map(str, r)) for r in rows) + "\n")
    return path


def csv_config(path, **kw):
    return TrajectoryFileConfig(path=str(path), time="t", states=["theta", "thetadot"], controls=["u"],
                                min_samples=kw.pop("min_samples", 2), **kw)


def test_csv_trajectories_load(tmp_path):
    rows = [[0.01 * k, 0.1 * k, 1.0, 0.0] for k in range(20)]
    d = load_trajectories(csv_config(write_csv(tmp_path / "ok.csv", rows)))
    assert len(d) == 19
    np.testing.assert_allclose(d.derivatives[:, 0], 10.0, rtol=1e-4)


@pytest.mark.parametrize("case, match", [
    ("nan", r"line 3 has a NaN"),
    ("columns", r"line 2 has 3 columns"),
    ("dt", r"dt = 0 <= 0\) at line 3"),
    ("few", r"at least 50 needed"),
    ("missing", r"missing columns \['u'\]"),
])
def test_bad_trajectory_files_name_the_file_and_row(tmp_path, case, match):
    rows = [[0.01 * k, 0.1 * k, 1.0, 0.0] for k in range(20)]
    header = "t,theta,thetadot,u"
    kw = {}
    if case == "nan":
        rows[1][2] = float("nan")
    elif case == "columns":
        rows[0] = rows[0][:3]
    elif case == "dt":
        rows[1][0] = rows[0][0]
    elif case == "few":
        kw["min_samples"] = 50
    elif case == "missing":
        header = "t,theta,thetadot,v"
    path = write_csv(tmp_path / f"{case}.csv", rows, header)
    with pytest.raises(DataError, match=match) as err:
        load_trajectories(csv_config(path, **kw))
    assert str(path) in str(err.value)


def test_bad_in_memory_and_foreign_files(tmp_path):
    with pytest.raises(DataError, match=r"sample 1 \(0-based\)"):
        TransitionDataset(np.array([[0.0, 0.0], [np.nan, 0.0]]), np.zeros((2, 1)), np.zeros((2, 2)))
    with pytest.raises(DataError, match="differ in count"):
        TransitionDataset(np.zeros((3, 2)), np.zeros((2, 1)), np.zeros((3, 2)))
    foreign = tmp_path / "foreign.npz"
    np.savez(foreign, a=np.zeros(3))
    with pytest.raises(DataError, match="not a robustreach transition dataset"):
        TransitionDataset.load(foreign)
    truncated = tmp_path / "trunc.npz"
    truncated.write_bytes(b"PK\x03\x04garbage")
    with pytest.raises(DataError, match="trunc.npz"):
        TransitionDataset.load(truncated)


def test_npz_trajectories_with_ids(tmp_path):
    t = np.r_[np.arange(10) * 0.1, np.arange(10) * 0.1]
    path = tmp_path / "log.npz"
    np.savez(path, t=t, theta=np.r_[np.arange(10) * 0.1, np.arange(10) * -0.2], thetadot=np.ones(20),
             u=np.zeros(20), run=np.r_[np.zeros(10), np.ones(10)])
    d = load_trajectories(csv_config(path, trajectory="run"))
    assert len(d) == 18  # one transition fewer per trajectory, none across the seam
    assert set(np.round(d.derivatives[:, 0], 4)) == {1.0, -2.0}


def test_central_labels_are_exact_for_a_held_quadratic_and_never_straddle_a_control_switch():
    t = np.arange(21) * 0.05
    u = np.where(t[:-1] < 0.5 - 1e-9, 1.0, -1.0)[:, None]  # one switch at t = 0.5 (sample 10)
    x = np.where(t < 0.5, t ** 2, 0.25 + (t - 0.5) - (t - 0.5) ** 2)  # xdot = 2 t, then 1 - 2 (t - 0.5)
    d = finite_difference_transitions(t, np.stack([x, t], 1), u, window=2)  # state 2 is the clock
    kept = np.round(d.states[:, 1] / 0.05).astype(int)
    assert kept.tolist() == [2, 3, 4, 5, 6, 7, 8, 12, 13, 14, 15, 16, 17, 18]  # 2 samples clear of the switch and ends
    xdot = np.where(t[kept] < 0.5, 2 * t[kept], 1 - 2 * (t[kept] - 0.5))
    np.testing.assert_allclose(d.derivatives[:, 0], xdot, atol=1e-12)  # central differences: exact for quadratics
    np.testing.assert_allclose(d.derivatives[:, 1], 1.0, atol=1e-12)
    np.testing.assert_array_equal(d.controls[:, 0], np.where(kept < 10, 1.0, -1.0))


def test_central_labels_shrink_white_measurement_noise_by_twice_the_window():
    g = np.random.default_rng(0)
    t = np.arange(4001) * 0.05
    noisy = np.stack([0.002 * g.standard_normal(t.size)], 1)
    u = np.zeros((t.size - 1, 1))
    forward = finite_difference_transitions(t, noisy, u).derivatives[:, 0].std()
    central = finite_difference_transitions(t, noisy, u, window=2).derivatives[:, 0].std()
    assert abs(forward - 0.002 * np.sqrt(2) / 0.05) < 0.003
    assert abs(central / forward - 0.25) < 0.02

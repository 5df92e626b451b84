"""The TurtleBot study's configuration (defaults: the paper's setting where it gives one)."""
from __future__ import annotations

from dataclasses import dataclass, field, replace

from ..config import SystemConfig, TrainerConfig
from ..data.vehicle_trajectories import VehicleTrajectoryConfig
from ..ensemble.config import EnsembleConfig
from ..neural.config import ValueTrainingConfig

TurtleBotDataConfig = VehicleTrajectoryConfig  # how the vehicle's training runs are recorded


@dataclass
class TurtleBotEvalConfig:
    """Closed-loop tests on the true vehicle.

    Args:
        starts: random starts per entry (inside the entry's set).
        candidates: uniform random states drawn to find them (arena positions, any heading, yaw rates
            in ``[-start_omega, start_omega]``).
        start_omega: yaw-rate range of the random starts [rad/s].
        duration: seconds per rollout; dt: control period [s] (20 Hz).
        filter_threshold: the least-restrictive filter takes over when ``V <= level + threshold``.
        figure_starts: trajectories per controller in ``rollouts.png``.
        seed: seeds the starts and the vehicle's process noise.
    """

    starts: int = 200
    candidates: int = 50_000
    start_omega: float = 0.5
    duration: float = 20.0
    dt: float = 0.05
    filter_threshold: float = 0.03
    figure_starts: int = 2
    seed: int = 1


def _default_ensemble() -> EnsembleConfig:
    return EnsembleConfig(hidden=[512, 512, 512], lr=1e-3, input_dims=[2, 3], periodic_inputs=[2], max_epochs=40)


def _default_value() -> ValueTrainingConfig:
    # The slow curriculum matters: with the time-to-go range opened over the first 20% of the steps the
    # network settled on V ~ l (IoU 0.69 with the grid); over 80% it reached IoU 0.95 in 3000 steps.
    # compile and fields_from_table change no figure (scripts/bench_turtlebot.py, quick ensemble: IoU 0.8613
    # with and without) and take the 8,000-step fit from 5.8 to 4.2 min on 2 cores.
    # residual_weight="failure_slope": with the conservative edges folded into l (the grid's rule) and the
    # plain residual, the steep edge ramps owned the loss and the network settled on V ~ l: IoU 0.658 with
    # the grid in the --quick budget, and its safety controller drove the true vehicle out of the arena from
    # 200 of 200 starts inside its set. Each residual divided by 1 + |grad l|: IoU 0.965 counting the edge
    # planes, 0 of 200 (bench_turtlebot.py --quick; the study's quick run). Edges left out instead: IoU 0.843
    # counting the planes (0.968 off them), also 0 of 200, but the network then solves another problem.
    # Rollout targets (the network's own saddle rollouts' outcomes, 4,096 a step from 1,024 rollouts every 100
    # steps, weighted 2, an error above the outcome costing 4x one below: pessimism 0.8) with a quarter of each
    # batch at the network's zero level set: IoU 0.9901-0.9912 with the grid in 3.2-3.3 min on 2 cores (seeds 0
    # to 2), where 8,000 steps of the residual alone reached 0.9891 in 4.11 min (scripts/bench_turtlebot.py; README).
    return ValueTrainingConfig(network="siren", hidden=(128, 128, 128), first_omega=10.0, hidden_omega=30.0,
                               steps=4000, batch_points=8192, lr=1e-3, lr_final_ratio=0.05, lr_decay_fraction=0.5,
                               curriculum_fraction=0.8, pool_size=200_000, validation_interval=1000,
                               table_resolution=121, compile=True, fields_from_table=True,
                               residual_weight="failure_slope", sampling="level", rollout_weight=2.0,
                               rollout_every=100, rollout_dt=0.05, rollout_batch=4096, rollout_starts=1024,
                               rollout_pessimism=0.8)


@dataclass
class TurtleBotStudyConfig:
    """Everything the TurtleBot reproduction runs (defaults: the paper's setting where it gives one).

    Args:
        system: the simulated real vehicle (payload effects: lag, turn gain, yaw bias, speed, noise).
        nominal: the Dubins3D model a roboticist would write down (nominal speed and turn limit).
        data: how the training runs are recorded.
        ensemble: the 5-member ensemble (3 x 512 hidden, ``px, py`` dropped, heading as sin/cos).
        batch_size: ensemble training batch.
        alpha, gamma: bound multiples of the ensemble std.
        horizon: time-to-go [s] of every grid solve, long enough for the sets to stop changing (each
            solve reports the change since ``convergence_check * horizon``).
        neural_horizon: time-to-go [s] of the neural solve. Shorter than ``horizon`` because the set has
            nearly converged by then (4-D grid, quick ensemble: IoU 0.983 between the 6 s and the 12 s
            sets) while a PINN fitted over a longer time range is less accurate for the same steps
            (quick config, IoU with the 10 s grid set after 4000 steps: 0.965 at 6 s, 0.955 at 8 s, 0.956
            at 10 s, also 0.956 after 8000 steps at 10 s; worst-case rollouts on the learned model under
            the network's own controller failed from 2.1% of its safe set at 6 s against 12.5% at 10 s).
            The cross-check compares it with the grid's converged set, so the truncation is part of the
            reported disagreement.
        convergence_check: fraction of the horizon at which the set is compared with the final one.
        grid_shape: the 4-D grid of the cross-check, the mean-dynamics and the true-vehicle sets.
        dubins_grid_shape: the 3-D Dubins3D grid.
        accuracy: grid solver preset.
        neural: solve ours with the neural solver (the main path); otherwise the 4-D grid stands in.
        value: the neural solver's training config.
        certify: raise the neural set's level until worst-case rollouts on the learned model (our
            controller against the worst uncertainty within the bounds, stationary ``grad V(x, T)`` as
            deployed) from ``certify_samples`` sampled safe states all stay in the arena over the horizon
            (:func:`robustreach.neural.certify`, steps of ``certify_dt``). Uses the learned model only.
        truth: also solve the true vehicle's set (a simulation-only diagnostic).
        calibrated: also solve the ``calibrated`` bounds' set on the 4-D grid (issue 17): the ensemble's
            spread times split-conformal multipliers from ``calibration_trajectories`` held-out runs
            recorded like the training runs (another seed), at level ``calibration_level`` (1 - epsilon)
            per component; its bounds' coverage is measured on two further held-out sets
            (:mod:`robustreach.experiments.turtlebot_calibrated`). ``calibration_label_window``: the
            calibration and coverage runs' labels are central differences over this many samples each side
            within one held set point (``data.label_window`` of those runs; the training runs keep theirs).
            The guarantee is about the labels the calibration distribution defines, and forward labels of
            the 0.002 pose noise carry 0.057 m/s of noise that the bounds would have to cover as if it were
            model error (measured: an empty set). ``calibration_floor_rule``: ``fixed`` (0.1 x the median
            spread) or ``width`` (the floor with the narrowest mean bound, chosen on half of the calibration
            runs, ``kappa`` from the other half; :func:`~robustreach.uncertainty.calibrated.calibrated_bounds`):
            the vehicle's label error is mostly noise of one size everywhere, which the ensemble's spread does
            not shape.
        evaluation: the closed-loop tests.
        trainer: how Lightning trains the ensemble and the value network (accelerator, devices, strategy;
            default: one CPU device, the setting of the recorded results).
        slice_theta, slice_omega: the x-y projection shown in the figures (the paper's theta = 0.7, omega = 0).
        seed: ensemble initialisation and data split.
    """

    system: SystemConfig = field(default_factory=lambda: SystemConfig(name="payload_turtlebot"))
    nominal: SystemConfig = field(default_factory=lambda: SystemConfig(
        name="dubins3d", params={"speed": 0.25, "max_turn_rate": 1.0}))
    data: TurtleBotDataConfig = field(default_factory=TurtleBotDataConfig)
    ensemble: EnsembleConfig = field(default_factory=_default_ensemble)
    batch_size: int = 256
    alpha: float = 3.0
    gamma: float = 3.0
    horizon: float = 10.0
    neural_horizon: float = 6.0
    convergence_check: float = 0.8
    grid_shape: list[int] = field(default_factory=lambda: [51, 51, 40, 17])
    dubins_grid_shape: list[int] = field(default_factory=lambda: [81, 81, 64])
    accuracy: str = "very_high"
    neural: bool = True
    value: ValueTrainingConfig = field(default_factory=_default_value)
    certify: bool = True
    certify_samples: int = 2000
    certify_dt: float = 0.01
    truth: bool = True
    calibrated: bool = True
    calibration_level: float = 0.99
    calibration_trajectories: int = 120
    calibration_label_window: int = 2
    calibration_floor_rule: str = "width"
    evaluation: TurtleBotEvalConfig = field(default_factory=TurtleBotEvalConfig)
    trainer: TrainerConfig | None = None
    slice_theta: float = 0.7
    slice_omega: float = 0.0
    seed: int = 0

    def quick(self) -> "TurtleBotStudyConfig":
        """The reduced run (``--quick``): a 3 x 128 ensemble for 20 epochs, half the neural steps at half the
        points, coarser grids (41 x 41 x 32 x 15 is as coarse as the 4-D cross-check can go: at 31 x 31 x
        24 x 11 the grid's own set is eroded, IoU 0.958 with the 41 one, so it would be no check)."""
        return replace(self, ensemble=replace(self.ensemble, hidden=[128, 128, 128], max_epochs=20),
                       grid_shape=[41, 41, 32, 15], dubins_grid_shape=[61, 61, 48],
                       value=replace(self.value, steps=max(1, self.value.steps // 2), batch_points=4096,
                                     pool_size=100_000, validation_interval=500, table_resolution=61))


__all__ = ["TurtleBotDataConfig", "TurtleBotEvalConfig", "TurtleBotStudyConfig"]

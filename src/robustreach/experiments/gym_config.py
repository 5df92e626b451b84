"""The gymnasium study's configuration: an unmodified MuJoCo env, a declared failure set, sample and hold."""
from __future__ import annotations

from dataclasses import MISSING, dataclass, field, fields, replace

from ..config import TrainerConfig
from ..errors import ConfigError
from ..ensemble.config import EnsembleConfig
from ..gym.config import GymCollectConfig
from ..neural.config import ValueTrainingConfig

# The declared systems of the envs the study knows (state order = MuJoCo's qpos, then qvel). The velocity
# boxes are artificial edges: the solvers treat leaving them as failure (conservative edges).
DECLARATIONS: dict[str, dict] = {
    "InvertedPendulum-v5": {
        "name": "inverted_pendulum_v5",
        "states": [{"name": "x", "lo": -0.95, "hi": 0.95}, {"name": "theta", "lo": -0.25, "hi": 0.25},
                   {"name": "xdot", "lo": -6.0, "hi": 6.0, "derivative_of": "x"},
                   {"name": "thetadot", "lo": -8.0, "hi": 8.0, "derivative_of": "theta"}],
        "controls": {"names": ["force"], "lo": [-3.0], "hi": [3.0]},
        "keep_in": [{"state": "theta", "abs_le": 0.2}, {"state": "x", "abs_le": 0.9}],
    },
    # The env terminates when its tip (links of 0.6 m) is at height <= 1 m. The box is where a held control
    # can still keep the links up: an LQR on MuJoCo's linearisation, its action clipped to +-1 and held for
    # 0.05 s, keeps 3.9% of this box's states safe and inside it for 5 s, and 0.3% of a box up to the
    # termination angles (|theta1| < 0.85, |theta2| < 1.7) and the velocities random actions reach (3, 6,
    # 8). A tighter box gives the neural solver a safe set it can resolve; its edges count as failure.
    "InvertedDoublePendulum-v5": {
        "name": "inverted_double_pendulum_v5",
        "states": [{"name": "x", "lo": -0.95, "hi": 0.95}, {"name": "theta1", "lo": -0.3, "hi": 0.3},
                   {"name": "theta2", "lo": -0.5, "hi": 0.5},
                   {"name": "xdot", "lo": -1.5, "hi": 1.5, "derivative_of": "x"},
                   {"name": "theta1dot", "lo": -3.0, "hi": 3.0, "derivative_of": "theta1"},
                   {"name": "theta2dot", "lo": -5.0, "hi": 5.0, "derivative_of": "theta2"}],
        "controls": {"names": ["force"], "lo": [-1.0], "hi": [1.0]},
        "keep_in": [{"state": "x", "abs_le": 0.9},
                    {"chain": ["theta1", "theta2"], "lengths": [0.6, 0.6], "height_ge": 1.0}],
    },
}


def _default_ensemble() -> EnsembleConfig:
    return EnsembleConfig(hidden=[256, 256, 256], lr=1e-3, max_epochs=60)


def _default_value() -> ValueTrainingConfig:
    return ValueTrainingConfig(steps=4000, batch_points=8192, pool_size=200_000, validation_interval=1000,
                               table_resolution=31)


def _held_value() -> ValueTrainingConfig:
    """The cart-pole's held fit with ``neural_hold`` (the study sets ``hold`` to the env's dt): 5 held controls,
    1 RK4 sub-step, and 10-hold bootstrapped rollout targets, which took the quick run's fit from IoU 0.34 with
    the discrete-time grid (66% of its set outside it) to 0.69 (26%) (README, session 29)."""
    return ValueTrainingConfig(steps=3000, batch_points=2048, pool_size=200_000, validation_interval=1000,
                               table_resolution=21, fields_from_table=True, hold_controls=5, hold_substeps=1,
                               value_floor=0.3, rollout_weight=2.0, rollout_every=100, rollout_holds=10)


# The held neural fit's horizon on a grid study unless set (``GymStudyConfig.neural_holds``).
HELD_NEURAL_HOLDS = 75


def _double_pendulum_profile() -> dict:
    """The double pendulum's settings (6-D: no grid; the held neural fit is the set; see :data:`PROFILES`)."""
    return {
        "collection": GymCollectConfig(samples=20000, hold=2, run_steps=20, labels="central"),
        # The slider's position does not enter the dynamics (the rail ends lie beyond the failure set), so
        # the nets do not see it: the fields tabulate over 5 dims (18 nodes a dim) for training.
        "ensemble": EnsembleConfig(hidden=[256, 256, 256], lr=1e-3, max_epochs=60, input_dims=[1, 2, 3, 4, 5]),
        # Every certification start is rolled out under the neural look-ahead filter (9 held candidates, 4 RK4
        # sub-steps, 3 adversaries, 100 holds): about 15 ms a start and hold on one shared thread, 4.6 s a
        # start. The starts are uniform in the set, so 200 of them test it; 2,000 would take hours.
        "certify_samples": 200,
        "grid_shape": [], "holds": 20, "certify_holds": 100, "controls_per_axis": 9, "steps": 100,
        "policies": ["random"], "slice_dims": [1, 2],
        # 512 points x 5 held controls x 1 RK4 sub-step: about 5 steps a second on the 2-core CPU. The floor
        # flattens the deep unsafe part (over 95% of the box), which otherwise owns the loss.
        "value": ValueTrainingConfig(steps=3000, batch_points=512, pool_size=100_000, table_resolution=18,
                                     fields_from_table=True, hold_controls=5, hold_substeps=1, value_floor=0.1),
    }


# Per-env settings that replace the study's cart-pole defaults; a setting the user changed is kept.
PROFILES = {"InvertedDoublePendulum-v5": _double_pendulum_profile}


@dataclass
class GymStudyConfig:
    """The sample-and-hold study on a gymnasium env (defaults: MuJoCo's cart-pole, ``InvertedPendulum-v5``).

    Args:
        env: gymnasium id; its declaration comes from ``system`` or :data:`DECLARATIONS`.
        system: a declaration (states, controls, keep_in/keep_out), or the path of a YAML/JSON file holding
            one (as ``--system.name`` takes it elsewhere), overriding the built-in one.
        collection: exploration through the gymnasium adapter (``set_state`` resets over the box).
        calibration_samples: held-out transitions for the calibrated bounds (another seed).
        ensemble: the control-affine ensemble; alpha, gamma: our bounds' multiples of its spread.
        calibration_level: ``1 - epsilon`` of the calibrated bounds.
        calibration_floor_rule: their floor, ``width`` (default: chosen on half of the calibration samples,
            ``kappa`` from the other half; :func:`~robustreach.uncertainty.calibrated.calibrated_bounds`) or
            ``fixed`` (0.1 x the median spread). Measured on the cart-pole (README): over 40 calibration draws
            both rules cover at the nominal rate on average, and the width floor's filter failed 1 and 0 of
            200 episodes where the fixed floor's failed 103 and 0.
        grid_shape: every grid solve's nodes; empty: no grid (above 4-D), the neural held fits are the sets
            (:mod:`.gym_neural`: ours and mean dynamics).
        holds: discrete-time horizon in env steps (``holds * dt`` seconds). The cart-pole's default, 150 (6 s):
            its 75-hold (3 s) set was still shrinking (5.2% of the box, 3.1% at 150 holds) and not invariant under
            its filter (0.85% of its states had no certified hold), and the filter failed 1 of 200 episodes a
            policy; at 150 holds no sampled state lacks a certified hold and ours and calibrated fail 0 of 200
            under both policies (README, session 30; each grid solve's ``late_change`` is in metrics.json).
        substeps, controls_per_axis: the discrete solver's box integration and held-control candidates.
        reserve_every: store the discrete values' snapshots every this many holds (0: none) and give the
            filters reserves where the full horizon certifies no held control (:class:`DiscreteSafetyFilter`;
            measured: no fewer failures, larger checkpoints, so off by default).
        continuous_horizon, accuracy: the continuous-time grid solve shown for comparison.
        neural: also solve ours with the neural solver (certified for the hold); value: its training.
        neural_hold: the neural row fits the discrete-time recursion (``value.hold`` = the env's dt; a ``value``
            and ``certify_samples`` left at their defaults become the held recipe's, 3,000 steps and 200 starts),
            certified with the policy reading the value at the time-to-go left. Default False: the
            continuous-time fit over ``continuous_horizon`` with a held certificate. Measured on the quick run
            (README, session 29): neither is certified; the held row fails 40% / 48% of episodes against 98%,
            and makes the quick run 17.9 min instead of 4.9.
        certify_samples: starts of the neural value's sample-and-hold certification (uniform in the fitted set
            ``V > 0`` for a held fit; from the box for the continuous-time one) and of its margin.
        neural_holds: the held neural fit's horizon in holds (0: ``holds``). With ``neural_hold`` on a grid study and
            left at 0, at most 75: over the grids' 150 holds the held fit was not certifiable (session 31: 130 of 200
            starts refuted at level 0 and some at every tested level, where the 75-hold fit on the same ensemble
            was certified at level 0.0628).
        certify_holds: holds each certification rollout lasts (0: the neural fit's horizon; the double pendulum:
            its 5 s episode).
        slice_dims: the two states of the sets' slice figure (the others at 0).
        episodes, steps: closed loop per policy and filter (the env's own dt per step).
        policies: nominal policies: ``random`` (uniform), ``push`` (the largest action toward the nearest rail
            end), ``push_value`` (bang-bang against our value), ``zero``, ``upper`` / ``lower`` (every control at
            its bound), ``square`` (switching between the bounds every 10 steps).
        seed: data, ensemble and episodes.
        trainer: how Lightning trains (default: one CPU device).
        reuse: load the ensemble and the grid values of an earlier run in the same output folder made with
            the same settings of everything they depend on (not the neural fit, episodes or policies), e.g.
            to add the neural row afterwards; ``metrics.json`` lists what was loaded under ``reused``.
    """

    env: str = "InvertedPendulum-v5"
    system: dict | str | None = None
    collection: GymCollectConfig = field(default_factory=lambda: GymCollectConfig(samples=5000, hold=2, run_steps=20,
                                                                                  labels="central"))
    calibration_samples: int = 2000
    ensemble: EnsembleConfig = field(default_factory=_default_ensemble)
    alpha: float = 3.0
    gamma: float = 3.0
    calibration_level: float = 0.99
    calibration_floor_rule: str = "width"
    grid_shape: list[int] = field(default_factory=lambda: [31, 31, 31, 31])
    holds: int = 150
    substeps: int = 4
    controls_per_axis: int = 9
    reserve_every: int = 0
    continuous_horizon: float = 1.0
    accuracy: str = "high"
    neural: bool = True
    neural_hold: bool = False
    value: ValueTrainingConfig = field(default_factory=_default_value)
    certify_samples: int = 2000
    neural_holds: int = 0
    certify_holds: int = 0
    slice_dims: list[int] = field(default_factory=lambda: [0, 1])
    episodes: int = 200
    steps: int = 250
    policies: list[str] = field(default_factory=lambda: ["random", "push"])
    seed: int = 0
    trainer: TrainerConfig | None = None
    reuse: bool = False

    def __post_init__(self) -> None:
        """Apply the env's :data:`PROFILES` entry to every setting still at its cart-pole default (so
        ``--env InvertedDoublePendulum-v5`` alone runs the double pendulum's study), then, with ``neural_hold``
        on a grid study, the held recipe to a ``value`` and ``certify_samples`` still at theirs."""
        make = PROFILES.get(self.env)
        profile = make() if make is not None else {}
        for f in fields(self):
            value = profile.get(f.name, MISSING)
            default = f.default if f.default is not MISSING else f.default_factory()  # type: ignore[misc]
            if value is not MISSING and getattr(self, f.name) == default:
                setattr(self, f.name, value)
        if self.neural_hold and self.grid_shape:
            if self.value == _default_value():
                self.value = _held_value()
            if self.certify_samples == type(self).certify_samples:  # still the field's default
                self.certify_samples = 200
        if self.neural_holds < 0 or self.certify_holds < 0:
            raise ConfigError(f"neural_holds and certify_holds must be >= 0 (0: the default), got "
                              f"{self.neural_holds} and {self.certify_holds}")

    @property
    def fit_holds(self) -> int:
        """The neural fit's horizon in holds: ``neural_holds``; where that is 0, ``holds``, at most
        :data:`HELD_NEURAL_HOLDS` for the held row of a grid study."""
        if self.neural_holds:
            return self.neural_holds
        return min(self.holds, HELD_NEURAL_HOLDS) if self.neural_hold and self.grid_shape else self.holds

    def declaration(self) -> dict:
        if isinstance(self.system, str):
            from ..systems.registry import declaration_from_file

            return dict(declaration_from_file(self.system).declaration)
        if self.system is not None:
            return dict(self.system)
        if self.env not in DECLARATIONS:
            raise ValueError(f"no built-in declaration for env {self.env!r} (known: {sorted(DECLARATIONS)}); "
                             "give one as study.system")
        return DECLARATIONS[self.env]

    def quick(self) -> "GymStudyConfig":
        """The reduced run (``--quick``): a coarser grid over at most 75 holds, a shorter neural fit, 50 episodes a
        policy."""
        v = self.value
        # The no-grid study's certificate rolls out every start (see its profile): 100 starts there.
        # 75 holds at most on the coarse grid: its conservative recursion (wider cell margins, an ensemble trained
        # for half the epochs) emptied ours' set by 150 holds (session 30; 3.7% of the box at 75).
        return replace(self, grid_shape=[21] * len(self.grid_shape), episodes=50,
                       holds=min(self.holds, 75) if self.grid_shape else self.holds,
                       certify_samples=min(self.certify_samples,
                                           500 if self.grid_shape and not self.neural_hold else 100),
                       ensemble=replace(self.ensemble, max_epochs=30),
                       value=replace(v, steps=min(v.steps, 1500), batch_points=min(v.batch_points, 4096),
                                     pool_size=min(v.pool_size, 50_000), validation_interval=500,
                                     table_resolution=min(v.table_resolution, 21)))


__all__ = ["GymStudyConfig", "DECLARATIONS", "PROFILES", "HELD_NEURAL_HOLDS"]

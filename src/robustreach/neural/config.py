"""The one configuration object of a neural value fit (flat, so a YAML file maps onto it directly)."""
from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import Literal, Union

from ..systems.edges import EDGE_BAND, EDGE_RULES
from .networks import NetworkConfig
from .trunks import TRUNK_KINDS

SAMPLING = ("uniform", "residual", "level", "boundary", "safe")
# ``compile="auto"`` compiles a fit of at least this many steps. The pendulum recipe (4,096 points a step, SIREN
# 3 x 128, one thread; scripts/bench_neural.py): compiled, a step costs about 28 ms less (1,500 steps: 95 s
# against 124 s eager), and compiling costs about 13 s a process with a warm inductor cache and 43 s with a cold
# one; 500 steps took 34.0 s warm and 64.2 s cold against 35.1 s eager. So a fit pays for a cold compile from
# about 1,500 steps, and a user's first run is a cold one.
COMPILE_STEPS_FROM = 1500
CompileFlag = Union[bool, Literal["auto"]]
HEADS = ("single", "parts")


@dataclass
class ValueTrainingConfig:
    """Everything that defines a DeepReach-style fit of the robust value function.

    Defaults are the measured best on the robust pendulum (2-core CPU): SIREN 3 x 128 with
    ``first_omega = 10`` (DeepReach's 30 reached IoU 0.92 where 10 reached 0.98 after 1500 steps),
    4096 points a step, Adam 1e-3 with a cosine decay over the second half, curriculum over 20%.

    Network: ``network`` is ``siren`` or ``mlp``; ``hidden`` the hidden widths; ``activation`` the MLP's
    (tanh / relu / softplus); ``first_omega`` / ``hidden_omega`` the SIREN frequencies; ``output_scale``
    the size of the learnt correction in ``V = l + (tau / T) * output_scale * NN``; ``heads`` ``single`` (that
    form) or ``parts``: one output per part of a failure function ``l = min_k l_k`` (a system's
    ``failure_parts``: keep-in and keep-out primitives, product copies, plus one part per domain edge),
    ``V = min_k (l_k + (tau / T) * output_scale * NN_k)`` (:class:`~robustreach.neural.networks.ValueNetwork`);
    a failure function of one part (``edge_smooth > 0`` makes the folded one a single part) gets one head.
    ``trunks`` (with ``parts``): ``shared``, one hidden stack for every head, or ``per_head``, a stack of
    ``hidden`` for each (:mod:`robustreach.neural.trunks`; ``bf16_hidden`` does not apply to it). Measured
    (session 21, the 6-D product, 7 heads of 3 x 48 against the shared 3 x 128, as many weights): more
    conservative at 8,000 steps (IoU 0.894 / false-safe 0.067% against 0.912 / 0.524%); with
    ``rollout_pessimism`` 0.5 over 16,000 steps IoU 0.938, false-safe 0.192%, at 1.4x the fit's time.
    ``value_floor`` (``c > 0``; 0 = none): fit ``max(V, -c)``, the exact value of the floored failure
    function ``max(l, -c)`` (same zero level set; flat where ``V < -c``, see ``networks.floored``);
    ``pool_flat_keep``: with a floor, the share of pool states with ``l < -2c`` (where ``V = -c``) kept.
    Optimisation: ``steps`` iterations of ``batch_points`` collocation points, Adam at ``lr``, cosine decay
    to ``lr * lr_final_ratio`` over the last ``lr_decay_fraction`` of the steps, ``loss`` ``l1`` or ``l2``;
    ``residual_weight`` ``none`` or ``failure_slope`` (each point's residual divided by ``1 + |grad l|``: the
    same solution, but steep parts of ``l`` such as the edge ramps no longer own the loss; measured on the
    TurtleBot's --quick budget with the conservative edges: IoU with the grid 0.658 -> 0.953, and its safety
    controller let 5 of 200 starts leave the arena instead of 200).
    Curriculum: the largest time-to-go sampled grows linearly from 0 to the horizon over the first
    ``curriculum_fraction`` of the steps (0 = the whole horizon from the start).
    Points: a pool of ``pool_size`` states with precomputed model fields, redrawn every
    ``pool_resample_every`` steps (0 = never); ``sampling`` ``uniform``, ``residual`` (a
    ``residual_fraction`` of each batch from the highest-residual of ``residual_candidates`` pairs scored
    every ``residual_refresh_every`` steps, keeping the top ``residual_keep`` share), ``level`` (the
    same, scoring closeness to the zero level set ``-|V|`` instead of the residual) or ``boundary``
    (``level`` where a ``proposal_fraction`` of the candidates are Gaussian perturbations, of
    ``proposal_scale`` times each domain width, of the points kept last time: the adaptive points then
    follow the network's zero level set into regions of tiny volume, as the safe set of a 6-D product)
    or ``safe`` (the same proposals, keeping random points of the network's own safe set
    ``{V > -safe_band}``: at 6-D uniform points are 99.7% unsafe, and the network collapses to "unsafe
    everywhere" unless its safe set keeps a share of every batch).
    The adaptive points are kept as unit times ``tau / tau_max``, so they follow the curriculum; fresh
    candidates get unit times uniform in ``[candidate_time_min, 1]``.
    Validation: every ``validation_interval`` steps against the reference, if one is given, with a
    level-set picture every ``figure_interval`` validations (0 = only at the end); the validations before the
    last score a seeded subsample of ``validation_points`` reference states (0 = all: a 4-D grid's 1.8 M
    nodes cost ~4 s a validation on 2 cores), the last one every state.
    Edges: ``edges`` ``conservative`` (default) folds the distance to the domain's non-periodic edges into
    the failure function (:mod:`robustreach.systems.edges`), as the grid solver does, so a state whose
    trajectory leaves the box within the horizon is unsafe and the two solvers solve the same problem;
    ``extrapolate`` leaves the box's edges out (the network's values near them are then unchecked, and the
    value's ``info["caveats"]`` says so). ``edge_band``: the ramp's width as a share of each axis (the set
    does not depend on it); ``edge_smooth`` (``k / max l``, 0 = none): a soft minimum of ``l`` and the
    ramp, never above the hard one (a same-or-smaller set; measured worse on the TurtleBot, so off).
    Checkpoint: the model fields are tabulated at ``table_resolution`` nodes a dim; ``fields_from_table``
    tabulates them first and trains on that table (the fields the checkpoint, its certification and the
    filter use), so an ensemble model is evaluated on the table's nodes only, not on every pool state
    (pendulum: 2.4 s for the 201^2 table and 0.1 s for a 200,000-state pool, against 10.6 s).
    Speed: ``compile`` wraps the loss (network, input gradient, Hamiltonian, residual) in ``torch.compile``
    (fuses the elementwise work; ~13 s to compile once a process, ~43 s with a cold inductor cache; a loss
    that fails to compile runs eagerly, with a warning); ``auto`` (default) compiles a fit of at least
    ``COMPILE_STEPS_FROM`` steps, the ones that repay a cold compile (:meth:`compiles`). The saddle
    rollouts' step is compiled too when the rollouts are long enough to repay its ~9 s
    (``neural.module.COMPILE_ROLLOUTS_FROM``: the 6-D and TurtleBot recipes); ``bf16_hidden`` runs the hidden
    128-wide matmuls in bfloat16 (fast on CPUs with AMX and on GPUs) while the input layer, the
    Hamiltonian and the residual stay in float32.
    Sample and hold: ``hold > 0`` (seconds) fits the discrete-time robust value of a plant that holds each
    control for ``hold`` instead of the HJI-VI: each point's residual is ``V(x, tau)`` minus the one-hold
    backup of the network's earlier time, the best of ``hold_controls`` values per control component held
    against the gradient-sign disturbance, integrated with ``hold_substeps`` RK4 sub-steps
    (:mod:`robustreach.neural.held_residual`; the time-to-go is then ``holds * hold``; ``compile`` does not
    apply to it). ``hold_target_decay`` (0 = off): the backup reads a copy of the network whose weights
    follow the trained ones as an exponential average with this decay a step. Measured with 0.995: on the
    cart-pole (3,000 steps) IoU with the discrete-time grid 0.47 against 0.32 without (fitted value
    iteration's optimism, the best of noisy estimates, is smaller on an averaged copy), but 0.33 after
    6,000 steps; on the double integrator's 600-step test 0.88 against 0.96 (the copy lags a short fit); on the
    learned pendulum (1,500 steps) 0.52 against 0.90, scored against the backup's own fixed point.
    ``hold_pessimism`` ``p`` in ``[0.5, 1)``: a value above its one-hold backup costs ``2 p`` times its residual, one
    below it ``2 (1 - p)`` (0.5: symmetric). A value never above its own backup, ``V <= min(l, max_u min_d V(next))``,
    makes every level set ``{V >= c}`` invariant under the one-hold look-ahead filter (its best control keeps the
    worst next state in the set), which is what a filter deployed beyond the horizon needs. Measured on the quick
    cart-pole run (session 30, 10-hold targets, 3,000 steps): p = 0.75 / 0.9 give IoU with the discrete-time grid
    0.628 / 0.605 with 21.8% / 14.0% of the set outside the grid's (symmetric, session 29: 0.687, 26.3%), but 10.3% /
    7.2% of the set's states still have no certified hold (:func:`~robustreach.filter.invariance.
    one_step_violations`), and the env filter failed 97 / 85 of 100 random-action episodes at level 0. An estimate of
    the grid solver's recursion, certified afterwards by rollouts. In low dimensions,
    :func:`~robustreach.neural.held_fixed_point.held_fixed_point` gives what the fit aims at, on a grid.
    Rollout targets: ``rollout_weight > 0`` (0 = off) adds ``rollout_weight`` times the mean error (``loss``'s
    norm) of ``V`` against the outcomes of the network's own saddle rollouts
    (:mod:`robustreach.neural.rollout_targets`): every ``rollout_every`` steps, ``rollout_starts`` states
    (random ones with ``V(x, tau_max) > -rollout_band`` among 8 times as many candidates, half of them
    adaptive points once there are any) are rolled out over the curriculum's ``tau_max`` with RK4 steps of
    about ``rollout_dt``, and each step draws ``rollout_batch`` points: half start states, half any point passed;
    ``rollout_from``: the share of the steps trained on the residual alone first (the strategies of an
    early network are poor, and so are its rollouts' outcomes); ``rollout_pessimism`` ``p`` in ``[0.5, 1)``: a
    value above its target costs ``2 p`` times its error, one below it ``2 (1 - p)`` (0.5: symmetric; above, the fit
    aims at a lower quantile of the outcomes, since the network's disturbance is not the worst one). With
    ``hold``, the rollouts play the held backup's own strategies hold by hold (the best candidate against the
    gradient-sign adversary; ``rollout_dt`` is then unused: :mod:`robustreach.neural.held_rollout_targets`).
    ``rollout_holds > 0`` (a held fit only; continuous time ignores it; 0 = the whole horizon): each start plays
    that many holds from a time-to-go drawn in ``(0, tau_max]`` and its path ends on the network's value (n-step
    targets, :func:`~robustreach.neural.held_rollout_targets.bootstrapped_held_targets`). Measured on the quick
    cart-pole run (75 holds, session 29): IoU with the discrete-time grid 0.34 residual alone, 0.61 / 0.69 / 0.66
    with 5 / 10 / 20 holds.
    ``rollout_head_weight > 0`` (with ``heads="parts"``; 0 = off) adds this weight times the same error, averaged
    over heads and points, of every head against its own part's outcome on the rollouts (``l_k``'s minimum along
    the path under the same strategies), where that outcome lies below ``J + rollout_band``; above it, a head is
    only kept from dipping below ``J + rollout_band``. The value's own loss reaches only the head that attains the
    minimum, so the others drift where they do not attain it, and a drift below the minimum biases it low. (A
    failure function of one part gets one head, whose label is the value's own: the term then adds nothing.)
    Measured on the 10-D product (session 28, weight 8 beside value weight 8): the heads' spread over other copies'
    coordinates halved (0.03-0.05 -> 0.02-0.03); IoU 0.706 / 0.586 at 24,000 / 32,000 steps against 0.609 without.
    Measured (README, session 17): on the learned pendulum (14 holds) IoU with the backup's fixed point 0.99
    against 0.85-0.87, with 0.15-0.18% of the set outside it against 12-14%; on the cart-pole (75 holds) the
    greedy held strategies fall from most states and the fit collapses to an empty set, so it is opt-in.
    Weight averaging: ``average_decay > 0`` (0 = off) keeps an exponential average of the network's weights with
    this decay a step, from ``average_from`` of the steps on, and the fit ends with the average as its network
    (before the last validation). A resumed fit starts the average afresh. Session 20 (a script outside the
    solver, 6-D, decay 0.998 from half-way): false-safe 0.406% -> 0.250% at IoU 0.9568 -> 0.9594.
    """

    network: str = "siren"
    hidden: tuple[int, ...] = (128, 128, 128)
    activation: str = "tanh"
    first_omega: float = 10.0
    hidden_omega: float = 30.0
    output_scale: float = 1.0
    heads: str = "single"
    trunks: str = "shared"
    value_floor: float = 0.0
    pool_flat_keep: float = 1.0
    steps: int = 3000
    batch_points: int = 4096
    lr: float = 1e-3
    lr_final_ratio: float = 0.05
    lr_decay_fraction: float = 0.5
    loss: str = "l1"
    residual_weight: str = "none"
    curriculum_fraction: float = 0.2
    pool_size: int = 200_000
    pool_resample_every: int = 0
    sampling: str = "uniform"
    residual_fraction: float = 0.25
    residual_candidates: int = 65536
    residual_keep: float = 0.1
    residual_refresh_every: int = 100
    proposal_fraction: float = 0.5
    proposal_scale: float = 0.05
    candidate_time_min: float = 0.0
    safe_band: float = 0.05
    validation_interval: int = 500
    validation_points: int = 200_000
    figure_interval: int = 0
    edges: str = "conservative"
    edge_band: float = EDGE_BAND
    edge_smooth: float = 0.0
    table_resolution: int = 201
    compile: CompileFlag = "auto"
    fields_from_table: bool = False
    bf16_hidden: bool = False
    hold: float = 0.0
    hold_substeps: int = 2
    hold_controls: int = 9
    hold_target_decay: float = 0.0
    hold_pessimism: float = 0.5
    rollout_weight: float = 0.0
    rollout_starts: int = 512
    rollout_every: int = 200
    rollout_batch: int = 1024
    rollout_dt: float = 0.01
    rollout_from: float = 0.0
    rollout_band: float = 0.15
    rollout_pessimism: float = 0.5
    rollout_head_weight: float = 0.0
    rollout_holds: int = 0
    average_decay: float = 0.0
    average_from: float = 0.5
    seed: int = 0

    def __post_init__(self) -> None:
        self.hidden = tuple(int(h) for h in self.hidden)
        if self.compile not in (True, False, "auto"):
            raise ValueError(f"compile must be True, False or 'auto', got {self.compile!r}")
        if self.sampling not in SAMPLING:
            raise ValueError(f"sampling must be one of {', '.join(SAMPLING)}, got {self.sampling!r}")
        if not (0.0 <= self.residual_fraction <= 1.0 and 0.0 <= self.proposal_fraction <= 1.0):
            raise ValueError("residual_fraction and proposal_fraction must lie in [0, 1]")
        if self.heads not in HEADS:
            raise ValueError(f"heads must be one of {', '.join(HEADS)}, got {self.heads!r}")
        if self.trunks not in TRUNK_KINDS or (self.trunks == "per_head" and self.bf16_hidden):
            raise ValueError(f"trunks must be one of {', '.join(TRUNK_KINDS)} (per_head not with bf16_hidden), got "
                             f"{self.trunks!r}")
        if self.edges not in EDGE_RULES:
            raise ValueError(f"edges must be one of {', '.join(EDGE_RULES)}, got {self.edges!r}")
        if not 0.0 < self.edge_band <= 0.5:
            raise ValueError(f"edge_band must lie in (0, 0.5], got {self.edge_band}")
        if self.edge_smooth < 0:
            raise ValueError(f"edge_smooth must be >= 0, got {self.edge_smooth}")
        if self.residual_weight not in ("none", "failure_slope"):
            raise ValueError(f"residual_weight must be 'none' or 'failure_slope', got {self.residual_weight!r}")
        if self.loss not in ("l1", "l2"):
            raise ValueError(f"loss must be 'l1' or 'l2', got {self.loss!r}")
        if self.value_floor < 0:
            raise ValueError(f"value_floor must be >= 0 (0 = none), got {self.value_floor}")
        if self.validation_points < 0:
            raise ValueError(f"validation_points must be >= 0 (0 = all reference states), got {self.validation_points}")
        if self.steps < 1 or self.batch_points < 1:
            raise ValueError("steps and batch_points must be positive")
        if not self.hold >= 0 or self.hold == float("inf") or self.hold_substeps < 1 or self.hold_controls < 2:
            raise ValueError(f"need hold >= 0 (0 = continuous time), hold_substeps >= 1 and hold_controls >= 2, got "
                             f"{self.hold}, {self.hold_substeps}, {self.hold_controls}")
        if not 0.0 <= self.average_decay < 1.0:
            raise ValueError(f"average_decay must lie in [0, 1), got {self.average_decay}")
        if not 0.0 <= self.average_from < 1.0:
            raise ValueError(f"average_from must lie in [0, 1), got {self.average_from}")
        if not 0.5 <= self.hold_pessimism < 1.0:
            raise ValueError(f"hold_pessimism must lie in [0.5, 1), got {self.hold_pessimism}")
        if not 0.0 <= self.hold_target_decay < 1.0:
            raise ValueError(f"hold_target_decay must lie in [0, 1), got {self.hold_target_decay}")
        if self.hold > 0 and (self.heads != "single" or self.sampling == "residual"):
            raise ValueError("a sample-and-hold fit (hold > 0) takes heads='single' and a sampling other than "
                             "'residual' (its residual is the discrete-time backup, not the HJI residual)")
        if not self.rollout_weight >= 0 or self.rollout_weight == float("inf"):
            raise ValueError(f"rollout_weight must be a finite number >= 0 (0 = off), got {self.rollout_weight}")
        if min(self.rollout_starts, self.rollout_every, self.rollout_batch) < 1 or not self.rollout_dt > 0:
            raise ValueError("rollout_starts, rollout_every and rollout_batch must be positive and rollout_dt > 0")
        if not self.rollout_band > 0:
            raise ValueError(f"rollout_band must be positive, got {self.rollout_band}")
        if not 0.5 <= self.rollout_pessimism < 1.0:
            raise ValueError(f"rollout_pessimism must lie in [0.5, 1), got {self.rollout_pessimism}")
        if not 0.0 <= self.rollout_head_weight < float("inf") or (
                self.rollout_head_weight and (not self.rollout_weight or self.heads != "parts")):
            raise ValueError(f"rollout_head_weight must be a finite number >= 0, and above 0 only with "
                             f"rollout_weight > 0 and heads='parts', got {self.rollout_head_weight}")
        if self.rollout_holds < 0:
            raise ValueError(f"rollout_holds must be >= 0 (0 = the whole horizon), got {self.rollout_holds}")
        if not 0.0 <= self.rollout_from < 1.0:
            raise ValueError(f"rollout_from must lie in [0, 1), got {self.rollout_from}")
        if not 0.0 <= self.curriculum_fraction <= 1.0:
            raise ValueError(f"curriculum_fraction must be in [0, 1], got {self.curriculum_fraction}")
        self.network_config()  # validate the architecture early

    def compiles(self) -> bool:
        """Whether the fit compiles its loss: ``compile`` itself, or for ``auto`` whether it runs at least
        ``COMPILE_STEPS_FROM`` steps. A sample-and-hold fit (``hold > 0``) never does."""
        if self.hold > 0:
            return False
        return self.steps >= COMPILE_STEPS_FROM if self.compile == "auto" else bool(self.compile)

    def network_config(self, heads: int = 1) -> NetworkConfig:
        """The architecture, with ``heads`` outputs (the number of failure parts when ``heads="parts"``)."""
        return NetworkConfig(self.network, self.hidden, self.activation, self.first_omega, self.hidden_omega, heads,
                             self.trunks)

    def to_dict(self) -> dict:
        d = asdict(self)
        d["hidden"] = list(self.hidden)
        return d

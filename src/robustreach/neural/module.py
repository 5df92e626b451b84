"""``ValueModule``: the Lightning module that fits the robust value network to the HJI-VI residual.

The module holds the network, the loss, the time curriculum and the validation against references; the
points come from :class:`~robustreach.neural.data.CollocationData` (batches with unit times, scaled here
by the curriculum's ``tau_max``), the Trainer owns the loop, and Lightning's ``Timer`` callback the
clock. Counters derive from ``global_step``; the validation history and the training time go into the
Lightning checkpoint (``on_save_checkpoint``), so a resumed fit keeps them.

Data parallel: any Lightning strategy/accelerator works, e.g. ``Trainer(strategy="ddp", accelerator="gpu",
devices=4, num_nodes=2)`` (launched with ``torchrun`` or a cluster launcher, as Lightning documents); the
data module draws different points on every rank.
"""
from __future__ import annotations

import copy
import math
from pathlib import Path
from typing import Any, Callable

import lightning as L
import numpy as np
import torch
from lightning.pytorch.callbacks import Timer
from torch import Tensor

from ..grid.discrete_boxes import candidate_controls
from ..runtime import compiled_or_eager
from ..systems.edges import EdgeFoldedFailure, head_parts, part_count
from ..uncertainty.model import UncertainModel
from .config import ValueTrainingConfig
from .networks import ValueNetwork, smallest_part
from .held_residual import held_residual
from .residual import hji_residual
from .held_rollout_targets import bootstrapped_held_targets, held_rollout_targets
from .rollout_targets import RolloutTargets, rollout_steps, saddle_rollout_targets, saddle_step
from .sampling import PointBatch
from .validation import Reference, as_references, safe_set_metrics, zero_level_figure

STATE_KEY = "robustreach_value_module"
VALIDATION_CHUNK = 65536
# With ``compile``, the saddle rollouts' step is compiled too when a fit's rollouts take at least this many
# state-steps (refreshes x steps a rollout x starts; an upper bound, the curriculum shortens the early ones).
# Eager, a state-step costs about 15 us at 6-D (a refresh of 1,024 rollouts of 70 steps: 1.1-1.8 s), compiled
# about 4 us (0.28-0.50 s); compiling costs about 9 s a process (30 s with a cold inductor cache), the saving of
# 0.8-2.7 million state-steps. 6-D, 1,000 steps with 100 refreshes (7 million): 204 s eager, 102 s compiled.
COMPILE_ROLLOUTS_FROM = 2_000_000


def rollout_refreshes(config: ValueTrainingConfig) -> int:
    """How many times a fit with ``config`` rolls its starts out (0 without rollout targets)."""
    if not config.rollout_weight:
        return 0
    first = max(1, math.ceil(config.rollout_from * config.steps))  # the steps refreshing: multiples of rollout_every
    return max(0, config.steps // config.rollout_every - (first - 1) // config.rollout_every)


@torch.no_grad()
def follow(average: torch.nn.Module, net: torch.nn.Module, decay: float) -> None:
    """One step of an exponential average of ``net``'s weights: ``average <- decay average + (1 - decay) net``."""
    for pa, p in zip(average.parameters(), net.parameters()):
        pa.lerp_(p, 1.0 - decay)


def slope_weight(l: Tensor, grad_l: Tensor) -> Tensor:
    """``1 + |grad l|`` a point ``(B,)``; for failure parts ``l (B, K)``, ``grad_l (B, K, n)``, the slope of the
    smallest part (the one ``l = min_k l_k`` follows there).

    Dividing the residual by it leaves the VI's solution alone (a positive weight a point) and keeps steep
    parts of ``l``, such as the conservative edge ramps (20x the failure's own slope across the axis),
    from owning the loss: there ``|H|`` scales with ``|grad V| ~ |grad l|``.
    """
    if grad_l.ndim == 3:
        grad_l = smallest_part(l, grad_l)[1]
    return 1.0 + grad_l.norm(dim=-1)


class ValueModule(L.LightningModule):
    """The value network, the residual loss, the curriculum, the adaptive-point scorer and the validation.

    reference: a :class:`~robustreach.neural.validation.Reference`, a ValueFunction, arrays, or a dict of
    named ones (each validated; the first one's metrics are the history's unprefixed columns).
    """

    def __init__(self, model: UncertainModel, failure: Callable[[Tensor], Tensor], horizon: float,
                 config: ValueTrainingConfig, reference: Any = None) -> None:
        super().__init__()
        self.config, self.model, self.failure, self.horizon = config, model, failure, float(horizon)
        self.parts = head_parts(failure, model.domain) if config.heads == "parts" else None
        heads = 1 if self.parts is None else part_count(self.parts, model.domain)
        self.net = ValueNetwork(config.network_config(heads), model.domain, horizon, config.output_scale,
                                config.value_floor or None)
        if config.bf16_hidden:
            self.net.layers.hidden_dtype = torch.bfloat16
        # Only the plain config goes into Lightning checkpoints; the model is rebuilt by the caller.
        self.save_hyperparameters({"config": config.to_dict(), "horizon": self.horizon})
        self.references: dict[str, Reference] = as_references(reference) if reference is not None else {}
        self._ref_l: dict[str, Tensor] = {}
        self._val_rows: dict[str, np.ndarray] = {}  # intermediate validations' subsample a reference
        self.history: list[dict] = []   # one row a validation: step, train_time_s, metrics
        self._train_time_offset = 0.0   # training time of the runs before a resume (when no Timer restores it)
        self._held = (candidate_controls(model.controls, config.hold_controls).float() if config.hold > 0 else None)
        # The backup's own copy of the network, an average of its recent weights (a list: not a submodule,
        # so neither the checkpoint nor the optimiser sees it); made in on_fit_start, from the weights the
        # fit starts with (a resumed fit's restored ones), on their device and dtype.
        self._target: list[ValueNetwork | None] = [None]
        self._average: list[ValueNetwork | None] = [None]  # config.average_decay's average (a list, as above)
        self._rollouts: RolloutTargets | None = None  # the last refresh's rollout targets (not checkpointed)
        self._rollout_generator = torch.Generator().manual_seed(config.seed + 104729)
        compiled = config.compiles()
        self._loss_fn = compiled_or_eager(self.residual_loss, "residual loss") if compiled else self.residual_loss
        # The rollout targets' loss is a second network pass a step (4,096 points on the TurtleBot): eager it
        # was about a fifth of the step there.
        self._rollout_fn = compiled_or_eager(self.rollout_error, "rollout loss") if compiled else self.rollout_error
        self._saddle_step = saddle_step(self.net, model, model.controls, failure, self.parts)
        rollout_work = rollout_refreshes(config) * rollout_steps(horizon, config.rollout_dt) * config.rollout_starts
        if compiled and rollout_work >= COMPILE_ROLLOUTS_FROM:
            self._saddle_step = compiled_or_eager(self._saddle_step, "saddle rollout step")

    # ---- set-up ----------------------------------------------------------------------------------
    def setup(self, stage: str) -> None:
        for name, ref in self.references.items():
            if name not in self._ref_l:
                self._ref_l[name] = self.failure_values(torch.as_tensor(ref.points(), dtype=torch.float32)).detach().float()

    def on_fit_start(self) -> None:
        if self._held is not None and self.config.hold_target_decay:
            self._target[0] = copy.deepcopy(self.net).requires_grad_(False)

    def failure_values(self, x: Tensor) -> Tensor:
        """What the network takes as ``l``: ``l(x)`` ``(B,)``, or its parts ``(B, K)`` for a network with heads."""
        return self.parts(x) if self.parts is not None else self.failure(x)

    def configure_optimizers(self):
        # fused: one kernel for all parameters (the per-tensor loop was ~6% of a 2-D pendulum step)
        opt = torch.optim.Adam(self.net.parameters(), lr=self.config.lr, fused=True)
        steps, frac, final = self.config.steps, self.config.lr_decay_fraction, self.config.lr_final_ratio
        start = steps * (1.0 - frac)

        def factor(step: int) -> float:
            # Constant, then a cosine decay to lr * final over the last `frac` of the steps.
            if frac <= 0 or step <= start:
                return 1.0
            t = min(1.0, (step - start) / max(1.0, steps - start))
            return final + (1 - final) * 0.5 * (1 + math.cos(math.pi * t))

        sched = torch.optim.lr_scheduler.LambdaLR(opt, factor)
        return {"optimizer": opt, "lr_scheduler": {"scheduler": sched, "interval": "step"}}

    # ---- curriculum, time and scoring --------------------------------------------------------------
    def tau_max(self, step: int | None = None) -> float:
        """Largest time-to-go sampled at ``step``: grows linearly from 0 to T over the curriculum."""
        step = self.global_step if step is None else step
        ramp = self.config.curriculum_fraction * self.config.steps
        if ramp <= 0:
            return self.horizon
        return self.horizon * min(1.0, (step + 1) / ramp)

    @property
    def train_time(self) -> float:
        """Seconds of training so far, by Lightning's ``Timer`` callback (it includes in-fit validation)."""
        trainer = self._trainer
        timers = [c for c in trainer.callbacks if isinstance(c, Timer)] if trainer is not None else []
        return float(timers[0].time_elapsed("train")) if timers else self._train_time_offset

    @torch.no_grad()
    def score(self, batch: PointBatch) -> Tensor:
        """Adaptive-point score of candidates (times-to-go in ``batch.tau``): ``|residual|``, ``-|V|``, or
        (``safe``) a random order that puts ``{V > -safe_band}`` first."""
        batch = batch.to(self.device)
        if self.config.sampling == "residual":
            lo, hi = self.model.controls.tensors(self.device)
            return hji_residual(self.net, batch, lo, hi)[0].abs().cpu()
        v = self.net.value(batch.x, batch.tau, batch.l, clamp=False).cpu()
        if self.config.sampling == "safe":
            # A random subset of the network's own safe set (plus a band), before any other candidate.
            return (v > -self.config.safe_band).float() + 0.5 * torch.rand(v.shape)
        score = -v.abs()
        if isinstance(self.failure, EdgeFoldedFailure):
            # Where the edge ramp binds, V's zero level set is the box's edge, known exactly: not worth
            # adaptive points (at 4-D the edges would otherwise take a large share of them).
            on_ramp = (self.failure.margin(batch.x) < self.failure.base(batch.x)).cpu()
            score = torch.where(on_ramp, torch.full_like(score, -float("inf")), score)
        return score

    # ---- training --------------------------------------------------------------------------------
    def residual_loss(self, batch: PointBatch, u_lo: Tensor, u_hi: Tensor) -> Tensor:
        """Mean absolute (``l1``) or squared (``l2``) HJI-VI residual over a batch (with ``config.hold``, the
        discrete-time backup's residual, :func:`~robustreach.neural.held_residual.held_residual`)."""
        if self._held is not None:
            r, _ = held_residual(self.net, batch, self.model, self.failure, self.config.hold,
                                 self._held.to(batch.x.device), self.config.hold_substeps, self._target[0])
        else:
            r, _ = hji_residual(self.net, batch, u_lo, u_hi)
        if self.config.residual_weight == "failure_slope":
            r = r / slope_weight(batch.l, batch.grad_l)
        if self._held is not None:  # 0.5 weighs both signs by 1: the plain norm
            return self._weighted(r, self.config.hold_pessimism)
        return r.abs().mean() if self.config.loss == "l1" else r.square().mean()

    def training_step(self, batch: PointBatch, batch_idx: int) -> Tensor:
        lo, hi = self.model.controls.tensors(self.device)
        tau_max = self.tau_max()
        loss = self._loss_fn(batch.with_times(batch.tau * tau_max), lo, hi)
        if self._rollouts is not None:
            loss = loss + self.rollout_loss()
        if self._logging_step():
            self.log("train/loss", loss, prog_bar=True, batch_size=1)
            self.log("train/tau_max", tau_max, batch_size=1)
        return loss

    def _logging_step(self) -> bool:
        """Whether the trainer writes this step's logs (every ``log_every_n_steps``): Lightning's ``log`` costs
        about 0.6 ms a call, 3% of a 6-D step, and the values of other steps would be dropped anyway."""
        trainer = self._trainer
        return trainer is None or (self.global_step + 1) % max(1, trainer.log_every_n_steps) == 0

    def rollout_loss(self) -> Tensor:
        """``rollout_weight`` times the mean error (the ``loss`` norm, weighted by ``rollout_pessimism``) of the raw
        ``V`` against a batch of the last saddle-rollout targets, plus ``rollout_head_weight`` times its heads'."""
        assert self._rollouts is not None
        t = self._rollouts.draw(self.config.rollout_batch, self._rollout_generator).to(self.device)
        loss = self._rollout_fn(t.x, t.tau, t.l, t.target, t.part_target)
        if self._logging_step():
            self.log("train/rollout_loss", loss, batch_size=1)
        return loss

    def _weighted(self, err: Tensor, pessimism: float | None = None) -> Tensor:
        """Mean of ``err``'s ``loss`` norm, asymmetric around 0: above (optimistic) costs 2 p, below 2 (1 - p)
        (``p``: ``pessimism``, default ``rollout_pessimism``)."""
        p = self.config.rollout_pessimism if pessimism is None else pessimism
        weight = torch.where(err > 0, 2.0 * p, 2.0 * (1.0 - p))
        return (weight * (err.abs() if self.config.loss == "l1" else err.square())).mean()

    def rollout_error(self, x: Tensor, tau: Tensor, l: Tensor, target: Tensor, part_target: Tensor | None = None
                      ) -> Tensor:
        """The weighted loss of :meth:`rollout_loss` at points ``x, tau`` (with ``l``) against ``target`` and, if
        given, the heads against ``part_target`` ``(B, K)``."""
        cfg = self.config
        heads = self.net.head_values(x, tau, l)
        loss = cfg.rollout_weight * self._weighted(heads.amin(-1) - target)
        if part_target is not None:
            # A head matters where it may attain the minimum: fit it to its part's outcome below J + band, and
            # above that only keep it from dipping under J + band.
            cap = (target + cfg.rollout_band).unsqueeze(-1)
            err = torch.where(part_target < cap, heads - part_target, (heads - cap).clamp(max=0.0))
            loss = loss + cfg.rollout_head_weight * self._weighted(err)
        return loss

    @torch.no_grad()
    def near_safe(self, x: Tensor, count: int) -> Tensor:
        """``count`` of the states ``x``: those with ``V(x, tau_max) > -rollout_band`` first, in random order
        (the residual fit errs low there, 0.1 where the dynamics make the set's edge), then the next highest."""
        tau = torch.full((x.shape[0],), self.tau_max(), device=x.device)
        v = self.net.value(x, tau, self.failure_values(x))
        near = v > -self.config.rollout_band
        score = torch.where(near, 1.0 + torch.rand(v.shape, generator=self._rollout_generator).to(v.device), v)
        return x[torch.topk(score, min(count, x.shape[0])).indices]

    def refresh_rollouts(self, data: Any) -> None:
        """Roll the data module's start states out under the current network's strategies (saddle, or with
        ``hold`` the held backup's)."""
        cfg = self.config
        starts = self.near_safe(data.rollout_starts(8 * cfg.rollout_starts).to(self.device), cfg.rollout_starts)
        if self._held is not None and cfg.rollout_holds:  # n holds from every time-to-go, then the network
            self._rollouts = bootstrapped_held_targets(self.net, self.model, self.failure, starts, self.tau_max(),
                                                       cfg.hold, self._held.to(self.device), cfg.hold_substeps,
                                                       cfg.rollout_holds, self._rollout_generator)
            return
        if self._held is not None:  # the held backup's own strategies, hold by hold
            self._rollouts = held_rollout_targets(self.net, self.model, self.failure, starts, self.tau_max(),
                                                  cfg.hold, self._held.to(self.device), cfg.hold_substeps)
            return
        self._rollouts = saddle_rollout_targets(self.net, self.model, self.model.controls, self.failure, starts,
                                                self.tau_max(), cfg.rollout_dt, self.parts, self._saddle_step,
                                                part_labels=cfg.rollout_head_weight > 0)

    def on_train_batch_end(self, outputs: Any, batch: Any, batch_idx: int) -> None:
        cfg, step = self.config, self.global_step  # global_step already counts the finished step
        if self._target[0] is not None:
            follow(self._target[0], self.net, cfg.hold_target_decay)
        if cfg.average_decay and step >= cfg.average_from * cfg.steps:
            self.average_weights(last=step >= cfg.steps)
        data = self.trainer.datamodule
        if data is None:
            raise RuntimeError("ValueModule trains on a CollocationData data module: trainer.fit(module, datamodule=...)")
        if cfg.pool_resample_every and step % cfg.pool_resample_every == 0:
            data.resample_pool()
        if cfg.sampling != "uniform" and step % cfg.residual_refresh_every == 0:
            data.refresh(self.score, self.tau_max())
        if cfg.rollout_weight and step % cfg.rollout_every == 0 and step >= cfg.rollout_from * cfg.steps:
            self.refresh_rollouts(data)

    @torch.no_grad()
    def average_weights(self, last: bool) -> None:
        """Fold the current weights into their exponential average; with ``last``, the network takes the average."""
        if self._average[0] is None:
            self._average[0] = copy.deepcopy(self.net).requires_grad_(False)
        else:
            follow(self._average[0], self.net, self.config.average_decay)
        if last:
            for p, pa in zip(self.net.parameters(), self._average[0].parameters()):
                p.copy_(pa)

    # ---- validation against references -------------------------------------------------------------
    @torch.no_grad()
    def value_at(self, states: np.ndarray, l: Tensor | None = None) -> np.ndarray:
        """The network's ``min(V(x, T), l(x))`` at states ``(N, n)``, in chunks."""
        x_all = torch.as_tensor(states, dtype=torch.float32)
        l_all = self.failure_values(x_all).float() if l is None else l
        out = []
        for i in range(0, x_all.shape[0], VALIDATION_CHUNK):
            x = x_all[i:i + VALIDATION_CHUNK].to(self.device)
            tau = torch.full((x.shape[0],), self.horizon, device=self.device)
            out.append(self.net.value(x, tau, l_all[i:i + VALIDATION_CHUNK].to(self.device), clamp=True).cpu())
        return torch.cat(out).numpy() if out else np.zeros(0)

    def validation_step(self, batch: Any, batch_idx: int) -> None:
        if not self.references:
            return
        row: dict[str, Any] = {"step": int(self.global_step), "train_time_s": self.train_time}
        # The last validation, and any run outside a fit (trainer.validate), scores every reference state.
        last = self.global_step >= self.config.steps or self.trainer.state.fn != "fit"
        for k, (name, ref) in enumerate(self.references.items()):
            rows = None if last else self._validation_rows(name, ref)
            points, l, value = ref.points(), self._ref_l.get(name), ref.value
            if rows is not None:
                points, l, value = points[rows], None if l is None else l[torch.as_tensor(rows)], value[rows]
            metrics = safe_set_metrics(self.value_at(points, l), value)
            if k == 0:
                row["points"] = int(len(points))
            prefix = "" if k == 0 else f"{name}/"
            row.update({f"{prefix}{key}": v for key, v in metrics.items()})
            self.log_dict({f"val/{prefix}{key}": v for key, v in metrics.items()}, sync_dist=True, batch_size=1)
        self.log("val/train_time_s", row["train_time_s"], sync_dist=True, batch_size=1)
        self.history.append(row)
        fig_every = self.config.figure_interval
        first = next(iter(self.references.values()))
        if self.global_rank == 0 and first.dim >= 2 and self.logger is not None \
                and (last or (fig_every and len(self.history) % fig_every == 0)):
            self.log_figure(first, row)

    def _validation_rows(self, name: str, ref: Reference) -> np.ndarray | None:
        """The seeded subsample of ``ref``'s states an intermediate validation scores (None: all of them)."""
        count, total = self.config.validation_points, ref.points().shape[0]
        if not count or total <= count:
            return None
        if name not in self._val_rows:
            rng = np.random.default_rng(self.config.seed)
            self._val_rows[name] = np.sort(rng.choice(total, size=count, replace=False))
        return self._val_rows[name]

    def log_figure(self, ref: Reference, metrics: dict) -> None:
        """Both zero level sets: to the logger if it takes images (wandb), else a PNG in the log dir."""
        import matplotlib.pyplot as plt

        from ..files import save_figure

        title = f"step {self.global_step}: IoU {metrics['iou']:.3f}, false-safe {100 * metrics['false_safe']:.2f}%"
        try:
            fig = zero_level_figure(ref, self.value_at, names=self.model.domain.names, title=title)
        except ValueError:
            return  # a sampled reference without a function has no slice to draw
        logger = self.logger
        try:
            if logger is not None and hasattr(logger, "log_image"):
                logger.log_image(key="val/level_sets", images=[fig], step=self.global_step)
            else:
                root = (logger.log_dir if logger is not None and getattr(logger, "log_dir", None)
                        else self.trainer.default_root_dir)
                save_figure(fig, Path(root) / f"level_sets_step{self.global_step:06d}.png")
        finally:
            plt.close(fig)

    # ---- checkpoint state --------------------------------------------------------------------------
    def on_save_checkpoint(self, checkpoint: dict[str, Any]) -> None:
        # Plain numbers only, so the checkpoint loads with weights_only=True.
        checkpoint[STATE_KEY] = {"history": [dict(r) for r in self.history], "train_time_s": self.train_time}

    def on_load_checkpoint(self, checkpoint: dict[str, Any]) -> None:
        state = checkpoint.get(STATE_KEY) or {}
        self.history = [dict(r) for r in state.get("history", [])]
        self._train_time_offset = float(state.get("train_time_s", 0.0))

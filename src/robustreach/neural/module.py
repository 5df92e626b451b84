"""``ValueModule``: the Lightning module that fits the robust value network to the HJI-VI residual.

Training is iteration-based. The train "dataloader" yields step numbers only; every ``training_step``
draws its own collocation points from the module's :class:`PointPool` (states with precomputed model
fields) and its own times-to-go. All counters (curriculum, pool refresh, hard-point scans) are derived
from ``self.global_step`` in the module, so resuming from a Lightning checkpoint restores them.

Data parallel: each process seeds its pool and its draws with ``seed + rank``, so ranks see different
points; the Trainer's DDP strategy averages the gradients. Any Lightning strategy/accelerator works,
e.g. ``Trainer(strategy="ddp", accelerator="gpu", devices=4, num_nodes=2)`` for several GPUs and nodes
(launched with ``torchrun`` or a cluster launcher, as Lightning documents).
"""
from __future__ import annotations

import math
import time
from pathlib import Path
from typing import Any, Callable, Iterator

import lightning as L
import numpy as np
import torch
from torch import Tensor
from torch.utils.data import DataLoader, IterableDataset

from ..uncertainty.model import UncertainModel
from .config import ValueTrainingConfig
from .networks import ValueNetwork
from .residual import hji_residual
from .sampling import HardPointBuffer, PointBatch, PointPool
from .validation import GridReference, as_reference, safe_set_metrics, zero_level_figure


class StepIndices(IterableDataset):
    """An endless stream of step numbers: the trainer's loop needs batches, the module draws the points."""

    def __iter__(self) -> Iterator[int]:
        i = 0
        while True:
            yield i
            i += 1


class _OneItem(torch.utils.data.Dataset):
    def __len__(self) -> int:
        return 1

    def __getitem__(self, i: int) -> int:
        return i


class ValueModule(L.LightningModule):
    """Holds the value network, the point pool, the loss, the curriculum and the grid validation."""

    def __init__(self, model: UncertainModel, failure: Callable[[Tensor], Tensor], horizon: float,
                 config: ValueTrainingConfig, reference: Any = None) -> None:
        super().__init__()
        self.config = config
        self.model = model
        self.failure = failure
        self.horizon = float(horizon)
        self.net = ValueNetwork(config.network_config(), model.domain, horizon, config.output_scale)
        if config.bf16_hidden:
            self.net.layers.hidden_dtype = torch.bfloat16
        # Only the plain config goes into Lightning checkpoints; the model is rebuilt by the caller.
        self.save_hyperparameters({"config": config.to_dict(), "horizon": self.horizon})
        self.reference: GridReference | None = as_reference(reference) if reference is not None else None
        self.pool: PointPool | None = None
        self.hard = HardPointBuffer()
        self.history: list[dict] = []   # one row a validation: step, train_time_s, metrics
        self.train_time = 0.0           # seconds spent in training steps (validation excluded)
        self._t0 = 0.0
        self._ref_points: Tensor | None = None
        self._ref_l: Tensor | None = None
        self._loss_fn = torch.compile(self.residual_loss) if config.compile else self.residual_loss

    # ---- set-up ----------------------------------------------------------------------------------
    def on_fit_start(self) -> None:
        # Here (not in setup) the module is already on its device and knows its rank.
        self.generator = torch.Generator().manual_seed(self.config.seed + 7919 * self.global_rank)
        if self.pool is None:
            self.pool = PointPool(self.model, self.failure, self.config.pool_size, self.generator, self.device)

    def setup(self, stage: str) -> None:
        if self.reference is not None and self._ref_points is None:
            pts = torch.as_tensor(self.reference.points(), dtype=torch.float32)
            self._ref_points = pts
            self._ref_l = self.failure(pts).detach().float()

    def train_dataloader(self) -> DataLoader:
        return DataLoader(StepIndices(), batch_size=None)

    def val_dataloader(self) -> DataLoader:
        return DataLoader(_OneItem(), batch_size=None)

    def configure_optimizers(self):
        opt = torch.optim.Adam(self.net.parameters(), lr=self.config.lr)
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

    # ---- curriculum and sampling -----------------------------------------------------------------
    def tau_max(self, step: int | None = None) -> float:
        """Largest time-to-go sampled at ``step``: grows linearly from 0 to T over the curriculum."""
        step = self.global_step if step is None else step
        ramp = self.config.curriculum_fraction * self.config.steps
        if ramp <= 0:
            return self.horizon
        return self.horizon * min(1.0, (step + 1) / ramp)

    def _draw(self, count: int, tau_max: float) -> tuple[Tensor, Tensor]:
        assert self.pool is not None
        return self.pool.random_indices(count), self.pool.random_times(count, tau_max)

    def draw_batch(self):
        """The step's points: uniform over pool and ``[0, tau_max]``, plus hard points if residual sampling."""
        assert self.pool is not None
        cfg, B, tmax = self.config, self.config.batch_points, self.tau_max()
        n_hard = int(cfg.residual_fraction * B) if cfg.sampling != "uniform" and self.hard.ready else 0
        idx, tau = self._draw(B - n_hard, tmax)
        if n_hard:
            hi, ht = self.hard.draw(n_hard, self.generator)
            idx, tau = torch.cat([idx, hi]), torch.cat([tau, ht])
        return self.pool.batch(idx, tau)

    @torch.no_grad()
    def refresh_hard_points(self) -> None:
        """Score random (state, tau) pairs; keep the best-scoring for the next steps' batches.

        ``residual``: score ``|residual|`` (where the network violates the VI most); ``level``: score
        ``-|V|`` (closest to the zero level set, the only part of the value the safe set depends on).
        """
        assert self.pool is not None
        cfg = self.config
        idx, tau = self._draw(cfg.residual_candidates, self.tau_max())
        lo, hi = self.model.controls.tensors(self.device)
        r, v = hji_residual(self.net, self.pool.batch(idx, tau), lo, hi)
        score = r.abs() if cfg.sampling == "residual" else -v.abs()
        self.hard.update(idx, tau, score, int(cfg.residual_keep * cfg.residual_candidates))

    # ---- training --------------------------------------------------------------------------------
    def on_train_batch_start(self, batch: Any, batch_idx: int) -> None:
        self._t0 = time.perf_counter()

    def residual_loss(self, batch: PointBatch, u_lo: Tensor, u_hi: Tensor) -> Tensor:
        """Mean absolute (``l1``) or squared (``l2``) HJI-VI residual over a batch."""
        r, _ = hji_residual(self.net, batch, u_lo, u_hi)
        return r.abs().mean() if self.config.loss == "l1" else r.square().mean()

    def training_step(self, batch: Any, batch_idx: int) -> Tensor:
        lo, hi = self.model.controls.tensors(self.device)
        loss = self._loss_fn(self.draw_batch(), lo, hi)
        self.log("train/loss", loss, prog_bar=True, batch_size=1)
        self.log("train/tau_max", self.tau_max(), batch_size=1)
        return loss

    def on_train_batch_end(self, outputs: Any, batch: Any, batch_idx: int) -> None:
        cfg, step = self.config, self.global_step  # global_step already counts the finished step
        assert self.pool is not None
        if cfg.pool_resample_every and step % cfg.pool_resample_every == 0:
            self.pool.resample()
        if cfg.sampling != "uniform" and step % cfg.residual_refresh_every == 0:
            self.refresh_hard_points()
        self.train_time += time.perf_counter() - self._t0

    # ---- validation against the grid -------------------------------------------------------------
    @torch.no_grad()
    def value_on_reference(self) -> np.ndarray:
        """The network's ``V(x, T)`` at every reference grid point (flattened, C order)."""
        assert self._ref_points is not None and self._ref_l is not None
        out = []
        for i in range(0, self._ref_points.shape[0], 65536):
            x = self._ref_points[i:i + 65536].to(self.device)
            tau = torch.full((x.shape[0],), self.horizon, device=self.device)
            out.append(self.net.value(x, tau, self._ref_l[i:i + 65536].to(self.device), clamp=True).cpu())
        return torch.cat(out).numpy()

    def validation_step(self, batch: Any, batch_idx: int) -> None:
        if self.reference is None:
            return
        net_value = self.value_on_reference()
        metrics = safe_set_metrics(net_value, self.reference.value)
        self.log_dict({f"val/{k}": v for k, v in metrics.items()}, sync_dist=True, batch_size=1)
        self.log("val/train_time_s", self.train_time, sync_dist=True, batch_size=1)
        self.history.append({"step": int(self.global_step), "train_time_s": self.train_time, **metrics})
        n_val = len(self.history)
        last = self.global_step >= self.config.steps
        fig_every = self.config.figure_interval
        if self.global_rank == 0 and self.reference.dim >= 2 and self.logger is not None \
                and (last or (fig_every and n_val % fig_every == 0)):
            self.log_figure(net_value, metrics)

    def on_train_end(self) -> None:
        # The last step is always validated, also when the interval does not divide the step count.
        if self.reference is None or (self.history and self.history[-1]["step"] == self.global_step):
            return
        net_value = self.value_on_reference()
        metrics = safe_set_metrics(net_value, self.reference.value)
        self.history.append({"step": int(self.global_step), "train_time_s": self.train_time, **metrics})
        # Figures go only where the user asked for logs: no logger, no files in the working directory.
        if self.global_rank == 0 and self.reference.dim >= 2 and self.logger is not None:
            self.log_figure(net_value, metrics)

    def log_figure(self, net_value: np.ndarray, metrics: dict) -> None:
        """Both zero level sets: to the logger if it takes images (wandb), else a PNG in the log dir."""
        import matplotlib.pyplot as plt

        assert self.reference is not None
        title = f"step {self.global_step}: IoU {metrics['iou']:.3f}, false-safe {100 * metrics['false_safe']:.2f}%"
        fig = zero_level_figure(self.reference, net_value, names=self.model.domain.names, title=title)
        logger = self.logger
        try:
            if logger is not None and hasattr(logger, "log_image"):
                logger.log_image(key="val/level_sets", images=[fig], step=self.global_step)
            else:
                root = (logger.log_dir if logger is not None and getattr(logger, "log_dir", None)
                        else self.trainer.default_root_dir)
                path = Path(root) / f"level_sets_step{self.global_step:06d}.png"
                path.parent.mkdir(parents=True, exist_ok=True)
                fig.savefig(path)
        finally:
            plt.close(fig)


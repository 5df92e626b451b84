"""The control-affine ensemble as a LightningModule: ``xdot ~ NN1^k(x) + NN2^k(x) u``, k = 1..K.

Units. The nets see standardised input features and predict standardised labels from scaled controls:

    features  z = (phi(x) - mu_z) / s_z        phi: chosen state dims, periodic ones as (sin, cos)
    controls  v = u / s_u                      a scale only: a shift would mix NN2 into NN1
    labels    y = (xdot - mu_y) / s_y          predicted as g1(z) + g2(z) v

so in physical units ``xdot = mu_y + s_y * (g1 + g2 u / s_u)``, i.e.

    f1 = mu_y + s_y * g1                       (n,)
    f2 = s_y[:, None] * g2 / s_u[None, :]      (n, m)

Every public method returns physical units. The statistics are buffers (saved in checkpoints), set by
:meth:`EnsembleModule.fit_normalisation` or, in ``setup``, from the data module's train split.

Spread. :meth:`EnsembleModule.std` is the standard deviation across members with ``std_ddof``
degrees of freedom removed; the default 0 is the population std (numpy's default, as in the authors'
code, for which the paper's alpha = gamma = 3 were chosen).
"""
from __future__ import annotations

import inspect
import math
from pathlib import Path
from typing import Any, Sequence

import lightning.pytorch as pl
import numpy as np
import torch
from torch import Tensor

from ..arrays import is_tensor, namespace
from ..data.dataset import TransitionDataset
from ..trusted_load import CheckpointReadError, check_finite, load_trusted
from .vectorised import ControlAffineEnsembleNet

CHECKPOINT_KIND = "robustreach-ensemble-v1"


def _safe_scale(scale: Tensor) -> Tensor:
    # A constant feature or label (std 0) gets scale 1: standardising it would divide by zero.
    return torch.where(scale > 1e-8, scale, torch.ones_like(scale))


def raw_features(x: Any, input_dims: Sequence[int], periodic_inputs: Sequence[int]) -> Any:
    """``phi(x) (B, d)`` of a torch or numpy batch: the chosen dims in order, a periodic dim as ``sin, cos``."""
    xp = namespace(x)
    cols = []
    for i in input_dims:
        cols += [xp.sin(x[:, i]), xp.cos(x[:, i])] if i in periodic_inputs else [x[:, i]]
    return xp.stack(cols, -1)


def physical_units(g1: Any, g2: Any, label_mean: Any, label_std: Any, control_scale: Any) -> tuple[Any, Any]:
    """Members' standardised outputs in physical units (module docstring): ``f1 (K, B, n)``, ``f2 (K, B, n, m)``."""
    return label_mean + label_std * g1, label_std[:, None] * g2 / control_scale


def member_moments(f1: Any, f2: Any, ddof: int) -> tuple[Any, Any, Any, Any]:
    """``(f1bar, f2bar, sigma1, sigma2)`` over the members (axis 0) of torch or numpy arrays."""
    if is_tensor(f1):
        return f1.mean(0), f2.mean(0), f1.std(0, correction=ddof), f2.std(0, correction=ddof)
    # By hand: numpy's std costs ~10 us of Python a call, the filter's whole budget for a tiny batch.
    m1, m2 = f1.mean(0), f2.mean(0)
    d1, d2, k = f1 - m1, f2 - m2, f1.shape[0] - ddof
    return m1, m2, np.sqrt((d1 * d1).sum(0) / k), np.sqrt((d2 * d2).sum(0) / k)


class EnsembleModule(pl.LightningModule):
    """``num_members`` control-affine nets trained together in one vectorised pass.

    Args:
        state_dim: ``n``.
        control_dim: ``m``.
        num_members: ``K`` (paper: 5).
        hidden: hidden widths of each sub-net (paper pendulum 3 x 256, TurtleBot 3 x 512).
        activation: hidden activation (paper: relu).
        lr: Adam learning rate (paper: 2e-4).
        weight_decay: Adam L2 penalty.
        input_dims: state dims the nets see (default all); e.g. drop a vehicle's ``px, py``.
        periodic_inputs: among ``input_dims``, the dims fed as ``(sin, cos)`` (angles).
        bootstrap: train each member on its own bootstrap resample of the train split (multinomial
            counts used as per-sample loss weights, so all members still share one pass).
        std_ddof: degrees of freedom removed in :meth:`std` (0: population std).
        seed: seeds the member initialisations and bootstrap resamples.
        system: ``ControlAffineSystem.describe()`` of the plant the data came from (metadata).

    Gradient clipping by norm would couple the members (one norm over all); clip by value if at all.
    """

    def __init__(self, state_dim: int, control_dim: int, num_members: int = 5,
                 hidden: Sequence[int] = (256, 256, 256), activation: str = "relu", lr: float = 2e-4,
                 weight_decay: float = 0.0, input_dims: Sequence[int] | None = None,
                 periodic_inputs: Sequence[int] = (), bootstrap: bool = False, std_ddof: int = 0,
                 seed: int = 0, system: dict | None = None) -> None:
        super().__init__()
        if state_dim < 1 or control_dim < 1:
            raise ValueError(f"state_dim and control_dim must be positive, got {state_dim}, {control_dim}")
        if not (math.isfinite(lr) and lr > 0):
            raise ValueError(f"lr must be a finite positive learning rate, got {lr!r}")
        if not (math.isfinite(weight_decay) and weight_decay >= 0):
            raise ValueError(f"weight_decay must be a finite number >= 0, got {weight_decay!r}")
        if isinstance(num_members, bool) or not isinstance(num_members, int) or num_members < 1:
            raise ValueError(f"num_members must be a positive integer, got {num_members!r}")
        if std_ddof not in (0, 1):
            raise ValueError(f"std_ddof must be 0 (population) or 1 (sample), got {std_ddof}")
        if std_ddof >= num_members:
            raise ValueError(f"std_ddof={std_ddof} needs more than {num_members} member(s)")
        dims = list(range(state_dim)) if input_dims is None else [int(i) for i in input_dims]
        if not dims or len(set(dims)) != len(dims) or not all(0 <= i < state_dim for i in dims):
            raise ValueError(f"input_dims must be distinct state dims in [0, {state_dim}), got {input_dims}")
        periodic = [int(i) for i in periodic_inputs]
        if not set(periodic) <= set(dims):
            raise ValueError(f"periodic_inputs {periodic} must be among input_dims {dims}")
        self.save_hyperparameters()
        self.input_dims, self.periodic_inputs = dims, periodic
        feature_dim = len(dims) + len(set(periodic))
        self.net = ControlAffineEnsembleNet(num_members, feature_dim, state_dim, control_dim, hidden,
                                            activation, seed)
        self.register_buffer("feature_mean", torch.zeros(feature_dim))
        self.register_buffer("feature_std", torch.ones(feature_dim))
        self.register_buffer("control_scale", torch.ones(control_dim))
        self.register_buffer("label_mean", torch.zeros(state_dim))
        self.register_buffer("label_std", torch.ones(state_dim))
        self.register_buffer("normalisation_fitted", torch.tensor(False))
        # Bootstrap counts (K, N_train): training-only, regenerated from (seed, N_train) in setup, so
        # they need not be in the checkpoint and a resumed run gets the same resamples.
        self.bootstrap_counts: Tensor | None = None
        self._val_sse: Tensor | None = None
        self._val_count = 0

    # ---------------------------------------------------------------- sizes
    @property
    def num_members(self) -> int:
        return self.hparams.num_members

    @property
    def state_dim(self) -> int:
        return self.hparams.state_dim

    @property
    def control_dim(self) -> int:
        return self.hparams.control_dim

    # ---------------------------------------------------------------- normalisation
    def features(self, x: Tensor) -> Tensor:
        """Raw features ``phi(x) (B, d)``: chosen dims in order, a periodic dim as ``sin, cos``."""
        return raw_features(x, self.input_dims, self.periodic_inputs)

    @torch.no_grad()
    def fit_normalisation(self, data: TransitionDataset) -> None:
        """Set the feature, control and label statistics from (training) data."""
        if data.state_dim != self.state_dim or data.control_dim != self.control_dim:
            raise ValueError(f"data has state/control dims ({data.state_dim}, {data.control_dim}); "
                             f"this ensemble expects ({self.state_dim}, {self.control_dim})")
        x = torch.as_tensor(data.states, dtype=torch.float64)
        u = torch.as_tensor(data.controls, dtype=torch.float64)
        y = torch.as_tensor(data.derivatives, dtype=torch.float64)
        z = self.features(x)
        self.feature_mean.copy_(z.mean(0))
        self.feature_std.copy_(_safe_scale(z.std(0, correction=0)))
        self.control_scale.copy_(_safe_scale(u.pow(2).mean(0).sqrt()))  # RMS: a scale without a shift
        self.label_mean.copy_(y.mean(0))
        self.label_std.copy_(_safe_scale(y.std(0, correction=0)))
        self.normalisation_fitted.fill_(True)

    def set_bootstrap(self, num_train: int) -> None:
        """Draw each member's bootstrap resample of a train split of ``num_train`` samples.

        Member k's counts are a multinomial draw of ``num_train`` samples with replacement; a sample's
        count is its loss weight for that member. Deterministic in ``(seed, num_train)``.
        """
        gen = torch.Generator().manual_seed(self.hparams.seed + 7919)
        draws = torch.randint(0, num_train, (self.num_members, num_train), generator=gen)  # with replacement
        counts = torch.zeros(self.num_members, num_train)
        counts.scatter_add_(1, draws, torch.ones_like(draws, dtype=counts.dtype))
        self.bootstrap_counts = counts

    def _check_fitted(self) -> None:
        if not bool(self.normalisation_fitted):
            raise RuntimeError("the ensemble has no normalisation statistics: call fit_normalisation(train_data) "
                               "or train it with a TransitionDataModule")

    def _as_input(self, x: Tensor) -> Tensor:
        x = torch.as_tensor(x, dtype=self.feature_mean.dtype, device=self.feature_mean.device)
        if x.ndim != 2 or x.shape[-1] != self.state_dim:
            raise ValueError(f"states must have shape (B, {self.state_dim}), got {tuple(x.shape)}")
        return x

    # ---------------------------------------------------------------- standardised space (training)
    def standardised_members(self, x: Tensor) -> tuple[Tensor, Tensor]:
        """``g1 (K, B, n)``, ``g2 (K, B, n, m)``: the nets' outputs in standardised units."""
        z = (self.features(x) - self.feature_mean) / self.feature_std
        return self.net(z)

    def standardised_prediction(self, x: Tensor, u: Tensor) -> Tensor:
        """``g1 + g2 (u / s_u)``, shape ``(K, B, n)``: each member's standardised label prediction."""
        g1, g2 = self.standardised_members(x)
        return g1 + torch.einsum("kbnm,bm->kbn", g2, u / self.control_scale)

    # ---------------------------------------------------------------- physical units (public)
    def members(self, x: Tensor) -> tuple[Tensor, Tensor]:
        """Every member's ``f1 (K, B, n)`` and ``f2 (K, B, n, m)`` in physical units."""
        self._check_fitted()
        g1, g2 = self.standardised_members(self._as_input(x))
        return physical_units(g1, g2, self.label_mean, self.label_std, self.control_scale)

    def nominal(self, x: Tensor) -> tuple[Tensor, Tensor]:
        """The ensemble mean ``f1bar (B, n)``, ``f2bar (B, n, m)``."""
        f1, f2 = self.members(x)
        return f1.mean(0), f2.mean(0)

    def std(self, x: Tensor) -> tuple[Tensor, Tensor]:
        """Std across members ``sigma1 (B, n)``, ``sigma2 (B, n, m)`` (``std_ddof``; default population)."""
        f1, f2 = self.members(x)
        ddof = self.hparams.std_ddof
        return f1.std(0, correction=ddof), f2.std(0, correction=ddof)

    def moments(self, x: Tensor) -> tuple[Tensor, Tensor, Tensor, Tensor]:
        """``(f1bar, f2bar, sigma1, sigma2)`` from one pass over the members (nominal + std in one)."""
        return member_moments(*self.members(x), self.hparams.std_ddof)

    def predict(self, x: Tensor, u: Tensor) -> Tensor:
        """The nominal model's ``xdot = f1bar + f2bar u``, shape ``(B, n)``."""
        f1, f2 = self.nominal(x)
        u = torch.as_tensor(u, dtype=f1.dtype, device=f1.device)
        return f1 + torch.einsum("bnm,bm->bn", f2, u)

    def forward(self, x: Tensor, u: Tensor) -> Tensor:
        """Each member's ``xdot`` prediction, ``(K, B, n)``, physical units."""
        f1, f2 = self.members(x)
        u = torch.as_tensor(u, dtype=f1.dtype, device=f1.device)
        return f1 + torch.einsum("kbnm,bm->kbn", f2, u)

    # ---------------------------------------------------------------- training
    def setup(self, stage: str) -> None:
        if stage != "fit":
            return
        datamodule = getattr(self.trainer, "datamodule", None)
        train_set = getattr(datamodule, "train_set", None)
        if not bool(self.normalisation_fitted):
            if train_set is None:
                raise RuntimeError("no normalisation statistics: call fit_normalisation(train_data) before "
                                   "Trainer.fit, or pass a TransitionDataModule as datamodule")
            self.fit_normalisation(train_set)
        if self.hparams.bootstrap and train_set is not None:
            self.set_bootstrap(len(train_set))

    def _member_losses(self, batch: Sequence[Tensor], weighted: bool) -> Tensor:
        """Per-member MSE on standardised labels, ``(K,)``."""
        x, u, y = batch[0], batch[1], batch[2]
        target = (y - self.label_mean) / self.label_std
        err = (self.standardised_prediction(x, u) - target).pow(2).mean(-1)  # (K, B)
        if weighted and self.hparams.bootstrap:
            if self.bootstrap_counts is None or len(batch) < 4:
                raise RuntimeError("bootstrap training needs set_bootstrap(num_train) and batches that carry "
                                   "sample indices (a TransitionDataModule provides both)")
            if self.bootstrap_counts.device != err.device:  # once, not every step
                self.bootstrap_counts = self.bootstrap_counts.to(err.device)
            w = self.bootstrap_counts[:, batch[3]]
            # Dividing by the batch size, not by sum(w): the counts average 1, and this keeps a batch in
            # which a member drew few samples from being over-weighted.
            return (w * err).sum(1) / err.shape[1]
        return err.mean(1)

    def training_step(self, batch: Sequence[Tensor], batch_idx: int) -> Tensor:
        losses = self._member_losses(batch, weighted=True)
        # Summed: members share no parameters, so each gets exactly the gradient of its own loss.
        loss = losses.sum()
        self.log("train_loss", loss.detach() / self.num_members, on_step=False, on_epoch=True,
                 prog_bar=True, batch_size=batch[0].shape[0])
        return loss

    def on_validation_epoch_start(self) -> None:
        self._val_sse = torch.zeros(self.state_dim, device=self.device, dtype=torch.float64)
        self._val_count = 0

    def validation_step(self, batch: Sequence[Tensor], batch_idx: int) -> None:
        losses = self._member_losses(batch, weighted=False)
        self.log("val_loss", losses.mean(), on_step=False, on_epoch=True, prog_bar=True,
                 batch_size=batch[0].shape[0])
        err = self.predict(batch[0], batch[1]) - batch[2]
        assert self._val_sse is not None
        self._val_sse += err.double().pow(2).sum(0)
        self._val_count += err.shape[0]

    def on_validation_epoch_end(self) -> None:
        if not self._val_count or self._val_sse is None:
            return
        mse = self._val_sse / self._val_count
        # RMSE of the nominal (mean) model in physical units: overall and per state component.
        self.log("val_rmse", mse.mean().sqrt().float(), prog_bar=True)
        for i, v in enumerate(mse.sqrt().float()):
            self.log(f"val_rmse_{i}", v)

    def configure_optimizers(self) -> torch.optim.Optimizer:
        # Adam is elementwise, so one optimiser over the stacked weights is K independent optimisers.
        # The fused kernel is several times faster than the default on CPU (measured: 1.0 vs 5.4 ms a
        # step for 5 x 3 x 256 members), which matters once the forward/backward is vectorised.
        fused = self.device.type in ("cpu", "cuda")
        return torch.optim.Adam(self.parameters(), lr=self.hparams.lr, weight_decay=self.hparams.weight_decay,
                                fused=fused or None)

    def on_save_checkpoint(self, checkpoint: dict[str, Any]) -> None:
        checkpoint["robustreach"] = {"kind": CHECKPOINT_KIND}

    @classmethod
    def load_from_checkpoint(cls, checkpoint_path: Any, map_location: Any = None, hparams_file: Any = None,
                             strict: bool | None = None, weights_only: bool | None = True,
                             **kwargs: Any) -> "EnsembleModule":
        """Lightning's loader with ``weights_only=True`` pinned (an unset value is what
        ``TORCH_FORCE_NO_WEIGHTS_ONLY_LOAD=1`` turns into unrestricted unpickling); prefer :func:`load_ensemble`."""
        if weights_only is not True:
            raise ValueError("EnsembleModule checkpoints are only read with weights_only=True")
        if isinstance(checkpoint_path, (str, Path)):
            load_trusted(checkpoint_path, what="ensemble checkpoint")  # robustreach's one-line errors first
        return super().load_from_checkpoint(checkpoint_path, map_location=map_location, hparams_file=hparams_file,
                                            strict=strict, weights_only=True, **kwargs)


def load_ensemble(path: str | Path) -> EnsembleModule:
    """Load a trained ensemble checkpoint (``.ckpt``) on the CPU, in eval mode.

    Read with ``weights_only=True`` whatever the environment says, and checked: the format tag, the
    hyper-parameters, tensor shapes, finite weights and statistics, positive scales. Every problem is a
    ``CheckpointReadError`` (a ``ValueError``) naming the file; a missing file is also a ``FileNotFoundError``.
    """
    path = Path(path)
    ckpt = load_trusted(path, what="ensemble checkpoint")
    tag = ckpt.get("robustreach")
    kind = tag.get("kind") if isinstance(tag, dict) else None
    if kind != CHECKPOINT_KIND:
        raise CheckpointReadError(f"{path}: not a robustreach ensemble checkpoint (kind {kind!r}, found "
                                  f"{sorted(map(str, ckpt))[:8]}); train one with `robustreach fit-ensemble`")
    return ensemble_from_payload(ckpt.get("hyper_parameters"), ckpt.get("state_dict"), str(path))


def ensemble_from_payload(stored: Any, state: Any, where: str) -> EnsembleModule:
    """An eval-mode ensemble from its hyper-parameters and ``state_dict`` (a training checkpoint's, or the
    copy a neural value checkpoint keeps), checked as :func:`load_ensemble` says; ``where`` names the file."""
    if not isinstance(stored, dict) or not isinstance(state, dict):
        raise CheckpointReadError(f"{where}: ensemble checkpoint without hyper_parameters or state_dict dicts")
    # Keep only constructor arguments: LightningCLI adds its own keys (``_instantiator``, ``_class_path``).
    accepted = inspect.signature(EnsembleModule.__init__).parameters
    hparams = {k: v for k, v in stored.items() if k in accepted and k != "self"}
    try:
        model = EnsembleModule(**hparams)
        model.load_state_dict(state)
    except (TypeError, ValueError, RuntimeError, KeyError, IndexError, OverflowError) as exc:
        msg = str(exc).splitlines()[0][:300] if str(exc) else type(exc).__name__
        raise CheckpointReadError(f"{where}: inconsistent ensemble checkpoint ({msg})") from None
    check_finite(where, state, "ensemble")
    if not bool(model.normalisation_fitted):
        raise CheckpointReadError(f"{where}: the ensemble was saved before its normalisation was fitted")
    for name in ("feature_std", "control_scale", "label_std"):
        if not bool((getattr(model, name) > 0).all()):
            raise CheckpointReadError(f"{where}: ensemble statistic {name!r} must be positive")
    return model.eval()

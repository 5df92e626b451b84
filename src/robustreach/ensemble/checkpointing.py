"""Training checkpoints that a killed or interrupted fit can resume from, written and read safely.

* :class:`SafeCheckpointIO` is the Lightning ``CheckpointIO`` plugin robustreach trains with: every write
  goes through :func:`robustreach.files.torch_save` (temporary file in the same folder, fsync,
  ``os.replace``) and every read through :func:`robustreach.trusted_load.load_trusted`
  (``weights_only=True``), whatever ``weights_only`` Lightning passes.
  Lightning's own ``_atomic_save`` writes into a transaction whose temporary file lives in the system
  temp folder and is ``shutil.move``-d into place without an fsync: atomic only where ``/tmp`` and the
  destination share a filesystem, and not durable across a power cut.
* :class:`TrainingCheckpoints` writes ``last.ckpt`` every ``last_every_n_epochs`` epochs, a kept
  ``epoch-NNNN.ckpt`` (after NNNN epochs) every ``every_n_epochs``, and on SIGINT finishes the epoch
  in progress, saves ``last.ckpt`` and stops the fit. A second SIGINT interrupts at once.

Checkpoints are written at the end of an epoch only, so a resumed fit sees exactly the batches the
uninterrupted one would have seen (the data module's shuffling is seeded per epoch).
"""
from __future__ import annotations

import os
import signal
import threading
from pathlib import Path
from typing import Any, Callable, Optional

import lightning.pytorch as pl
from lightning.fabric.plugins.io.torch_io import TorchCheckpointIO

from ..files import torch_save
from ..trusted_load import load_trusted


class SafeCheckpointIO(TorchCheckpointIO):
    """Atomic, fsynced checkpoint writes and ``weights_only=True`` reads for a Lightning Trainer."""

    def save_checkpoint(self, checkpoint: dict[str, Any], path: str | Path,
                        storage_options: Optional[Any] = None) -> None:
        if storage_options is not None:
            raise TypeError("SafeCheckpointIO.save_checkpoint takes no storage_options")
        torch_save(checkpoint, path)

    def load_checkpoint(self, path: str | Path, map_location: Optional[Callable] = None,
                        weights_only: Optional[bool] = None) -> dict[str, Any]:
        # ``weights_only`` is ignored on purpose: a resume never unpickles arbitrary objects.
        return load_trusted(path, map_location="cpu" if map_location is None else map_location,
                            what="training checkpoint")


class TrainingCheckpoints(pl.Callback):
    """Periodic training checkpoints in ``dirpath`` and one on SIGINT (then the fit stops cleanly).

    Args:
        dirpath: folder of ``last.ckpt`` and the kept ``epoch-NNNN.ckpt`` files.
        every_n_epochs: keep a numbered checkpoint after every this many epochs (0: none).
        last_every_n_epochs: overwrite ``last.ckpt`` after every this many epochs (0: only on SIGINT
            and after the final epoch).
        on_sigint: catch SIGINT (main thread only) and stop after the epoch in progress.

    After the fit, :attr:`interrupted` tells whether SIGINT stopped it and :attr:`last_path` is the
    newest ``last.ckpt`` written (``None`` if none).
    """

    LAST = "last.ckpt"

    def __init__(self, dirpath: str | Path, every_n_epochs: int = 0, last_every_n_epochs: int = 1,
                 on_sigint: bool = True) -> None:
        if every_n_epochs < 0 or last_every_n_epochs < 0:
            raise ValueError(f"checkpoint intervals must be >= 0 epochs, got every_n_epochs={every_n_epochs}, "
                             f"last_every_n_epochs={last_every_n_epochs}")
        self.dirpath = Path(dirpath)
        self.every_n_epochs, self.last_every_n_epochs = int(every_n_epochs), int(last_every_n_epochs)
        self.on_sigint = on_sigint
        self.interrupted = False
        self.last_path: Path | None = None
        self._requested = False
        self._previous_handler: Any = None

    @staticmethod
    def numbered_name(epochs_done: int) -> str:
        return f"epoch-{epochs_done:04d}.ckpt"

    # ------------------------------------------------------------------ SIGINT
    def _handle_sigint(self, signum: int, frame: Any) -> None:
        self._requested = True
        # os.write, not print: a handler may run while the main thread is inside a print.
        os.write(2, b"\nSIGINT: saving a training checkpoint after this epoch (Ctrl-C again to abort now)\n")
        signal.signal(signal.SIGINT, self._previous_handler or signal.default_int_handler)

    def on_fit_start(self, trainer: pl.Trainer, pl_module: pl.LightningModule) -> None:
        self.interrupted, self._requested, self.last_path = False, False, None
        if self.on_sigint and threading.current_thread() is threading.main_thread():
            self._previous_handler = signal.signal(signal.SIGINT, self._handle_sigint)

    def teardown(self, trainer: pl.Trainer, pl_module: pl.LightningModule, stage: str) -> None:
        if self._previous_handler is not None:
            signal.signal(signal.SIGINT, self._previous_handler)
            self._previous_handler = None

    # ------------------------------------------------------------------ saving
    def on_train_epoch_end(self, trainer: pl.Trainer, pl_module: pl.LightningModule) -> None:
        done = trainer.current_epoch + 1
        # Every rank must take the same decision: save_checkpoint is collective under DDP.
        stop = bool(trainer.strategy.reduce_boolean_decision(self._requested, all=False))
        final = trainer.max_epochs is not None and 0 <= trainer.max_epochs <= done  # -1: no last epoch
        if self.every_n_epochs and done % self.every_n_epochs == 0:
            trainer.save_checkpoint(self.dirpath / self.numbered_name(done), weights_only=False)
        if stop or final or (self.last_every_n_epochs and done % self.last_every_n_epochs == 0):
            self.last_path = self.dirpath / self.LAST
            trainer.save_checkpoint(self.last_path, weights_only=False)
        if stop:
            self.interrupted = True
            trainer.should_stop = True


__all__ = ["SafeCheckpointIO", "TrainingCheckpoints"]

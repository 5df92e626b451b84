"""``robustreach fit-value``: the DeepReach-style neural value function."""
from __future__ import annotations

import warnings
from pathlib import Path

from ..config import LoggerConfig, SystemConfig, TrainerConfig, trainer_kwargs
from ..uncertainty.config import BoundsConfig
from .registry import command


def _value_config_type():
    from ..neural.config import ValueTrainingConfig
    return ValueTrainingConfig


@command("fit-value", "Train the DeepReach-style neural value function and write a .ckpt checkpoint.",
         {"system": SystemConfig, "model": BoundsConfig, "value": _value_config_type(), "trainer": TrainerConfig,
          "logger": LoggerConfig},
         {"horizon": (float, 0.7, "time horizon [s]"),
          "reference": (str | None, None, "value checkpoint (grid .npz, any format) of the same problem, for "
                                        "validation metrics"),
          "out": (str, "results/pendulum/robust_neural.ckpt", "value-function checkpoint to write"),
          "resume": (str | None, None, "Lightning training checkpoint to resume from (checked, read weights-only)"),
          "certify": (int, 0, "after training, certify with this many sampled safe states (0: skip; tuning also "
                              "on half as many states proposed near the set's known states and half near its hardest "
                              "ones); a fit with value.hold: worst-case held-control rollouts under its one-hold "
                              "filter")})
def fit_value_command(system: SystemConfig, model: BoundsConfig, value, trainer: TrainerConfig,
                      logger: LoggerConfig, horizon: float, reference: str | None, out: str, resume: str | None,
                      certify: int, resolved_config: dict) -> None:
    from ..checkpoints import load_value
    from ..neural.fit import fit_value
    from ..trusted_load import check_resumable
    from ..uncertainty import build_uncertain_model

    if resume:
        # Validated with weights_only=True before Lightning sees it (Lightning then reads it weights-only
        # too), so a crafted file never runs code, whatever TORCH_FORCE_NO_WEIGHTS_ONLY_LOAD says.
        check_resumable(resume)
    ref_value = load_value(reference) if reference else None
    plant = system.build()
    uncertain = build_uncertain_model(plant, model)
    kwargs = trainer_kwargs(trainer, logger, "value")
    # The step-driven loader never ends an epoch, so training checkpoints are written after every
    # validation (they then hold its history row) or, without a reference, every N steps (into
    # trainer.default_root_dir/checkpoints); `--resume` takes one of them.
    from lightning.pytorch.callbacks import ModelCheckpoint
    every = max(1, min(value.validation_interval, value.steps))
    when = {"save_on_train_epoch_end": False} if ref_value is not None else {"every_n_train_steps": every}
    kwargs.update(enable_checkpointing=True, callbacks=[ModelCheckpoint(
        dirpath=Path(trainer.default_root_dir) / "checkpoints", save_last=True, **when)])
    neural = fit_value(uncertain, plant, horizon, value, reference=ref_value, trainer_kwargs=kwargs,
                       ckpt_path=resume, system=plant.describe())
    if certify and value.hold > 0:  # a fit of the discrete-time recursion: certified for its hold
        from ..filter.neural_hold_level import certify_held_neural
        from ..grid.discrete import hold_count

        # over the value's own horizon, so with the policy that reads it at the time-to-go left
        cert, _, _ = certify_held_neural(neural, uncertain, value.hold, plant.failure, certify,
                                         hold_count(horizon, value.hold), seed=value.seed, time_varying=True)
        print(cert.describe())
        if not cert.certified:
            warnings.warn("fit-value: no tested level survived the held-control rollouts; the stored level is the "
                          "highest tested, NOT certified (train longer, or solve on a grid where one fits)")
    elif certify:
        from ..neural.certify import CertificationConfig, certify as certify_value
        result = certify_value(neural, plant=plant if model.kind != "truth" else None,
                               config=CertificationConfig(samples=certify, tune_samples=certify,
                                                          tune_proposals=certify // 2, tune_falsify=certify // 2))
        neural.level = result.delta
        neural.info["certificate"] = result.to_dict()
        print(result)
    neural.info["config"] = resolved_config
    for note in neural.info.get("caveats", []):
        warnings.warn(f"fit-value: {note} (recorded in the checkpoint's info)")
    path = neural.save(out)
    history = neural.info.get("history") or []
    print(f"wrote {path}" + (f"; last validation: {history[-1]}" if history else ""))

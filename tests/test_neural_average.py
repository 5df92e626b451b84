"""Weight averaging: the fit ends with the exponential average of the weights it trained."""
from __future__ import annotations

import lightning as L
import pytest
import torch

from robustreach.neural import ValueTrainingConfig, fit_value
from robustreach.systems import DoubleIntegrator
from robustreach.uncertainty import system_model


class _Weights(L.Callback):
    """The network's weights after each optimiser step (callbacks run before the module's own hook)."""

    def __init__(self) -> None:
        self.steps: list[tuple[int, list[torch.Tensor]]] = []

    def on_train_batch_end(self, trainer, pl_module, outputs, batch, batch_idx) -> None:
        self.steps.append((trainer.global_step, [p.detach().clone().cpu() for p in pl_module.net.parameters()]))


def test_the_fit_ends_with_the_exponential_average_of_its_weights(one_thread, tmp_path):
    system, decay, start = DoubleIntegrator(max_accel=1.0, bound=1.0, extent=2.0), 0.6, 0.3
    cfg = ValueTrainingConfig(steps=10, hidden=(8,), batch_points=64, pool_size=500, table_resolution=11,
                              average_decay=decay, average_from=start)
    seen = _Weights()
    value = fit_value(system_model(system), system, 0.5, cfg,
                      trainer_kwargs={"default_root_dir": str(tmp_path), "callbacks": [seen]})
    averaged = None
    for step, weights in seen.steps:
        if step < start * cfg.steps:
            continue
        averaged = weights if averaged is None else [a + (1 - decay) * (w - a) for a, w in zip(averaged, weights)]
    final = [p.detach() for p in value.net.parameters()]
    assert all(torch.allclose(f, a, atol=1e-6) for f, a in zip(final, averaged))
    last_trained = seen.steps[-1][1]
    assert not all(torch.allclose(f, w) for f, w in zip(final, last_trained))  # the average, not the last weights


@pytest.mark.parametrize("bad", [{"average_decay": 1.0}, {"average_decay": -0.1}, {"average_from": 1.0}])
def test_average_settings_out_of_range_are_refused(bad):
    with pytest.raises(ValueError, match="average_"):
        ValueTrainingConfig(**bad)

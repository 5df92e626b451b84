"""A short two-process DDP fit of the neural value (CPU, gloo): the module must train under Lightning's DDP.

Run: ``python scripts/ddp_smoke.py --out DIR [--steps 10] [--devices 2]``. Lightning re-launches this script
once per extra rank. Every rank writes ``DIR/rank{r}.json`` (steps done, world size, a checksum of its
weights and of its point pool); rank 0 also writes ``DIR/value.ckpt``. After a correct DDP fit the weight
checksums agree (gradients are averaged) while the pool checksums differ (per-rank seeded sampling).
"""
from __future__ import annotations

import argparse
import json
import os
from pathlib import Path

import torch


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--out", required=True, type=Path)
    parser.add_argument("--steps", type=int, default=10)
    parser.add_argument("--devices", type=int, default=2)
    args = parser.parse_args()
    torch.set_num_threads(1)

    import lightning as L

    from robustreach.grid import Grid, SolverSettings, solve_brt
    from robustreach.neural import ValueTrainingConfig, build_data, build_module, trainer_defaults
    from robustreach.neural.synthetic import synthetic_robust_model
    from robustreach.neural.value import NeuralValue
    from robustreach.systems import InvertedPendulum

    system = InvertedPendulum()
    model = synthetic_robust_model(system)
    grid = Grid.from_domain(system.domain, 41)
    solution = solve_brt(model, system.failure, grid, SolverSettings.preset("low"), 0.7, device="cpu", progress=False)
    config = ValueTrainingConfig(steps=args.steps, batch_points=256, pool_size=4096, validation_interval=5,
                                 table_resolution=21, sampling="residual", residual_candidates=1024,
                                 residual_refresh_every=3)
    module = build_module(model, system, 0.7, config, reference=(solution, grid))
    data = build_data(model, system, config)
    kwargs = trainer_defaults(config, with_reference=True)
    kwargs.update(strategy="ddp", accelerator="cpu", devices=args.devices, default_root_dir=str(args.out))
    trainer = L.Trainer(**kwargs)
    trainer.fit(module, datamodule=data)

    rank = trainer.global_rank
    params = torch.cat([p.detach().reshape(-1) for p in module.net.parameters()])
    report = {"rank": rank, "world_size": trainer.world_size, "global_step": int(trainer.global_step),
              "weights_checksum": float(params.double().sum()), "pool_checksum": float(data.pool.x.double().sum()),
              "validations": len(module.history), "iou": module.history[-1]["iou"] if module.history else None,
              "local_rank_env": os.environ.get("LOCAL_RANK")}
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / f"rank{rank}.json").write_text(json.dumps(report))
    if rank == 0:
        NeuralValue.from_model(module.net.cpu(), model, system, table_resolution=21).save(args.out / "value.ckpt")


if __name__ == "__main__":
    main()

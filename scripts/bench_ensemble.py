"""Wall time of training K ensemble members in one vectorised pass against training one member.

Same pendulum data, same epochs, same Trainer settings, in one process; prints both times and their
ratio (target: 5 members <= 1.5 x one member). It also times a bare optimiser step outside Lightning,
so the split between arithmetic (which grows with K) and per-step overhead (which does not) is visible:

    python scripts/bench_ensemble.py                       # paper sizes: 3 x 256, batch 256
    python scripts/bench_ensemble.py --samples 300 --epochs 128 --accelerator gpu
"""
from __future__ import annotations

import argparse
import logging
import statistics
import time
import warnings

import lightning.pytorch as pl
import torch

from robustreach.data.datamodule import TransitionDataModule
from robustreach.data.rollouts import RolloutConfig, collect_rollouts
from robustreach.ensemble import EnsembleModule
from robustreach.systems import InvertedPendulum


def parse() -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--samples", type=int, default=3000, help="pendulum transitions (paper figure: 300)")
    p.add_argument("--epochs", type=int, default=10)
    p.add_argument("--members", type=int, default=5, help="ensemble size compared with 1 member")
    p.add_argument("--hidden", type=int, nargs="+", default=[256, 256, 256])
    p.add_argument("--batch-size", type=int, default=256)
    p.add_argument("--repeats", type=int, default=1, help="timed runs per size (median reported)")
    p.add_argument("--threads", type=int, default=1, help="torch intra-op threads (CPU)")
    p.add_argument("--accelerator", default="cpu", help="Lightning accelerator: cpu, gpu, auto")
    p.add_argument("--precision", default="32-true",
                   help="Lightning precision, e.g. bf16-mixed (uses AMX/AVX512-BF16 matmuls on recent Xeons)")
    return p.parse_args()


def fit_seconds(members: int, datamodule: TransitionDataModule, args: argparse.Namespace, epochs: int) -> float:
    model = EnsembleModule(2, 1, num_members=members, hidden=args.hidden, periodic_inputs=(0,))
    trainer = pl.Trainer(max_epochs=epochs, accelerator=args.accelerator, devices=1, precision=args.precision, logger=False,
                         enable_checkpointing=False, enable_progress_bar=False, enable_model_summary=False,
                         num_sanity_val_steps=0)
    start = time.perf_counter()
    trainer.fit(model, datamodule=datamodule)
    if torch.cuda.is_available():
        torch.cuda.synchronize()
    return time.perf_counter() - start


def bare_step_ms(members: int, datamodule: TransitionDataModule, args: argparse.Namespace, steps: int = 20) -> float:
    """One forward/backward/Adam step on one batch, no Lightning: the arithmetic floor of a step."""
    device = "cuda" if args.accelerator in ("gpu", "cuda") or (args.accelerator == "auto" and torch.cuda.is_available()) else "cpu"
    model = EnsembleModule(2, 1, num_members=members, hidden=args.hidden, periodic_inputs=(0,)).to(device)
    model.fit_normalisation(datamodule.train_set)
    opt = model.configure_optimizers()  # the same (fused) Adam the Trainer uses
    batch = [t.to(device) for t in next(iter(datamodule.train_dataloader()))]
    for i in range(steps + 3):
        if i == 3:  # after warm-up
            if device == "cuda":
                torch.cuda.synchronize()
            start = time.perf_counter()
        opt.zero_grad(set_to_none=True)
        model._member_losses(batch, weighted=False).sum().backward()
        opt.step()
    if device == "cuda":
        torch.cuda.synchronize()
    return (time.perf_counter() - start) / steps * 1e3


def main() -> None:
    args = parse()
    from robustreach.runtime import set_threads

    set_threads(args.threads)  # and keep freed memory for reuse
    logging.getLogger("lightning.pytorch").setLevel(logging.ERROR)
    warnings.filterwarnings("ignore")
    data = collect_rollouts(InvertedPendulum(), RolloutConfig(num_samples=args.samples, seed=0))
    datamodule = TransitionDataModule(data, fractions=(0.9, 0.1, 0.0), batch_size=args.batch_size)
    steps = len(datamodule.train_dataloader()) * args.epochs
    sizes = (1, args.members)
    for k in sizes:  # warm-up: first-call costs (allocator, kernels, lazy imports) stay out of the timing
        fit_seconds(k, datamodule, args, epochs=1)
    times: dict[int, list[float]] = {k: [] for k in sizes}
    for _ in range(args.repeats):
        for k in sizes:  # interleaved, so a burst of load from other processes hits both sizes alike
            times[k].append(fit_seconds(k, datamodule, args, args.epochs))
    bare = {k: bare_step_ms(k, datamodule, args) for k in sizes}
    one, many = (statistics.median(times[k]) for k in sizes)
    print(f"pendulum, {len(datamodule.train_set)} train samples, hidden {args.hidden}, batch {args.batch_size}, "
          f"{args.epochs} epochs = {steps} steps, accelerator {args.accelerator}, threads {args.threads}")
    for k, t in zip(sizes, (one, many)):
        print(f"  {k} member(s): fit {t:7.2f} s  ({t / steps * 1e3:6.2f} ms/step incl. validation; "
              f"bare fwd+bwd+Adam step {bare[k]:6.2f} ms)   runs: {[round(x, 2) for x in times[k]]}")
    print(f"  ratio {args.members} members / 1 member: {many / one:.2f}  (target <= 1.5); "
          f"bare-step ratio {bare[args.members] / bare[1]:.2f}")
    print(f"  {args.members} separate 1-member runs would take {args.members * one:.2f} s: vectorising saves "
          f"{1 - many / (args.members * one):.0%}")


if __name__ == "__main__":
    main()

"""What the value network can represent at high dimension when it is told the answer: a diagnostic.

Fits the neural solver's own network (``ValueNetwork``: SIREN, exact boundary form, value floor, optional
one head per failure part) by direct regression on the exact product value ``max(V_ref(x, T), -floor)``, at
``tau = T`` only, and scores it as ``bench_highdim.py`` does (10^6 uniform states, 10^5 with
``|V_ref| < 0.05``). Points: half uniform over the box, half uniform on the band (from a fixed pool of
200,000 each); Adam with the recipe's schedule (constant, then a cosine decay to 5% over the second half).

If this regression reaches the IoU target in the step budget where the HJI-residual fit does not, the
network is not what holds the fit back; the residual loss is.

    python scripts/highdim_regression_ceiling.py --dims 6 --steps 12000 --heads parts
"""
from __future__ import annotations

import argparse
import json
import math
import sys
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--dims", default="6", help="a product of highdim_problems.py (2, 4, 6, 10, pendulum_x3)")
    p.add_argument("--steps", type=int, default=12000)
    p.add_argument("--lr", type=float, default=3e-4)
    p.add_argument("--batch", type=int, default=4096)
    p.add_argument("--heads", choices=("single", "parts"), default="parts")
    p.add_argument("--floor", type=float, default=0.3)
    p.add_argument("--hidden", type=int, nargs="+", default=[128, 128, 128])
    p.add_argument("--first-omega", type=float, default=10.0)
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--seed", type=int, default=1)
    args = p.parse_args()

    import torch

    sys.path.insert(0, str(HERE))
    from highdim_problems import HORIZON, product_problem, scoring_sets

    from robustreach.neural.networks import NetworkConfig, ValueNetwork
    from robustreach.neural.validation import safe_set_metrics
    from robustreach.systems.edges import head_parts, part_count

    from robustreach.runtime import set_threads

    set_threads(args.threads)  # and keep freed memory for reuse
    torch.manual_seed(args.seed)
    key = int(args.dims) if args.dims.isdigit() else args.dims
    system, _, ref = product_problem(key)
    sets = scoring_sets(ref, 1_000_000, 100_000, 0.05)
    gen = torch.Generator().manual_seed(args.seed)
    x = torch.cat([ref.domain.sample(200_000, generator=gen), ref.sample_band(200_000, 0.05, gen)]).float()
    target = ref.value(x).float().clamp(min=-args.floor)
    failure = head_parts(system.failure, ref.domain) if args.heads == "parts" else system.failure
    heads = part_count(failure, ref.domain) if args.heads == "parts" else 1
    l = failure(x).float()
    config = NetworkConfig("siren", tuple(args.hidden), first_omega=args.first_omega, heads=heads)
    net = ValueNetwork(config, ref.domain, HORIZON, 1.0, args.floor)
    opt = torch.optim.Adam(net.parameters(), lr=args.lr)
    half = args.steps / 2
    sched = torch.optim.lr_scheduler.LambdaLR(
        opt, lambda k: 1.0 if k < half else 0.05 + 0.475 * (1 + math.cos(math.pi * (k - half) / half)))
    tau = torch.full((args.batch,), HORIZON)
    start = time.perf_counter()
    for _ in range(args.steps):
        i = torch.randint(0, x.shape[0], (args.batch,), generator=gen)
        loss = (net.value(x[i], tau, l[i], clamp=False) - target[i]).abs().mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
        sched.step()
    row = {"dims": args.dims, "heads": heads, "steps": args.steps, "train_s": time.perf_counter() - start,
           "final_loss": float(loss.detach())}
    with torch.no_grad():
        for name, r in sets.items():
            xs = torch.as_tensor(r.states, dtype=torch.float32)
            v = torch.cat([net.value(xs[j:j + 65536], torch.full((xs[j:j + 65536].shape[0],), HORIZON),
                                     failure(xs[j:j + 65536]).float()) for j in range(0, xs.shape[0], 65536)])
            m = safe_set_metrics(v.double().numpy(), r.value)
            row[name] = {k: round(float(m[k]), 4) for k in ("iou", "false_safe", "recovered")}
    print(json.dumps(row))


if __name__ == "__main__":
    main()

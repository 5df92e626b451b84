"""Where a product fit's errors come from: each copy's head against that copy's exact value.

A product's neural fit with ``heads="parts"`` has one head per failure part, and the parts of copy ``i``
(its own ``l_i`` and its folded edges) depend on ``x_i`` only, so the minimum of copy ``i``'s heads
estimates ``V_i(x_i)`` (floored like the network). This script loads a saved fit
(``bench_highdim.py`` writes ``OUT/neural_<dim>.ckpt``) and prints, per copy:

- on the bench's scoring sets (the same seeded draws), the error of the copy's heads where ``|V_i| < 0.05``
  and the other copies are safe (so the copy decides the product's sign), its sign errors there, and which
  copies the false-safe and missed states blame;
- the copy's own IoU where the other copies are exactly safe (where its sign is the product's);
- the cross-talk: at states on the copy's own boundary (``|V_i| < 0.02``), the spread of its heads over
  other copies' coordinates drawn where those copies are safe. ``V_i`` does not depend on them, so the
  spread is fit error of a kind a 2-D fit does not have;
- with ``--rollouts N``: for ``N`` near-boundary states where the copy decides, the outcome ``J`` of the
  network's own saddle rollouts (the rollout targets' labels, at the recipe's 0.01 s) and the network's value,
  each against ``V_ref``: whether the fit is worse than the labels it is given.

    python scripts/highdim_heads.py results/bench_highdim/neural_6.ckpt --dims 6
"""
from __future__ import annotations

import argparse
import json

import numpy as np
import torch

from highdim_problems import product_problem, scoring_sets


def copy_heads(value, x: torch.Tensor, owner: list[int], copies: int, chunk: int = 65536) -> np.ndarray:
    """``(B, copies)``: the minimum of each copy's heads at time-to-go ``T``, each clamped to its part."""
    out = []
    with torch.no_grad():
        for i in range(0, len(x), chunk):
            xb = x[i:i + chunk]
            tau = torch.full((len(xb),), value.horizon)
            h = value.net.head_values(xb, tau, value.failure_values(xb), clamp=True)  # as the value clamps
            out.append(torch.stack([h[:, [k for k, o in enumerate(owner) if o == c]].amin(-1)
                                    for c in range(copies)], -1))
    return torch.cat(out).numpy()


def rollout_check(value, model, x: torch.Tensor, exact: np.ndarray, count: int) -> list[dict]:
    """Per copy: mean ``J - V_ref``, mean ``V_net - V_ref`` and the share of ``J`` with ``V_ref``'s sign, over
    ``count`` states with ``|V_c| < 0.05`` and every other copy safe by more than 0.05."""
    from robustreach.neural.rollout_targets import saddle_rollout_targets

    rows = []
    for c in range(exact.shape[1]):
        pick = np.flatnonzero((np.abs(exact[:, c]) < 0.05) & (np.delete(exact, c, 1).min(1) > 0.05))[:count]
        if not len(pick):
            rows.append({"copy": c, "states": 0})
            continue
        x0, ref = x[pick], exact[pick].min(1)
        out = saddle_rollout_targets(value.net, model, model.controls, value.failure, x0, value.horizon, 0.01,
                                     value._parts if value.net.heads > 1 else None)
        j = out.target[:len(pick)].numpy()  # the start states come first
        v = value.value(x0).numpy()
        rows.append({"copy": c, "states": len(pick), "rollout_minus_reference": float(np.mean(j - ref)),
                     "value_minus_reference": float(np.mean(v - ref)),
                     "rollout_sign_agreement": float(np.mean((j > 0) == (ref > 0)))})
    return rows


def part_owners(value, reference, x: torch.Tensor) -> list[int]:
    """The copy whose coordinates each failure part depends on (from the parts' gradients)."""
    from robustreach.neural.networks import parts_with_gradient

    _, grads = parts_with_gradient(value.failure_values, x)
    touched = (grads.abs().sum(0) > 0).numpy()  # (K, n)
    owners = []
    for k in range(touched.shape[0]):
        hit = [i for i, s in enumerate(reference.state_slices) if touched[k, s].any()]
        if len(hit) != 1:
            raise ValueError(f"failure part {k} depends on copies {hit}, not on one")
        owners.append(hit[0])
    return owners


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("checkpoint")
    p.add_argument("--dims", default="6", help="the product's key in highdim_problems.PROBLEMS")
    p.add_argument("--random", type=int, default=1_000_000)
    p.add_argument("--band-count", type=int, default=100_000)
    p.add_argument("--contexts", type=int, default=256, help="other-copy draws per boundary state (cross-talk)")
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--rollouts", type=int, default=0, help="near-boundary states a copy for the rollout check (0: none)")
    p.add_argument("--json", help="also write the figures here")
    args = p.parse_args(argv)
    from robustreach.runtime import set_threads

    set_threads(args.threads)  # and keep freed memory for reuse
    from robustreach.checkpoints import load_value

    key = int(args.dims) if args.dims.isdigit() else args.dims
    _, model, reference = product_problem(key)
    value = load_value(args.checkpoint)
    if value.net.heads < 2:
        raise SystemExit("this fit has one head; the per-copy view needs heads='parts'")
    floor = value.net.floor if value.net.floor is not None else float("inf")
    sets = scoring_sets(reference, args.random, args.band_count, 0.05)
    owner = part_owners(value, reference, torch.as_tensor(sets["boundary"].states[:2000], dtype=torch.float32))
    copies = len(reference.state_slices)
    report: dict = {"copies": reference.info.get("copies"), "sets": {}}
    for name, s in sets.items():
        x = torch.as_tensor(s.states, dtype=torch.float32)
        exact = reference.factor_values(x).numpy()
        heads = copy_heads(value, x, owner, copies)
        net, ref = heads.min(1), exact.min(1)
        false_safe, missed = (net > 0) & (ref <= 0), (net <= 0) & (ref > 0)
        rows = []
        for c in range(copies):
            others_safe = np.delete(exact, c, 1).min(1) > 0.05
            decides = (np.abs(exact[:, c]) < 0.05) & others_safe
            err = heads[decides, c] - np.maximum(exact[decides, c], -floor)
            # The copy's own set, where the product's sign is its sign (the other copies exactly safe): a product
            # of k copies at IoU q each scores about r / (2 - r), r = (2q / (1 + q))^k (equal set sizes), so the
            # product's IoU needs each copy's to be higher still (6-D, 0.97: each about 0.99).
            own = np.delete(exact, c, 1).min(1) > 0
            mine, true = heads[own, c] > 0, exact[own, c] > 0
            union = int(np.sum(mine | true))
            rows.append({"copy": c, "iou_where_others_safe": float(np.sum(mine & true) / union) if union else None,
                         "deciding_states": int(decides.sum()),
                         "mean_error": float(err.mean()) if err.size else None,
                         "median_abs_error": float(np.median(np.abs(err))) if err.size else None,
                         "sign_errors": int(np.sum((heads[decides, c] > 0) != (exact[decides, c] > 0))),
                         "blamed_false_safe": int(np.sum(false_safe & (exact[:, c] <= 0) & (heads[:, c] > 0))),
                         "blamed_missed": int(np.sum(missed & (heads[:, c] <= 0)))})
        report["sets"][name] = {"states": len(x), "false_safe": int(false_safe.sum()), "missed": int(missed.sum()),
                                "per_copy": rows}
        print(f"{name}: {len(x)} states, {int(false_safe.sum())} false safe, {int(missed.sum())} missed")
        for r in rows:
            errors = (f"error mean {r['mean_error']:+.4f} |median| {r['median_abs_error']:.4f}"
                      if r["deciding_states"] else "no error figures")
            iou = "n/a" if r["iou_where_others_safe"] is None else f"{r['iou_where_others_safe']:.4f}"
            print(f"  copy {r['copy']}: IoU {iou} where the others are safe; {r['deciding_states']} deciding, "
                  f"{errors}, {r['sign_errors']} sign errors; blamed for {r['blamed_false_safe']} false safe, "
                  f"{r['blamed_missed']} missed")
    g = torch.Generator().manual_seed(1)
    xb = torch.as_tensor(sets["boundary"].states, dtype=torch.float32)
    vb = reference.factor_values(xb)
    report["cross_talk"] = []
    for c, sl in enumerate(reference.state_slices):
        pool = xb[torch.cat([vb[:, :c], vb[:, c + 1:]], 1).amin(1) > 0]
        on_boundary = vb[:, c].abs() < 0.02
        own, own_v = xb[on_boundary][:200], vb[on_boundary, c][:200]
        if not len(pool) or not len(own):
            print(f"cross-talk, copy {c}: no states to test")
            continue
        spread, bias = [], []
        for i in range(len(own)):
            xs = pool[torch.randint(len(pool), (args.contexts,), generator=g)].clone()
            xs[:, sl] = own[i, sl]
            h = copy_heads(value, xs, owner, copies)[:, c]
            spread.append(h.std())
            bias.append(h.mean() - max(float(own_v[i]), -floor))
        row = {"copy": c, "states": len(own), "spread_median": float(np.median(spread)),
               "spread_p90": float(np.quantile(spread, 0.9)), "bias_median": float(np.median(bias))}
        report["cross_talk"].append(row)
        print(f"cross-talk, copy {c}: head spread over other copies' safe coordinates median "
              f"{row['spread_median']:.4f} (p90 {row['spread_p90']:.4f}), mean error median {row['bias_median']:+.4f}")
    if args.rollouts:
        xb = torch.as_tensor(sets["boundary"].states, dtype=torch.float32)
        report["rollouts"] = rollout_check(value, model, xb, reference.factor_values(xb).numpy(), args.rollouts)
        for r in report["rollouts"]:
            if r["states"]:
                print(f"rollouts, copy {r['copy']}: {r['states']} states, J - V_ref {r['rollout_minus_reference']:+.4f} "
                      f"(sign agrees {r['rollout_sign_agreement']:.3f}), V_net - V_ref {r['value_minus_reference']:+.4f}")
    if args.json:
        with open(args.json, "w") as f:
            json.dump(report, f, indent=2)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

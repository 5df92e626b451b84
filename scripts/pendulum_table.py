"""Print the pendulum study's metrics.json (or pendulum_ablation.py's JSON) as the Markdown tables in the README.

    python scripts/pendulum_table.py results/pendulum/metrics.json
    python scripts/pendulum_table.py results/pendulum_ablation/ablation.json
"""
import json
import sys
from collections import defaultdict

LABELS = {"ours": "ours", "mean": "B1 mean dynamics", "conformal": "B2 conformal", "partial": "B3 partial game",
          "calibrated": "calibrated (0.99)", "ours_neural": "ours, neural solver"}


def _coverage(cov) -> list[tuple[float, float, float]]:
    """(share, lo, hi) per component, from a coverage dict (with intervals) or a bare list of shares."""
    if isinstance(cov, dict):
        return [(c["coverage"], *c["interval"]) for c in cov["per_component"].values()]
    return [(c, float("nan"), float("nan")) for c in cov]


def _failures(rs, kind) -> str:
    cells = []
    for r in rs:
        cl = r[kind].get("closed_loop") or {}
        cells.append("-" if not cl.get("starts") else str(cl["failures"]))
    return ", ".join(cells)


def main_table(m: dict) -> None:
    print("| method | recovered | false safe | contained | bound coverage (theta, thetadot) | closed-loop failures |")
    print("|---|---|---|---|---|---|")
    for k, v in m["methods"].items():
        cov = v.get("bounds_coverage")
        cl = v.get("closed_loop")
        print(f"| {LABELS.get(k, k)} | {v['recovered']:.1%} | {v['false_safe']:.2%} | {v['contained']} | "
              + (f"{cov[0]:.1%}, {cov[1]:.1%}" if cov else "-") + " | "
              + (f"{cl['failures']} / {cl['starts']}" if cl else f"IoU vs grid {v.get('iou_vs_grid', float('nan')):.3f}")
              + " |")


def ablation_tables(rows: list[dict]) -> None:
    """The ablation over M (means over seeds) and, per (M, seed), the calibrated row's coverage with intervals."""
    by_m = defaultdict(list)
    for r in rows:
        by_m[r["M"]].append(r)
    cal = "calibrated" in rows[0]
    print("| M | seeds | ours | calibrated | calibrated / ours | B3 partial | B2 conformal | B1 mean (false safe) "
          "| false safe (max) ours / calibrated | contained, seeds ours / calibrated "
          "| closed-loop failures per seed (of 500) ours; calibrated; mean |")
    print("|---|---|---|---|---|---|---|---|---|---|---|")
    for M, rs in sorted(by_m.items()):
        def mean(k, f="recovered"):
            return sum(r[k][f] for r in rs) / len(rs)
        ours, c = mean("ours"), (mean("calibrated") if cal else float("nan"))
        ratio = f"{c / ours:.0%}" if ours > 0 else "-"
        print(f"| {M} | {len(rs)} | {ours:.1%} | {c:.1%} | {ratio} | {mean('partial'):.1%} | {mean('conformal'):.1%} | "
              f"{mean('mean', 'false_safe'):.2%} | {max(r['ours']['false_safe'] for r in rs):.2%} / "
              f"{max(r['calibrated']['false_safe'] for r in rs) if cal else float('nan'):.2%} | "
              f"{sum(r['ours']['contained'] for r in rs)}/{len(rs)} / "
              f"{sum(r['calibrated']['contained'] for r in rs) if cal else '-'}/{len(rs)} | "
              f"{_failures(rs, 'ours')}; {_failures(rs, 'calibrated') if cal else '-'}; {_failures(rs, 'mean')} |")
    if not cal:
        return
    print("\nHeld-out coverage (5,000 rollout transitions per seed, drawn like the training and calibration data; "
          "[95% Clopper-Pearson interval]):\n")
    print("| M | seed | calibrated theta | calibrated thetadot | calibrated joint | ours theta | ours thetadot |")
    print("|---|---|---|---|---|---|---|")
    for M, rs in sorted(by_m.items()):
        for r in sorted(rs, key=lambda r: r["seed"]):
            cov = r["calibrated"].get("coverage")
            cells = [f"{s:.1%} [{lo:.1%}, {hi:.1%}]" for s, lo, hi in _coverage(cov)] if cov else ["-", "-"]
            joint = cov["joint"] if isinstance(cov, dict) else None
            jc = f"{joint['coverage']:.1%} [{joint['interval'][0]:.1%}, {joint['interval'][1]:.1%}]" if joint else "-"
            ocov = r["ours"].get("coverage")
            oc = [f"{s:.1%}" for s, _, _ in _coverage(ocov)] if ocov else ["-", "-"]
            print(f"| {M} | {r['seed']} | {cells[0]} | {cells[1]} | {jc} | {oc[0]} | {oc[1]} |")


def main(path: str) -> None:
    m = json.load(open(path))
    if "methods" in m:
        main_table(m)
        print()
    ablation_tables(m.get("ablation") or m["rows"])
    if "wall_time_s" in m:
        print(f"\nwall time: {m['wall_time_s'] / 60:.1f} min")


if __name__ == "__main__":
    main(sys.argv[1])

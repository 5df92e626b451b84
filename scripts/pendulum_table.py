"""Print the pendulum study's metrics.json as the Markdown tables in the README.

    python scripts/pendulum_table.py results/pendulum/metrics.json
"""
import json
import sys
from collections import defaultdict

LABELS = {"ours": "ours", "mean": "B1 mean dynamics", "conformal": "B2 conformal", "partial": "B3 partial game",
          "ours_neural": "ours, neural solver"}


def main(path: str) -> None:
    m = json.load(open(path))
    print("| method | recovered | false safe | contained | bound coverage (theta, thetadot) | closed-loop failures |")
    print("|---|---|---|---|---|---|")
    for k, v in m["methods"].items():
        cov = v.get("bounds_coverage")
        cl = v.get("closed_loop")
        print(f"| {LABELS.get(k, k)} | {v['recovered']:.1%} | {v['false_safe']:.2%} | {v['contained']} | "
              + (f"{cov[0]:.1%}, {cov[1]:.1%}" if cov else "-") + " | "
              + (f"{cl['failures']} / {cl['starts']}" if cl else f"IoU vs grid {v.get('iou_vs_grid', float('nan')):.3f}")
              + " |")
    rows = defaultdict(list)
    for r in m["ablation"]:
        rows[r["M"]].append(r)
    print("\n| M | seeds | ours | B3 partial | B2 conformal | B1 mean (false safe) | ours false safe (max) |")
    print("|---|---|---|---|---|---|---|")
    for M, rs in sorted(rows.items()):
        def mean(k, f="recovered"):
            return sum(r[k][f] for r in rs) / len(rs)
        print(f"| {M} | {len(rs)} | {mean('ours'):.1%} | {mean('partial'):.1%} | {mean('conformal'):.1%} | "
              f"{mean('mean', 'false_safe'):.2%} | {max(r['ours']['false_safe'] for r in rs):.2%} |")
    print(f"\nwall time: {m['wall_time_s'] / 60:.1f} min")


if __name__ == "__main__":
    main(sys.argv[1])

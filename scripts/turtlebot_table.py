"""Print the TurtleBot study's metrics.json as the Markdown tables in the README.

    python scripts/turtlebot_table.py results/turtlebot/metrics.json
"""
import json
import sys

SETS = {"ours": "ours (neural, certified)", "ours_uncertified": "ours (neural, before certification)",
        "ours_grid": "ours (4-D grid cross-check)", "mean": "mean dynamics", "dubins": "Dubins3D",
        "truth": "true vehicle (simulation only)"}
TESTS = {"mean_controller": "mean-dynamics safety controller", "ours_controller": "our safety controller",
         "dubins_filter": "u = 0 filtered by Dubins3D", "ours_filter": "u = 0 filtered by ours",
         "mean_controller_outside_ours": "mean-dynamics controller, starts outside ours",
         "dubins_filter_outside_ours": "Dubins3D filter, starts outside ours",
         "ours_grid_controller": "4-D grid controller", "ours_grid_filter": "u = 0 filtered by the 4-D grid",
         "ours_uncertified_controller": "uncertified neural controller",
         "ours_uncertified_filter": "u = 0 filtered by the uncertified neural value"}


def main(path: str) -> None:
    m = json.load(open(path))
    truth = m.get("versus_truth", {})
    print("| set | share of the state domain | share of the arena | false safe vs truth | recovered of truth |")
    print("|---|---|---|---|---|")
    for k, label in SETS.items():
        if k in m["coverage"]:
            t = truth.get(k, {})
            fs = f"{t['false_safe']:.2%}" if t else "-"
            rec = f"{t['recovered']:.1%}" if t else "-"
            print(f"| {label} | {m['coverage'][k]:.1%} | {m['coverage_of_arena'][k]:.1%} | {fs} | {rec} |")
    print("\n| closed loop on the true vehicle (20 s) | starts | left the arena | exit rate |")
    print("|---|---|---|---|")
    for k, label in TESTS.items():
        r = m["closed_loop"].get(k)
        if r and r["starts"]:
            print(f"| {label} | {r['starts']} | {r['exits']} | {r['exit_rate']:.1%} |")
    n = m.get("neural", {})
    cert = n.get("certification") or {}
    print("\nneural vs grid:", json.dumps(m["neural_vs_grid"]))
    print("certification:", json.dumps(cert))
    print("convergence (set change over the last 20% of the horizon):",
          {k: round(v["set_change"], 4) for k, v in m["convergence"].items()})
    print("wall times [s]:", {k: round(v) for k, v in m["wall_times_s"].items()})


if __name__ == "__main__":
    main(sys.argv[1])

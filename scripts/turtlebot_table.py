"""Print the TurtleBot study's metrics.json as the Markdown tables in the README.

    python scripts/turtlebot_table.py results/turtlebot/metrics.json
"""
import json
import sys

SETS = {"ours": "ours (neural, certified)", "ours_uncertified": "ours (neural, before certification)",
        "ours_grid": "ours (4-D grid cross-check)", "calibrated": "calibrated, 1 - eps = {level} (4-D grid)",
        "mean": "mean dynamics", "dubins": "Dubins3D",
        "truth": "true vehicle (simulation only)"}
TESTS = {"mean_controller": "mean-dynamics safety controller", "ours_controller": "our safety controller",
         "dubins_filter": "u = 0 filtered by Dubins3D", "ours_filter": "u = 0 filtered by ours",
         "mean_controller_outside_ours": "mean-dynamics controller, starts outside ours",
         "dubins_filter_outside_ours": "Dubins3D filter, starts outside ours",
         "ours_grid_controller": "4-D grid controller", "ours_grid_filter": "u = 0 filtered by the 4-D grid",
         "calibrated_controller": "calibrated safety controller", "calibrated_filter": "u = 0 filtered by calibrated",
         "ours_uncertified_controller": "uncertified neural controller",
         "ours_uncertified_filter": "u = 0 filtered by the uncertified neural value"}


def main(path: str) -> None:
    m = json.load(open(path))
    truth = m.get("versus_truth", {})
    cal = m.get("calibration") or {}
    interior = m.get("versus_truth_interior", {})
    print("| set | share of the state domain | share of the arena | false safe vs truth | recovered of truth "
          "| contained in truth | false safe off the grid edges |")
    print("|---|---|---|---|---|---|---|")
    for k, label in SETS.items():
        if k in m["coverage"]:
            t = truth.get(k, {})
            fs = f"{t['false_safe']:.2%}" if t else "-"
            rec = f"{t['recovered']:.1%}" if t else "-"
            inside = ("yes" if t["contained"] else "no") if "contained" in t else "-"
            label = label.format(level=cal.get("level"))
            fs_in = f"{interior[k]['false_safe']:.2%}" if k in interior else "-"
            print(f"| {label} | {m['coverage'][k]:.1%} | {m['coverage_of_arena'][k]:.1%} | {fs} | {rec} | {inside} "
                  f"| {fs_in} |")
    print("\n| closed loop on the true vehicle (20 s) | starts | left the arena | exit rate |")
    print("|---|---|---|---|")
    for k, label in TESTS.items():
        r = m["closed_loop"].get(k)
        if r and r["starts"]:
            print(f"| {label} | {r['starts']} | {r['exits']} | {r['exit_rate']:.1%} |")
    if cal:
        kappa = ", ".join(f"{name.split()[0]} {k:.2f}" for name, k in zip(cal["names"], cal["kappa"]) if k is not None)
        print(f"\ncalibration: level {cal['level']}, n = {cal['samples']} ({cal['description']}); kappa: {kappa}")
    for where, table in (m.get("bounds_coverage") or {}).items():
        first = next(iter(table["models"].values()))
        names = [c.split()[0] for c in first["per_component"]]
        print(f"\ncoverage of the bounds, {where} ({table['samples']} samples; 95% Clopper-Pearson interval)\n")
        print("| bounds | " + " | ".join(names) + " | all at once |")
        print("|---|" + "---|" * (len(names) + 1))
        for name, rep in table["models"].items():
            cells = [f"{c['coverage']:.1%} [{c['interval'][0]:.1%}, {c['interval'][1]:.1%}]"
                     for c in list(rep["per_component"].values()) + [rep["joint"]]]
            print(f"| {name} | " + " | ".join(cells) + " |")
    n = m.get("neural", {})
    cert = n.get("certification") or {}
    print("\nneural vs grid:", json.dumps(m["neural_vs_grid"]))
    if "neural_vs_grid_interior" in m:
        print("neural vs grid off the grid edges:", json.dumps(m["neural_vs_grid_interior"]))
    print("certification:", json.dumps(cert))
    print("convergence (set change over the last 20% of the horizon):",
          {k: round(v["set_change"], 4) for k, v in m["convergence"].items()})
    print("wall times [s]:", {k: round(v) for k, v in m["wall_times_s"].items()})


if __name__ == "__main__":
    main(sys.argv[1])

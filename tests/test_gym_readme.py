"""README.md's "Your own robot", executed: its files are written, its commands run through the CLI (with
small networks and grids appended) and its Python snippet runs; then what it promises is checked."""
from __future__ import annotations

import json
import re
import sys
from pathlib import Path

import numpy as np

from robustreach.filter import DiscreteSafetyFilter, SafetyFilter, load_filter
from robustreach.systems import DeclaredSystem, rebuild_system
from test_tutorial import run_commands, snippets, write_files

README = Path(__file__).resolve().parents[1] / "README.md"


def section(markdown: str, heading: str = "## Your own robot") -> str:
    """The text from ``heading`` to the next ``## `` heading."""
    match = re.search(rf"^{re.escape(heading)}\s*$(.*?)(?=^## |\Z)", markdown, flags=re.M | re.S)
    assert match, f"README.md has no section {heading!r}"
    return match.group(1)


def small(args: list[str]) -> list[str]:
    """Sizes that keep the test quick; the README's own values stay in the commands run."""
    quick = ["--grid.progress=false", "--solver.compile=false"]
    if args[0] == "collect":
        return ["--gym.samples=600"]
    if args[0] == "fit-ensemble":
        return ["--model.hidden=[32, 32]", "--model.max_epochs=5", "--logger.kind=none", "--trainer.progress_bar=false"]
    if args[0] == "solve-grid" and any("--grid.hold" in a for a in args):  # the held solve: no solver.* keys
        return ["--grid.shape=[7, 9, 7, 9]", "--grid.horizon=0.2", "--grid.progress=false"]  # 5 holds
    if args[0] == "solve-grid" and any("cartpole.yaml" in a for a in args):
        return ["--grid.shape=[7, 9, 7, 9]", "--grid.horizon=0.1", "--grid.accuracy=low", *quick]
    if args[0] == "solve-grid":
        return ["--grid.shape=[41, 41]", "--grid.accuracy=medium", *quick]
    if args[0] == "evaluate" and any("--gym.env" in a for a in args):
        # A 5-epoch ensemble on a 7x9x7x9 grid has an empty safe set: start from the env's own resets.
        return ["--episodes=3", "--steps=20", "--start=env"]
    if args[0] == "evaluate":
        return ["--episodes=3", "--steps=20"]
    return []


def test_the_readme_section_runs_as_written(tmp_path, monkeypatch):
    text = section(README.read_text())
    monkeypatch.chdir(tmp_path)
    monkeypatch.setattr(sys, "path", [p for p in sys.path if p not in ("", str(tmp_path))])
    monkeypatch.delitem(sys.modules, "my_robots", raising=False)
    assert sorted(p.name for p in write_files(text, tmp_path)) == ["cartpole.yaml", "my_robots.py"]
    ran = run_commands(text, small)
    assert [a[0] for a in ran] == ["collect", "fit-ensemble", "solve-grid", "evaluate", "solve-grid", "evaluate"]
    namespace: dict = {}
    for snippet in snippets(text):
        exec(compile(snippet, "README.md", "exec"), namespace)
    assert set(namespace["safety"]) == {"value", "intervened", "outside", "certified"}  # a held checkpoint
    # The declared cart-pole came back from the checkpoint alone.
    f = load_filter(tmp_path / "results/cartpole/robust_grid.npz")  # solved for the env's hold: its own filter
    assert isinstance(f, DiscreteSafetyFilter) and f.dt == 0.04
    cartpole = rebuild_system(f.value_function.system)
    assert isinstance(cartpole, DeclaredSystem) and cartpole.kinematic_rows() == {0: 2, 1: 3}
    for name in ("cartpole", "rail"):
        metrics = json.loads((tmp_path / f"results/{name}/evaluate.json").read_text())
        assert metrics["unfiltered"]["episodes"] == metrics["filtered"]["episodes"] == 3
        assert 0 <= metrics["filtered"]["failure_rate"] <= 1 and (tmp_path / f"results/{name}/evaluate.png").exists()
    # The user's own class, rebuilt by its import path with the README's constant.
    rail = rebuild_system(SafetyFilter.from_checkpoint(tmp_path / "results/rail/truth_grid.npz").value_function.system)
    assert type(rail).__name__ == "RailCart" and rail.mass == 2.0
    rail_metrics = json.loads((tmp_path / "results/rail/evaluate.json").read_text())
    assert rail_metrics["filtered"]["failures"] == 0  # its own true dynamics: the guarantee holds (20 steps < 3 s)
    sys.modules.pop("my_robots", None)
    assert np.isfinite(namespace["safety"]["value"])

"""docs/tutorial.md, executed as written: a declared cart, its CSV log -> dataset -> ensemble -> coverage
-> grid value -> filter, through the CLI. The networks and the grid are made small (flags appended to
the tutorial's own commands) so that it runs in seconds; the log comes from a plant only this test knows."""
from __future__ import annotations

import math
import re
import shlex
from pathlib import Path
from typing import Callable, Union

import numpy as np

from robustreach.cli import main

TUTORIAL = Path(__file__).resolve().parents[1] / "docs" / "tutorial.md"
MASS, FRICTION, MAX_FORCE = 2.0, 0.5, 4.0  # the plant behind the log (the tutorial's user does not know them)
SMALL = {"fit-ensemble": ["--model.hidden=[32, 32]", "--model.max_epochs=60", "--logger.kind=none",
                          "--trainer.progress_bar=false"],
         "solve-grid": ["--grid.shape=[41, 41]", "--grid.accuracy=medium", "--grid.progress=false",
                        "--solver.compile=false"]}


def blocks(markdown: str, language: str) -> list[str]:
    """The fenced code blocks of one language, in order."""
    return re.findall(rf"```{language}\n(.*?)```", markdown, flags=re.S)


def commands(markdown: str) -> list[list[str]]:
    """Every ``robustreach ...`` command of the bash blocks, continuation lines joined, split like a shell."""
    out = []
    for block in blocks(markdown, "bash"):
        for line in block.replace("\\\n", " ").splitlines():
            words = shlex.split(line, comments=True)
            if words:
                assert words[0] == "robustreach", f"not a robustreach command: {line}"
                out.append(words[1:])
    return out


Extra = Union[dict, Callable[[list], list], None]


def run_commands(markdown: str, extra: Extra = None) -> list[list[str]]:
    """Run the commands through the CLI's ``main`` with flags appended (``extra[command]``, or
    ``extra(args)``); returns the commands as run."""
    ran = []
    for args in commands(markdown):
        more = extra(args) if callable(extra) else (extra or {}).get(args[0], [])
        args = args + list(more)
        assert main(args) == 0
        ran.append(args)
    return ran


FILE_HEADER = r"#\s*([\w./-]+\.{suffix})\b"


def write_files(markdown: str, folder: Path) -> list[Path]:
    """YAML and Python blocks whose first line is ``# <file>.yaml`` / ``# <file>.py`` are written to that file."""
    written = []
    for language, suffix in (("yaml", r"ya?ml"), ("python", "py")):
        for block in blocks(markdown, language):
            match = re.match(FILE_HEADER.format(suffix=suffix), block)
            if match:
                (folder / match.group(1)).write_text(block)
                written.append(folder / match.group(1))
    return written


def snippets(markdown: str) -> list[str]:
    """The Python blocks that are not files: the ones a reader would run."""
    return [b for b in blocks(markdown, "python") if not re.match(FILE_HEADER.format(suffix="py"), b)]


def write_log(path: Path, runs: int, seed: int, samples: int = 60, log_dt: float = 0.02) -> None:
    """A log as the robot would give it: 50 Hz samples of a 1 kHz plant, random forces held between samples."""
    rng = np.random.default_rng(seed)
    rows = []
    for run in range(runs):
        x, v = rng.uniform(-1.2, 1.2), rng.uniform(-2.0, 2.0)
        for k in range(samples):
            u = rng.uniform(-MAX_FORCE, MAX_FORCE)
            rows.append(f"{run},{k * log_dt:.2f},{x:.6f},{v:.6f},{u:.6f}")
            for _ in range(20):
                x, v = x + 1e-3 * v, v + 1e-3 * (u - FRICTION * v) / MASS
            if abs(x) > 1.45 or abs(v) > 2.9:
                break
    path.write_text("run,t,x,v,force\n" + "\n".join(rows) + "\n")


def truly_safe(x: np.ndarray) -> np.ndarray:
    """|x| <= 1 forever is possible iff full braking stops in time: x + d(v) <= 1 with
    d(v) = 4 v - 32 ln(1 + v / 8) for v >= 0 (this plant; mirrored for v < 0). Every stop takes < 3 s."""
    pos, vel = x[:, 0] * np.sign(x[:, 1]), np.abs(x[:, 1])
    stop = (MASS / FRICTION) * vel - (MASS * MAX_FORCE / FRICTION**2) * np.log1p(FRICTION * vel / MAX_FORCE)
    return (np.abs(x[:, 0]) <= 1.0) & (pos + stop <= 1.0)


def test_the_tutorial_runs_as_written(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    text = TUTORIAL.read_text()
    assert [p.name for p in write_files(text, tmp_path)] == ["cart.yaml"]
    write_log(tmp_path / "cart_log.csv", runs=50, seed=0)
    write_log(tmp_path / "cart_heldout.csv", runs=15, seed=1)
    ran = run_commands(text, SMALL)
    assert [a[0] for a in ran] == ["collect", "collect", "fit-ensemble", "coverage", "solve-grid"]
    assert all("configs/" not in " ".join(a) for a in ran)  # no pendulum configs borrowed
    namespace: dict = {}
    (python,) = snippets(text)
    exec(compile(python, str(TUTORIAL), "exec"), namespace)
    f = namespace["f"]
    assert f.value_function.system["name"] == "cart" and f.value_function.system["params"]["declaration"]
    # The example's claims: outward at speed, the push is replaced by braking; at rest, passed unchanged.
    assert namespace["intervened"] and namespace["u"][0] < 0 and namespace["f"].value(np.array([0.8, 1.5])) <= 0
    assert not namespace["calm"] and namespace["u_calm"][0] == 1.0
    # The robust safe set against the plant's true one (all stops take < 3 s, so the horizon is moot).
    g = np.random.default_rng(2).uniform([-1.5, -3.0], [1.5, 3.0], size=(20000, 2))
    robust, truth = np.asarray(f.value(g)) > 0, truly_safe(g)
    assert robust.sum() > 0.6 * truth.sum()
    false_safe = robust & ~truth
    # Grid error: a false-safe state lies within a couple of cells (0.075 m, 0.15 m/s) of the true boundary.
    shifted = truly_safe(g - np.stack([0.15 * np.sign(g[:, 1]), np.zeros(len(g))], 1))
    assert shifted[false_safe].all() and false_safe.mean() < 0.01
    assert math.isfinite(float(f.value(np.array([0.0, 0.0]))))

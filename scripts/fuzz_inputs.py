#!/usr/bin/env python
"""Fuzz robustreach's inputs as a hostile or careless user would; count the cases handled (issue 15).

Handled: a clear one-line error of a documented type (a ``UserError``, or a ``ValueError``/``TypeError``
raised by robustreach's own checks), or a correct result. Not handled: another exception, a hang, or a
silently wrong result (a damaged checkpoint that loads and decides differently, a bad CSV row that becomes a
label, an error naming the wrong line, a filter decision breaking the switching rule, a CLI user error
with a traceback or an exit code other than 2). Usage:
    ROBUSTREACH_THREADS=1 python scripts/fuzz_inputs.py [--seed 0] [--flips 30] [--states 150] [--rows 150]
"""
from __future__ import annotations

import argparse
import contextlib
import io
import random
import re
import signal
import sys
import tempfile
import traceback
import warnings
from pathlib import Path
from typing import Any, Callable

import numpy as np
import torch

CKPTS, CONFIGS = (Path(__file__).resolve().parents[1] / d / "pendulum" for d in ("checkpoints", "configs"))


class Hang(BaseException):
    """Raised by SIGALRM past a case's time limit (a BaseException: ``except Exception`` cannot swallow it)."""


def _alarm(signum: int, frame: Any) -> None:
    raise Hang()


def attempt(fn: Callable[[], Any], timeout: int) -> tuple[str, Any]:
    """``("ok", result)``, ``("error", exception)`` or ``("hang", None)``."""
    signal.signal(signal.SIGALRM, _alarm)
    signal.alarm(timeout)
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            return "ok", fn()
    except Hang:
        return "hang", None
    except Exception as exc:  # noqa: BLE001  (classifying every failure is the point)
        return "error", exc
    finally:
        signal.alarm(0)


def culprit(exc: BaseException) -> str:
    """The deepest robustreach source file in the exception's traceback (the file that needs fixing)."""
    frames = [f.filename for f in traceback.extract_tb(exc.__traceback__) if "/src/robustreach/" in f.filename]
    return "src/" + frames[-1].split("/src/")[-1] if frames else "?"


def clear(exc: BaseException) -> bool:
    """A documented, one-line error: a UserError, or a ValueError/TypeError raised in robustreach's own code."""
    from robustreach.errors import UserError

    msg, last = str(exc).strip(), traceback.extract_tb(exc.__traceback__)[-1:]
    ours = bool(last) and "/src/robustreach/" in last[0].filename
    return bool(msg) and "\n" not in msg and (isinstance(exc, UserError) or (isinstance(exc, (ValueError, TypeError))
                                                                            and ours))


class Tally:
    """Handled / total per area, and the unhandled cases with the file that needs fixing."""

    def __init__(self) -> None:
        self.counts: dict[str, list[int]] = {}
        self.unhandled: list[tuple[str, str, str]] = []

    def add(self, area: str, ok: bool, what: str = "", fix: str = "?") -> None:
        c = self.counts.setdefault(area, [0, 0])
        c[0], c[1] = c[0] + ok, c[1] + 1
        if not ok:
            self.unhandled.append((area, fix, what[:300]))

    def judge(self, area: str, what: str, outcome: tuple[str, Any], check: Callable[[Any], str | None],
              fix: str, error_ok: Callable[[BaseException], bool] = clear) -> None:
        """``check(result)`` is None when a returned result is correct, else what is wrong with it."""
        kind, value = outcome
        if kind == "error":
            ok = error_ok(value)
            self.add(area, ok, f"{what}: {type(value).__name__}: {str(value)[:160]}", fix if ok else culprit(value))
        else:
            problem = "hang" if kind == "hang" else check(value)
            self.add(area, problem is None, f"{what}: {problem}", fix)


# --------------------------------------------------------------------------- checkpoints: flips and cuts
def mutations(blob: bytes, count: int, rng: random.Random) -> list[tuple[str, bytes]]:
    """Damaged copies: bit flips (anywhere, or in the zip headers at either end), cuts, appended bytes."""
    out = [("empty file", b""), ("random bytes", bytes(rng.randrange(256) for _ in range(2048)))]
    for _ in range(count):
        b, r = bytearray(blob), rng.random()
        if r >= 0.8:
            cut = rng.randrange(1, len(b))
            out.append((f"cut at {cut}/{len(b)}", bytes(b[:cut])) if r < 0.95 else
                       ("appended garbage", bytes(b) + bytes(rng.randrange(256) for _ in range(64))))
            continue
        pos = rng.randrange(len(b)) if r < 0.5 else rng.choice([rng.randrange(min(512, len(b))),
                                                                len(b) - 1 - rng.randrange(min(4096, len(b)))])
        bit = rng.randrange(8)
        b[pos] ^= 1 << bit
        out.append((f"bit {bit} of byte {pos}/{len(b)} flipped", bytes(b)))
    return out


def fuzz_checkpoints(t: Tally, args: argparse.Namespace, rng: random.Random, tmp: Path) -> None:
    from robustreach.data import RolloutConfig, TransitionDataset, collect_rollouts
    from robustreach.ensemble import load_ensemble
    from robustreach.filter import SafetyFilter
    from robustreach.systems import InvertedPendulum

    gen = torch.Generator().manual_seed(1)
    x, u = InvertedPendulum().domain.sample(64, gen).mul(0.97), InvertedPendulum().controls.sample(64, gen)

    @torch.no_grad()
    def ensemble_out(p: Path) -> list[torch.Tensor]:
        m = load_ensemble(p)
        return [m(x, u), *m.std(x)]

    def filter_out(p: Path) -> list[np.ndarray]:
        f = SafetyFilter.from_checkpoint(p)
        control, flag = f.filter(x.numpy().astype(np.float64), u.numpy().astype(np.float64))
        return [np.asarray(control), np.asarray(flag), np.asarray(f.value(x.numpy().astype(np.float64)))]

    dataset = collect_rollouts(InvertedPendulum(), RolloutConfig(num_samples=200)).save(tmp / "data.npz")
    targets = [(CKPTS / "ensemble.ckpt", ensemble_out, "src/robustreach/ensemble/module.py"),
               (dataset, lambda p: [getattr(TransitionDataset.load(p), k) for k in ("states", "controls", "derivatives")],
                "src/robustreach/data/dataset.py")]
    targets += [(p, filter_out, "src/robustreach/checkpoints.py") for p in [*sorted(CKPTS.glob("*_grid.npz")),
                                                                               CKPTS / "robust_neural.ckpt"]]
    for path, load, fix in targets:
        reference = load(path)
        for what, blob in mutations(path.read_bytes(), args.flips, rng):
            (bad := tmp / f"damaged{path.suffix}").write_bytes(blob)
            same = (lambda r: None if all(np.array_equal(np.asarray(a, float), np.asarray(b, float), equal_nan=True)
                                          for a, b in zip(r, reference)) else "loaded, but decides differently")
            t.judge(f"checkpoint flips ({path.name})", f"{path.name}, {what}", attempt(lambda: load(bad), args.timeout),
                    same, fix)


# --------------------------------------------------------------------------- the filter: states, controls, args
def fuzz_filter(t: Tally, args: argparse.Namespace, rng: random.Random) -> None:
    from robustreach.filter import SafetyFilter

    nprng = np.random.default_rng(args.seed)  # states and controls; rng picks the kinds of case
    for name in ("robust_grid.npz", "robust_neural.ckpt"):
        f = SafetyFilter.from_checkpoint(CKPTS / name)
        safe = SafetyFilter.from_checkpoint(CKPTS / name, on_invalid="safe")
        vf, n, m = f.value_function, f.value_function.domain.dim, f.value_function.controls.dim
        lo, hi, ulo, uhi = map(np.asarray, (vf.domain.lo, vf.domain.hi, vf.controls.lo, vf.controls.hi))
        periodic, area, fix = np.asarray(vf.domain.periodic), f"filter ({name})", "src/robustreach/filter/inputs.py"

        def valid(batch: int) -> tuple[np.ndarray, np.ndarray]:  # inside the solved box and the control box
            return lo + (hi - lo) * (0.01 + 0.98 * nprng.random((batch, n))), ulo + (uhi - ulo) * nprng.random((batch, m))

        def oracle(xs: np.ndarray, un: np.ndarray, result: Any, flt: SafetyFilter = f) -> str | None:
            u, flag = (np.asarray(r.numpy() if isinstance(r, torch.Tensor) else r, float) for r in result)
            wrapped = vf.domain.wrap_np(np.atleast_2d(xs).astype(np.float64))
            act = ~(vf.query_np(wrapped).value > flt.level)
            want = np.where(act[:, None], np.atleast_2d(flt.safe_control(wrapped)), np.atleast_2d(un))
            if u.size != want.size or not np.allclose(u.reshape(want.shape), want, atol=1e-6):
                return f"control {u.ravel()[:4]} breaks the switching rule (want {want.ravel()[:4]})"
            return None if np.array_equal(flag.reshape(act.shape).astype(bool), act) else "flag != (V(x) <= level)"

        for _ in range(args.states):
            kind = rng.choice(["valid", "valid", "wrapped", "torch", "list", "state", "state", "control", "control", "safe"])
            xs, un = valid(rng.choice([1, 1, 5]))
            single = xs.shape[0] == 1 and rng.random() < 0.5
            if kind in ("valid", "wrapped", "torch", "list"):
                xq = xs + (kind == "wrapped") * periodic * 2 * np.pi * rng.choice([-3, -1, 1, 2])  # the same states
                xin, uin = (xq[0], un[0]) if single else (xq, un)
                if kind == "torch":
                    xin, uin = torch.as_tensor(xin, dtype=torch.float32), torch.as_tensor(uin, dtype=torch.float32)
                    xs, un = xin.double().numpy().reshape(-1, n), uin.double().numpy().reshape(-1, m)
                elif kind == "list":
                    xin, uin = np.asarray(xin).tolist(), np.asarray(uin).tolist()
                t.judge(area, f"{kind} state {np.asarray(xs).ravel()[:4]}", attempt(lambda: f.filter(xin, uin), 20),
                        lambda r: oracle(xs, un, r), "src/robustreach/filter/safety_filter.py")
                continue
            if kind == "state":
                bad_x: tuple[str, Callable[[], Any]] = rng.choice([
                    ("NaN", lambda: np.where(np.arange(n) == 0, np.nan, xs[0])), ("inf", lambda: np.full(n, np.inf)),
                    ("too short", lambda: xs[0, :-1]), ("too long", lambda: np.r_[xs[0], 0.0]),
                    ("3-D", lambda: xs[None]), ("string", lambda: "0.1, 0.2"), ("None", lambda: None),
                    ("dict", lambda: {"theta": 0.1}), ("ragged", lambda: [[0.1], [0.1, 0.2]]),
                    ("strings", lambda: np.array(["a"] * n)), ("complex", lambda: xs[0] + 1j),
                    ("far outside", lambda: np.where(periodic, 0.0, 1e300)),
                    ("batch with NaN row", lambda: np.r_[xs, np.full((1, n), np.nan)])])
                xin, uin = bad_x[1](), un[0]
                t.judge(area, f"malformed state: {bad_x[0]}", attempt(lambda: f.filter(xin, uin), 20),
                        lambda r: f"accepted a malformed state ({bad_x[0]}) and returned {r}", fix)
                continue
            bad_u = rng.choice([("NaN", np.full(m, np.nan)), ("inf", np.full(m, -np.inf)), ("outside box", uhi + 10),
                                ("wrong shape", np.zeros(m + 1)), ("string", "0.1"), ("None", None),
                                ("strings", np.array(["u"] * m))])
            if kind == "control":
                t.judge(area, f"malformed nominal control: {bad_u[0]}", attempt(lambda: f.filter(xs[0], bad_u[1]), 20),
                        lambda r: f"accepted a malformed nominal control ({bad_u[0]}) and returned {r}", fix)
            elif bad_u[0] in ("NaN", "inf", "outside box"):  # on_invalid="safe": u* and the flag, documented
                t.judge(area, f"on_invalid=safe with {bad_u[0]} control", attempt(lambda: safe.filter(xs[0], bad_u[1]), 20),
                        lambda r: None if bool(r[1]) and np.allclose(r[0], safe.safe_control(xs[0]))
                        else f"did not apply u* with the flag: {r}", "src/robustreach/filter/safety_filter.py")
        for arg, values in {"threshold": ["a", None, float("nan"), float("inf"), [1.0], True],
                            "mode": ["x", None, 3], "margin": [0, -1.0, "a", float("nan")],
                            "on_invalid": ["x", None], "outside": ["x", 1]}.items():
            for v in values:
                t.judge("filter constructor", f"SafetyFilter({arg}={v!r})", attempt(lambda: SafetyFilter(vf, **{arg: v}), 20),
                        lambda r: f"accepted {arg}={v!r}", "src/robustreach/filter/safety_filter.py",
                        lambda e: clear(e) and arg.split("_")[0] in str(e))


# --------------------------------------------------------------------------- CSV rows
def fuzz_csv(t: Tally, args: argparse.Namespace, rng: random.Random, tmp: Path) -> None:
    from robustreach.data import TrajectoryFileConfig, load_trajectories
    from robustreach.errors import UserError
    from robustreach.systems import InvertedPendulum

    s, gen, lines = InvertedPendulum(), torch.Generator().manual_seed(args.seed), ["run,t,theta,thetadot,tau"]
    for run in range(3):  # three 40-sample runs of the true pendulum under random held torques
        x = s.domain.sample(1, gen) * torch.tensor([0.5, 0.3])
        for k, uk in enumerate(s.controls.sample(40, gen)[:, None]):
            lines.append(f"{run},{k * 0.01:.2f},{float(x[0, 0]):.6f},{float(x[0, 1]):.6f},{float(uk[0, 0]):.6f}")
            x = s.step(x, uk, 0.01)
    cfg = dict(trajectory="run", time="t", states=["theta", "thetadot"], controls=["tau"], min_samples=5)

    def load(text: str | bytes, **kw: Any) -> Any:
        p = tmp / "log.csv"
        (p.write_bytes if isinstance(text, bytes) else p.write_text)(text)
        return load_trajectories(TrajectoryFileConfig(path=str(p), **{**cfg, **kw}), s.domain, s.controls)

    clean = load("\n".join(lines) + "\n")
    labels = {tuple(np.round(r, 4)) for r in np.c_[clean.states, clean.derivatives]}

    def subset_of_clean(lost: int) -> Callable[[Any], str | None]:
        """The clean file's transitions less ``lost`` of them, and no label the clean file does not have."""
        return lambda d: (f"{len(d)} transitions, expected {len(clean) - lost}" if len(d) != len(clean) - lost else
                          "a label not in the clean file (bogus)" if any(tuple(np.round(r, 4)) not in labels
                                                                         for r in np.c_[d.states, d.derivatives]) else None)

    run_of = [r.split(",")[0] for r in lines]
    inner = [k for k in range(2, len(lines)) if run_of[k] == run_of[k - 1]]  # data lines after their run's first
    junk = ["", "abc", "nan", "inf", "-inf", "1e999", "1.2.3", "--1", "0x10", "None", '"1,5"', "\u00e4"]
    kinds = ["junk", "junk", "columns", "backwards", "duplicate time", "gap", "control", "state", "drop", "blank",
             "crlf", "bom", "latin1", "nul", "cut", "no header", "swap", "empty"]
    for _ in range(args.rows):
        L = rng.choice(inner)  # an index into the lines: its file line number is L + 1
        rows, line, kind, kw = list(lines), L + 1, rng.choice(kinds), {}
        cells = rows[L].split(",")
        check: Callable[[Any], str | None] = lambda d: f"accepted: {len(d)} transitions"
        if kind == "junk":
            cells[rng.randrange(1, 5)] = rng.choice(junk)
        elif kind == "columns":
            cells = cells[:-1] if rng.random() < 0.5 else cells + ["0"]
        elif kind in ("backwards", "duplicate time"):
            cells[1] = f"{float(rows[L - 1].split(',')[1]) - (0.005 if kind == 'backwards' else 0.0):.3f}"
        elif kind == "gap":  # the rest of the run 100 s later: one transition fewer, no bogus label
            for j in (j for j in range(L, len(rows)) if run_of[j] == run_of[L]):
                c = rows[j].split(",")
                rows[j] = ",".join([c[0], f"{float(c[1]) + 100:.2f}", *c[2:]])
            cells, line, check = rows[L].split(","), None, subset_of_clean(1)
        elif kind in ("control", "drop", "state"):
            cells[3 if kind == "state" else 4] = "1e4" if kind == "state" else "100"
        elif kind == "swap":  # two rows of one run: time goes back at the second
            rows[L - 1], cells = rows[L], rows[L - 1].split(",")
        if kind == "drop":
            nxt = L + 1 < len(rows) and run_of[L + 1] == run_of[L]
            kw, line, check = {"out_of_bounds": "drop"}, None, subset_of_clean(1 + nxt)
        elif kind in ("blank", "crlf", "bom"):
            line, check = None, subset_of_clean(0)
        rows[L] = ",".join(cells)
        body = "\n".join(rows[:L] + ([""] if kind == "blank" else []) + rows[L:]) + "\n"
        text = {"crlf": lambda: body.replace("\n", "\r\n"), "bom": lambda: "\ufeff" + body,
                "latin1": lambda: body.encode().replace(rows[L].encode(), rows[L].encode() + b"\xe9", 1),
                "nul": lambda: body.replace(rows[L], rows[L] + "\x00", 1),
                "cut": lambda: body.rstrip("\n")[: body.rstrip("\n").rindex(",") - rng.randrange(0, 3)],
                "no header": lambda: body.split("\n", 1)[1], "empty": lambda: ""}.get(kind, lambda: body)()
        line = len(rows) if kind == "cut" else None if kind in ("no header", "empty") else line

        def right_error(e: BaseException) -> bool:
            found = re.search(r"\bline (\d+)", str(e))
            return (isinstance(e, UserError) and clear(e) and "log.csv" in str(e)
                    and (line is None or (found is not None and int(found.group(1)) == line)))
        t.judge("CSV rows", f"{kind} at file line {L + 1} ({rows[L][:50]!r})", attempt(lambda: load(text, **kw), 20),
                check, "src/robustreach/data/trajectories.py", right_error)


# --------------------------------------------------------------------------- configs through the CLI
def fuzz_configs(t: Tally, args: argparse.Namespace, rng: random.Random, tmp: Path) -> None:
    from robustreach.cli import main
    from robustreach.data import RolloutConfig, collect_rollouts
    from robustreach.systems import InvertedPendulum

    data = collect_rollouts(InvertedPendulum(), RolloutConfig(num_samples=60)).save(tmp / "d.npz")
    (tmp / "log.csv").write_text("t,theta,thetadot,u\n0,0,0,0\n")
    base = {
        "collect": ["--config", str(CONFIGS / "data.yaml"), "--data.num_samples=20"],
        "fit-ensemble": ["--config", str(CONFIGS / "ensemble.yaml"), f"--data={data}", "--model.hidden=[4]",
                         "--model.num_members=2", "--model.max_epochs=1", "--logger.kind=none",
                         "--trainer.progress_bar=false", f"--trainer.default_root_dir={tmp}"],
        "solve-grid": ["--config", str(CONFIGS / "ours.yaml"), "--model.kind=truth", "--grid.shape=[11, 11]",
                       "--grid.horizon=0.05", "--grid.accuracy=low", "--grid.progress=false", "--solver.compile=false"]}
    bad = {
        "collect": {"data.num_samples": ["-5", "0", "abc", "1.5"], "data.dt": ["0", "-0.01", "nan", "inf"],
                    "data.max_steps": ["0", "-1"], "data.labels": ["foo"], "data.state_noise_std": ["-1", "nan"],
                    "data.start_box_lo": ["[1]", "[nan, 0]", "[5, 50]"], "system.name": ["nope", ""],
                    "system.params": ["{max_torque: -1}", "{bogus: 1}", "{max_torque: abc}"],
                    "trajectories.path": ["/nonexistent.csv", str(tmp), str(data)], "out": [str(tmp)]},
        "fit-ensemble": {"model.num_members": ["0", "-1", "x"], "model.hidden": ["[0]", "[-4]", "abc"],
                         "model.activation": ["nope"], "model.lr": ["nan", "-1", "inf"], "model.std_ddof": ["2", "-1"],
                         "model.input_dims": ["[5]", "[0, 0]"], "model.periodic_inputs": ["[3]"],
                         "model.max_epochs": ["-2", "x"], "split.batch_size": ["0", "-1"],
                         "split.fractions": ["[0.5]", "[1, 1, 0]", "[0, 1, 0]", "[nan, 0.5, 0.5]"],
                         "checkpoints.every_n_epochs": ["-1"],
                         "data": [str(tmp / "log.csv"), "/nonexistent.npz", str(tmp)],
                         "resume": ["/nonexistent.ckpt", str(tmp / "log.csv"), str(CKPTS / "ensemble.ckpt")],  # the last: no optimiser state
                         "trainer.accelerator": ["gpu", "nope"], "trainer.devices": ["0", "abc"],
                         "trainer.precision": ["nope"], "logger.kind": ["nope"]},
        "solve-grid": {"grid.shape": ["[1, 1]", "[0, 11]", "[11]", "[-3, 11]", "abc", "[11, 11, 11]"],
                       "grid.horizon": ["-1", "nan", "inf"], "grid.accuracy": ["nope"], "grid.device": ["cuda:7", "nope"],
                       "solver.cfl": ["0", "-1", "nan"], "solver.dissipation": ["nope"], "model.kind": ["nope"],
                       "model.ensemble": ["/nonexistent.ckpt", str(tmp / "log.csv")], "model.alpha": ["-1", "nan"],
                       "system.name": ["nope"]}}
    yamls = {"random bytes": bytes(rng.randrange(256) for _ in range(200)), "unclosed list": b"model: [1, 2\n",
             "top-level list": b"- 1\n- 2\n", "latin-1": "out: caf\xe9\n".encode("latin-1"),
             "unknown section": b"modle: {hidden: [4]}\n", "tabs": b"model:\n\thidden: [4]\n"}
    ours = lambda cmd, k: ["--model.kind=ours"] if cmd == "solve-grid" and k in ("model.ensemble", "model.alpha") else []
    cases = [(cmd, [*ours(cmd, k), f"--{k}={v}"], f"--{k}={v}") for cmd, keys in bad.items() for k, vs in keys.items()
             for v in vs]
    owner = {"data": "data/rollouts.py", "system": "systems/ (make_system)", "trajectories": "data/trajectories.py",
             "split": "data/datamodule.py", "checkpoints": "ensemble/checkpointing.py", "trainer": "ensemble/train.py",
             "grid": "commands/solve_grid.py", "solver": "grid/settings.py", "out": "cli_checks.py"}
    cases += [(cmd, ["--nope=1"], "unknown flag --nope") for cmd in base]
    for name, blob in yamls.items():
        (tmp / f"{name}.yaml").write_bytes(blob)
        cases += [(cmd, ["--config", str(tmp / f"{name}.yaml")], f"YAML file: {name}") for cmd in base]
    rng.shuffle(cases)
    for i, (cmd, extra, what) in enumerate(cases[: args.configs]):
        argv = [cmd, *base[cmd], *extra]
        if not any(a.startswith("--out") for a in extra):
            argv.append(f"--out={tmp / f'out{i}'}{'.ckpt' if cmd == 'fit-ensemble' else '.npz'}")
        err = io.StringIO()

        def run() -> int:
            try:
                with contextlib.redirect_stderr(err), contextlib.redirect_stdout(io.StringIO()):
                    return main(argv)
            except SystemExit as exc:  # the CLI's exit after a user error
                return int(exc.code or 0)
        kind, value = attempt(run, args.timeout)
        last = (err.getvalue().strip().splitlines() or [""])[-1]
        one_line = value == 2 and "Traceback" not in err.getvalue() and last.startswith(f"robustreach {cmd}: error:")
        key = what.lstrip("-").split(".")[0].split("=")[0]
        place = owner.get(key, "cli.py") if key != "model" else ("ensemble/module.py" if cmd == "fit-ensemble"
                                                                  else "uncertainty/build.py")
        fix = culprit(value) if kind == "error" else "src/robustreach/" + ("cli.py" if value == 2 else place)
        detail = f"exit {value}, {last[:160]!r}" if kind == "ok" else f"{kind} {type(value).__name__}: {str(value)[:160]}"
        t.add("CLI configs", kind == "ok" and one_line, f"{cmd} {what}: {detail}", fix)


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    for flag, default, text in [("seed", 0, "random seed"), ("flips", 30, "damaged copies per checkpoint"),
                                ("states", 150, "filter cases per value checkpoint"), ("rows", 150, "bad CSV files"),
                                ("configs", 200, "bad CLI configs (at most all listed)"),
                                ("timeout", 60, "seconds before a case counts as a hang")]:
        p.add_argument(f"--{flag}", type=int, default=default, help=text)
    args = p.parse_args()
    rng, t = random.Random(args.seed), Tally()
    __import__("robustreach.config").config.quiet_lightning()
    with tempfile.TemporaryDirectory() as folder:
        tmp = Path(folder)
        fuzz_checkpoints(t, args, rng, tmp)
        fuzz_filter(t, args, rng)
        fuzz_csv(t, args, rng, tmp)
        fuzz_configs(t, args, rng, tmp)
    total = [sum(c[i] for c in t.counts.values()) for i in (0, 1)]
    for area, (ok, n) in [*t.counts.items(), ("all", total)]:
        print(f"{area:40s} {ok:4d} / {n:4d} handled")
    by_place: dict[tuple[str, str], list[str]] = {}
    for area, fix, what in t.unhandled:
        by_place.setdefault((area, fix), []).append(what)
    for (area, fix), items in sorted(by_place.items()):
        print(f"\nUNHANDLED [{area}] fix in {fix} ({len(items)}):\n  - " + "\n  - ".join(items[:8])
              + (f"\n  ... and {len(items) - 8} more" if len(items) > 8 else ""))
    return 0 if total[0] == total[1] else 1


if __name__ == "__main__":
    sys.exit(main())

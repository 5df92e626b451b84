"""The CLI's machinery: lazy start-up, the command table, configs, output checks and the error rule.

The error rule and the output checks are tested on a probe command registered for the test, so that each
property is shown without running a solver; tests/test_cli_errors.py drives the real commands.
"""
from __future__ import annotations

import json
import os
import subprocess
import sys
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pytest
import yaml

from robustreach import cli, cli_checks, commands
from robustreach.commands.registry import CommandSpec
from robustreach.errors import ConfigError, UserError
from robustreach.files import atomic_write

ROOT = Path(__file__).resolve().parents[1]
CONFIGS = ROOT / "configs"


def _modules_after(code: str) -> set[str]:
    """The modules a fresh interpreter holds after running ``code`` (SystemExit from --help is fine)."""
    script = ("import sys, json\ntry:\n" + "".join(f"    {line}\n" for line in code.splitlines())
              + "except SystemExit:\n    pass\nprint(json.dumps(sorted(sys.modules)))")
    out = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, check=True, cwd=ROOT,
                         env={**os.environ, "PYTHONPATH": str(ROOT / "src")})
    return set(json.loads(out.stdout.strip().splitlines()[-1]))


def test_import_robustreach_and_the_cli_load_no_torch():
    mods = _modules_after("import robustreach\nimport robustreach.cli")
    assert not {"torch", "lightning", "numpy", "jsonargparse"} & mods
    assert not any(m.startswith("robustreach.commands.") and m != "robustreach.commands.registry" for m in mods)


def test_top_level_help_imports_no_command_module():
    mods = _modules_after("from robustreach.cli import main\nmain(['--help'])")
    assert not {"torch", "lightning", "jsonargparse"} & mods
    assert "robustreach.commands.solve_grid" not in mods


def test_solve_grid_parser_and_help_import_no_lightning():
    mods = _modules_after("from robustreach.cli import command_parser, main\ncommand_parser('solve-grid')\n"
                          "main(['solve-grid', '--help'])")
    assert "robustreach.commands.solve_grid" in mods  # the parser was really built
    assert not any(m == "lightning" or m.startswith(("lightning.", "pytorch_lightning")) for m in mods)
    others = {f"robustreach.commands.{m}" for _, m in commands.COMMANDS.values()} - {"robustreach.commands.solve_grid"}
    assert not others & mods  # only the command at hand


def test_the_table_lists_what_each_module_registers():
    available = commands.available()
    assert {"collect", "fit-ensemble", "solve-grid", "fit-value", "coverage", "reproduce pendulum"} <= set(available)
    for name, help_line in available.items():
        spec = commands.load(name)
        assert spec.name == name and spec.help == help_line, name


def test_help_lists_every_available_command(capsys):
    with pytest.raises(SystemExit) as stop:
        cli.main(["--help"])
    assert stop.value.code == 0
    text = capsys.readouterr().out
    for name in commands.available():
        assert name.split(" ")[0] in text


# each shipped YAML and the command that reads it
SHIPPED = {"pendulum/data.yaml": "collect", "pendulum/ensemble.yaml": "fit-ensemble", "pendulum/ours.yaml": "solve-grid",
           "pendulum/value.yaml": "fit-value", "turtlebot/reproduce.yaml": "reproduce turtlebot"}


def test_every_shipped_config_is_read_by_its_command():
    assert {str(p.relative_to(CONFIGS)) for p in CONFIGS.rglob("*.yaml")} == set(SHIPPED)
    for rel, name in SHIPPED.items():
        cfg = cli.command_parser(name).parse_args(["--config", str(CONFIGS / rel)])  # unknown keys would raise
        assert cfg.out == yaml.safe_load((CONFIGS / rel).read_text())["out"]


def test_the_shipped_pendulum_value_config_is_the_studys_recipe():
    """``fit-value --config configs/pendulum/value.yaml`` fits what ``reproduce pendulum`` fits (one recipe)."""
    from robustreach.experiments.pendulum import pendulum_value

    recipe = pendulum_value().to_dict()
    shipped = yaml.safe_load((CONFIGS / "pendulum/value.yaml").read_text())["value"]
    differ = {k: (v, recipe[k]) for k, v in shipped.items() if k not in ("network", "hidden") and recipe[k] != v}
    assert not differ and shipped["network"] == recipe["network"] and tuple(shipped["hidden"]) == tuple(recipe["hidden"])
    assert recipe["rollout_weight"] > 0 and shipped["steps"] == recipe["steps"]


def test_no_default_output_goes_into_checkpoints():
    outs = {f"{name} default": str(commands.load(name).flags["out"][1]) for name in commands.available()
            if commands.load(name).flags.get("out", (None, None))[1] is not None}
    outs.update({rel: yaml.safe_load((CONFIGS / rel).read_text())["out"] for rel in SHIPPED})
    assert len(outs) >= 9
    for where, out in outs.items():
        assert not Path(out).is_absolute() and Path(out).parts[0] == "results", (where, out)


def test_one_solve_config_serves_every_bounds_kind(tmp_path):
    cfg = cli.command_parser("solve-grid").parse_args(["--config", str(CONFIGS / "pendulum/ours.yaml"),
                                                       "--model.kind=truth"])
    resolved = json.loads(json.dumps(cli._to_plain(cfg), default=str))
    assert cli.expand_out(cfg.out, resolved) == "results/pendulum/truth_grid.npz"
    assert cli.expand_out("a/{grid.shape}.npz", resolved) == "a/[201, 201].npz"
    assert cli.expand_out("plain/name.npz", resolved) == "plain/name.npz"
    with pytest.raises(UserError, match="model.knd"):
        cli.expand_out("a/{model.knd}.npz", resolved)


# ----------------------------------------------------------------------------------- the probe command
@dataclass
class ProbeSection:
    """What the probe command reads: a device, and what its handler should do."""

    device: str = "cpu"
    action: str = "write"
    sizes: list[int] = field(default_factory=lambda: [3])


def _probe_handler(probe: ProbeSection, out: str, resolved_config: dict) -> None:
    _probe_handler.calls.append((probe, out, resolved_config))
    if probe.action == "write":
        with atomic_write(out) as fh:
            fh.write(b"ok")
    elif probe.action == "check":  # a deliberate check in robustreach's code: a `raise ValueError`
        with atomic_write(out, mode="a"):
            pass
    elif probe.action == "broadcast":  # numpy's own ValueError: a bug, keeps its traceback
        np.broadcast_shapes((3,), (4,))
    elif probe.action == "type":
        len(3)  # type: ignore[arg-type]
    elif probe.action == "user":
        raise ConfigError("probe.action: the user asked for an error")
    elif probe.action == "missing":
        open(Path(out).parent / "nothere.npz", "rb")


@pytest.fixture
def probe(monkeypatch, tmp_path):
    """A command ``probe`` in the table and the registry; returns the handler's list of calls."""
    monkeypatch.setitem(commands.COMMANDS, "probe", ("Probe the CLI.", "registry"))
    monkeypatch.setitem(commands.REGISTRY, "probe", CommandSpec(
        "probe", "Probe the CLI.", {"probe": ProbeSection}, {"out": (str, "results/probe.bin", "output file")},
        _probe_handler))
    monkeypatch.setattr(cli_checks, "shipped_dirs", lambda: [tmp_path / "shipped"])
    monkeypatch.delenv("ROBUSTREACH_DEBUG", raising=False)
    _probe_handler.calls = []
    return _probe_handler.calls


def _one_error_line(capsys, argv: list[str], prog: str = "robustreach probe") -> str:
    with pytest.raises(SystemExit) as stop:
        cli.main(argv)
    assert stop.value.code == 2
    err = capsys.readouterr().err
    lines = err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith(f"{prog}: error: ") and "Traceback" not in err, err
    return lines[0]


def test_probe_runs_and_fills_out(probe, tmp_path):
    assert cli.main(["probe", f"--out={tmp_path}/{{probe.action}}.bin"]) == 0
    (_, out, resolved), = probe
    assert out == str(tmp_path / "write.bin") == resolved["out"] and (tmp_path / "write.bin").read_bytes() == b"ok"
    assert "overwrite" not in resolved and resolved["probe"]["device"] == "cpu"


@pytest.mark.parametrize("out, words", [
    ("{tmp}/afile/x.bin", "is a file, not a folder"),
    ("/proc/robustreach-test/x.bin", "cannot write in /proc"),
    ("{tmp}", "is a folder"),
    ("{tmp}/shipped/old.bin", "would replace a shipped file"),
])
def test_unusable_out_is_refused_before_the_work(probe, capsys, tmp_path, out, words):
    (tmp_path / "afile").write_text("x")
    (tmp_path / "shipped").mkdir()
    (tmp_path / "shipped" / "old.bin").write_bytes(b"shipped")
    line = _one_error_line(capsys, ["probe", f"--out={out.format(tmp=tmp_path)}"])
    assert words in line and "--out" in line
    assert probe == [] and (tmp_path / "shipped" / "old.bin").read_bytes() == b"shipped"


def test_overwrite_replaces_a_shipped_file_and_new_files_need_no_flag(probe, tmp_path):
    shipped = tmp_path / "shipped"
    shipped.mkdir()
    (shipped / "old.bin").write_bytes(b"shipped")
    assert cli.main(["probe", f"--out={shipped / 'new.bin'}"]) == 0
    assert cli.main(["probe", f"--out={shipped / 'old.bin'}", "--overwrite"]) == 0
    assert (shipped / "old.bin").read_bytes() == b"ok" and (shipped / "new.bin").read_bytes() == b"ok"


def test_the_real_shipped_folder_is_the_repository_checkpoints():
    assert [d.resolve() for d in cli_checks.shipped_dirs()] == [(ROOT / "checkpoints").resolve()]


def test_a_missing_device_is_refused_before_the_work(probe, capsys, tmp_path):
    import torch

    count = torch.cuda.device_count() if torch.cuda.is_available() else 0
    line = _one_error_line(capsys, ["probe", f"--probe.device=cuda:{count}", f"--out={tmp_path}/x.bin"])
    assert f"probe.device=cuda:{count}" in line and probe == []
    line = _one_error_line(capsys, ["probe", "--probe.device=warp-drive", f"--out={tmp_path}/x.bin"])
    assert "not a torch device" in line and probe == []


@pytest.mark.parametrize("action, words", [
    ("user", "the user asked for an error"),
    ("check", "atomic_write mode must be"),
    ("missing", "nothere.npz: No such file or directory"),
])
def test_user_errors_are_one_line(probe, capsys, tmp_path, action, words):
    assert words in _one_error_line(capsys, ["probe", f"--probe.action={action}", f"--out={tmp_path}/x.bin"])


@pytest.mark.parametrize("action, error", [("broadcast", ValueError), ("type", TypeError)])
def test_bugs_keep_their_traceback(probe, tmp_path, action, error):
    with pytest.raises(error):
        cli.main(["probe", f"--probe.action={action}", f"--out={tmp_path}/x.bin"])


def test_debug_variable_shows_user_errors_with_traceback(probe, monkeypatch, tmp_path):
    monkeypatch.setenv("ROBUSTREACH_DEBUG", "1")
    with pytest.raises(ConfigError, match="the user asked"):
        cli.main(["probe", "--probe.action=user", f"--out={tmp_path}/x.bin"])


@pytest.mark.parametrize("argv, words", [
    (["--probe.sizes=[a]"], 'Parser key "probe.sizes"'),
    (["--probe.sise=[3]"], "unrecognized arguments: --probe.sise"),
    (["--probe.size=[3]"], "unrecognized arguments: --probe.size"),  # no abbreviations
    (["--config", "{tmp}/none.yaml"], "File does not exist"),
    (["--config", "{tmp}/latin1.yaml"], "not UTF-8 text (byte 0xe9"),
    (["--config", "{tmp}/unknown.yaml"], "does not accept option 'colour'"),
])
def test_config_errors_are_one_line(probe, capsys, tmp_path, argv, words):
    (tmp_path / "latin1.yaml").write_bytes("probe:\n  action: caf\xe9\n".encode("latin-1"))
    (tmp_path / "unknown.yaml").write_text("probe:\n  colour: red\n")
    line = _one_error_line(capsys, ["probe", *[a.format(tmp=tmp_path) for a in argv], f"--out={tmp_path}/x.bin"])
    assert words in line and probe == []


@pytest.mark.parametrize("argv, prog, words", [
    (["no-such-command"], "robustreach", "unknown command 'no-such-command'"),
    ([], "robustreach", "choose a command"),
    (["--threads", "x", "probe"], "robustreach", "invalid int value"),
    (["reproduce"], "robustreach reproduce", "choose one of pendulum"),
    (["reproduce", "moon"], "robustreach reproduce", "unknown target 'moon'"),
])
def test_top_level_errors_are_one_line(probe, capsys, argv, prog, words):
    assert words in _one_error_line(capsys, argv, prog)


def test_the_console_script_prints_one_line_and_exits_2(tmp_path):
    run = subprocess.run([sys.executable, "-m", "robustreach", "solve-grid", "--config", str(tmp_path / "none.yaml")],
                         capture_output=True, text=True, cwd=tmp_path, env={**os.environ, "PYTHONPATH": str(ROOT / "src")})
    assert run.returncode == 2 and run.stdout == ""
    assert run.stderr.strip().splitlines() == [
        f"robustreach solve-grid: error: Parser key \"config\": File does not exist: '{tmp_path / 'none.yaml'}'"]


def test_wandb_logs_offline_by_default(tmp_path, monkeypatch):
    from lightning.pytorch.loggers import WandbLogger

    from robustreach.config import LoggerConfig
    from robustreach.runtime import make_logger, trainer_kwargs

    monkeypatch.delenv("WANDB_MODE", raising=False)
    logger = make_logger(LoggerConfig(save_dir=str(tmp_path)), "probe")
    assert isinstance(logger, WandbLogger) and logger._offline and os.environ["WANDB_MODE"] == "offline"
    assert make_logger(LoggerConfig(kind="none"), "probe") is False
    from robustreach.config import TrainerConfig, trainer_kwargs as old_name  # the transitional re-export

    assert old_name is trainer_kwargs
    assert trainer_kwargs(TrainerConfig(), LoggerConfig(kind="none"), "probe")["logger"] is False

"""The ``robustreach`` console script: one subcommand per pipeline stage, each reading a YAML config.

Every config value can be overridden on the command line as ``--section.key=value``; unknown keys and
wrong types are rejected by jsonargparse with a message naming the key.

Start-up stays cheap: ``robustreach --help`` is built from the static table in
:mod:`robustreach.commands` with the standard library only, and a command imports its own module alone.

Errors: a problem with the user's input prints one line, ``robustreach <command>: error: <message>``,
and exits with status 2 (see :func:`user_message` for what counts). Anything else is a bug and keeps its
traceback; ``ROBUSTREACH_DEBUG=1`` shows the traceback of user errors too.

Outputs (a flag named ``out``): ``{section.key}`` in it is filled from the config (:func:`expand_out`);
before the work starts, its folder must be writable, and an existing file or folder inside the
repository's shipped ``checkpoints/`` is replaced only with ``--overwrite`` (shipped files change through
``scripts/make_*_checkpoints.py``). Default outputs go under ``results/``.
"""
from __future__ import annotations

import argparse
import json
import os
import re
import sys
from dataclasses import asdict, is_dataclass
from pathlib import Path
from typing import Any, NoReturn

from . import commands
from .cli_checks import check_config_files, check_devices, check_output, user_message
from .errors import UserError

DESCRIPTION = ("robustreach: robust Hamilton-Jacobi reachability from learned dynamics, and safety filters. "
               "Each command reads a YAML config (--config) and takes overrides as --section.key=value.")
EPILOG = ("Example: robustreach solve-grid --config configs/pendulum/ours.yaml --model.kind=truth "
          "--grid.shape=[101,101]\nA command's own options: robustreach <command> --help")


class _TopParser(argparse.ArgumentParser):
    """The top-level parser: its errors are one line too."""

    def error(self, message: str) -> NoReturn:
        _fail(self.prog, message)


def _fail(prog: str, message: str) -> NoReturn:
    print(f"{prog}: error: {' '.join(part.strip() for part in message.splitlines() if part.strip())}",
          file=sys.stderr)
    raise SystemExit(2)


def _groups() -> dict[str, dict[str, str]]:
    """head -> {tail: help}; a plain command has the single tail ``""``."""
    groups: dict[str, dict[str, str]] = {}
    for name, help_line in commands.available().items():
        head, _, tail = name.partition(" ")
        groups.setdefault(head, {})[tail] = help_line
    return groups


def top_parser() -> argparse.ArgumentParser:
    """``robustreach [--threads N] <command> ...``, for ``--help`` and the global options (stdlib only)."""
    from . import __version__

    parser = _TopParser(prog="robustreach", description=DESCRIPTION, epilog=EPILOG,
                        formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--threads", type=int, default=0, help="torch CPU threads (0: all cores)")
    parser.add_argument("--version", action="version", version=f"robustreach {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="<command>", title="commands")
    for head, tails in _groups().items():
        sub.add_parser(head, help=tails[""] if list(tails) == [""] else f"{head}: " + ", ".join(tails))
    return parser


def _split(argv: list[str]) -> tuple[list[str], str | None, list[str]]:
    """Global options, the command's first word, and the rest (the command's own arguments)."""
    i = 0
    while i < len(argv) and argv[i].startswith("-"):
        i += 2 if argv[i] == "--threads" else 1
    i = min(i, len(argv))
    return argv[:i], (argv[i] if i < len(argv) else None), argv[i + 1:]


def _resolve(head: str, rest: list[str]) -> tuple[str, list[str]]:
    """The full command name (``reproduce pendulum``) and its arguments."""
    groups = _groups()
    if head not in groups:
        _fail("robustreach", f"unknown command {head!r}; choose from {', '.join(groups)} (robustreach --help)")
    tails = groups[head]
    if list(tails) == [""]:
        return head, rest
    if not rest or rest[0].startswith("-"):
        group = _TopParser(prog=f"robustreach {head}", formatter_class=argparse.RawDescriptionHelpFormatter)
        sub = group.add_subparsers(dest="target", metavar="<target>", title="targets")
        for tail, help_line in tails.items():
            sub.add_parser(tail, help=help_line)
        if rest and rest[0] in ("-h", "--help"):
            group.print_help()
            raise SystemExit(0)
        _fail(group.prog, f"choose one of {', '.join(tails)}")
    if rest[0] not in tails:
        _fail(f"robustreach {head}", f"unknown target {rest[0]!r}; choose from {', '.join(tails)}")
    return f"{head} {rest[0]}", rest[1:]


def command_parser(name: str) -> Any:
    """The jsonargparse parser of one command (imports that command's module, and no other)."""
    from jsonargparse import ActionConfigFile, ArgumentParser

    spec = commands.load(name)
    p = ArgumentParser(prog=f"robustreach {name}", description=spec.help, exit_on_error=False, allow_abbrev=False)
    p.add_argument("--config", action=ActionConfigFile, help="YAML config (see configs/)")
    new_api = hasattr(p, "instantiate")  # jsonargparse >= 4.49: add_class_arguments takes dataclasses
    for section, cls in spec.sections.items():
        (p.add_class_arguments if new_api else p.add_dataclass_arguments)(cls, section)
    for flag, (typ, default, flag_help) in spec.flags.items():
        if typ is bool:  # a switch: `--quick` alone means true, `--quick=false` is also accepted
            p.add_argument(f"--{flag}", type=bool, nargs="?", const=True, default=default, help=flag_help)
        else:
            p.add_argument(f"--{flag}", type=typ, default=default, help=flag_help)
    if "out" in spec.flags and "overwrite" not in spec.flags:  # a command may declare its own, stricter one
        p.add_argument("--overwrite", type=bool, nargs="?", const=True, default=False,
                       help="allow --out to replace a shipped file in the repository's checkpoints/")
    return p


def _to_plain(value: Any) -> Any:
    from jsonargparse import Namespace

    if is_dataclass(value) and not isinstance(value, type):
        return asdict(value)
    if isinstance(value, Namespace):
        return {k: _to_plain(v) for k, v in vars(value).items() if k != "config"}
    if isinstance(value, (list, tuple)):
        return [_to_plain(v) for v in value]
    if isinstance(value, Path):
        return str(value)
    return value


def run(name: str, args: list[str], threads: int = 0) -> None:
    """Parse one command's arguments, check its inputs and outputs, then run its handler."""
    check_config_files(args)
    parser = command_parser(name)
    try:
        cfg = parser.parse_args(args)
    except argparse.ArgumentError as exc:  # jsonargparse: unknown key, wrong type, missing config file...
        raise UserError(str(exc)) from exc
    spec = commands.REGISTRY[name]
    init = parser.instantiate(cfg) if hasattr(parser, "instantiate") else parser.instantiate_classes(cfg)
    kwargs = {k: init[k] for k in (*spec.sections, *(f.replace("-", "_") for f in spec.flags))}
    resolved = json.loads(json.dumps(_to_plain(cfg), default=str))
    resolved.pop("overwrite", None)  # how the output was allowed to land, not what made it
    if "out" in spec.flags:
        kwargs["out"] = resolved["out"] = expand_out(kwargs["out"], resolved)
        default = spec.flags["out"][1]
        check_output(kwargs["out"], None if default is None else str(default), bool(init.get("overwrite")))
    check_devices(kwargs)
    from .runtime import set_threads

    set_threads(threads or None)
    kwargs["resolved_config"] = resolved
    spec.handler(**kwargs)


_PLACEHOLDER = re.compile(r"\{([A-Za-z_][\w-]*(?:\.[A-Za-z_][\w-]*)*)\}")


def expand_out(out: Any, resolved: dict[str, Any]) -> Any:
    """``out`` with each ``{section.key}`` replaced by that config value, so that one YAML serves several
    runs: ``out: results/pendulum/{model.kind}_grid.npz`` with ``--model.kind=truth`` writes
    ``truth_grid.npz``. An unknown key is a :class:`UserError`."""
    if not isinstance(out, str):
        return out

    def value(match: re.Match[str]) -> str:
        node: Any = resolved
        for part in match.group(1).split("."):
            if not isinstance(node, dict) or part not in node:
                raise UserError(f"--out {out}: no config value {match.group(1)!r} to fill {match.group(0)}")
            node = node[part]
        return str(node)

    return _PLACEHOLDER.sub(value, out)


def main(argv: list[str] | None = None) -> int:
    """Run ``robustreach``; returns 0, or raises ``SystemExit(2)`` after a one-line user error."""
    argv = list(sys.argv[1:] if argv is None else argv)
    globals_, head, rest = _split(argv)
    parser = top_parser()
    top = parser.parse_args(globals_)  # --help, --version, a bad --threads: handled (and exit) here
    if head is None:
        _fail("robustreach", "choose a command (robustreach --help lists them)")
    name, args = _resolve(head, rest)
    if hasattr(sys.stdout, "reconfigure") and not sys.stdout.isatty():
        sys.stdout.reconfigure(line_buffering=True)  # a long study's stage lines reach a log file as they happen
    try:
        run(name, args, top.threads)
    except Exception as exc:
        message = user_message(exc)
        if message is None or os.environ.get("ROBUSTREACH_DEBUG", "") not in ("", "0"):
            raise
        _fail(f"robustreach {name}", message)
    return 0


if __name__ == "__main__":
    sys.exit(main())

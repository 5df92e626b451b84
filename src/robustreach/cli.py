"""The ``robustreach`` console script: one subcommand per pipeline stage, each reading a YAML config.

Every config value can be overridden on the command line as ``--section.key=value``; unknown keys and
wrong types are rejected by jsonargparse with a message naming the key.
"""
from __future__ import annotations

import json
import sys
from dataclasses import asdict, is_dataclass
from pathlib import Path
from typing import Any

from jsonargparse import ActionConfigFile, ArgumentParser, Namespace

from . import commands
from .config import set_threads

# name -> (help, {section: dataclass}, {flag: (type, default, help)}, handler)
COMMANDS = commands.REGISTRY


def build_parser() -> ArgumentParser:
    parser = ArgumentParser(prog="robustreach", description=__doc__.splitlines()[0],
                            epilog="Example: robustreach solve-grid --config configs/pendulum/truth.yaml --grid.shape=[101,101]")
    parser.add_argument("--threads", type=int, default=0, help="torch CPU threads (0: all cores)")
    sub = parser.add_subcommands(dest="command")
    groups: dict[str, list[str]] = {}
    for name in COMMANDS:  # "reproduce pendulum" is the subcommand "pendulum" of "reproduce"
        head, _, tail = name.partition(" ")
        groups.setdefault(head, []).append(tail)
    for head, tails in groups.items():
        if tails == [""]:
            sub.add_subcommand(head, _command_parser(head), help=COMMANDS[head][0])
            continue
        group = ArgumentParser(prog=f"robustreach {head}")
        sub.add_subcommand(head, group, help=f"{head}: " + ", ".join(tails))  # parents before children
        nested = group.add_subcommands(dest="target")
        for tail in tails:
            nested.add_subcommand(tail, _command_parser(f"{head} {tail}"), help=COMMANDS[f"{head} {tail}"][0])
    return parser


def _command_parser(name: str) -> ArgumentParser:
    help_text, sections, flags, _ = COMMANDS[name]
    p = ArgumentParser(prog=f"robustreach {name}", description=help_text)
    p.add_argument("--config", action=ActionConfigFile, help="YAML config (see configs/)")
    for section, cls in sections.items():
        p.add_dataclass_arguments(cls, section)
    for flag, (typ, default, flag_help) in flags.items():
        if typ is bool:  # a switch: `--quick` alone means true, `--quick=false` is also accepted
            p.add_argument(f"--{flag}", type=bool, nargs="?", const=True, default=default, help=flag_help)
        else:
            p.add_argument(f"--{flag}", type=typ, default=default, help=flag_help)
    return p


def _to_plain(value: Any) -> Any:
    if is_dataclass(value):
        return asdict(value)
    if isinstance(value, Namespace):
        return {k: _to_plain(v) for k, v in vars(value).items() if k != "config"}
    if isinstance(value, (list, tuple)):
        return [_to_plain(v) for v in value]
    if isinstance(value, Path):
        return str(value)
    return value


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    cfg = parser.parse_args(sys.argv[1:] if argv is None else argv)
    set_threads(cfg.threads or None)
    name, key = cfg.command, cfg.command
    init = parser.instantiate_classes(cfg)
    section_cfg, raw = init[name], cfg[name]
    if name not in COMMANDS:  # a group such as "reproduce"
        target = section_cfg["target"]
        section_cfg, raw, key = section_cfg[target], raw[target], f"{name} {target}"
    _, sections, flags, handler = COMMANDS[key]
    kwargs = {k: section_cfg[k] for k in (*sections, *(f.replace("-", "_") for f in flags))}
    kwargs["resolved_config"] = json.loads(json.dumps(_to_plain(raw), default=str))
    handler(**kwargs)
    return 0


if __name__ == "__main__":
    sys.exit(main())

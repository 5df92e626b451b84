"""Where systems come from: the registry, a user's import path, or a declaration (no code).

- Registered: ``make_system("inverted_pendulum", max_torque=0.3)``. A new built-in system is one file plus
  one :func:`register_system` line in ``systems/__init__.py``.
- From the user's own code: ``make_system("my_package.robots:MyRobot", mass=2.0)`` imports a
  :class:`~robustreach.systems.ControlAffineSystem` subclass (a module in the current folder is found too).
- Declared: ``make_system(declaration={...})``, a config section with ``states:``, or the name of a YAML
  file holding the declaration, ``make_system("robot.yaml")`` (see :mod:`robustreach.systems.declared`).

:func:`rebuild_system` turns a checkpoint's ``describe()`` record back into the system, with no user code
for declared systems.
"""
from __future__ import annotations

from pathlib import Path
from typing import Any, Mapping

from ..errors import ConfigError
from ..import_path import import_module
from .base import ControlAffineSystem
from .declared import DECLARATION_KEYS, DeclaredSystem

SYSTEMS: dict[str, type[ControlAffineSystem]] = {}
DECLARATION_SUFFIXES = (".yaml", ".yml", ".json")


def register_system(name: str, cls: type[ControlAffineSystem]) -> type[ControlAffineSystem]:
    """Register ``cls`` under ``name``; it must build with no arguments (every constant has a default)."""
    if not (isinstance(cls, type) and issubclass(cls, ControlAffineSystem)):
        raise TypeError(f"register_system({name!r}, ...) needs a ControlAffineSystem subclass, got {cls!r}")
    if name in SYSTEMS and SYSTEMS[name] is not cls:
        raise ValueError(f"system name {name!r} is already registered to {SYSTEMS[name].__name__}")
    SYSTEMS[name] = cls
    return cls


def import_system_class(path: str) -> type[ControlAffineSystem]:
    """The class named by ``"package.module:Class"``; a :class:`ConfigError` says what went wrong."""
    module_name, _, attr = path.partition(":")
    if not module_name or not attr:
        raise ConfigError(f"system import path {path!r} must look like 'package.module:ClassName'")
    try:
        module = import_module(module_name)
    except Exception as err:  # noqa: BLE001  (a user module may raise anything at import)
        raise ConfigError(f"system {path!r}: cannot import module {module_name!r} "
                          f"({type(err).__name__}: {err})") from err
    obj: Any = module
    for part in attr.split("."):
        if not hasattr(obj, part):
            raise ConfigError(f"system {path!r}: module {module_name!r} has no attribute {attr!r}")
        obj = getattr(obj, part)
    if not (isinstance(obj, type) and issubclass(obj, ControlAffineSystem)):
        raise ConfigError(f"system {path!r} is {type(obj).__name__} {obj!r}, not a ControlAffineSystem subclass")
    return obj


def make_system(name: str | None = None, /, *, declaration: Mapping | None = None, **params: Any) -> ControlAffineSystem:
    """Build a system: a registered name, an import path ``"pkg.module:Class"`` (constants as ``params``),
    or a ``declaration`` (a mapping with ``states``, ``controls``, ``keep_in``/``keep_out``).

    ``make_system(desc["name"], **desc["params"])`` rebuilds any of the three from ``describe()``.
    """
    if declaration is not None:
        if params:
            raise ConfigError(f"a declared system takes no params, got {sorted(params)}")
        return DeclaredSystem(declaration)
    if not name:
        raise ConfigError("a system needs a name (registered or 'package.module:Class') or a declaration (states: ...)")
    if name.lower().endswith(DECLARATION_SUFFIXES):
        if params:
            raise ConfigError(f"a declared system ({name}) takes no params, got {sorted(params)}")
        return declaration_from_file(name)
    if ":" in name:
        cls = import_system_class(name)
        system = _construct(cls, name, params)
        if system.name == ControlAffineSystem.name:  # the class did not name itself: its import path does
            system.name = name
        return system
    if name not in SYSTEMS:
        raise ConfigError(f"unknown system {name!r}; registered: {sorted(SYSTEMS)} (or give 'package.module:Class', "
                          "or declare one with states:)")
    return _construct(SYSTEMS[name], name, params)


def declaration_from_file(path: str | Path) -> DeclaredSystem:
    """The declared system in a YAML (or JSON) file: the declaration itself, or under a ``system:`` key.

    Without a ``name:`` the system is named after the file (``cartpole.yaml`` -> ``cartpole``).
    """
    import yaml

    path = Path(path)
    if not path.is_file():
        raise ConfigError(f"system declaration file {path} does not exist")
    try:
        content = yaml.safe_load(path.read_text())
    except yaml.YAMLError as err:
        raise ConfigError(f"system declaration file {path} is not valid YAML: {' '.join(str(err).split())}") from err
    if isinstance(content, Mapping) and "system" in content and "states" not in content:
        content = content["system"]
    if not isinstance(content, Mapping):
        raise ConfigError(f"system declaration file {path} must hold a mapping (states, controls, keep_in ...)")
    content = dict(content)
    content.setdefault("name", path.stem)
    return system_from_config(content)


def _construct(cls: type[ControlAffineSystem], name: str, params: Mapping) -> ControlAffineSystem:
    try:
        system = cls(**params)
    except TypeError as err:  # unknown or missing constructor constants
        raise ConfigError(f"system {name!r} does not accept params {dict(params)}: {err}") from err
    if not isinstance(system, ControlAffineSystem):
        raise ConfigError(f"system {name!r} built {type(system).__name__}, not a ControlAffineSystem")
    return system


def system_from_config(section: Mapping) -> ControlAffineSystem:
    """A config file's ``system:`` section: ``{name, params}`` or a declaration ``{states, controls, ...}``."""
    if not isinstance(section, Mapping):
        raise ConfigError(f"the system section must be a mapping, got {type(section).__name__}")
    if "states" in section:
        if section.get("params"):
            raise ConfigError("a declared system (states: ...) takes no params; constants belong in the declaration")
        return DeclaredSystem({k: v for k, v in section.items() if k != "params"})
    unknown = set(section) - {"name", "params"}
    if unknown & set(DECLARATION_KEYS):
        raise ConfigError(f"system section has {sorted(unknown & set(DECLARATION_KEYS))} but no states: "
                          "a declared system lists its states")
    if unknown:
        raise ConfigError(f"system section: unknown keys {sorted(unknown)}; expected name and params, "
                          f"or a declaration ({', '.join(DECLARATION_KEYS)})")
    return make_system(section.get("name"), **dict(section.get("params") or {}))


def rebuild_system(desc: Mapping) -> ControlAffineSystem:
    """The system a checkpoint's ``describe()`` record names: registered, declared or imported."""
    params = dict(desc.get("params") or {})
    if "import" in desc:
        system = make_system(desc["import"], **params)
        system.name = desc.get("name", system.name)
        return system
    return make_system(desc.get("name"), **params)


__all__ = ["SYSTEMS", "register_system", "make_system", "system_from_config", "rebuild_system",
           "import_system_class", "declaration_from_file"]

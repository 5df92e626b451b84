"""The bound-kind registry: a new kind of uncertainty bound is one new file plus one registration line.

A builder takes ``(system, cfg, ensemble)`` (``cfg``: a :class:`~robustreach.uncertainty.build.BoundsConfig`,
``ensemble``: a loaded ensemble or ``None`` for kinds that need none) and returns an ``UncertainModel``.
Register it with the decorator in its own module and add that module to the registration import in
``uncertainty/build.py`` (``_register_kinds``)::

    @register_bounds("mine", help="my bounds")
    def build_mine(system, cfg, ensemble): ...

This module imports nothing heavy, so configs can name and validate kinds without loading torch.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Callable

from ..errors import ConfigError

BoundsBuilder = Callable[[Any, Any, Any], Any]  # (system, BoundsConfig, ensemble | None) -> UncertainModel


@dataclass(frozen=True)
class BoundsKind:
    """One registered kind: its builder and whether it comes from a learned ensemble.

    ``learned`` kinds get the system's known kinematic rows imposed (exact, zero uncertainty) and an
    ensemble loaded for them; ``truth`` is the one kind that is not learned.
    """

    name: str
    builder: BoundsBuilder
    learned: bool = True
    help: str = ""


_KINDS: dict[str, BoundsKind] = {}
# The kinds uncertainty/build.py registers (by importing their modules, which load torch); naming them
# here lets a config be validated without that import.
BUILT_IN = ("truth", "ours", "mean", "conformal", "partial", "calibrated")


def check_kind_name(name: str) -> None:
    """Refuse a kind that is neither built in nor registered, listing the known kinds (no heavy import)."""
    if name not in _KINDS and name not in BUILT_IN:
        known = list(dict.fromkeys([*BUILT_IN, *_KINDS]))
        raise ConfigError(f"unknown bounds kind {name!r} (model.kind); known kinds: {', '.join(known)}")


def register_bounds(name: str, *, learned: bool = True, help: str = "") -> Callable[[BoundsBuilder], BoundsBuilder]:
    """Decorator registering ``builder`` as bound kind ``name`` (a name can be registered once)."""
    def register(builder: BoundsBuilder) -> BoundsBuilder:
        if name in _KINDS and _KINDS[name].builder is not builder:
            raise ValueError(f"bound kind {name!r} is already registered (by {_KINDS[name].builder.__module__})")
        _KINDS[name] = BoundsKind(name, builder, learned, help)
        return builder
    return register


def known_kinds() -> list[str]:
    """Registered kind names, in registration order."""
    return list(_KINDS)


def learned_kinds() -> list[str]:
    """Registered kinds that come from an ensemble (every kind but ``truth``), in registration order."""
    return [k for k, v in _KINDS.items() if v.learned]


def bounds_kind(name: str) -> BoundsKind:
    """The registered kind ``name``; a :class:`ConfigError` (a ``ValueError``) listing the known kinds otherwise."""
    if name not in _KINDS:
        raise ConfigError(f"unknown bounds kind {name!r} (model.kind); known kinds: {', '.join(_KINDS)}")
    return _KINDS[name]

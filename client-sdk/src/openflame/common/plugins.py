"""Plug-ins found by name: a part's built-in table ``{name: "module:attribute"}``, then the
installed distributions' entry points of a group (``openflame.commands``, ``openflame.publishers``,
``openflame.extractors``, ``openflame.retrieval``, ``openflame.detectors``). One loader for every
part, so adding a plug-in is the same everywhere: an entry point in your distribution's
``pyproject.toml`` (docs/architecture.md, "Where to add ...")."""

from __future__ import annotations

import importlib
from importlib.metadata import EntryPoint, entry_points
from typing import Any


class PluginError(LookupError, ValueError):
    """No plug-in of that name; the message lists the known ones. A ValueError too, so a settings
    validator that looks a plug-in up reports it as a bad value."""


def group(name: str) -> list[EntryPoint]:
    """The entry points of group ``name``, sorted by name."""
    return sorted(entry_points(group=name), key=lambda e: e.name)


def load(kind: str, name: str, builtin: dict[str, str] | None = None, group_name: str | None = None) -> Any:
    """The object of plug-in ``name``: from ``builtin`` (``"module:attribute"``) first, else from
    the entry-point group. ``kind`` names what is looked up, for the error message."""
    spec = (builtin or {}).get(name)
    if spec is not None:
        module, attr = spec.split(":")
        return getattr(importlib.import_module(module), attr)
    eps = {e.name: e for e in group(group_name)} if group_name else {}
    if name in eps:
        return eps[name].load()
    known = sorted({*(builtin or {}), *eps})
    raise PluginError(f"unknown {kind} {name!r}; known: {', '.join(known) or 'none'}")


def names(builtin: dict[str, str] | None = None, group_name: str | None = None) -> list[str]:
    """Every plug-in name available: the built-in ones and the installed entry points."""
    return sorted({*(builtin or {}), *(e.name for e in group(group_name))} if group_name else set(builtin or {}))

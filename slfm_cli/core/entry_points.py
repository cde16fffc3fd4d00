"""Plugins found through Python entry points, shared by the method and task registries."""

from __future__ import annotations

import importlib.metadata
from collections.abc import Sequence
from dataclasses import dataclass

PROJECT = "slfm"


@dataclass(frozen=True)
class Entry:
    """One entry point of a group: `name = target` declared by the distribution `package`."""

    name: str
    target: str  # "module:Class"
    package: str

    @property
    def where(self) -> str:
        return f"package '{self.package}', entry point '{self.name} = {self.target}'"


def discover(group: str, builtin: dict[str, str]) -> list[Entry]:
    """Every entry point of `group` on this interpreter's path; slfm's own from `builtin` (name: target) where
    its metadata declares none (run from a source tree)."""
    found = [Entry(ep.name, ep.value, ep.dist.name if ep.dist is not None else "(unknown package)")
             for ep in importlib.metadata.entry_points(group=group)]
    if not any(entry.package == PROJECT for entry in found):
        found = [Entry(name, target, PROJECT) for name, target in builtin.items()] + found
    return list(dict.fromkeys(found))


def by_name(entries: list[Entry]) -> dict[str, list[Entry]]:
    """The entries of each name, in discovery order (more than one: a name two packages declare)."""
    out: dict[str, list[Entry]] = {}
    for entry in entries:
        out.setdefault(entry.name, []).append(entry)
    return out


def only_entry(kind: str, name: str, entries: list[Entry], group: str, choices: Sequence[str],
               error: type[Exception]) -> Entry:
    """The one entry of `kind` (method, task) declared under name; `error` when there is none or more than one."""
    if not entries:
        raise error(f"unknown {kind} '{name}' (choose from {', '.join(choices)}; a plugin adds one through an "
                    f"'{group}' entry point)")
    if len(entries) > 1:
        own = [e for e in entries if e.package == PROJECT]
        others = "; ".join(e.where for e in entries if e.package != PROJECT)
        clash = f"clashes with the built-in {kind} '{name}'" if own else "is declared more than once"
        raise error(f"{kind} '{name}' of {others} {clash}: rename that entry point or uninstall the package")
    return entries[0]

"""Named choices of one kind (capture formats, labellers, field variants, colour modes, target styles), each
defined once: the CLI's choices, the error messages and the code that acts on a name all read the registry.

An entry is a name, a one-line help text and a target: any object, or a "module:attribute" string imported
on first use (so `--help` and argument parsing import nothing heavy).
"""
from __future__ import annotations

import importlib
from dataclasses import dataclass
from typing import Any, Generic, Iterator, TypeVar

from .errors import OvafError

T = TypeVar("T")


@dataclass(frozen=True)
class Entry:
    name: str
    help: str
    target: Any


class Registry(Generic[T]):
    """Entries of one kind in registration order (the first is the default where a default is needed)."""

    def __init__(self, kind: str):
        self.kind = kind
        self._entries: dict[str, Entry] = {}

    def register(self, name: str, target: Any, help: str = "") -> None:
        """Add `name`; a second registration of one name is a programming error."""
        if name in self._entries:
            raise ValueError(f"{self.kind} {name!r} is registered twice")
        self._entries[name] = Entry(name, help, target)

    def names(self) -> tuple[str, ...]:
        return tuple(self._entries)

    def __contains__(self, name: object) -> bool:
        return name in self._entries

    def __iter__(self) -> Iterator[str]:
        return iter(self._entries)

    def __len__(self) -> int:
        return len(self._entries)

    def help(self, name: str) -> str:
        return self._entry(name).help

    def check(self, name: str) -> str:
        """`name` when registered, else OvafError listing the known names."""
        self._entry(name)
        return name

    def get(self, name: str) -> T:
        """The entry's target (a "module:attribute" string is imported now)."""
        target = self._entry(name).target
        if isinstance(target, str) and ":" in target:
            module, _, attr = target.partition(":")
            mod = importlib.import_module(module)
            target = getattr(mod, attr) if attr else mod
        return target

    def _entry(self, name: str) -> Entry:
        try:
            return self._entries[name]
        except KeyError:
            raise OvafError(f"unknown {self.kind} {name!r} (expected one of: {', '.join(self._entries)})") from None

"""Values of a config table checked against the types of a settings dataclass's defaults, as a TOML file must
write them: true/false for a flag, a number for a number (a whole one where the default is an integer).
Shared by the field and query settings so one table is read by one rule."""
from __future__ import annotations

from typing import Any, Mapping


def typed_values(defaults: Any, table: Mapping[str, Any]) -> dict[str, Any]:
    """`table` with each number converted to its default's type; ValueError naming the first bad key."""
    out = {}
    for k, v in table.items():
        t = type(getattr(defaults, k))
        if t is bool and not isinstance(v, bool):
            raise ValueError(f"{k} must be true or false, got {v!r}")
        if t in (int, float):
            if isinstance(v, bool) or not isinstance(v, (int, float)):
                raise ValueError(f"{k} must be a number, got {v!r}")
            if t is int and v != int(v):
                raise ValueError(f"{k} must be a whole number, got {v!r}")
            v = t(v)
        out[k] = v
    return out

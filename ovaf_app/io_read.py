"""Reading inputs: JSON with finite numbers only, and settings files (JSON or TOML); every failure is one
InputError line naming the file."""
from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from .errors import InputError
from .io_checks import check_input_file


def _no_constant(name: str):
    raise ValueError(f"non-finite number {name} (numbers must be finite)")


def _finite_float(text: str) -> float:
    v = float(text)
    if v != v or v in (float("inf"), float("-inf")):
        raise ValueError(f"number {text[:30]} is out of range (numbers must be finite)")
    return v


def parse_json(text: str) -> Any:
    """json.loads that refuses NaN, Infinity and numbers that overflow to them."""
    return json.loads(text, parse_constant=_no_constant, parse_float=_finite_float)


def read_json(path: str | Path) -> Any:
    """Read JSON (finite numbers only), turning any failure into a one-line InputError."""
    p = check_input_file(path)
    try:
        return parse_json(p.read_text())
    except OSError as exc:
        raise InputError(p, f"cannot read ({exc.strerror or exc})") from None
    except (UnicodeDecodeError, ValueError, RecursionError) as exc:
        raise InputError(p, f"not valid JSON ({exc})") from None


def read_config_file(path: str | Path, what: str = "config") -> dict[str, Any]:
    """A JSON or TOML (by suffix) object of settings; any failure is a one-line InputError naming the file."""
    import tomllib

    p = check_input_file(path, what)
    toml = p.suffix.lower() == ".toml"
    try:
        text = p.read_text()
    except OSError as exc:
        raise InputError(p, f"cannot read {what} ({exc.strerror or exc})") from None
    try:
        data = tomllib.loads(text) if toml else parse_json(text)
    except (tomllib.TOMLDecodeError, ValueError, UnicodeDecodeError, RecursionError) as exc:
        raise InputError(p, f"not valid {'TOML' if toml else 'JSON'} ({exc})") from None
    if not isinstance(data, dict):
        raise InputError(p, f"{what} must be an object of settings")
    return data

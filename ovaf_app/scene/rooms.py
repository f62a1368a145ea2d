"""A scene's named rooms: SCENE/rooms.json ({"rooms": [{"name": str, "lo": [x, y, z], "hi": [x, y, z]}]}),
axis-aligned boxes in the cloud's frame. `ingest --synthetic floor` writes it; an operator can write one for a
real floor from its plan. Instructions that name a room are answered inside it (query/rooms.py).
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..errors import InputError
from ..io_read import read_json

ROOMS_FILE = "rooms.json"
ROOM_MARGIN_M = 0.05  # a room's box is padded by this much (its walls' points lie on the box)


@dataclass(frozen=True)
class Room:
    name: str
    lo: np.ndarray   # (3,) box corner, metres
    hi: np.ndarray   # (3,)

    def contains(self, xyz: np.ndarray) -> np.ndarray:
        """(N,) bool: points of `xyz` (N,3) inside the padded box."""
        p = np.asarray(xyz)
        return np.all((p >= self.lo - ROOM_MARGIN_M) & (p <= self.hi + ROOM_MARGIN_M), axis=1)


def room_key(name: str) -> str:
    """A room name compared without case or extra spaces."""
    return " ".join(name.lower().split())


def read_rooms(scene: str | Path) -> list[Room]:
    """The rooms of SCENE/rooms.json ([] without the file); a malformed file is an InputError naming it."""
    p = Path(scene) / ROOMS_FILE
    if not p.is_file():
        return []
    doc = read_json(p)
    rooms = doc.get("rooms") if isinstance(doc, dict) else None
    if not isinstance(rooms, list):
        raise InputError(p, 'expected {"rooms": [{"name", "lo", "hi"}, ...]}')
    out, seen = [], set()
    for i, r in enumerate(rooms):
        try:
            name = str(r["name"]).strip()
            lo, hi = np.asarray(r["lo"], np.float64).reshape(3), np.asarray(r["hi"], np.float64).reshape(3)
        except (KeyError, TypeError, ValueError):
            raise InputError(p, f"room {i}: needs a name and lo, hi corners of 3 numbers each") from None
        if not name or room_key(name) in seen:
            raise InputError(p, f"room {i}: name {name!r} is empty or repeated")
        if not (np.all(np.isfinite(lo)) and np.all(np.isfinite(hi)) and np.all(hi > lo)):
            raise InputError(p, f"room {name!r}: lo must be below hi on every axis")
        seen.add(room_key(name))
        out.append(Room(name, lo, hi))
    return out

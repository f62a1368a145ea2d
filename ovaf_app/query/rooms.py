"""Room-scoped instructions: "open the fridge in the kitchen" answered inside the kitchen.

With a scene's rooms (scene/rooms.py), an instruction with an "in (the) NAME" phrase, NAME a room's name (case
and spacing ignored) up to the next such phrase or the end, is scored without that phrase, and its selection is
made among the points inside the room's box: the threshold comes from the room's own score histogram. Of
several phrases ("the tap in the bathroom in the home") only the last that names a room is removed.
Instructions naming no known room are answered over the whole scene, as in a scene without rooms.
"""
from __future__ import annotations

import re

from ..scene.rooms import Room, room_key

_IN = re.compile(r"(?<=\s)in\s+(?:the\s+)?", re.IGNORECASE)


def room_scope(text: str, rooms: list[Room]) -> tuple[str, Room | None]:
    """(the text to score, the room it names or None): the last "in (the) NAME" phrase whose NAME, up to the
    next such phrase or the end, is a room's name; that phrase is removed from the text."""
    if not rooms:
        return text, None
    by_key = {room_key(r.name): r for r in rooms}
    phrases = list(_IN.finditer(text))
    for k in range(len(phrases) - 1, -1, -1):
        end = phrases[k + 1].start() if k + 1 < len(phrases) else len(text)
        room = by_key.get(room_key(text[phrases[k].end():end].strip(" \t,.;!?")))
        if room is not None:
            return " ".join((text[:phrases[k].start()] + text[end:]).split()), room
    return text, None

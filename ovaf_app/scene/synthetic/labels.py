"""Ground-truth part table of a layout and per-point part labels of a fused cloud."""
from __future__ import annotations

from typing import Any

import numpy as np

from .home_inventory import HOME_PART_INFO
from .inventory import PART_INFO
from .layout import Layout

LABEL_RADIUS = 0.01  # metres: a cloud point is labelled only this close to its part's surface


def part_table(layout: Layout) -> tuple[list[dict[str, Any]], dict[tuple[int, int], int], list[dict[str, Any]]]:
    """(parts, piece -> part id, objects) for a layout.

    parts: labels.json entries {"id", "object", "instance", "part", "affordance", "description"}, ids 0..P-1
    in layout order; instance numbers count objects of the same name from 0. piece -> part id maps
    (object index in layout.objects, piece index) of labelled pieces. objects: one entry per labelled object
    {"id", "object", "instance", "parts", "attributes"}.
    """
    parts: list[dict[str, Any]] = []
    piece_parts: dict[tuple[int, int], int] = {}
    objects: list[dict[str, Any]] = []
    counts: dict[str, int] = {}
    for oi, obj in enumerate(layout.objects):
        if not obj.labelled:
            continue
        inst = counts.get(obj.name, 0)
        counts[obj.name] = inst + 1
        ids: dict[tuple[str, int], int] = {}
        for pi, piece in enumerate(obj.pieces):
            if piece.part is None:
                continue
            key = (piece.part, piece.slot)
            if key not in ids:
                affordance, desc = PART_INFO.get((obj.name, piece.part)) or HOME_PART_INFO[(obj.name, piece.part)]
                ids[key] = len(parts)
                parts.append({"id": len(parts), "object": obj.name, "instance": inst, "part": piece.part,
                              "affordance": affordance,
                              "description": desc.format(colour=obj.attributes.get("colour", "")).replace("  ", " ")})
            piece_parts[(oi, pi)] = ids[key]
        objects.append({"id": len(objects), "object": obj.name, "instance": inst, "parts": sorted(ids.values()),
                        "attributes": dict(obj.attributes)})
    return parts, piece_parts, objects


def label_points(renderer, xyz: np.ndarray, radius: float = LABEL_RADIUS) -> np.ndarray:
    """Part id (int32, -1 none) of each point: its nearest surface's part, if within `radius`."""
    dist, part = renderer.closest(xyz)
    return np.where(dist <= radius, part, -1).astype(np.int32)

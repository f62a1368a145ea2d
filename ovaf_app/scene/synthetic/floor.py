"""A building floor: N seeded rooms of the sample families in a row along a corridor, one continuous capture.

Room i is the family layout `FAMILIES[(i + k) % len(FAMILIES)]` (k drawn from the seed) with layout seed
`100 * seed + i`, moved to x offset sum(widths before it) + `GAP` * i. Each room's own front wall (y = 0) is
replaced by the corridor's north wall, which has a doorway (`DOOR_W` x `DOOR_H`) at the middle of every room's
front; the corridor runs along y in [-CORRIDOR_D, 0]. The rooms keep their own doors, switches and fittings.
The camera walks the corridor, enters each room through its doorway, follows that room's own waypoints and
leaves again. Each frame is lit by the ceiling light of the room its camera is in (or nearest, in the
corridor). Rooms are named by family, numbered from the second of a family on ("kitchen", "lab",
"kitchen 2", ...).

Queries (queries.json): every family instruction over the whole floor, accepting any instance (the targets of
all rooms; texts shared by families are merged), and per room `ROOM_QUERIES` of its plain and need
instructions naming the room ("open the fridge in the kitchen 2"), whose targets are that room's parts only;
those carry "room". The same (seed, rooms, sizes) always gives the same output.
"""
from __future__ import annotations

import os
from dataclasses import asdict
from pathlib import Path
from typing import Any

import numpy as np

from ...errors import OvafError
from ..fusion import FusionConfig
from ..model import Scene
from ..rooms import ROOMS_FILE
from .camera import camera_path, intrinsics
from .capture import fuse_capture, render_frames
from .objects import SceneObject, mat
from .labels import LABEL_RADIUS, label_points, part_table
from .layout import KINDS, Layout, View, build_layout
from .noise import CaptureNoise, drift_poses
from .parts import box_between
from .queries import build_queries

FAMILIES = tuple(k for k in ("kitchen", "lab", "home") if k in KINDS)
FLOOR_VERSION = 2  # 2: rooms.json (query/rooms.py)
FRAMES_PER_ROOM = 48
CORRIDOR_D, CORRIDOR_H, GAP = 1.8, 2.6, 0.25
DOOR_W, DOOR_H = 1.0, 2.1
ROOM_QUERIES = 4  # room-named instructions per room
WALL_T = 0.1


def _room_name(kinds: list[str], i: int) -> str:
    n = kinds[: i + 1].count(kinds[i])
    return kinds[i] if n == 1 else f"{kinds[i]} {n}"


def _without_front_wall(room: SceneObject) -> SceneObject:
    """The family's room shell without its y = 0 wall (the corridor's wall, with the doorway, replaces it)."""
    keep = []
    for p in room.pieces:
        lo, hi = p.mesh.bounds
        if hi[1] <= 1e-6 and lo[1] < -0.05 and hi[2] - lo[2] > 1.0 and hi[0] - lo[0] > 1.0:
            continue
        keep.append(p)
    if len(keep) != len(room.pieces) - 1:
        raise OvafError("floor: could not find a room's front wall")
    return SceneObject(room.name, keep, dict(room.attributes), room.labelled)


def floor_layout(seed: int, rooms: int) -> tuple[Layout, list[dict[str, Any]], list[np.ndarray]]:
    """(the floor's layout, one record per room {"name", "kind", "seed", "offset", "size", "lights"},
    per waypoint the light of the room it lies in)."""
    if rooms < 1:
        raise OvafError(f"a floor needs >= 1 room (got {rooms})")
    rng = np.random.default_rng([seed, 31])
    k = int(rng.integers(len(FAMILIES)))
    kinds = [FAMILIES[(i + k) % len(FAMILIES)] for i in range(rooms)]
    objects: list[SceneObject] = []
    views: list[View] = []
    view_lights: list[np.ndarray] = []
    records = []
    x = 0.0
    doors = []
    for i, kind in enumerate(kinds):
        lay = build_layout(kind, 100 * seed + i)
        W, D, H = lay.size
        off = np.array([x, 0.0, 0.0])
        for o in lay.objects:
            if o.name == "room" and not o.labelled:
                o = _without_front_wall(o)
            objects.append(o.placed(off))
        xd = x + W / 2
        doors.append((xd, W))
        light = lay.light + off
        # In through the doorway, the room's own path, out again.
        path = [View(np.array([xd, -0.9, 1.5]), np.array([xd, 1.5, 1.2])),
                View(np.array([xd, 0.45, 1.5]), np.array([xd, 2.5, 1.1]))]
        path += [View(v.position + off, v.target + off) for v in lay.views]
        path += [View(np.array([xd, 0.5, 1.5]), np.array([xd, -1.5, 1.3])),
                 View(np.array([xd + 0.6, -0.9, 1.5]), np.array([xd + 3.0, -0.9, 1.3]))]
        views += path
        view_lights += [light] * len(path)
        records.append({"name": _room_name(kinds, i), "kind": kind, "seed": 100 * seed + i,
                        "offset": off.tolist(), "size": list(lay.size), "light": light.tolist()})
        x += W + GAP
    total_w = x - GAP
    H = max(r["size"][2] for r in records)
    wall = mat((0.85, 0.85, 0.83), "paint", 0.02)
    pieces = [box_between((-WALL_T, -CORRIDOR_D - WALL_T, -WALL_T), (total_w + WALL_T, 0.0, 0.0)),  # floor
              box_between((-WALL_T, -CORRIDOR_D - WALL_T, CORRIDOR_H), (total_w + WALL_T, -WALL_T, CORRIDOR_H + WALL_T)),
              box_between((-WALL_T, -CORRIDOR_D - WALL_T, 0.0), (total_w + WALL_T, -CORRIDOR_D, CORRIDOR_H)),  # south
              box_between((-WALL_T, -CORRIDOR_D, 0.0), (0.0, 0.0, CORRIDOR_H)),  # end walls
              box_between((total_w, -CORRIDOR_D, 0.0), (total_w + WALL_T, 0.0, CORRIDOR_H))]
    # The north wall: solid between doorways, a lintel over each.
    edge = -WALL_T
    for xd, _ in doors:
        pieces.append(box_between((edge, -WALL_T, 0.0), (xd - DOOR_W / 2, 0.0, H + WALL_T)))
        pieces.append(box_between((xd - DOOR_W / 2, -WALL_T, DOOR_H), (xd + DOOR_W / 2, 0.0, H + WALL_T)))
        edge = xd + DOOR_W / 2
    pieces.append(box_between((edge, -WALL_T, 0.0), (total_w + WALL_T, 0.0, H + WALL_T)))
    from .objects import Piece

    floor_mat = mat((0.5, 0.48, 0.45), "speckle", 0.1)
    corridor = SceneObject("corridor", [Piece(m, floor_mat if j == 0 else wall) for j, m in enumerate(pieces)],
                           labelled=False)
    objects.append(corridor)
    size = (total_w, max(r["size"][1] for r in records), H)
    layout = Layout("floor", seed, size, objects, views, np.asarray(records[0]["light"]))
    return layout, records, view_lights


def _room_of(parts: list[dict[str, Any]], objects_meta: list[dict[str, Any]], layout: Layout,
             records: list[dict[str, Any]]) -> dict[int, int]:
    """Part id -> room index, from where the part's object stands."""
    labelled = layout.labelled_objects()
    edges = [r["offset"][0] + r["size"][0] + GAP / 2 for r in records]
    obj_room = {}
    for om, so in zip(objects_meta, labelled):
        obj_room[om["id"]] = int(np.searchsorted(edges, so.centre[0]))
    room = {}
    for om in objects_meta:
        for pid in om["parts"]:
            room[pid] = min(obj_room[om["id"]], len(records) - 1)
    return room


def floor_queries(parts: list[dict[str, Any]], objects_meta: list[dict[str, Any]], records: list[dict[str, Any]],
                  room_of: dict[int, int], seed: int) -> list[dict[str, Any]]:
    """Any-instance instructions of every family present, then room-named ones (see the module docstring)."""
    merged: dict[str, dict[str, Any]] = {}
    for kind in dict.fromkeys(r["kind"] for r in records):
        for q in build_queries(kind, parts, objects_meta):
            m = merged.setdefault(q["text"], {"text": q["text"], "targets": [], "type": q["type"]})
            m["targets"] = sorted(set(m["targets"]) | set(q["targets"]))
    out = list(merged.values())
    rng = np.random.default_rng([seed, 37])
    for ri, rec in enumerate(records):
        mine = [p for p in parts if room_of.get(p["id"]) == ri]
        ids = {p["id"] for p in mine}
        mine_objs = [o for o in objects_meta if set(o["parts"]) & ids]
        cands = [q for q in build_queries(rec["kind"], mine, mine_objs) if q["type"] in ("plain", "need")]
        for j in sorted(rng.choice(len(cands), size=min(ROOM_QUERIES, len(cands)), replace=False)):
            q = cands[int(j)]
            out.append({"text": f"{q['text']} in the {rec['name']}", "targets": q["targets"], "type": "room",
                        "room": rec["name"]})
    return out


def generate_floor(out: str | Path, rooms: int = 2, seed: int = 0, fusion: FusionConfig | None = None,
                   frames_per_room: int | None = None, width: int = 640, height: int = 480, progress: bool = True,
                   noise: CaptureNoise | None = None) -> Path:
    """Render, fuse and write a floor of `rooms` rooms (seed `seed`) to `out`, with ground truth and queries.
    OVAF_SYNTHETIC_FRAMES (frames per room) and OVAF_SYNTHETIC_WIDTH apply as for the room families."""
    from tqdm import tqdm

    from . import _env_default
    from ..store import write_scene

    if width == 640 and height == 480 and os.environ.get("OVAF_SYNTHETIC_WIDTH"):
        width = _env_default("OVAF_SYNTHETIC_WIDTH", 640)
        height = width * 3 // 4
    per_room = _env_default("OVAF_SYNTHETIC_FRAMES", FRAMES_PER_ROOM) if frames_per_room is None else int(frames_per_room)
    if per_room < 1 or width < 16 or height < 12:
        raise OvafError(f"a floor needs >= 1 frame per room and >= 16x12 pixels (got {per_room}, {width}x{height})")
    fusion = fusion or FusionConfig()
    noise = noise or CaptureNoise()
    layout, records, view_lights = floor_layout(seed, rooms)
    parts, piece_parts, objects_meta = part_table(layout)
    from .render import Renderer

    renderer = Renderer(layout, piece_parts)
    K = intrinsics(width, height)
    n = per_room * rooms
    rng = np.random.default_rng([seed, 41, rooms, n, width, height])
    true_poses = camera_path(layout.views, n, rng)
    poses = drift_poses(true_poses, rng, noise)
    lights = np.array([r["light"] for r in records])

    def light_of_room(i: int) -> None:  # each room is lit by its own light
        cam = true_poses[i][:3, 3]
        inside = [j for j, r in enumerate(records) if r["offset"][0] <= cam[0] <= r["offset"][0] + r["size"][0]
                  and cam[1] >= 0]
        renderer.light = lights[inside[0] if inside else int(np.argmin(np.abs(lights[:, 0] - cam[0])))]

    loaders, extra = render_frames(renderer, true_poses, poses, K, rng, noise, f"rendering floor ({rooms} rooms)",
                                   progress, light_of_room)
    cloud = fuse_capture(loaders, fusion, width, height, "synthetic floor")
    part_ids = label_points(renderer, cloud.xyz)
    room_of = _room_of(parts, objects_meta, layout, records)
    for p in parts:
        p["room"] = records[room_of[p["id"]]]["name"]
    extra.update({
        "labels.json": {"parts": parts, "objects": objects_meta, "label_radius_m": LABEL_RADIUS,
                        "world": {"units": "m", "up": [0, 0, 1]}, "rooms": records},
        "part_ids.npy": part_ids,
        "queries.json": floor_queries(parts, objects_meta, records, room_of, seed),
        ROOMS_FILE: {"rooms": [{"name": r["name"], "lo": [float(v) for v in r["offset"]],
                                "hi": [float(o + d) for o, d in zip(r["offset"], r["size"])]} for r in records]},
    })
    source = {"format": "synthetic", "kind": "floor", "seed": int(seed), "rooms": records,
              "generator_version": FLOOR_VERSION, "frames": n, "width": width, "height": height,
              "noise": asdict(noise), "floor_size_m": list(layout.size)}
    scene = Scene(f"synthetic-floor-{rooms}-{seed}", loaders, cloud, source, {"gravity_align": np.eye(4).tolist()})
    bar = tqdm(total=n, desc="writing scene", unit="frame", disable=None if progress else True)
    try:
        return write_scene(scene, out, fusion, color_ext=".png", extra_files=extra, on_frame=lambda _i: bar.update())
    finally:
        bar.close()

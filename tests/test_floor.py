"""The synthetic floor: rooms joined by a corridor with doorways, one capture, ground truth, room-aware queries."""
from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from ovaf_app.scene.synthetic.floor import DOOR_H, floor_layout, floor_queries, part_table, _room_of

ROOT = Path(__file__).resolve().parents[1]


def _first_hit(layout, origin, direction) -> float:
    from ovaf_app.scene.synthetic.render import Renderer

    r = Renderer(layout, part_table(layout)[1])
    import open3d as o3d

    rays = o3d.core.Tensor(np.array([[*origin, *direction]], np.float32))
    return float(r.scene.cast_rays(rays)["t_hit"].numpy()[0])


def test_rooms_are_joined_by_doorways_off_the_corridor():
    layout, rooms, _ = floor_layout(seed=0, rooms=2)
    assert [r["kind"] for r in rooms] in (["kitchen", "lab"], ["lab", "kitchen"])
    a, b = rooms
    assert b["offset"][0] >= a["offset"][0] + a["size"][0]  # side by side, not overlapping
    for r in rooms:
        xd = r["offset"][0] + r["size"][0] / 2
        # From the corridor, through the doorway: the ray goes on into the room (past y = 0) ...
        assert _first_hit(layout, (xd, -0.9, 1.0), (0, 1, 0)) > 1.5
        # ... above the doorway, and beside it, the corridor's north wall stops it at y = -0.1.
        assert _first_hit(layout, (xd, -0.9, DOOR_H + 0.2), (0, 1, 0)) == pytest.approx(0.8, abs=1e-3)
        assert _first_hit(layout, (r["offset"][0] + 0.3, -0.9, 1.0), (0, 1, 0)) == pytest.approx(0.8, abs=1e-3)
    again, rooms2, _ = floor_layout(seed=0, rooms=2)
    assert rooms2 == rooms and len(again.objects) == len(layout.objects)


def test_queries_accept_any_instance_or_name_a_room():
    layout, rooms, _ = floor_layout(seed=3, rooms=3)
    parts, _, objects = part_table(layout)
    room_of = _room_of(parts, objects, layout, rooms)
    qs = floor_queries(parts, objects, rooms, room_of, seed=3)
    assert len({q["text"] for q in qs}) == len(qs)
    doors = {p["id"] for p in parts if p["object"] == "door" and p["part"] == "handle"}
    assert len({room_of[d] for d in doors}) == 3  # a door in each room
    assert set(next(q for q in qs if q["text"] == "open the door")["targets"]) == doors  # any instance
    named = [q for q in qs if q["type"] == "room"]
    assert named and {q["room"] for q in named} == {r["name"] for r in rooms}
    for q in named:
        ri = [r["name"] for r in rooms].index(q["room"])
        assert q["text"].endswith(f" in the {q['room']}") and all(room_of[t] == ri for t in q["targets"])


@pytest.mark.slow
def test_ingest_floor_writes_a_scene_with_ground_truth(tmp_path):
    env = {**os.environ, "OVAF_SYNTHETIC_FRAMES": "5", "OVAF_SYNTHETIC_WIDTH": "96"}
    out = tmp_path / "floor"
    proc = subprocess.run([sys.executable, str(ROOT / "app.py"), "ingest", "--synthetic", "floor", "--rooms", "2",
                           "--seed", "0", "--out", str(out)], capture_output=True, text=True, env=env, timeout=600)
    assert proc.returncode == 0, proc.stderr[-2000:]
    from ovaf_app.scene.store import SceneStore

    store = SceneStore(out)
    assert len(store) == 10 and store.has_ground_truth
    labels = json.loads((out / "labels.json").read_text())
    ids = store.gt_part_ids()
    seen_rooms = {labels["parts"][i]["room"] for i in np.unique(ids[ids >= 0])}
    assert seen_rooms == {r["name"] for r in labels["rooms"]}  # both rooms' parts are in the cloud
    qs = store.queries()
    assert any(q["type"] == "room" for q in qs) and all(q["targets"] for q in qs)
    assert store.meta["source"]["kind"] == "floor" and len(store.meta["source"]["rooms"]) == 2
    # rooms.json names each room's box; every room's parts lie in its own box (room-scoped instructions).
    from ovaf_app.scene.rooms import read_rooms

    boxes = {r.name: r for r in read_rooms(out)}
    assert set(boxes) == {r["name"] for r in labels["rooms"]}
    xyz = store.cloud().xyz
    for pid in np.unique(ids[ids >= 0]):
        room = boxes[labels["parts"][pid]["room"]]
        assert room.contains(xyz[ids == pid]).mean() > 0.99, labels["parts"][pid]

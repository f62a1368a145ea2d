"""Room-scoped instructions: the rooms file, the phrase that names a room, and answers made inside it."""
from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from ovaf_app.errors import InputError
from ovaf_app.query.rooms import room_scope
from ovaf_app.scene.rooms import ROOM_MARGIN_M, ROOMS_FILE, Room, read_rooms

ROOT = Path(__file__).resolve().parents[1]
BOX = (np.zeros(3), np.ones(3))


@pytest.mark.parametrize("text,core,room", [
    ("open the fridge in the kitchen", "open the fridge", "kitchen"),
    ("open the fridge in the  Kitchen.", "open the fridge", "kitchen"),
    ("open the fridge in kitchen", "open the fridge", "kitchen"),
    ("turn on the tap in the bathroom in the home", "turn on the tap in the bathroom", "home"),
    ("let some fresh air in in the home 2", "let some fresh air in", "home 2"),
    ("put the cup in the sink", "put the cup in the sink", None),     # "sink" is no room
    ("in the kitchen", "in the kitchen", None),                       # nothing left to score
    ("open the kitchen door", "open the kitchen door", None),
])
def test_the_last_phrase_naming_a_room_is_taken_off(text, core, room):
    rooms = [Room(n, *BOX) for n in ("home", "home 2", "kitchen")]
    got, r = room_scope(text, rooms)
    assert got == core and (r.name if r else None) == room
    assert room_scope(text, []) == (text, None)  # a scene without rooms answers the text as it is


def test_a_room_box_holds_its_points_with_a_margin():
    r = Room("lab", np.array([0.0, 0.0, 0.0]), np.array([2.0, 1.0, 3.0]))
    pts = np.array([[1, 0.5, 1], [2 + ROOM_MARGIN_M / 2, 0.5, 1], [2 + 2 * ROOM_MARGIN_M, 0.5, 1], [-1, 0, 0]])
    assert r.contains(pts).tolist() == [True, True, False, False]


@pytest.mark.parametrize("doc,why", [
    ({"rooms": "kitchen"}, "expected"),
    ({"rooms": [{"name": "a", "lo": [0, 0], "hi": [1, 1, 1]}]}, "3 numbers"),
    ({"rooms": [{"name": "a", "lo": [0, 0, 0], "hi": [1, 1, 1]}, {"name": "A", "lo": [0, 0, 0], "hi": [1, 1, 1]}]},
     "repeated"),
    ({"rooms": [{"name": "a", "lo": [0, 0, 2], "hi": [1, 1, 1]}]}, "below"),
])
def test_a_bad_rooms_file_is_refused_naming_it(tmp_path, doc, why):
    (tmp_path / ROOMS_FILE).write_text(json.dumps(doc))
    with pytest.raises(InputError, match=why) as e:
        read_rooms(tmp_path)
    assert ROOMS_FILE in str(e.value)
    assert read_rooms(tmp_path / "none") == []


@pytest.fixture(scope="module")
def oracle(tmp_path_factory):
    """A real scene, its oracle feature cache and a field file with the cache beside it."""
    from ovaf_app.eval.oracle import make_scene, oracle_cache
    from ovaf_app.field.features import features_path_for
    from ovaf_app.field.io import save_header_only_field
    from ovaf_app.perception.text import TextEncoder
    from ovaf_app.scene.store import SceneStore

    d = tmp_path_factory.mktemp("rooms")
    store = SceneStore(make_scene(d / "scene"))
    cache = oracle_cache(store, TextEncoder.load(None), noise=0.03)
    field = save_header_only_field(d / "oracle.ovaf", {"scene_fingerprint": store.fingerprint})
    cache.save(features_path_for(field))
    return store, cache, field


def test_an_instruction_naming_a_room_is_answered_inside_it(oracle):
    """The same instruction over the whole scene and inside one room's box."""
    from ovaf_app.query.engine import QueryEngine

    store, cache, _ = oracle
    text = "open the fridge"
    whole = QueryEngine.from_cache(store, cache).run([text])[0]
    assert len(whole.selected) and whole.room is None
    xyz = store.cloud().xyz
    lo, hi = xyz.min(0), xyz.max(0)
    centre = float(np.median(xyz[whole.selected, 0]))  # two rooms: the fridge's side of the scene, and the other
    rooms = {"rooms": [{"name": "pantry", "lo": [float(lo[0]) - 1, float(lo[1]), float(lo[2])],
                        "hi": [centre + 1.0, float(hi[1]), float(hi[2])]},
                       {"name": "far side", "lo": [centre + 1.5, float(lo[1]), float(lo[2])],
                        "hi": [float(hi[0]) + 1, float(hi[1]), float(hi[2])]}]}
    path = store.path / ROOMS_FILE
    path.write_text(json.dumps(rooms))
    try:
        eng = QueryEngine.from_cache(store, cache)
    finally:
        path.unlink()
    same, far = eng.run([f"{text} in the pantry", f"{text} in the far side"])
    assert same.room == "pantry" and far.room == "far side" and same.query == f"{text} in the pantry"
    np.testing.assert_array_equal(same.scores, whole.scores)  # scored without the room phrase
    box = [Room(r["name"], np.array(r["lo"]), np.array(r["hi"])) for r in rooms["rooms"]]
    assert len(same.selected) and box[0].contains(xyz[same.selected]).all()
    assert len(far.selected) and box[1].contains(xyz[far.selected]).all()
    assert all(box[1].contains(xyz[r.point_indices]).all() for r in far.regions)
    assert not np.isin(far.selected, whole.selected).all()  # not the whole scene's answer


def test_a_bad_rooms_file_is_one_line_exit_2_for_query(oracle):
    store, _, field = oracle
    path = store.path / ROOMS_FILE
    path.write_text("{not json")
    try:
        proc = subprocess.run([sys.executable, str(ROOT / "app.py"), "query", str(store.path), "--field", str(field),
                               "--text", "open the fridge in the pantry"], capture_output=True, text=True, timeout=120)
    finally:
        path.unlink()
    lines = proc.stderr.strip().splitlines()
    assert proc.returncode == 2 and len(lines) == 1 and ROOMS_FILE in lines[0], proc.stderr

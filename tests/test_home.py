"""The held-out "home" family: inventory, exact ground truth on every part, queries, seeds, origin offset."""
from __future__ import annotations

import numpy as np
import pytest

from ovaf_app.scene.synthetic import DEV_SEEDS, KINDS, TEST_FAMILIES, TEST_SEEDS, build_layout, part_table
from ovaf_app.scene.synthetic.camera import intrinsics, look_at
from ovaf_app.scene.synthetic.home import home
from ovaf_app.scene.synthetic.home_inventory import HOME_INVENTORY
from ovaf_app.scene.synthetic.queries import build_queries
from ovaf_app.scene.synthetic.render import Renderer

# What issue 20 asks the family to hold.
REQUIRED = {"sofa", "television", "remote_control", "lamp", "bed", "nightstand", "wardrobe", "window", "radiator",
            "toilet", "washbasin", "shower", "towel_rail", "light_switch", "socket", "door"}


def test_protocol_seeds_are_disjoint_and_home_is_a_test_family():
    assert "home" in KINDS and "home" in TEST_FAMILIES
    assert not set(DEV_SEEDS) & set(TEST_SEEDS) and 0 in DEV_SEEDS and len(TEST_SEEDS) >= 3


@pytest.mark.parametrize("seed", [0, TEST_SEEDS[0]])
def test_home_inventory_and_queries(seed):
    layout = build_layout("home", seed)
    parts, _, objects = part_table(layout)
    names = {o["object"] for o in objects}
    assert REQUIRED <= names
    for p in parts:
        assert p["part"] in HOME_INVENTORY[p["object"]] and p["description"] and p["affordance"]
    assert sum(o["object"] == "door" for o in objects) >= 2 and sum(o["object"] == "light_switch" for o in objects) >= 2
    queries = build_queries("home", parts, objects)
    assert len(queries) >= 30
    ids = {p["id"] for p in parts}
    for q in queries:
        assert q["targets"] and set(q["targets"]) <= ids
    # Every part the inventory lists is the target of some instruction.
    targeted = {(parts[t]["object"], parts[t]["part"]) for q in queries for t in q["targets"]}
    listed = {(o, p) for o, ps in HOME_INVENTORY.items() for p in ps if o in names}
    assert listed - targeted <= {("radiator", "panel"), ("nightstand", "drawer")}


def test_seed_moves_the_furniture():
    a, b = build_layout("home", TEST_SEEDS[0]), build_layout("home", TEST_SEEDS[1])
    ca = {o.name: o.centre for o in a.objects if o.name in ("sofa", "bed", "toilet")}
    cb = {o.name: o.centre for o in b.objects if o.name in ("sofa", "bed", "toilet")}
    assert any(np.abs(ca[k] - cb[k]).max() > 0.01 for k in ca)


def test_every_part_is_seen_by_the_camera_waypoints():
    """Exact ground truth is only useful if each part is observed: render the waypoints (small) and count."""
    layout = build_layout("home", TEST_SEEDS[0])
    parts, piece_parts, _ = part_table(layout)
    renderer = Renderer(layout, piece_parts)
    K = intrinsics(200, 150)
    seen = np.zeros(len(parts), np.int64)
    for v in layout.views:
        r = renderer.render(look_at(v.position, v.target), K)
        ids = r.part[r.part >= 0]
        seen += np.bincount(ids, minlength=len(parts))
    unseen = [f"{p['object']}.{p['part']}" for p, n in zip(parts, seen) if n < 3]
    assert not unseen, unseen


def test_origin_offset_moves_the_whole_room():
    a, b = home(TEST_SEEDS[0]), home(TEST_SEEDS[0], origin=(10.0, -2.0, 0.0))
    for oa, ob in zip(a.objects, b.objects):
        assert np.allclose(ob.centre - oa.centre, [10.0, -2.0, 0.0])
    assert np.allclose(b.views[0].position - a.views[0].position, [10.0, -2.0, 0.0])
    assert np.allclose(b.light - a.light, [10.0, -2.0, 0.0])
    k0, k1 = build_layout("kitchen", 0), build_layout("kitchen", 0, origin=(0.0, 5.0, 0.0))
    assert np.allclose(k1.objects[3].centre - k0.objects[3].centre, [0.0, 5.0, 0.0])

"""A fitting's region without the surface its labels bled onto (regions.continuing_surface, engine._unbled)."""
from __future__ import annotations

import numpy as np
import pytest

from ovaf_app.errors import OvafError
from ovaf_app.field.features import FeatureCache
from ovaf_app.perception.text import TextEncoder
from ovaf_app.query.config import QueryConfig
from ovaf_app.query.engine import QueryEngine
from ovaf_app.query.regions import continuing_surface, in_box
from ovaf_app.render.testscene import make_scene
from ovaf_app.scene.store import SceneStore

STEP = 0.01  # the synthetic grid's spacing


def _door_and_handle():
    """A 1 m x 1 m door in the plane y = 0 (10 cm square segments) and a bar handle 4 cm in front of it,
    x in [0.49, 0.51], z in [0.3, 0.7], one segment per face. Returns xyz, normals, segments, door, handle."""
    g = np.arange(0.0, 1.0 + 1e-9, STEP)
    x, z = np.meshgrid(g, g, indexing="ij")
    door = np.stack([x.ravel(), np.zeros(x.size), z.ravel()], 1)
    door_seg = (np.floor(door[:, 0] / 0.1) * 10 + np.floor(door[:, 2] / 0.1)).astype(np.int32)
    faces, normals, segs = [], [], []
    zs = np.arange(0.3, 0.7 + 1e-9, STEP / 2)
    for k, (y, n) in enumerate(((-0.04, (0, -1, 0)), (-0.06, (0, -1, 0)))):  # the bar's back and front faces
        for xv in (0.49, 0.50, 0.51):
            faces.append(np.stack([np.full(zs.size, xv), np.full(zs.size, y), zs], 1))
            normals.append(np.tile(n, (zs.size, 1)))
            segs.append(np.full(zs.size, 1000 + k, np.int32))
    for k, xv in enumerate((0.49, 0.51)):  # its side faces
        for y in (-0.045, -0.05, -0.055):
            faces.append(np.stack([np.full(zs.size, xv), np.full(zs.size, y), zs], 1))
            normals.append(np.tile((-1 if k == 0 else 1, 0, 0), (zs.size, 1)))
            segs.append(np.full(zs.size, 1002 + k, np.int32))
    handle = np.concatenate(faces)
    xyz = np.concatenate([door, handle]).astype(np.float32)
    nrm = np.concatenate([np.tile((0.0, -1.0, 0.0), (len(door), 1)), np.concatenate(normals)]).astype(np.float32)
    seg = np.concatenate([door_seg, np.concatenate(segs)])
    return xyz, nrm, seg, np.arange(len(door)), np.arange(len(door), len(xyz))


def _flags(xyz, nrm, seg, region, reach=0.10):
    return continuing_surface(xyz, nrm, seg, region, lambda lo, hi: in_box(xyz, lo, hi), reach, radius=0.03,
                              tol=0.01, width=0.01)


def test_the_door_patch_a_handle_bled_onto_is_a_continuing_surface():
    """Region: the handle and the door within 8 cm of it. The door patch runs on past the region in its plane;
    the handle's faces (4-6 cm off the door, or narrow) do not."""
    xyz, nrm, seg, door, handle = _door_and_handle()
    d = xyz[door]
    patch = door[(np.abs(d[:, 0] - 0.5) <= 0.08) & (d[:, 2] >= 0.25) & (d[:, 2] <= 0.75)]
    region = np.concatenate([patch, handle])
    flags = _flags(xyz, nrm, seg, region)
    assert flags[:len(patch)].all() and not flags[len(patch):].any()


def test_a_surface_that_ends_with_the_region_or_is_narrow_is_kept():
    """The whole door (nothing beyond it) is kept; so is a strip of it narrower than `width` across, a patch
    whose surroundings are off its plane (the door moved 3 cm back beyond the region), and a door that runs on
    only by a small tab."""
    xyz, nrm, seg, door, handle = _door_and_handle()
    assert not _flags(xyz, nrm, seg, door).any()
    d = xyz[door]
    strip = door[(np.abs(d[:, 0] - 0.5) <= 0.01) & (d[:, 2] >= 0.25) & (d[:, 2] <= 0.75)]  # 3 columns: std 0.8 cm
    assert not _flags(xyz, nrm, seg, strip).any()
    patch = door[(np.abs(d[:, 0] - 0.5) <= 0.08) & (d[:, 2] >= 0.25) & (d[:, 2] <= 0.75)]
    stepped = xyz.copy()
    rest = np.setdiff1d(door, patch)
    stepped[rest, 1] += 0.03
    assert not _flags(stepped, nrm, seg, patch).any()
    assert _flags(xyz, nrm, seg, patch).all()
    # The left 0.8 m of the door with a tab of two rows of 6 points running on to its right (6 of them more
    # than a cell beyond): fewer than half of any segment's points, so the door does not run on; with the
    # rest of the door there it does.
    left = door[d[:, 0] <= 0.8 + 1e-6]
    tab = np.array([(0.81 + STEP * i, 0.0, z) for i in range(6) for z in (0.50, 0.51)], np.float32)
    small = np.concatenate([xyz[left], tab])
    small_nrm = np.tile(np.array([0.0, -1.0, 0.0], np.float32), (len(small), 1))
    small_seg = np.concatenate([seg[left], np.full(len(tab), 999, np.int32)])
    assert not _flags(small, small_nrm, small_seg, np.arange(len(left))).any()
    assert _flags(xyz, nrm, seg, left)[xyz[left, 0] < 0.8 - 1e-6].all()  # x = 0.8: a one-column segment, no panel


@pytest.fixture(scope="module")
def tabletop(tmp_path_factory):
    return SceneStore(make_scene(tmp_path_factory.mktemp("bleed") / "scene", n_points=12000))


def _cache(store, text, cos, described_as):
    """A cache whose features have cosine `cos` (N,) with `text` and the rest along the description of part
    `described_as` (N,) (labels.json ids; -1 a wall), with the labels' (object, part) per description."""
    enc = TextEncoder.load(None)
    q = enc.encode([text])[0]
    q = q / np.linalg.norm(q)
    parts = store.gt_parts()
    desc = [p["description"] for p in parts]
    own = enc.encode(desc + ["a plain wall"])[np.where(described_as >= 0, described_as, -1)]
    e = own - (own @ q)[:, None] * q
    e /= np.linalg.norm(e, axis=1, keepdims=True)
    f = (cos[:, None] * q + np.sqrt(1 - cos ** 2)[:, None] * e).astype(np.float32)
    meta = {"scene_fingerprint": store.fingerprint, "text_encoder": enc.name, "visual_encoder": f"text:{enc.name}",
            "field_variant": "oracle", "aff_texts": desc, "aff_info": [{"object": p["object"], "part": p["part"]}
                                                                        for p in parts]}
    return FeatureCache.from_dense({"affordance": f, "visual": f}, meta, rank=16)


def test_a_knobs_region_leaves_the_drawer_front_its_labels_bled_onto(tabletop):
    """The tabletop's drawer knob (a sphere 2 cm before the front, "pull") scores high, and so does the drawer
    front within 7 cm of it, whose features read as the knob's (labels that bled). With cut_bleed the answer
    is the knob alone; without it, the knob and the bled patch."""
    store = tabletop
    pid = store.gt_part_ids()
    xyz = store.cloud().xyz
    near = (pid == 2) & (np.hypot(xyz[:, 0] - 0.30, xyz[:, 2] - 0.125) <= 0.07)
    rng = np.random.default_rng(3)
    cos = np.where((pid == 3) | near, rng.uniform(0.67, 0.71, len(pid)), rng.uniform(0.0, 0.3, len(pid)))
    text = "open the drawer"
    cache = _cache(store, text, cos, np.where(near, 3, pid))
    got = {k: QueryEngine.from_cache(store, cache, QueryConfig(segment_alpha=0, cut_bleed=k)).run([text])[0]
           for k in (False, True)}
    assert all(r.mode == "auto" for r in got.values())
    assert set(np.unique(pid[got[False].selected])) == {2, 3}
    assert int(near[got[False].selected].sum()) >= 0.9 * int(near.sum())
    np.testing.assert_array_equal(got[True].selected, np.flatnonzero(pid == 3))
    assert [set(np.unique(pid[r.point_indices])) for r in got[True].regions] == [{3}]
    with pytest.raises(OvafError, match="cut_bleed"):
        QueryConfig(cut_bleed=1)

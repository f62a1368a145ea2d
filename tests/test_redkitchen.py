"""The real-capture evaluation set on the 7-Scenes RedKitchen (skips when the capture is absent)."""
from __future__ import annotations

import json

import numpy as np

from ovaf_app.eval.redkitchen import LABELS, box_mask, build_scene, load_labels, part_ids


def test_labels_file_is_small_and_well_formed():
    data = load_labels()
    assert LABELS.stat().st_size < 64_000  # boxes only: nothing of the capture itself
    assert len(data["parts"]) >= 12 and len(data["queries"]) >= 24
    ids = {p["id"] for p in data["parts"]}
    assert ids == set(range(len(ids)))
    named = {(p["object"], p["part"]) for p in data["parts"]}
    assert {("counter", "top"), ("cabinet", "door"), ("sink", "basin"), ("sink", "faucet_handle"), ("table", "top"),
            ("chair", "seat"), ("chair", "backrest"), ("mug", "body"), ("mug", "handle"), ("keyboard", "keys")} <= named
    for q in data["queries"]:
        assert q["targets"] and set(q["targets"]) <= ids


def test_smaller_boxes_win_and_points_outside_get_minus_one():
    big = {"centre": [0, 0, 0], "axes": np.eye(3).tolist(), "half": [1, 1, 1]}
    rot = np.array([[np.cos(0.5), np.sin(0.5), 0], [-np.sin(0.5), np.cos(0.5), 0], [0, 0, 1]])
    small = {"centre": [0.5, 0, 0], "axes": rot.tolist(), "half": [0.1, 0.3, 0.1]}
    labels = {"parts": [{"id": 0, "boxes": [big]}, {"id": 1, "boxes": [small]}]}
    # Along the small box's rotated y axis it reaches 0.3 m; along the world y axis it does not.
    xyz = np.array([[0.0, 0.0, 0.0], [0.5, 0.0, 0.0], [0.5 - 0.25 * np.sin(0.5), 0.25 * np.cos(0.5), 0],
                    [0.5, 0.28, 0.0], [3, 0, 0]])
    assert box_mask(xyz, small).tolist() == [False, True, True, False, False]
    assert part_ids(xyz, labels).tolist() == [0, 1, 1, 0, -1]


def test_real_kitchen_scene_gets_ground_truth_and_evaluates(redkitchen, tmp_path):
    from ovaf_app.cli import main as cli_main
    from ovaf_app.eval.oracle import oracle_cache
    from ovaf_app.field.features import features_path_for
    from ovaf_app.field.io import save_header_only_field
    from ovaf_app.perception.text import TextEncoder
    from ovaf_app.scene.store import SceneStore

    store = SceneStore(build_scene(redkitchen, tmp_path / "rk", stride=10, voxel=0.025))  # small: a fast test
    assert store.has_ground_truth
    ids = store.gt_part_ids()
    parts = store.gt_parts()
    counts = np.bincount(ids[ids >= 0], minlength=len(parts))
    assert len(parts) >= 12 and (counts >= 3).sum() >= 12, counts
    assert all(p["description"] and p["affordance"] for p in parts)
    # `eval` runs on it: an oracle feature cache (the ground truth's own texts) answers nearly everything.
    cache = oracle_cache(store, TextEncoder.load(None), noise=0.02)
    field = save_header_only_field(tmp_path / "f.ovaf", {"scene_fingerprint": store.fingerprint})
    cache.save(features_path_for(field))
    out = tmp_path / "eval.json"
    assert cli_main(["eval", str(store.path), "--field", str(field), "--json", str(out)]) == 0
    rep = json.loads(out.read_text())
    assert rep["n_queries"] >= 24 and rep["mIoU"] > 30

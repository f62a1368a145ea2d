"""Field capacity that grows with the scene (FieldConfig.for_scene): unchanged for a room, scaled for a floor,
and what a trained field records is what it was built with."""
from __future__ import annotations

import math

import pytest

from ovaf_app.field.config import MAX_LOG2_TABLE, FieldConfig


def test_rooms_keep_their_settings_and_floors_scale_with_extent_and_points():
    c = FieldConfig()
    assert c.for_scene(c.scale_extent_m, c.scale_points) is c  # up to the references: untouched
    big = c.for_scene(4 * c.scale_extent_m, 8 * c.scale_points)
    assert (big.base_resolution, big.finest_resolution) == (4 * c.base_resolution, 4 * c.finest_resolution)
    assert big.log2_table == c.log2_table + 3
    assert (big.max_steps, big.min_steps) == (8 * c.max_steps, 8 * c.min_steps)
    # Only what the extent says, or only what the points say.
    wide = c.for_scene(2 * c.scale_extent_m, 10)
    assert wide.finest_resolution == 2 * c.finest_resolution and wide.max_steps == c.max_steps
    dense = c.for_scene(1.0, 3 * c.scale_points)
    assert dense.finest_resolution == c.finest_resolution and dense.log2_table == c.log2_table + math.ceil(math.log2(3))
    # The table stops growing at MAX_LOG2_TABLE; a larger table set by hand is never shrunk.
    assert c.for_scene(1.0, 10_000 * c.scale_points).log2_table == MAX_LOG2_TABLE
    assert c.replace(log2_table=MAX_LOG2_TABLE + 1).for_scene(1.0, 4 * c.scale_points).log2_table == MAX_LOG2_TABLE + 1
    # 0 turns either rule off.
    assert c.replace(scale_extent_m=0, scale_points=0).for_scene(1e3, 10**9).finest_resolution == c.finest_resolution


@pytest.mark.parametrize("scaled", [False, True])
def test_a_trained_field_records_the_capacity_it_was_built_with(tmp_path, scaled, one_torch_thread):
    from ovaf_app import api
    from ovaf_app.eval.oracle import make_scene
    from ovaf_app.field.io import read_field_meta
    from ovaf_app.scene.store import SceneStore

    store = SceneStore(make_scene(tmp_path / "scene"))
    cfg = tmp_path / "field.toml"
    extent = 0.5 if scaled else 100.0  # a reference below the scene's extent scales it
    cfg.write_text(f'preset = "tiny"\nscale_extent_m = {extent}\nscale_points = {5000 if scaled else 10**9}\n'
                   "max_steps = 4\nmin_steps = 4\n")
    field = api.train(store, tmp_path / "f.ovaf", config=cfg)
    saved = read_field_meta(tmp_path / "f.ovaf")["config"]
    tiny = FieldConfig.from_preset("tiny")
    if scaled:
        assert saved["finest_resolution"] > tiny.finest_resolution and saved["log2_table"] > tiny.log2_table
        assert saved["max_steps"] > 4
    else:
        assert saved["finest_resolution"] == tiny.finest_resolution and saved["log2_table"] == tiny.log2_table
        assert saved["max_steps"] == 4
    from ovaf_app.field.io import load_field

    model, _ = load_field(tmp_path / "f.ovaf", store)  # the saved settings rebuild the model that was trained
    assert model.grid.resolutions[-1] == saved["finest_resolution"]
    assert model.grid.table.shape[0] <= model.grid.levels * 2 ** saved["log2_table"]
    (res,) = field.ask("open the fridge")
    assert len(res.scores) == len(store.cloud())


def test_label_budget_grows_with_clouds_beyond_a_room():
    from ovaf_app.errors import OvafError
    from ovaf_app.perception.build import BuildConfig

    b = BuildConfig()
    assert b.for_cloud(b.reference_cloud) is b and b.for_cloud(1000) is b  # rooms and small tests: as set
    assert b.for_cloud(3 * b.reference_cloud).target_points == 3 * b.target_points
    small = BuildConfig.from_dict({"target_points": 5000})
    assert small.for_cloud(2 * b.reference_cloud).target_points == 10_000
    assert BuildConfig.from_dict({"reference_cloud": 0}).for_cloud(10**8).target_points == b.target_points
    with pytest.raises(OvafError, match="reference_cloud"):
        BuildConfig.from_dict({"reference_cloud": -1})

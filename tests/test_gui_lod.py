"""The GUI's level of detail, without a window: the drawn subset, its colours, and picking over every point."""
from __future__ import annotations

import numpy as np
import pytest

from ovaf_app.gui import model as gui_model
from ovaf_app.query.result import QueryResult
from ovaf_app.render.colors import point_colors
from ovaf_app.render.geometry import level_of_detail, missing_from


def test_level_of_detail_keeps_at_most_the_limit_evenly_and_the_same_each_time():
    assert level_of_detail(1000, 1000) is None and level_of_detail(10, 50) is None
    n, m = 200_000, 20_000
    idx = level_of_detail(n, m)
    assert 0.97 * m <= len(idx) <= m and idx.dtype == np.int64
    assert (np.diff(idx) > 0).all() and idx[0] >= 0 and idx[-1] < n  # sorted, distinct, in range
    assert np.array_equal(idx, level_of_detail(n, m))                   # the same subset every time
    # Evenly thinned whatever the storage order: every tenth of the cloud keeps about a tenth of the subset.
    counts = np.bincount(idx * 10 // n, minlength=10)
    assert counts.min() > 0.9 * len(idx) / 10, counts
    # A stride in the stored order would alias with a periodic layout; a random keep does not.
    assert len(np.unique(np.diff(idx))) > 5


def test_the_overlay_holds_the_selected_points_the_subset_lacks():
    n = 10_000
    lod = level_of_detail(n, 2000)
    sel = np.arange(0, n, 7)
    add = missing_from(lod, sel, max_points=n)
    assert not np.isin(add, lod).any() and np.array_equal(np.union1d(add, np.intersect1d(sel, lod)), sel)
    assert len(missing_from(lod, sel, max_points=100)) <= 100          # a huge selection is thinned too
    assert np.array_equal(missing_from(np.zeros(0, np.int64), sel, n), sel)
    assert len(missing_from(lod, lod, n)) == 0


@pytest.mark.parametrize("mode,threshold", [("highlight", None), ("highlight", 0.3), ("rgb", None)])
def test_colours_of_the_drawn_subset_are_those_of_the_whole_cloud(mode, threshold):
    rng = np.random.default_rng(3)
    n = 5000
    rgb = rng.integers(0, 256, (n, 3)).astype(np.uint8)
    scores = rng.random(n).astype(np.float32)
    res = QueryResult("q", scores, 0.8, np.flatnonzero(scores >= 0.8), [])
    idx = level_of_detail(n, 700)
    whole = point_colors(rgb, res, mode, threshold)
    assert np.array_equal(point_colors(rgb, res, mode, threshold, indices=idx), whole[idx])


def test_heatmap_of_the_subset_spans_its_own_scores():
    scores = np.linspace(0, 1, 1000, dtype=np.float32)
    res = QueryResult("q", scores, 0.5, np.flatnonzero(scores >= 0.5), [])
    idx = np.arange(500, 1000)
    cols = point_colors(np.zeros((1000, 3), np.uint8), res, "heatmap", indices=idx)
    assert cols.shape == (500, 3) and not np.array_equal(cols[0], cols[-1])


def test_picking_takes_the_nearest_of_all_points_across_chunks(monkeypatch, tmp_path):
    from scipy.spatial import cKDTree

    from ovaf_app.render import testscene
    from ovaf_app.scene.store import SceneStore

    monkeypatch.setattr(gui_model, "PICK_CHUNK", 1000)  # several chunks, the nearest in any of them
    m = gui_model.SessionModel()
    m.store = SceneStore(testscene.make_scene(tmp_path / "scene", n_points=4321))
    xyz = m.store.cloud().xyz
    tree = cKDTree(xyz)
    lo, hi = xyz.min(0), xyz.max(0)
    for p in np.random.default_rng(5).uniform(lo - 0.1, hi + 0.1, (50, 3)):
        d, i = tree.query(p)
        got_i, got_d = m.nearest_point(p)
        assert got_i == i and abs(got_d - d) < 1e-5

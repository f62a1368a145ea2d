"""Query stage: thresholds, regions, grasp targets, exports, the engine on an oracle cache, and the CLI."""
from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

from conftest import rrd_contents
from ovaf_app.cli import main as cli_main
from ovaf_app.errors import InputError, OvafError
from ovaf_app.eval.oracle import make_scene, oracle_cache
from ovaf_app import native
from ovaf_app.field.features import FeatureCache, features_path_for
from ovaf_app.field.io import save_header_only_field
from ovaf_app.query import export
from ovaf_app.perception.text import TextEncoder
from ovaf_app.query.config import QueryConfig
from ovaf_app.query.engine import QueryEngine
from ovaf_app.query.grasp import FrameViews, grasp_target
from ovaf_app.query.intent import instrument_text, is_handover, names_a_thing, names_object, names_part
from ovaf_app.query.regions import (PART_MIN_POINTS, apart, best_part, cell_majority, find_regions, in_box,
                                    strong_regions)
from ovaf_app.query.result import Region
from ovaf_app.query.threshold import auto_threshold, histogram, prominent_peaks, select, sibling_threshold
from ovaf_app.scene.ply import read_ply
from ovaf_app.scene.store import SceneStore

ROOT = Path(__file__).resolve().parents[1]


# --- fixtures -------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def oracle(tmp_path_factory):
    """A tiny labelled scene, its oracle feature cache, and a field file with the cache beside it."""
    d = tmp_path_factory.mktemp("oracle")
    store = SceneStore(make_scene(d / "scene"))
    enc = TextEncoder.load(None)
    cache = oracle_cache(store, enc, noise=0.03)
    field = save_header_only_field(d / "oracle.ovaf", {"scene_fingerprint": store.fingerprint})
    cache.save(features_path_for(field))
    return store, cache, field


@pytest.fixture(scope="module")
def engine(oracle):
    store, cache, _ = oracle
    return QueryEngine.from_cache(store, cache)


def _bimodal(rng, n_bg=20000, n_fg=300, fg=0.8):
    return np.concatenate([rng.normal(0.2, 0.05, n_bg), rng.normal(fg, 0.02, n_fg)]).astype(np.float32)


# --- thresholds -----------------------------------------------------------------------------------
def test_threshold_last_prominent_peak_selects_the_high_bump():
    rng = np.random.default_rng(0)
    s = _bimodal(rng)
    sel = select(s)
    assert sel.mode == "auto"
    assert 0.45 < sel.threshold < 0.76          # below the bump, above the background
    fg = np.arange(20000, 20300)
    assert np.isin(fg, sel.indices).mean() > 0.95 and len(sel.indices) < 400
    # The reference's anchor: the peak centre keeps about the upper half of the bump.
    from ovaf_app.query.threshold import ThresholdConfig
    thr, mode = auto_threshold(s, ThresholdConfig(anchor="peak"))
    assert mode == "auto" and abs(thr - 0.8) < 0.03


def test_threshold_picks_the_last_of_several_peaks_and_ignores_tiny_spikes():
    rng = np.random.default_rng(1)
    s = np.concatenate([_bimodal(rng, fg=0.55), rng.normal(0.85, 0.015, 200), [0.99, 0.991]]).astype(np.float32)
    sel = select(s)
    assert sel.mode == "auto" and 0.6 < sel.threshold < 0.83
    assert 180 <= len(sel.indices) <= 230


def test_threshold_cuts_at_the_valley_next_to_the_answer_not_below_a_similar_neighbour():
    # Two parts' bumps of about the same height (the upper one slightly higher) above the background:
    # only the upper bump is selected (the prominence base of the upper peak lies below both).
    rng = np.random.default_rng(3)
    # A few stray points between the bumps and below them (the blends at part boundaries).
    s = np.concatenate([rng.normal(0.25, 0.02, 20000), rng.normal(0.5, 0.004, 180), rng.normal(0.62, 0.004, 200),
                        rng.uniform(0.53, 0.59, 6), rng.uniform(0.34, 0.47, 4)])
    sel = select(s.astype(np.float32))
    assert sel.mode == "auto" and 0.52 < sel.threshold < 0.6
    assert 200 <= len(sel.indices) <= 206


def test_threshold_without_peak_falls_back_to_quantile():
    s = np.random.default_rng(2).normal(0.3, 0.05, 50000).astype(np.float32)  # unimodal: no answer bump
    sel = select(s)
    assert sel.mode == "fallback"
    assert sel.threshold == pytest.approx(np.quantile(s, 0.99), abs=1e-4)
    assert 0.005 < len(sel.indices) / len(s) < 0.015


def test_fallback_selects_about_an_objects_size_on_a_large_scene():
    # 1 % of a floor's 1.2 M points would be a dozen objects' worth: the fallback keeps fallback_points.
    s = np.random.default_rng(4).normal(0.3, 0.05, 1_200_000).astype(np.float32)
    from dataclasses import replace

    from ovaf_app.query.threshold import ThresholdConfig
    cfg = ThresholdConfig()
    sel = select(s, cfg=cfg)
    assert sel.mode == "fallback"
    assert abs(len(sel.indices) - cfg.fallback_points) <= 2
    assert sel.threshold == pytest.approx(np.quantile(s, 1 - cfg.fallback_points / len(s)), abs=1e-4)
    uncapped = select(s, cfg=replace(cfg, fallback_points=0))
    assert 0.0099 < len(uncapped.indices) / len(s) < 0.0101


def test_long_score_vectors_find_the_exact_quantile_among_a_few_bins():
    """_quantile narrows long vectors to a histogram window; it must give np.quantile's value bit for bit, at the
    ends of the range, on ties, with non-finite scores, and where a window reaches either end."""
    from ovaf_app.query.threshold import QUANTILE_NARROW_MIN, _quantile

    rng = np.random.default_rng(4)
    n = QUANTILE_NARROW_MIN + 12_345
    smooth = rng.normal(0.3, 0.1, n).astype(np.float32)
    ties = np.round(smooth * 20) / 20                                  # few distinct values: ties across bins
    holes = smooth.copy()
    holes[::1001], holes[7], holes[8] = np.nan, np.inf, -np.inf
    skewed = np.concatenate([np.zeros(n - 50, np.float32), rng.random(50).astype(np.float32)])
    for s in (smooth, ties, holes, skewed):
        finite = s[np.isfinite(s)]
        for q in (0.0, 1e-6, 0.01, 0.5, 0.99, 0.999999, 1.0, float(rng.random())):
            assert _quantile(s, q) == float(np.quantile(finite, q)), q


def test_prominent_peaks_equal_scipy_find_peaks():
    """The threshold's own peak finder against scipy.signal.find_peaks: peaks and left bases, with plateaus
    (small integer counts), ties, edges and every prominence filter the threshold uses."""
    from scipy.signal import find_peaks

    rng = np.random.default_rng(0)
    cases = [np.zeros(5), np.array([0.0, 1, 1, 1, 0]), np.array([2.0, 1, 2]), np.array([0.0, 3, 1, 3, 0, 3, 3])]
    for t in range(3000):
        n = int(rng.integers(3, 140))
        cases.append(rng.integers(0, 6, n).astype(float) if t % 2 else np.log1p(np.abs(rng.normal(0, 50, n))))
    for i, x in enumerate(cases):
        pm = [0.0, 0.3, 1.0, 2.0][i % 4]
        ref, props = find_peaks(x, prominence=pm)
        got, bases = prominent_peaks(x, pm)
        np.testing.assert_array_equal(got, ref)
        np.testing.assert_array_equal(bases, props["left_bases"])


def test_grid_components_kernel_equals_the_numpy_reference():
    """The compiled cell-graph components give the reference's labels, numbered alike, on clustered, sparse,
    negative, single-cell and single-point selections; coordinates beyond the packing take the reference."""
    from ovaf_app.query.regions import cluster_labels

    if native.kernels() is None:
        pytest.skip("compiled kernels unavailable")
    rng = np.random.default_rng(8)
    blobs = np.concatenate([rng.normal(c, 0.02, (400, 3)) for c in rng.uniform(-1, 1, (12, 3))])
    cases = [blobs, rng.uniform(-3, 3, (5000, 3)), rng.uniform(0, 0.01, (50, 3)), np.array([[0.5, -0.2, 7.0]]),
             np.array([[0.0, 0, 0], [0.031, 0, 0], [0.062, 0.03, -0.03], [0.2, 0, 0]]),  # a chain, then a gap
             np.array([[0.0, 0, 0], [1e6, 0, 0]])]                                       # beyond the packing
    for pts in cases:
        for radius in (0.03, 0.011, 0.5):
            got, want = cluster_labels(pts, radius), cluster_labels(pts, radius, use_native=False)
            np.testing.assert_array_equal(got, want)
    assert cluster_labels(cases[4], 0.03).tolist() == [0, 0, 0, 1]


def test_histogram_kernel_equals_numpy_bincount():
    if native.kernels() is None:
        pytest.skip("compiled kernels unavailable")
    rng = np.random.default_rng(3)
    base = rng.normal(0.3, 0.1, 100_003).astype(np.float32)
    holes = base.copy()
    holes[::97] = np.nan
    holes[5], holes[6] = np.inf, -np.inf
    chunks = rng.normal(0.3, 0.1, 3 * (1 << 18) + 5).astype(np.float32)  # several of the kernel's chunks
    chunks[(1 << 18) - 1: (1 << 18) + 1] = np.nan, np.inf          # non-finite values at a chunk boundary
    chunks[-1] = 2.0                                              # the maximum in the last, ragged chunk
    cases = [base, holes, np.full(50, 0.25, np.float32), np.full(9, np.nan, np.float32), np.zeros(0, np.float32),
             np.array([0.1, 0.1, 0.9, 0.9], np.float32), rng.random(777).astype(np.float32) * 1e-7, chunks]
    for s in cases:
        for bins in (128, 7):
            c_fast, e_fast = histogram(s, bins)
            c_ref, e_ref = histogram(s, bins, use_native=False)
            np.testing.assert_array_equal(c_fast, c_ref)
            np.testing.assert_allclose(e_fast, e_ref, rtol=0, atol=1e-7)
    assert histogram(base, 128)[0].sum() == base.size


def test_threshold_constant_nan_and_empty_scores_never_crash():
    const = select(np.full(1000, 0.4, np.float32))
    assert const.mode == "fallback" and len(const.indices) == 0 and np.isfinite(const.threshold)
    nan = select(np.full(1000, np.nan, np.float32))
    assert len(nan.indices) == 0 and np.isfinite(nan.threshold)
    rng = np.random.default_rng(3)
    s = _bimodal(rng)
    s[::7] = np.nan
    sel = select(s)
    assert sel.mode == "auto" and not np.isnan(s[sel.indices]).any()
    assert len(select(np.zeros(0, np.float32)).indices) == 0


def test_manual_threshold_and_top_k_override():
    s = np.array([0.1, 0.9, 0.5, np.nan, 0.7, 0.3], np.float32)
    m = select(s, threshold=0.4)
    assert m.mode == "manual" and m.indices.tolist() == [1, 2, 4]
    k = select(s, top_k=2)
    assert k.mode == "top-k" and k.indices.tolist() == [1, 4] and k.threshold == pytest.approx(0.7)
    assert select(s, top_k=100).indices.tolist() == [0, 1, 2, 4, 5]  # NaN never selected


# --- regions and grasp targets ----------------------------------------------------------------------
def test_regions_split_separated_blobs_and_rank_by_score_mass():
    rng = np.random.default_rng(4)
    a = rng.uniform(0, 0.1, (400, 3))                        # big, moderately scored
    b = rng.uniform(0, 0.05, (100, 3)) + [1.0, 0, 0]         # small, highly scored
    noise = rng.uniform(-1, 2, (3, 3)) + [0, 5, 0]           # isolated outliers
    xyz = np.concatenate([a, b, noise]).astype(np.float32)
    scores = np.concatenate([np.full(400, 0.6), np.full(100, 0.9), np.full(3, 0.9)]).astype(np.float32)
    sel = np.arange(len(xyz))
    regions = find_regions(xyz, scores, sel, threshold=0.5, radius=0.03, min_points=5)
    assert len(regions) == 2                                  # outliers (< 5 points) dropped
    assert sorted(len(r.point_indices) for r in regions) == [100, 400]
    assert regions[0].score > regions[1].score
    assert len(regions[0].point_indices) == 400               # mass 400*0.1 > 100*0.4
    regions = find_regions(xyz, scores, sel, threshold=0.59, radius=0.03)
    assert len(regions[0].point_indices) == 100               # now the confident blob has more mass
    np.testing.assert_allclose(regions[0].centroid, b.mean(0), atol=1e-6)


def test_touching_instances_part_at_the_region_cell_and_the_engine_uses_its_config(oracle):
    """Two cupboard doors 3.5 cm apart: one region on the 3-voxel grid alone, two with the 1.5-voxel parting
    (the default); a speckled selection (every other point each way, 2 voxels apart) stays one region."""
    g = np.stack(np.meshgrid(np.arange(0, 0.4, 0.01), np.arange(0, 0.4, 0.01), indexing="ij"), -1).reshape(-1, 2)
    door = np.c_[g[:, 0] + 0.004, np.zeros(len(g)), g[:, 1]]  # off the cells' edges: no rounding decides
    xyz = np.concatenate([door, door + [0.39 + 0.035, 0, 0]]).astype(np.float32)
    scores = np.full(len(xyz), 0.8, np.float32)
    store, cache, _ = oracle
    voxel = store.voxel
    xyz *= voxel / 0.01  # the same layout in the scene's voxels
    even = (np.round(xyz[:, 0] / voxel) % 2 == 0) & (np.round(xyz[:, 2] / voxel) % 2 == 0)
    speckle = np.flatnonzero(even[:len(door)])  # one door, every other point each way
    counts = {}
    for cfg in (QueryConfig(), QueryConfig(region_split_voxels=0), QueryConfig(region_cell_voxels=1.5)):
        eng = QueryEngine.from_cache(store, cache, cfg)
        assert eng.region_cell == pytest.approx(max(cfg.region_cell_voxels * voxel, 0.0075))
        n = [len(find_regions(xyz, scores, sel, 0.5, radius=eng.region_cell, split_radius=eng.region_split))
             for sel in (np.arange(len(xyz)), speckle)]
        counts[(cfg.region_cell_voxels, cfg.region_split_voxels)] = n
    assert counts[(3.0, 1.5)] == [2, 1]  # the default: doors parted, speckle whole
    assert counts[(3.0, 0.0)] == [1, 1]  # no parting: one region over both doors
    assert counts[(1.5, 1.5)][0] == 2
    with pytest.raises(OvafError, match="region_cell_voxels"):
        QueryConfig(region_cell_voxels=0)
    with pytest.raises(OvafError, match="region_split_voxels"):
        QueryConfig(region_split_voxels=-1)


def test_parting_needs_pieces_that_are_instances():
    from ovaf_app.query.regions import split_labels

    coarse = np.zeros(100, np.int64)
    halves = np.r_[np.zeros(50), np.ones(50)].astype(np.int64)
    assert len(np.unique(split_labels(coarse, halves))) == 2
    crumbs = np.arange(100) // 4  # 25 pieces of 4 points: speckle
    assert len(np.unique(split_labels(coarse, crumbs))) == 1
    mostly = np.r_[np.zeros(45), np.ones(40), 2 + np.arange(15)].astype(np.int64)  # 85 % in two instances
    assert len(np.unique(split_labels(coarse, mostly))) == 17
    little = np.r_[np.zeros(45), np.ones(30), 2 + np.arange(25)].astype(np.int64)  # 75 %: below SPLIT_COVER
    assert len(np.unique(split_labels(coarse, little))) == 1
    two = np.r_[coarse, np.ones(100, np.int64)]  # components are parted on their own
    lab = split_labels(two, np.r_[halves, crumbs + 2])
    assert len(np.unique(lab[:100])) == 2 and len(np.unique(lab[100:])) == 1
    assert not set(lab[:100]) & set(lab[100:])


def test_instructions_answered_in_chunks_match_one_batch(engine, monkeypatch):
    from ovaf_app.query import engine as engine_mod

    texts = ["open the fridge", "pull the drawer handle", "open the door", "press the button", "pick up the mug",
             "open the cabinet", "turn the knob"]
    whole = engine.run(texts, keep_heads=True)
    monkeypatch.setattr(engine_mod, "RUN_CHUNK", 3)  # chunks of 3 and 4 (a tail of one joins the chunk before)
    parts = engine.run(texts, keep_heads=False)
    assert [r.query for r in parts] == texts
    for a, b in zip(whole, parts):
        # GEMMs of other widths may round the last bit differently (a half-precision cache's do not: DECISIONS)
        np.testing.assert_allclose(a.scores, b.scores, atol=1e-6)
        assert abs(a.threshold - b.threshold) < 1e-5
        differ = np.setxor1d(a.selected, b.selected)
        assert (np.abs(a.scores[differ] - a.threshold) < 1e-5).all()  # only points on the threshold may differ
        assert a.head_scores and not b.head_scores  # keep_heads=False leaves the per-head cosines out


def test_grasp_target_approach_opposes_normal_and_quaternion_matches_pose(oracle):
    # A thin vertical bar (a handle) on the plane y = 0, seen from -y: normals are -y.
    ys = np.zeros(60)
    xyz = np.stack([np.full(60, 0.5) + np.tile([0.0, 0.01], 30), ys, np.linspace(0.6, 1.2, 60)], 1).astype(np.float32)
    normals = np.tile([0.0, -1.0, 0.0], (60, 1)).astype(np.float32)
    scores = np.full(60, 0.8, np.float32)
    region = Region(np.arange(60), 1.0, xyz.mean(0), xyz.max(0) - xyz.min(0))
    store = oracle[0]
    t = grasp_target(region, xyz, normals, scores, 0.5, FrameViews.from_records(store.frame_records), "pull", "hook_pull")
    np.testing.assert_allclose(t.approach, [0, 1, 0], atol=1e-6)   # into the surface, against the normal
    R = t.pose[:3, :3]
    np.testing.assert_allclose(R.T @ R, np.eye(3), atol=1e-9)
    assert np.linalg.det(R) == pytest.approx(1.0)
    np.testing.assert_allclose(Rotation.from_quat(t.quaternion_xyzw).as_matrix(), R, atol=1e-9)
    np.testing.assert_allclose(t.pose[:3, 3], t.position)
    assert abs(R[:, 0] @ [1, 0, 0]) > 0.99                          # closes across the bar, not along it
    assert 0.01 <= t.width < 0.05
    assert t.frame_id == 0                                          # the camera in front of x = 0.3..0.5
    assert t.affordance == "pull" and t.scenefun3d_label == "hook_pull"


def test_contact_point_stays_on_the_heavier_of_two_parts_in_one_region():
    from ovaf_app.query.grasp import weighted_geometric_median

    # One region: a knob (4 x 4 cm, 100 points), a button pad 8 cm beside it (60 points) and the door between
    # them, just above the threshold. The weighted mean falls on the door, the median on the knob.
    kx, kz = np.meshgrid(np.linspace(0.48, 0.52, 10), np.linspace(0.73, 0.77, 10))
    knob = np.stack([kx.ravel(), np.zeros(100), kz.ravel()], 1)
    gx, gz = np.meshgrid(np.linspace(0.575, 0.59, 6), np.linspace(0.73, 0.775, 10))
    pad = np.stack([gx.ravel(), np.zeros(60), gz.ravel()], 1)
    dx, dz = np.meshgrid(np.arange(0.53, 0.57, 0.01), np.arange(0.72, 0.78, 0.01))
    door = np.stack([dx.ravel(), np.zeros(dx.size), dz.ravel()], 1)
    xyz = np.concatenate([knob, pad, door]).astype(np.float32)
    scores = np.concatenate([np.full(len(knob) + len(pad), 0.8), np.full(len(door), 0.5001)]).astype(np.float32)
    normals = np.tile([0.0, -1.0, 0.0], (len(xyz), 1)).astype(np.float32)
    region = Region(np.arange(len(xyz)), 1.0, xyz.mean(0), xyz.max(0) - xyz.min(0))
    w = scores.astype(np.float64) - 0.5
    mean = (xyz * w[:, None]).sum(0) / w.sum()
    assert np.argmin(((xyz - mean) ** 2).sum(1)) >= len(knob) + len(pad)  # the mean's nearest point: the door
    t = grasp_target(region, xyz, normals, scores, 0.5, None)
    assert np.min(np.abs(knob - t.position).sum(1)) < 1e-6                  # the median's: on the knob
    # It minimises the weighted sum of distances (reference: the mean, every input point, small steps around it).
    rng = np.random.default_rng(0)
    p, w = rng.normal(size=(500, 3)) * [1.0, 0.3, 0.1], rng.uniform(0.1, 1.0, 500)
    cost = lambda c: float((w * np.linalg.norm(p - c, axis=1)).sum())
    c = weighted_geometric_median(p, w)
    assert cost(c) <= cost((p * w[:, None]).sum(0) / w.sum()) and cost(c) <= min(cost(q) for q in p)
    assert cost(c) <= min(cost(c + d) for d in np.r_[np.eye(3), -np.eye(3)] * 1e-3) + 1e-6


# --- engine on the oracle --------------------------------------------------------------------------
def test_engine_oracle_end_to_end(oracle, engine):
    store, _, _ = oracle
    pid = store.gt_part_ids()
    queries = store.queries()
    results = engine.run([q["text"] for q in queries])
    assert [r.query for r in results] == [q["text"] for q in queries]
    for r, q in zip(results, queries):
        assert r.scores.shape == (len(pid),) and r.scores.dtype == np.float32
        truth = np.isin(pid, q["targets"])
        sel = np.zeros(len(pid), bool)
        sel[r.selected] = True
        iou = (sel & truth).sum() / (sel | truth).sum()
        assert iou > 0.8, (q["text"], r.mode, iou)
        assert r.regions and truth[r.regions[0].point_indices].mean() > 0.5
        t = r.regions[0].target
        assert t is not None and t.frame_id is not None and t.affordance
        assert set(r.timing_ms) >= {"encode", "similarity", "threshold", "regions", "targets", "total"}
    # The handle query names its region with a pulling affordance from the knowledge / label texts.
    handle = results[1].regions[0].target
    assert handle.scenefun3d_label in ("hook_pull", "pinch_pull")


def test_engine_weights_and_single_head(oracle):
    store, cache, _ = oracle
    only_aff = QueryEngine.from_cache(store, cache, QueryConfig(visual_weight=0.0))
    assert list(only_aff.weights) == ["affordance"]
    r = only_aff.run(["pull the handle of the refrigerator"], keep_heads=True)[0]
    np.testing.assert_allclose(r.scores, r.head_scores["affordance"], atol=1e-6)
    engine = QueryEngine.from_cache(store, cache)
    texts = ["pull the handle of the refrigerator", "open the fridge door", "turn on the light"]
    for batch in (texts[:1], texts):  # the kernel's mat-vec and torch's GEMM
        kept = engine.run(batch, keep_heads=True)
        for both, fused in zip(kept, engine.run(batch)):
            want = (both.head_scores["visual"] + 2 * both.head_scores["affordance"]) / 3
            np.testing.assert_allclose(both.scores, want, atol=1e-5)
            # without the per-head arrays each head's weighted cosines are added into the scores directly
            assert not fused.head_scores
            np.testing.assert_allclose(fused.scores, want, atol=1e-5)
    first, second = (engine.run(["open the fridge door"])[0] for _ in range(2))
    assert not np.shares_memory(first.scores, second.scores)  # one answer's scores outlive the next answer
    np.testing.assert_array_equal(first.scores, second.scores)


def test_engine_averages_the_field_with_its_stored_observations(oracle):
    """Per head: (1 - w) * the field's cosine + w * the observations' cosine, from one concatenated mat-vec; the
    field's cosine alone where nothing was observed."""
    from ovaf_app.field.features import FeatureCache, HeadFeatures
    from ovaf_app.field.observed import observed_name

    store, cache, _ = oracle
    obs = oracle_cache(store, TextEncoder.load(None), noise=0.08, seed=1, rank=16)  # another basis and rank
    both = FeatureCache({**cache.heads, **{observed_name(h): hf for h, hf in obs.heads.items()}}, dict(cache.meta))
    texts = ["pull the handle of the refrigerator", "open the fridge door", "turn on the light"]
    _, field_only, _ = QueryEngine.from_cache(store, cache).scores(texts)
    _, observed_only, _ = QueryEngine.from_cache(store, obs).scores(texts)
    for w in (0.0, 0.3, 1.0):
        eng = QueryEngine.from_cache(store, both, QueryConfig(observed_weight=w))
        for batch in (texts[:1], texts[:2], texts):              # the kernel (1-2 queries) and torch's GEMM
            _, heads, _ = eng.scores(batch)
            for h in ("visual", "affordance"):
                want = (1 - w) * field_only[h][:, :len(batch)] + w * observed_only[h][:, :len(batch)]
                np.testing.assert_allclose(heads[h], want, atol=2e-3)
    # Points no label reached (zero observation rows; no segment prior to fill them in) score the field alone
    # below w = 1, and 0 at w = 1 (the observations alone).
    x = store.cloud().xyz[:, 0]
    empty = torch.as_tensor(x < np.median(x))
    holes = {observed_name(h): HeadFeatures(hf.basis, torch.where(empty[:, None], 0, hf.coef))
             for h, hf in obs.heads.items()}
    plain = QueryConfig(segment_alpha=0.0)
    _, field_only, _ = QueryEngine.from_cache(store, cache, plain).scores(texts)
    _, observed_only, _ = QueryEngine.from_cache(store, obs, plain).scores(texts)
    for w in (0.3, 0.5, 1.0):
        eng = QueryEngine.from_cache(store, FeatureCache({**cache.heads, **holes}, dict(cache.meta)),
                                     QueryConfig(observed_weight=w, segment_alpha=0.0))
        _, heads, _ = eng.scores(texts)
        for h in ("visual", "affordance"):
            want = (1 - w) * field_only[h] + w * observed_only[h]
            want[empty.numpy()] = field_only[h][empty.numpy()] if w < 1 else 0.0
            np.testing.assert_allclose(heads[h], want, atol=2e-3)
    res = QueryEngine.from_cache(store, both).run(texts[:1])[0]   # naming regions works on the wider rows too
    assert res.regions and res.regions[0].target.affordance
    assert set(QueryEngine.from_cache(store, both).cache.heads) == {"visual", "affordance"}
    with pytest.raises(OvafError, match="observed_weight must be in 0..1"):
        QueryEngine.from_cache(store, both, QueryConfig(observed_weight=1.5))


def test_engine_scores_equal_with_and_without_the_compiled_mat_vec(oracle):
    store, cache, _ = oracle
    fast = QueryEngine.from_cache(store, cache)
    if fast._kernels is None:
        pytest.skip("compiled kernels unavailable")
    plain = QueryEngine.from_cache(store, cache)
    plain._kernels = None                            # torch's float32 mat-vec / GEMM, the reference
    texts = ["pull the handle of the refrigerator", "open the fridge door"]
    for batch in (texts[:1], texts):                 # one and two queries take the kernel
        a, ha, _ = fast.scores(batch)
        b, hb, _ = plain.scores(batch)
        np.testing.assert_allclose(a, b, atol=1e-5)
        for h in hb:
            np.testing.assert_allclose(ha[h], hb[h], atol=1e-5)
    r, s = fast.run(texts[:1])[0], plain.run(texts[:1])[0]
    np.testing.assert_array_equal(r.selected, s.selected)


def test_engine_describe_point_and_bad_input(oracle, engine):
    store, cache, _ = oracle
    pid = store.gt_part_ids()
    desc = engine.describe_point(int(np.flatnonzero(pid == 1)[0]), k=3)
    assert len(desc) == 3 and desc[0][1] >= desc[1][1] >= desc[2][1]
    assert "handle" in desc[0][0] or "pull" in desc[0][0]
    for bad in ([], [""], ["   "], ["x" * 10_000], ["caf\udcc3"]):
        with pytest.raises(OvafError):
            engine.run(bad)
    with pytest.raises(OvafError):
        engine.describe_point(len(pid))
    other = cache.__class__(cache.heads, {**cache.meta, "scene_fingerprint": "0000000000000000"})
    with pytest.raises(InputError, match="another scene"):
        QueryEngine.from_cache(store, other)


# --- exports ---------------------------------------------------------------------------------------
def test_exports_round_trip_and_refuse_overwrite(tmp_path, oracle, engine):
    store, _, _ = oracle
    res = engine.run(["pull the handle of the refrigerator", "give me the knife"])
    ply = export.write_region_ply(tmp_path / "r.ply", store, res[0])
    cols = read_ply(ply)
    n = len(store.cloud())
    assert len(cols["x"]) == n
    np.testing.assert_allclose(cols["score"], res[0].scores, atol=1e-7)
    assert np.flatnonzero(cols["highlight"]).tolist() == res[0].selected.tolist()
    assert set(np.unique(cols["region"][res[0].regions[0].point_indices])) == {1}
    only = read_ply(export.write_region_only_ply(tmp_path / "r.region.ply", store, res[0]))
    assert only["index"].tolist() == res[0].selected.tolist()
    np.testing.assert_allclose(only["x"], store.cloud().xyz[res[0].selected, 0])

    mask = export.write_scenefun3d_mask(tmp_path / "m.txt", res[0])
    assert [int(x) for x in mask.read_text().split()] == res[0].selected.tolist()
    # A selection of several regions: the mask is the whole selection, `region=k` that region alone.
    low = float(np.quantile(res[0].scores[np.isfinite(res[0].scores)], 0.7))
    several = engine.run(["pull the handle of the refrigerator"], threshold=low)[0]
    assert len(several.regions) > 1
    m_all = export.write_scenefun3d_mask(tmp_path / "m-all.txt", several)
    assert [int(x) for x in m_all.read_text().split()] == several.selected.tolist()
    m_one = export.write_scenefun3d_mask(tmp_path / "m-one.txt", several, region=1)
    assert [int(x) for x in m_one.read_text().split()] == several.regions[1].point_indices.tolist()

    tj = json.loads(export.write_targets_json(tmp_path / "t.json", res, store).read_text())
    assert "axis_convention" in tj and tj["scene_fingerprint"] == store.fingerprint
    t0 = tj["queries"][0]["targets"][0]
    np.testing.assert_allclose(np.array(t0["pose"])[:3, 3], t0["position"])

    g = np.load(export.write_graspnet_npy(tmp_path / "g.npy", res))
    assert g.shape == (sum(len(r.targets) for r in res), 17)
    rows = [(r.target, rank) for q in res for rank, r in enumerate(q.regions) if r.target is not None]
    assert len(rows) == len(g) > 1
    for row, (t, rank) in zip(g, rows):
        R_gn = row[4:13].reshape(3, 3)
        np.testing.assert_allclose(R_gn.T @ R_gn, np.eye(3), atol=1e-9)      # a rotation ...
        assert np.linalg.det(R_gn) == pytest.approx(1.0, abs=1e-9)           # ... not a reflection
        pose = np.asarray(t.pose)
        np.testing.assert_allclose(R_gn[:, 0], t.approach, atol=1e-9)        # GraspNet x = approach = our z
        np.testing.assert_allclose(R_gn[:, 0], pose[:3, 2], atol=1e-9)
        np.testing.assert_allclose(R_gn[:, 1], pose[:3, 0], atol=1e-9)       # GraspNet y = closing = our x
        np.testing.assert_allclose(row[13:16], t.position)
        assert row[0] == pytest.approx(t.score) and row[1] == pytest.approx(t.width) and row[16] == rank

    before = mask.read_text()
    with pytest.raises(OvafError, match="already exists"):
        export.write_scenefun3d_mask(mask, res[1])
    assert mask.read_text() == before
    export.write_scenefun3d_mask(mask, res[1], force=True)
    assert mask.read_text() != before
    assert not list(tmp_path.glob(".*tmp*")), "temp files left behind"


# --- CLI -------------------------------------------------------------------------------------------
def test_cli_query_writes_exact_json_schema_and_per_query_files(tmp_path, oracle, capsys):
    store, _, field = oracle
    out = tmp_path / "res.json"
    argv = ["query", str(store.path), "--field", str(field), "--text", "open the fridge", "--text", "give me the knife",
            "--json", str(out), "--ply", str(tmp_path / "q.ply"), "--targets", str(tmp_path / "t.json"),
            "--mask", str(tmp_path / "m.txt"), "--graspnet", str(tmp_path / "g.npy"), "--rerun", str(tmp_path / "q.rrd")]
    assert cli_main(argv) == 0
    doc = json.loads(out.read_text())
    assert set(doc) == {"results"} and len(doc["results"]) == 2
    n = len(store.cloud())
    for r in doc["results"]:
        assert set(r) == {"query", "threshold", "point_indices", "clusters", "targets", "timing_ms"}
        assert isinstance(r["query"], str) and isinstance(r["threshold"], float)
        assert all(isinstance(i, int) and 0 <= i < n for i in r["point_indices"])
        assert r["clusters"] and all({"point_indices", "score"} <= set(c) for c in r["clusters"])
        scores = [c["score"] for c in r["clusters"]]
        assert scores == sorted(scores, reverse=True)
        assert set(sum((c["point_indices"] for c in r["clusters"]), [])) <= set(r["point_indices"])
        assert r["targets"] and {"position", "approach", "pose", "quaternion_xyzw", "width", "frame_id"} <= set(r["targets"][0])
        assert all(isinstance(v, float) for v in r["timing_ms"].values())
    names = sorted(p.name for p in tmp_path.iterdir())
    assert "q-01-open-the-fridge.ply" in names and "q-02-give-me-the-knife.region.ply" in names
    assert "m-01-open-the-fridge.txt" in names and "q.rrd" in names and (tmp_path / "q.rrd").stat().st_size > 1000
    from ovaf_app import rerun_tree as tree

    got = rrd_contents(tmp_path / "q.rrd")
    q = tree.query_slug("give me the knife", 1)
    for entity, component in ((tree.CLOUD, "Points3D:positions"), (tree.query_entity(q, tree.SCORES), "Points3D:colors"),
                              (tree.query_entity(q, tree.REGIONS) + "/0/points", "Points3D:class_ids"),
                              (tree.query_entity(q, tree.TARGETS), "Arrows3D:vectors")):
        assert component in got.get("/" + entity, set()), (entity, sorted(got))
    # Second run without --force: refused before anything is written, files untouched.
    stamp = out.stat().st_mtime_ns
    assert cli_main(argv) == 2
    assert out.stat().st_mtime_ns == stamp
    assert cli_main(argv + ["--force"]) == 0


@pytest.mark.parametrize("text", ["", "   ", "x" * 10_000])
def test_cli_query_bad_text_one_line_exit_2_no_output(tmp_path, oracle, capsys, text):
    store, _, field = oracle
    out = tmp_path / "o.json"
    rc = cli_main(["query", str(store.path), "--field", str(field), "--text", text, "--json", str(out)])
    err = capsys.readouterr().err
    assert rc == 2 and len(err.strip().splitlines()) == 1 and "Traceback" not in err
    assert not out.exists() and list(tmp_path.iterdir()) == []


def test_cli_query_output_that_cannot_be_created_is_refused_before_any_work(tmp_path, oracle, capsys):
    store, _, field = oracle
    blocker = tmp_path / "a-file"
    blocker.write_text("x")
    for flag in ("--json", "--ply", "--targets"):
        rc = cli_main(["query", str(store.path), "--field", str(field), "--text", "open the door", flag,
                       str(blocker / "out")])
        err = capsys.readouterr().err
        assert rc == 2 and len(err.strip().splitlines()) == 1 and str(blocker / "out") in err, err
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a-file"]


def test_cli_query_missing_or_mismatched_field(tmp_path, oracle, capsys):
    store, cache, _ = oracle
    rc = cli_main(["query", str(store.path), "--field", str(tmp_path / "none.ovaf"), "--text", "a", "--json",
                   str(tmp_path / "o.json")])
    err = capsys.readouterr().err
    assert rc == 2 and "none.ovaf" in err and len(err.strip().splitlines()) == 1
    other = cache.__class__(cache.heads, {**cache.meta, "scene_fingerprint": "ffffffffffffffff"})
    field = save_header_only_field(tmp_path / "other.ovaf", {"scene_fingerprint": store.fingerprint})
    other.save(features_path_for(field))
    rc = cli_main(["query", str(store.path), "--field", str(field), "--text", "a", "--json", str(tmp_path / "o.json")])
    err = capsys.readouterr().err
    assert rc == 2 and "other.features.safetensors" in err and len(err.strip().splitlines()) == 1
    # A field of another scene, or a truncated field file, is refused although its cache would answer.
    good = tmp_path / "good.ovaf"
    cache.save(features_path_for(good))
    for fingerprint, cut in (("ffffffffffffffff", False), (store.fingerprint, True)):
        save_header_only_field(good, {"scene_fingerprint": fingerprint})
        if cut:
            good.write_bytes(good.read_bytes()[:-2])
        rc = cli_main(["query", str(store.path), "--field", str(good), "--text", "a", "--json", str(tmp_path / "o.json")])
        err = capsys.readouterr().err
        assert rc == 2 and "good.ovaf" in err and len(err.strip().splitlines()) == 1, err
    assert not (tmp_path / "o.json").exists()


def test_cli_query_non_utf8_argv_subprocess(tmp_path, oracle):
    store, _, field = oracle
    out = tmp_path / "o.json"
    cmd = [sys.executable.encode(), str(ROOT / "app.py").encode(), b"query", str(store.path).encode(), b"--field",
           str(field).encode(), b"--text", b"open the \xff\xfe fridge", b"--json", str(out).encode()]
    proc = subprocess.run(cmd, capture_output=True, timeout=120)
    err = proc.stderr.decode("utf-8", "replace")
    assert proc.returncode == 2, err
    assert len(err.strip().splitlines()) == 1 and "UTF-8" in err and "Traceback" not in err
    assert not out.exists()


def test_threshold_finds_a_tiny_part_in_a_large_cloud():
    """A 30-point bump (a light switch in a 380k-point kitchen) above a broad background is the answer."""
    rng = np.random.default_rng(7)
    s = np.concatenate([rng.normal(0.15, 0.06, 300_000), rng.normal(0.32, 0.02, 10_000),
                        rng.normal(0.67, 0.004, 30)]).astype(np.float32)
    sel = select(s)
    assert sel.mode == "auto" and 0.4 < sel.threshold < 0.66
    assert np.isin(np.arange(310_000, 310_030), sel.indices).all() and len(sel.indices) <= 40


def test_parting_the_kept_components_gives_what_parting_every_one_gives():
    """part_kept labels only the components the kept regions come from at the finer grid; the kept regions
    (points and masses) are those of the reference that parts every component."""
    from ovaf_app.query.regions import _kept, cluster_labels, part_kept, split_labels

    rng = np.random.default_rng(3)
    for trial in range(6):
        blobs = []
        for _ in range(25):  # patches of a 1 cm grid, some of them two touching instances 3 cm apart
            n = int(rng.integers(4, 14))
            g = np.stack(np.meshgrid(np.arange(n), np.arange(n), indexing="ij"), -1).reshape(-1, 2) * 0.01
            p = np.c_[g, np.zeros(len(g))] + rng.uniform(0, 3, 3).round(2) + 0.004
            if rng.random() < 0.5:
                p = np.r_[p, p + [n * 0.01 + 0.025, 0, 0]]
            blobs.append(p[rng.random(len(p)) < 0.8])  # with holes
        pts = np.concatenate(blobs)
        w = rng.random(len(pts)) + 1e-3
        coarse = cluster_labels(pts, 0.03)
        for max_regions in (1, 3, 10):
            ref = split_labels(coarse, cluster_labels(pts, 0.015))
            fast = part_kept(pts, coarse, w, 0.015, 5, max_regions)
            a, ma, _ = _kept(ref, w, 5, max_regions)
            b, mb, _ = _kept(fast, w, 5, max_regions)
            assert np.allclose(ma[a], mb[b]), (trial, max_regions)
            assert [sorted(np.flatnonzero(ref == i)) for i in a] == [sorted(np.flatnonzero(fast == i)) for i in b]


def test_best_part_keeps_the_decoded_part_with_the_highest_mean_score():
    rng = np.random.default_rng(0)
    parts = np.repeat([7, 3, 9], [500, 60, 5])           # front, handle, a few stray points
    scores = np.concatenate([rng.normal(0.66, 0.004, 500), rng.normal(0.68, 0.004, 60), np.full(5, 0.9)])
    keep = best_part(parts, scores)
    np.testing.assert_array_equal(keep, parts == 3)      # the handle; the 5 strays are below PART_MIN_POINTS
    assert best_part(np.full(100, 4), scores[:100]) is None          # one part: whole
    assert best_part(parts[500:], scores[500:], min_points=100) is None  # no part large enough: whole
    small = np.repeat([1, 2], [PART_MIN_POINTS, PART_MIN_POINTS - 1])
    np.testing.assert_array_equal(best_part(small, np.linspace(0, 1, len(small))), small == 1)
    tie = best_part(np.repeat([5, 2], 30), np.full(60, 0.5))
    np.testing.assert_array_equal(tie, np.repeat([5, 2], 30) == 2)  # ties: the lower label
    assert best_part(np.zeros(0, np.int64), np.zeros(0)) is None


def test_weak_regions_leave_the_answer_by_mean_score_excess():
    """A door panel just above the threshold outweighs its handle in score mass; by mean excess the handle
    stands out and the panel leaves. Two burners of about the same excess both stay; a speck of a few points
    is not the reference."""
    rng = np.random.default_rng(1)
    g = np.stack(np.meshgrid(np.arange(60), np.arange(40)), -1).reshape(-1, 2) * 0.01
    panel = np.c_[g, np.zeros(len(g))]
    handle = np.c_[np.stack(np.meshgrid(np.arange(12), np.arange(3)), -1).reshape(-1, 2) * 0.01, np.zeros(36)] + [0.8, 0, 0]
    burner = np.c_[np.stack(np.meshgrid(np.arange(8), np.arange(8)), -1).reshape(-1, 2) * 0.01, np.zeros(64)]
    speck = np.c_[np.arange(6) * 0.01, np.zeros((6, 2))] + [0, 1.0, 0]
    xyz = np.concatenate([panel, handle, burner + [0, 0.6, 0], burner + [0.2, 0.6, 0], speck])
    n = [len(panel), len(handle), 64, 64, 6]
    level = [0.52, 0.60, 0.595, 0.59, 0.9]                 # threshold 0.5
    scores = np.concatenate([rng.normal(v, 0.002, k) for v, k in zip(level, n)]).astype(np.float32)
    regions = find_regions(xyz, scores, np.arange(len(xyz)), 0.5, radius=0.015)
    assert len(regions) == 5 and len(regions[0].point_indices) == n[0]  # the panel first by mass
    kept = strong_regions(regions, 0.5)
    assert sorted(len(r.point_indices) for r in kept) == [6, 36, 64, 64]
    assert [r.score for r in kept] == sorted((r.score for r in kept), reverse=True)  # order kept
    assert len(strong_regions(regions, 0.0)) == 5 and strong_regions(regions[:1], 0.9) == regions[:1]
    # Without the handle and burners, the panel is the best of the regions that are large enough: it stays.
    assert [len(r.point_indices) for r in strong_regions([regions[0], regions[-1]], 0.5)] == [n[0], 6]
    with pytest.raises(OvafError, match="weak_region_share"):
        QueryConfig(weak_region_share=1.5)


def _designed_cosines(store, text: str, cos: np.ndarray, descriptions: list[str] | None = None,
                      parts: bool = False) -> FeatureCache:
    """A cache whose features have exactly cosine `cos` (N,) with `text`'s embedding (both heads), the rest of
    each feature along its part's description (`descriptions` per part id, default the labels'), so each part
    decodes to that description; `parts`: the labels also record each description's (object, part)."""
    enc = TextEncoder.load(None)
    q = enc.encode([text])[0]
    q = q / np.linalg.norm(q)
    pid = store.gt_part_ids()
    descriptions = descriptions or [p["description"] for p in store.gt_parts()]
    own = enc.encode(descriptions + ["a plain wall"])[np.where(pid >= 0, pid, -1)]
    e = own - (own @ q)[:, None] * q
    e /= np.linalg.norm(e, axis=1, keepdims=True)
    f = (cos[:, None] * q + np.sqrt(1 - cos ** 2)[:, None] * e).astype(np.float32)
    meta = {"scene_fingerprint": store.fingerprint, "text_encoder": enc.name, "visual_encoder": f"text:{enc.name}",
            "field_variant": "oracle", "aff_texts": list(dict.fromkeys(descriptions))}
    if parts:
        info = {d: {"object": p["object"], "part": p["part"]} for d, p in zip(descriptions, store.gt_parts())}
        meta["aff_info"] = [info[d] for d in meta["aff_texts"]]
    return FeatureCache.from_dense({"affordance": f, "visual": f}, meta, rank=16)


def _scored_alike(store, ids: list[int], seed: int) -> np.ndarray:
    """(N,) cosines: parts `ids` at 0.67-0.71 (one bump above the threshold), the rest at 0.0-0.3."""
    pid = store.gt_part_ids()
    rng = np.random.default_rng(seed)
    return np.where(np.isin(pid, ids), rng.uniform(0.67, 0.71, len(pid)), rng.uniform(0.0, 0.3, len(pid)))


def test_engine_drops_a_weak_door_region_beside_a_strong_handle(oracle):
    """Fridge door cosines 0.45-0.60 and its handle's 0.60-0.72 form one bump above the background: the
    threshold takes both as two regions, the door first by mass; the weak-region rule leaves the handle.
    A weak region that is the same part as a strong one (another instance) stays."""
    store, _, _ = oracle
    pid = store.gt_part_ids()
    rng = np.random.default_rng(0)
    cos = np.where(pid == 0, rng.uniform(0.45, 0.60, len(pid)),
                   np.where(pid == 1, rng.uniform(0.60, 0.72, len(pid)), rng.uniform(0.0, 0.3, len(pid))))
    for text, handover in (("pull the handle of the refrigerator", False), ("give me the refrigerator handle", True)):
        cache = _designed_cosines(store, text, cos)
        got = {}
        for share in (0.0, 0.5):
            cfg = QueryConfig(segment_alpha=0, refine_parts=False, weak_region_share=share)
            got[share] = QueryEngine.from_cache(store, cache, cfg).run([text])[0]
            assert got[share].mode == "auto"
        kept, dropped = got[0.0], got[0.5]
        assert set(np.unique(pid[kept.selected])) == {0, 1} and len(kept.regions) == 2
        if handover:  # a hand-over keeps every region
            np.testing.assert_array_equal(dropped.selected, kept.selected)
        else:
            np.testing.assert_array_equal(dropped.selected, np.flatnonzero(pid == 1))
            assert len(dropped.regions) == 1 and set(np.unique(pid[dropped.regions[0].point_indices])) == {1}
    # The door's features along the handle's description, as a second handle's would be: a weaker instance
    # of the same part, kept.
    text = "pull the handle of the refrigerator"
    desc = [p["description"] for p in store.gt_parts()]
    desc[0] = desc[1]
    eng = QueryEngine.from_cache(store, _designed_cosines(store, text, cos, desc),
                                 QueryConfig(segment_alpha=0, refine_parts=False))
    both = eng.run([text])[0]
    assert set(np.unique(pid[both.selected])) == {0, 1} and len(both.regions) == 2


def test_engine_parts_a_named_things_region_into_its_decoded_parts(oracle):
    """"the refrigerator" names a thing. The fridge door is one region at one level of cosines, its left half
    decoding to the door's description and its right half to the handle's: it stays selected whole and is
    parted into two regions, one per decoded part. Without part refinement it stays one region; the
    selection is the same either way."""
    store, _, _ = oracle
    pid = store.gt_part_ids()
    xyz = store.cloud().xyz
    door = pid == 0
    right = door & (xyz[:, 0] > np.median(xyz[door, 0]))
    rng = np.random.default_rng(2)
    cos = np.where(door, rng.uniform(0.55, 0.65, len(pid)), rng.uniform(0.0, 0.3, len(pid)))
    text = "the refrigerator"
    assert names_a_thing(text)
    enc = TextEncoder.load(None)
    q = enc.encode([text])[0]
    q = q / np.linalg.norm(q)
    descriptions = [p["description"] for p in store.gt_parts()]
    own = enc.encode(descriptions + ["a plain wall"])[np.where(right, 1, np.where(pid >= 0, pid, -1))]
    e = own - (own @ q)[:, None] * q
    e /= np.linalg.norm(e, axis=1, keepdims=True)
    f = (cos[:, None] * q + np.sqrt(1 - cos ** 2)[:, None] * e).astype(np.float32)
    meta = {"scene_fingerprint": store.fingerprint, "text_encoder": enc.name, "visual_encoder": f"text:{enc.name}",
            "field_variant": "oracle", "aff_texts": list(dict.fromkeys(descriptions))}
    cache = FeatureCache.from_dense({"affordance": f, "visual": f}, meta, rank=16)
    whole = QueryEngine.from_cache(store, cache, QueryConfig(segment_alpha=0, refine_parts=False)).run([text])[0]
    parted = QueryEngine.from_cache(store, cache, QueryConfig(segment_alpha=0)).run([text])[0]
    assert whole.mode == parted.mode == "auto"
    np.testing.assert_array_equal(parted.selected, whole.selected)
    np.testing.assert_array_equal(whole.selected, np.flatnonzero(door))
    assert len(whole.regions) == 1 and len(parted.regions) == 2
    halves = [set(r.point_indices.tolist()) for r in parted.regions]
    assert sorted(halves, key=min) == sorted([set(np.flatnonzero(door & ~right)), set(np.flatnonzero(right))], key=min)
    assert parted.regions[0].score >= parted.regions[1].score


def test_engine_adds_further_instances_of_the_answers_part_below_its_threshold(oracle):
    """The knife handle's cosines 0.67-0.71 are the answer's bump; the mug handle, whose features decode to the
    knife handle's description (another instance of that part), and the tap handle (its own part) score
    0.55-0.58, below the threshold but above the lower one. The mug handle joins as a second region, the
    tap handle does not; the knife handle's own rim (half of it) at 0.55-0.58 stays out, joined to the
    selection. sibling_share = 1 keeps the knife handle alone."""
    store, _, _ = oracle
    pid = store.gt_part_ids()
    xyz = store.cloud().xyz
    rng = np.random.default_rng(3)
    rim = (pid == 3) & (xyz[:, 0] > 1.655)
    cos = np.where(pid == 3, rng.uniform(0.67, 0.71, len(pid)), rng.uniform(0.0, 0.3, len(pid)))
    cos = np.where(np.isin(pid, [2, 4]) | rim, rng.uniform(0.55, 0.58, len(pid)), cos)
    text = "cut the bread with the knife"
    desc = [p["description"] for p in store.gt_parts()]
    desc[4] = desc[3]
    cache = _designed_cosines(store, text, cos, desc)
    got = {}
    for share in (1.0, 0.8):
        cfg = QueryConfig(segment_alpha=0, sibling_share=share)
        got[share] = QueryEngine.from_cache(store, cache, cfg).run([text])[0]
        assert got[share].mode == "auto" and 0.58 < got[share].threshold < 0.66
    alone, more = got[1.0], got[0.8]
    knife = np.flatnonzero((pid == 3) & ~rim)
    np.testing.assert_array_equal(alone.selected, knife)
    assert len(alone.regions) == 1
    np.testing.assert_array_equal(more.selected, np.union1d(knife, np.flatnonzero(pid == 4)))
    assert [set(np.unique(pid[r.point_indices])) for r in more.regions] == [{3}, {4}]
    assert all(r.target is not None for r in more.regions)
    with pytest.raises(OvafError, match="sibling_share"):
        QueryConfig(sibling_share=-0.1)


def test_points_beyond_the_listed_regions_stay_only_where_they_decode_to_a_listed_part(oracle):
    """The tap, knife and mug handles score alike (one bump above the threshold), the mug handle's features
    along the tap handle's description (another instance of that part). With one region listed (the tap
    handle, the largest by score mass), the other two are selected but unlisted: the instance of the listed
    part stays, the knife handle (another part) leaves; `unlisted = false` keeps both, as listing every
    region does."""
    store, _, _ = oracle
    pid = store.gt_part_ids()
    text = "pull the handle"
    desc = [p["description"] for p in store.gt_parts()]
    desc[4] = desc[2]
    cache = _designed_cosines(store, text, _scored_alike(store, [2, 3, 4], seed=5), desc)
    runs = {(on, m): QueryEngine.from_cache(store, cache, QueryConfig(segment_alpha=0, max_regions=m,
                                                                      unlisted=on)).run([text])[0]
            for on in (True, False) for m in (1, 10)}
    for (on, m), got in runs.items():
        assert got.mode == "auto" and len(got.regions) == (1 if m == 1 else 3), (on, m)
    handles = np.flatnonzero(np.isin(pid, [2, 3, 4]))
    for got in (runs[(True, 10)], runs[(False, 10)], runs[(False, 1)]):
        np.testing.assert_array_equal(got.selected, handles)
    one = runs[(True, 1)]
    assert set(np.unique(pid[one.regions[0].point_indices])) == {2}
    np.testing.assert_array_equal(one.selected, np.flatnonzero(np.isin(pid, [2, 4])))
    with pytest.raises(OvafError, match="unlisted"):
        QueryConfig(unlisted=0)


def test_a_named_thing_gets_its_other_parts_near_it_and_a_named_part_does_not(oracle):
    """Fridge door cosines 0.67-0.71 are the bump; its handle, 5 cm in front, and the mug handle, 1.4 m away,
    score 0.55-0.58, below the threshold but above the lower one. "the refrigerator" gets the handle as a
    second region, the mug handle stays out (out of reach, and another object); "the refrigerator door" names
    the door's part and gets the door alone, as does sibling_share = 1."""
    store, _, _ = oracle
    pid = store.gt_part_ids()
    rng = np.random.default_rng(5)
    cos = np.where(pid == 0, rng.uniform(0.67, 0.71, len(pid)), rng.uniform(0.0, 0.3, len(pid)))
    cos = np.where(np.isin(pid, [1, 4]), rng.uniform(0.55, 0.58, len(pid)), cos)
    door, handle = np.flatnonzero(pid == 0), np.flatnonzero(pid == 1)
    for text, share, want in (("the refrigerator", 0.8, [{0}, {1}]), ("the refrigerator door", 0.8, [{0}]),
                              ("the refrigerator", 1.0, [{0}])):
        cache = _designed_cosines(store, text, cos, parts=True)
        r = QueryEngine.from_cache(store, cache, QueryConfig(segment_alpha=0, sibling_share=share)).run([text])[0]
        assert r.mode == "auto" and 0.58 < r.threshold < 0.67, (text, r.threshold)
        assert [set(np.unique(pid[g.point_indices])) for g in r.regions] == want, text
        np.testing.assert_array_equal(r.selected, door if len(want) == 1 else np.union1d(door, handle))


def test_whole_object_decoding_lets_a_thin_part_compete_with_its_things_nearest_entries(oracle, monkeypatch):
    """With one candidate entry (the one nearest the mean of the door's and handle's points: the door's), the
    handle's points decode to the door; with the whole object's entries they decode to the handle."""
    from ovaf_app.query import engine as engine_mod

    store, _, _ = oracle
    pid = store.gt_part_ids()
    cache = _designed_cosines(store, "the refrigerator", np.full(len(pid), 0.3), parts=True)
    eng = QueryEngine.from_cache(store, cache, QueryConfig(segment_alpha=0))
    idx = np.flatnonzero(np.isin(pid, [0, 1]))
    monkeypatch.setattr(engine_mod, "DECODE_CANDIDATES", 1)
    entries = eng._vocabulary()[0]
    names = lambda d: {eng._entry_name(entries[i][1]) for i in d}  # noqa: E731
    assert names(eng._decoded(idx)) == {("refrigerator", "door")}
    whole = eng._decoded(idx, whole_object=True)
    assert names(whole[pid[idx] == 1]) == {("refrigerator", "handle")}
    assert names(whole[pid[idx] == 0]) == {("refrigerator", "door")}


def test_regions_are_ranked_by_how_well_their_description_matches_the_instruction(oracle):
    """The fridge handle (a long bar) and the tap handle score alike, so by score mass the fridge handle comes
    first; for "I want some water from the tap" the tap handle's description ("turn the tap handle to get
    water") matches the instruction better, and text_rank puts it first. The selection does not change."""
    store, _, _ = oracle
    pid = store.gt_part_ids()
    rng = np.random.default_rng(6)
    cos = np.where(np.isin(pid, [1, 2]), rng.uniform(0.67, 0.71, len(pid)), rng.uniform(0.0, 0.3, len(pid)))
    text = "I want some water from the tap"
    cache = _designed_cosines(store, text, cos)
    got = {k: QueryEngine.from_cache(store, cache, QueryConfig(segment_alpha=0, text_rank=k)).run([text])[0]
           for k in (0.0, 50.0)}
    firsts = {k: set(np.unique(pid[r.regions[0].point_indices])) for k, r in got.items()}
    assert firsts == {0.0: {1}, 50.0: {2}}
    assert len(got[0.0].regions) == len(got[50.0].regions) == 2
    np.testing.assert_array_equal(got[0.0].selected, got[50.0].selected)
    assert got[50.0].regions[0].target.affordance != got[0.0].regions[0].target.affordance  # targets follow
    with pytest.raises(OvafError, match="text_rank"):
        QueryConfig(text_rank=-1.0)


def test_names_part_reads_singular_and_plural_part_words():
    assert names_part("the fridge door", "door") and names_part("the cupboard doors", "door")
    assert names_part("the scissor blades", "blade") and names_part("the tap", "tap_handle")
    assert not names_part("the fridge", "door") and not names_part("the cream kettle", "body")


def test_cell_majority_and_apart_keep_a_separate_coherent_instance():
    """A 20 x 20 panel with a fifth of its points flagged, spread (noise among the panel's points), keeps none;
    a flagged 6 x 6 patch keeps all. Of two candidate patches, the one touching the selection is not apart."""
    ij = np.stack(np.meshgrid(np.arange(20), np.arange(20)), -1).reshape(-1, 2)
    g = ij * 0.01 + 0.005                                         # off the 3 cm cells' edges
    panel = np.c_[g, np.zeros(len(g))]
    patch = np.c_[g[(ij[:, 0] < 6) & (ij[:, 1] < 6)], np.zeros(36)] + [0.5, 0, 0]
    xyz = np.concatenate([panel, patch])
    flags = np.r_[(ij[:, 0] + 2 * ij[:, 1]) % 5 == 0, np.ones(len(patch), bool)]
    kept = cell_majority(xyz, flags, 0.03)
    assert not kept[:len(panel)].any() and kept[len(panel):].all()
    assert not cell_majority(xyz, np.zeros(len(xyz), bool), 0.03).any()
    sel = np.arange(len(panel))                                   # the panel is the selection
    near = patch - [0.5 - 0.205, 0, 0]                            # 1.5 cm from the panel's edge
    both = np.concatenate([panel, patch, near])
    cand = np.arange(len(panel), len(both))
    got = apart(both, sel, cand, 0.03)
    assert got[:len(patch)].all() and not got[len(patch):].any()
    assert apart(both, sel[:0], cand, 0.03).all()


def test_in_box_keeps_the_points_inside_as_a_whole_row_test_does():
    rng = np.random.default_rng(7)
    xyz = rng.uniform(-1, 1, (5000, 3)).astype(np.float32)
    xyz[:10] = [0.2, -0.1, 0.3]                               # on the box's faces: inside (closed box)
    lo, hi = np.array([-0.3, -0.1, -0.5], np.float32), np.array([0.2, 0.6, 0.3], np.float32)
    want = np.flatnonzero(np.all((xyz >= lo) & (xyz <= hi), axis=1))
    assert want.size > 100 and set(range(10)) <= set(want)
    np.testing.assert_array_equal(in_box(xyz, lo, hi), want)
    some = rng.permutation(5000)[:2000]
    np.testing.assert_array_equal(in_box(xyz, lo, hi, some), some[np.isin(some, want)])


def test_box_points_read_a_slab_of_a_fused_cloud_and_agree_with_in_box_in_any_order():
    """In fused order (voxel key, x first) a box query reads only the blocks of its x range; in random order
    the bounds widen but the indices are the same; an empty range and boxes beyond the cloud give none."""
    from ovaf_app.query.regions import X_BLOCK, XBlocks, box_points
    from ovaf_app.scene.fusion import fused_order

    rng = np.random.default_rng(8)
    xyz = rng.uniform(-2, 2, (60_000, 3)).astype(np.float32)
    fused = xyz[fused_order(xyz, 0.01)]
    lo, hi = np.array([0.1, -0.5, -1.0], np.float32), np.array([0.4, 0.5, 1.0], np.float32)
    for cloud in (fused, xyz):
        blocks = XBlocks(cloud[:, 0])
        want = in_box(cloud, lo, hi)
        assert want.size > 100
        np.testing.assert_array_equal(box_points(cloud, blocks, lo, hi), want)
        for far in (5.0, -5.0):
            assert box_points(cloud, blocks, lo + far, hi + far).size == 0
    a, b = XBlocks(fused[:, 0]).span(0.1, 0.4)
    assert (b - a) <= len(fused) * 0.3 / 4 + 2 * X_BLOCK  # the slab: 0.3 m of the cloud's 4 m, give or take a block
    assert XBlocks(xyz[:, 0]).span(0.1, 0.4) == (0, len(xyz))  # random order: every block may hold such points
    assert XBlocks(np.zeros(0, np.float32)).span(0.0, 1.0) == (0, 0)


def test_sibling_threshold_lies_between_the_background_and_the_threshold():
    rng = np.random.default_rng(4)
    s = rng.normal(0.2, 0.01, 50000).astype(np.float32)
    s[::7] = np.nan
    low = sibling_threshold(s, 0.6, 0.8)
    assert abs(low - (0.2 + 0.8 * 0.4)) < 0.005
    assert sibling_threshold(s, 0.6, 1.0) == pytest.approx(0.6)
    assert sibling_threshold(s, 0.1, 0.8) == 0.1                  # background above the threshold: no band
    assert sibling_threshold(np.full(10, np.nan, np.float32), 0.5, 0.8) == 0.5


def test_engine_cuts_a_region_holding_two_parts_to_the_one_the_instruction_prefers(oracle):
    """A fridge door and handle whose features blend (each 0.8 of the other's description embedding): the
    automatic threshold takes both in one region, and the decoded parts cut it to the handle."""
    store, _, _ = oracle
    enc = TextEncoder.load(None)
    parts, pid = store.gt_parts(), store.gt_part_ids()
    texts = [p["description"] for p in parts] + ["background"]
    emb = enc.encode(texts)
    emb /= np.linalg.norm(emb, axis=1, keepdims=True)
    aff = emb[np.where(pid >= 0, pid, len(parts))]
    aff[pid == 0] = emb[0] + 0.8 * emb[1]
    aff[pid == 1] = emb[1] + 0.8 * emb[0]
    vis = enc.encode([p["object"] for p in parts] + ["wall"])[np.where(pid >= 0, pid, len(parts))]
    meta = {"scene_fingerprint": store.fingerprint, "text_encoder": enc.name, "visual_encoder": f"text:{enc.name}",
            "field_variant": "oracle", "aff_texts": texts}
    cache = FeatureCache.from_dense({"affordance": aff, "visual": vis}, meta, rank=32)
    got = {}
    for refine in (False, True):
        cfg = QueryConfig(region_cell_voxels=6, segment_alpha=0, refine_parts=refine)  # door and handle touch
        eng = QueryEngine.from_cache(store, cache, cfg)
        got[refine] = eng.run(["pull the handle of the refrigerator"])[0]
        assert got[refine].mode == "auto"
    whole, cut = got[False], got[True]
    assert len(whole.regions) == 1 and set(np.unique(pid[whole.selected])) == {0, 1}
    np.testing.assert_array_equal(cut.selected, np.flatnonzero(pid == 1))
    assert len(cut.regions) == 1 and set(np.unique(pid[cut.regions[0].point_indices])) == {1}
    assert cut.regions[0].target is not None and cut.regions[0].target.affordance == "pull"
    # A bare noun phrase names the whole thing: its selection is not cut, its region is parted by part.
    thing = eng.run(["the refrigerator"])[0]
    assert set(np.unique(pid[thing.selected])) == {0, 1}
    assert sorted(tuple(np.unique(pid[r.point_indices])) for r in thing.regions) == [(0,), (1,)]
    # A manual threshold keeps every point above it.
    eng = QueryEngine.from_cache(store, cache, QueryConfig(region_cell_voxels=6, segment_alpha=0))
    manual = eng.run(["pull the handle of the refrigerator"], threshold=whole.threshold)[0]
    np.testing.assert_array_equal(manual.selected, whole.selected)
    with pytest.raises(OvafError, match="refine_parts"):
        QueryConfig(refine_parts="yes")


def test_something_to_act_with_at_a_place_is_scored_without_the_place(oracle):
    """"I need something to write on the board" asks for the thing to write with: the board is where it is used.
    The engine scores the rewritten text (its scores are those of "... to write with") and answers with it."""
    for text, want in (("I need something to write on the board", "I need something to write with"),
                       ("Is there anything to draw at the whiteboard?", "Is there anything to draw with"),
                       ("I want something to hang on the wall", "I want something to hang"),
                       ("give me something to put the flowers in", None), ("something to sit on", None),
                       ("write on the board", None), ("give me something to eat", None)):
        assert instrument_text(text) == (want or text), text
    store, cache, _ = oracle
    eng = QueryEngine.from_cache(store, cache)
    asked, rewritten, place = eng.run(["I need something to write on the board", "I need something to write with",
                                       "write on the board"])
    np.testing.assert_allclose(asked.scores, rewritten.scores, atol=1e-6)
    assert np.abs(asked.scores - place.scores).max() > 0.01
    np.testing.assert_array_equal(asked.selected, rewritten.selected)


def test_a_hand_over_request_lets_the_grasping_parts_compete_first():
    for text in ("give me the knife", "Hand me the scissors", "please bring me a cup", "could you pass me the salt",
                 "  fetch  me the marker"):
        assert is_handover(text), text
    for text in ("the knife", "cut the bread with the knife", "give the plant some water", "I gave up"):
        assert not is_handover(text), text
    for text in ("the green bottle", "The fridge", "a mug", "my keys", "the cupboard doors"):
        assert names_a_thing(text), text
    for text in ("open the fridge", "the light is too dim so turn it on please", "theatre seats", "give me a mug"):
        assert not names_a_thing(text), text
    parts = np.repeat([4, 8], [40, 120])                  # blade (higher scores), handle
    scores = np.concatenate([np.full(40, 0.7), np.full(120, 0.6)])
    np.testing.assert_array_equal(best_part(parts, scores), parts == 4)
    np.testing.assert_array_equal(best_part(parts, scores, preferred=np.array([8])), parts == 8)
    # A preferred part below PART_MIN_POINTS does not compete: the best of the rest wins.
    few = np.repeat([4, 8], [150, 10])
    np.testing.assert_array_equal(best_part(few, np.linspace(1, 0, 160), preferred=np.array([8])), few == 4)


def test_a_hand_over_request_on_a_blade_answers_at_the_same_objects_handle(oracle):
    """The fridge's door and handle relabelled as a (large) knife's blade and handle: "give me the sharp blade"
    selects the blade only, and the hand-over moves the answer to the handle within reach of it."""
    store, _, _ = oracle
    enc = TextEncoder.load(None)
    parts, pid = store.gt_parts(), store.gt_part_ids()
    texts = ["cut with the sharp blade of the knife", "hold the knife by its handle"] + \
        [p["description"] for p in parts[2:]] + ["background"]
    info = [{"object": "knife", "part": "blade"}, {"object": "knife", "part": "handle"}] + \
        [{"object": p["object"], "part": p["part"]} for p in parts[2:]] + [{"object": None, "part": None}]
    emb = enc.encode(texts)
    row = np.where(pid >= 0, pid, len(texts) - 1)  # part ids 0, 1, 2.. index the texts in this order
    vis = enc.encode(["knife", "knife"] + [p["object"] for p in parts[2:]] + ["wall"])
    meta = {"scene_fingerprint": store.fingerprint, "text_encoder": enc.name, "visual_encoder": f"text:{enc.name}",
            "field_variant": "oracle", "aff_texts": texts, "aff_info": info}
    cache = FeatureCache.from_dense({"affordance": emb[row], "visual": vis[row]}, meta, rank=32)
    eng = QueryEngine.from_cache(store, cache, QueryConfig(segment_alpha=0))
    plain, handover = eng.run(["cut with the sharp blade", "give me the sharp blade"])
    assert set(np.unique(pid[plain.selected])) == {0}                  # the threshold keeps the blade alone
    np.testing.assert_array_equal(handover.selected, np.flatnonzero(pid == 1))
    assert handover.regions[0].target.part == "knife handle"


def test_an_action_keeps_one_part_of_its_best_regions_object(tabletop):
    """The mug body decodes as the cabinet's knob (its description) and the drawer front as the cabinet's front:
    two regions of one object, scored alike. "Pull the knob to open it" ranks the knob first and acts on
    it alone; with one_part false the front stays too. A bare noun phrase is not an action: one_part leaves it
    alone, and "the cabinet knob" keeps the front beside the knob once named_part is off too."""
    store = tabletop
    pid = store.gt_part_ids()
    cos = _scored_alike(store, [0, 2], 9)
    desc = [p["description"] for p in store.gt_parts()]
    desc[0] = desc[3]
    got = {}
    for text in ("pull the knob to open it", "the cabinet knob"):
        cache = _designed_cosines(store, text, cos, desc, parts=True)
        for one in (True, False):
            cfg = QueryConfig(segment_alpha=0, weak_region_share=0.0, one_part=one, named_part=False)
            got[text, one] = QueryEngine.from_cache(store, cache, cfg).run([text])[0]
    assert all(r.mode == "auto" for r in got.values())
    acted = got["pull the knob to open it", True]
    assert [set(np.unique(pid[r.point_indices])) for r in acted.regions] == [{0}]
    np.testing.assert_array_equal(acted.selected, np.flatnonzero(pid == 0))
    for key in (("pull the knob to open it", False), ("the cabinet knob", True)):
        assert set(np.unique(pid[got[key].selected])) == {0, 2}, key
        assert {int(pid[r.point_indices[0]]) for r in got[key].regions} == {0, 2}, key
    with pytest.raises(OvafError, match="one_part"):
        QueryConfig(one_part=1)


def test_names_object_needs_every_word_of_a_name():
    assert names_object("the kitchen cabinets", ["cabinet", "kitchen cabinet"])
    assert names_object("the green bottle", ["bottle"]) and names_object("the cupboard", ["cabinet", "cupboard"])
    assert not names_object("the tap", ["sink", "basin", "washbasin", "kitchen sink"])
    assert not names_object("the kitchen", ["kitchen sink"]) and not names_object("the sink", [])


def test_a_bare_noun_phrase_keeps_one_object(tabletop):
    """The cabinet's knob and the bottle's body (five times larger) score alike. "The knob" ranks the knob
    first by its description and keeps it alone: the bottle, apart from it, leaves with one_object and stays
    without it."""
    store = tabletop
    pid = store.gt_part_ids()
    rng = np.random.default_rng(11)
    cos = np.select([pid == 3, pid == 4], [rng.uniform(0.74, 0.76, len(pid)), rng.uniform(0.72, 0.74, len(pid))],
                    rng.uniform(0.0, 0.3, len(pid)))
    cache = _designed_cosines(store, "the knob", cos, parts=True)
    got = {one: QueryEngine.from_cache(store, cache, QueryConfig(segment_alpha=0, one_object=one)).run(["the knob"])[0]
           for one in (True, False)}
    assert all(r.mode == "auto" for r in got.values())
    assert [set(np.unique(pid[r.point_indices])) for r in got[True].regions] == [{3}]
    np.testing.assert_array_equal(got[True].selected, np.flatnonzero(pid == 3))
    assert set(np.unique(pid[got[False].selected])) == {3, 4}
    assert int(pid[got[False].regions[0].point_indices[0]]) == 3
    with pytest.raises(OvafError, match="one_object"):
        QueryConfig(one_object="yes")


def test_a_weak_part_stays_when_the_phrase_names_its_whole_object(tabletop):
    """The knob's region far above the threshold, its drawer front's (six times larger) just above it: the front
    is weak. It stays for "the cabinet" (the phrase names the whole object) and leaves for "the knob", "the
    cabinet knob" (they name the part) and for an instruction that is no bare noun phrase."""
    store = tabletop
    pid = store.gt_part_ids()
    rng = np.random.default_rng(12)
    s = np.select([pid == 3, pid == 2], [rng.uniform(0.74, 0.76, len(pid)), rng.uniform(0.66, 0.67, len(pid))],
                  rng.uniform(0.0, 0.3, len(pid))).astype(np.float32)
    eng = QueryEngine.from_cache(store, _designed_cosines(store, "the cabinet", s, parts=True), QueryConfig())
    regions = eng._regions(s, np.flatnonzero(pid == 3), 0.65) + eng._regions(s, np.flatnonzero(pid == 2), 0.65)
    selected = np.flatnonzero(np.isin(pid, [2, 3]))
    for named, kept in (("the cabinet", {2, 3}), ("the knob", {3}), ("the cabinet knob", {3}), (None, {3})):
        sel, left = eng._strong_regions(selected, regions, named)
        assert set(np.unique(pid[sel])) == kept, named
        assert {int(pid[r.point_indices[0]]) for r in left} == kept, named


def test_a_bare_noun_phrase_that_names_a_part_keeps_that_part(tabletop):
    """The mug's handle and its body (ten times larger) score alike. "The handle" names the part, not the mug:
    its answer keeps the handle alone with named_part and both parts without it; "the mug" names the whole
    object and keeps both either way."""
    store = tabletop
    pid = store.gt_part_ids()
    rng = np.random.default_rng(13)
    cos = np.select([pid == 1, pid == 0], [rng.uniform(0.74, 0.76, len(pid)), rng.uniform(0.72, 0.74, len(pid))],
                    rng.uniform(0.0, 0.3, len(pid)))
    for text, kept in (("the handle", {1}), ("the mug", {0, 1})):
        cache = _designed_cosines(store, text, cos, parts=True)
        got = {on: QueryEngine.from_cache(store, cache, QueryConfig(segment_alpha=0, named_part=on)).run([text])[0]
               for on in (True, False)}
        assert all(r.mode == "auto" for r in got.values()), text
        assert set(np.unique(pid[got[False].selected])) == {0, 1}, text
        assert set(np.unique(pid[got[True].selected])) == kept, text
        assert {int(pid[r.point_indices[0]]) for r in got[True].regions} == kept, text
    with pytest.raises(OvafError, match="named_part"):
        QueryConfig(named_part=1)


def test_an_action_drops_another_object_whose_description_is_far_from_it(tabletop):
    """The cabinet's knob and the bottle's body score alike, the bottle five times heavier. "Pull the knob to open
    it" ranks the knob first by its description; the bottle, whose description ("pour water") is far from the
    instruction, leaves the answer with text_keep 0.01 and stays with 0."""
    store = tabletop
    pid = store.gt_part_ids()
    cos = _scored_alike(store, [3, 4], 10)
    text = "pull the knob to open it"
    cache = _designed_cosines(store, text, cos, parts=True)
    got = {k: QueryEngine.from_cache(store, cache, QueryConfig(segment_alpha=0, weak_region_share=0.0,
                                                               text_keep=k)).run([text])[0] for k in (0.0, 0.01)}
    assert all(r.mode == "auto" for r in got.values())
    assert set(np.unique(pid[got[0.0].selected])) == {3, 4}
    assert int(pid[got[0.0].regions[0].point_indices[0]]) == 3
    assert [set(np.unique(pid[r.point_indices])) for r in got[0.01].regions] == [{3}]
    np.testing.assert_array_equal(got[0.01].selected, np.flatnonzero(pid == 3))
    with pytest.raises(OvafError, match="text_keep"):
        QueryConfig(text_keep=2.0)

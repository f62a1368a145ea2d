"""Geometric segments (superpoints): a handle separates from its door, smoothing denoises without mixing them,
the per-scene cache, and the query engine's use of the segment prior."""
from __future__ import annotations

import numpy as np
import pytest
import torch

from ovaf_app.eval.oracle import make_scene, oracle_cache
from ovaf_app.perception.text import TextEncoder
from ovaf_app.query.config import QueryConfig
from ovaf_app.query.engine import QueryEngine
from ovaf_app.scene.segments import (SegmentConfig, compute_segments, ensure_segments, segments_path,
                                     smooth_coefficients)
from ovaf_app.scene.store import SceneStore

VOXEL = 0.01


def _grid(a: np.ndarray, b: np.ndarray, step: float = VOXEL) -> np.ndarray:
    u, v = np.meshgrid(np.arange(a[0], a[1] + 1e-9, step), np.arange(b[0], b[1] + 1e-9, step), indexing="ij")
    return np.stack([u.ravel(), v.ravel()], axis=1)


def door_with_handle() -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """A white 0.4 x 0.8 m door (z = 0) and a dark bar handle standing 4 cm off it (front and side faces)."""
    rng = np.random.default_rng(0)
    pts, nrm, col, is_handle = [], [], [], []

    def add(p, n, c, h):
        pts.append(p); nrm.append(np.tile(n, (len(p), 1))); col.append(np.tile(c, (len(p), 1)))
        is_handle.append(np.full(len(p), h))

    uv = _grid(np.array([0.0, 0.4]), np.array([0.0, 0.8]))
    add(np.c_[uv, np.zeros(len(uv))], [0, 0, 1], [230, 228, 220], False)
    x0, x1, y0, y1, z1 = 0.30, 0.33, 0.25, 0.55, 0.04
    uv = _grid(np.array([x0, x1]), np.array([y0, y1]))
    add(np.c_[uv, np.full(len(uv), z1)], [0, 0, 1], [40, 40, 45], True)              # front face
    for x, n in ((x0, [-1, 0, 0]), (x1, [1, 0, 0])):                                   # long side faces
        yz = _grid(np.array([y0, y1]), np.array([0.01, z1]))
        add(np.c_[np.full(len(yz), x), yz], n, [40, 40, 45], True)
    for y, n in ((y0, [0, -1, 0]), (y1, [0, 1, 0])):                                   # short end faces
        xz = _grid(np.array([x0, x1]), np.array([0.01, z1]))
        add(np.c_[xz[:, 0], np.full(len(xz), y), xz[:, 1]], n, [40, 40, 45], True)
    xyz = np.concatenate(pts) + rng.normal(0, 0.0005, (sum(map(len, pts)), 3))
    rgb = np.clip(np.concatenate(col) + rng.normal(0, 3, (len(xyz), 3)), 0, 255).astype(np.uint8)
    return xyz.astype(np.float32), np.concatenate(nrm).astype(np.float32), rgb, np.concatenate(is_handle)


def test_handle_separates_from_its_door():
    xyz, nrm, rgb, handle = door_with_handle()
    lab = compute_segments(xyz, nrm, rgb, VOXEL)
    assert lab.shape == (len(xyz),) and lab.dtype == np.int32
    assert set(np.unique(lab)) == set(range(int(lab.max()) + 1))     # labels 0..S-1
    mixed = [s for s in np.unique(lab) if 0 < handle[lab == s].mean() < 1]
    assert not mixed, "a segment holds both handle and door points"
    # Not trivially split: the door forms a few large patches, bounded by the grid cell size.
    door_sizes = np.bincount(lab[~handle])
    door_sizes = door_sizes[door_sizes > 0]
    assert len(door_sizes) <= 12 and door_sizes.max() > 200
    ext = max(np.ptp(xyz[lab == s], axis=0).max() for s in np.unique(lab))
    assert ext <= SegmentConfig().max_extent + 2 * VOXEL


def test_without_the_normal_and_colour_cuts_the_handle_leaks_into_the_door():
    """The cuts are what separates them: with both disabled the handle's side faces join the door."""
    xyz, nrm, rgb, handle = door_with_handle()
    lab = compute_segments(xyz, nrm, rgb, VOXEL, SegmentConfig(normal_deg=91.0, color_tol=2.0))
    assert any(0 < handle[lab == s].mean() < 1 for s in np.unique(lab))


def test_smoothing_denoises_but_keeps_the_handle_apart():
    xyz, nrm, rgb, handle = door_with_handle()
    lab = compute_segments(xyz, nrm, rgb, VOXEL)
    rng = np.random.default_rng(1)
    a, b = np.eye(8)[0], np.eye(8)[1]                      # door and handle "features"
    f = np.where(handle[:, None], b, a) + rng.normal(0, 0.6, (len(xyz), 8))
    coef = torch.as_tensor(f / np.linalg.norm(f, axis=1, keepdims=True), dtype=torch.float16)
    out = smooth_coefficients(coef, lab, alpha=0.8)
    assert out.dtype == torch.float16 and out.shape == coef.shape
    o = out.float().numpy()
    assert np.allclose(np.linalg.norm(o, axis=1), 1.0, atol=1e-2)
    c0 = coef.float().numpy()
    # Denoised: each point is closer to its own part's feature than before, on average and almost everywhere.
    own = np.where(handle[:, None], b, a)
    assert (o * own).sum(1).mean() > (c0 * own).sum(1).mean() + 0.2
    # Not mixed: handle points still prefer the handle feature, door points the door feature.
    assert ((o @ b) > (o @ a))[handle].mean() > 0.98
    assert ((o @ a) > (o @ b))[~handle].mean() > 0.98
    # alpha 0 is the identity; a size cap leaves big segments alone.
    assert smooth_coefficients(coef, lab, alpha=0.0) is coef
    capped = smooth_coefficients(coef, lab, alpha=0.8, max_size=1).float().numpy()
    assert np.allclose(capped, c0, atol=2e-3)


def _smooth_reference(coef: torch.Tensor, lab: np.ndarray, alpha: float, max_size: int | None) -> torch.Tensor:
    """The whole-array expression smooth_coefficients evaluates block by block."""
    lab_t = torch.as_tensor(lab.astype(np.int64))
    c = coef.float()
    s = int(lab_t.max()) + 1
    size = torch.bincount(lab_t, minlength=s).float()
    mean = torch.zeros(s, c.shape[1]).index_add_(0, lab_t, c) / size.clamp_min(1)[:, None]
    mean = mean / mean.norm(dim=1, keepdim=True).clamp_min(1e-12)
    out = alpha * mean[lab_t] + (1 - alpha) * c
    if max_size is not None:
        big = size[lab_t] > max_size
        out[big] = c[big]
    return (out / out.norm(dim=1, keepdim=True).clamp_min(1e-12)).to(coef.dtype)


def test_blockwise_smoothing_equals_the_whole_array_expression_exactly(monkeypatch):
    import ovaf_app.scene.segments as segments

    rng = np.random.default_rng(4)
    n = 5000
    lab = rng.integers(0, 300, n)
    coef = torch.as_tensor(rng.normal(size=(n, 16)), dtype=torch.float32)
    coef = (coef / coef.norm(dim=1, keepdim=True)).half()
    coef[:7] = 0                                        # unlabelled points
    for block in (4096, 777, n + 1):                    # ragged last block, several blocks, one block
        monkeypatch.setattr(segments, "SMOOTH_BLOCK", block)
        for alpha, cap in ((0.8, None), (0.3, 20), (1.0, None)):
            out = smooth_coefficients(coef, lab, alpha=alpha, max_size=cap)
            assert torch.equal(out, _smooth_reference(coef, lab, alpha, cap)), (block, alpha, cap)


def test_zero_normals_do_not_cut_and_tiny_inputs_work():
    xyz = np.array([[0, 0, 0], [0.01, 0, 0], [0.02, 0, 0], [1, 1, 1]], np.float32)
    lab = compute_segments(xyz, np.zeros_like(xyz), np.full((4, 3), 100, np.uint8), VOXEL)
    assert lab[0] == lab[1] == lab[2] != lab[3]
    assert compute_segments(xyz[:0], xyz[:0], np.zeros((0, 3), np.uint8), VOXEL).shape == (0,)
    assert compute_segments(xyz[:1], xyz[:1], np.zeros((1, 3), np.uint8), VOXEL).tolist() == [0]


def _clutter(n: int = 6000, seed: int = 0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Noisy planes and scattered points: mixed normals (some unknown), colours near the tolerance, gaps."""
    rng = np.random.default_rng(seed)
    xyz = rng.uniform(0, 0.6, (n, 3))
    xyz[: n // 2, 2] = 0.3 + rng.normal(0, 0.002, n // 2)                # a plane ...
    xyz[n // 2: 3 * n // 4, 0] = 0.1 + rng.normal(0, 0.002, n // 4)      # ... and one across it
    nrm = rng.normal(0, 1, (n, 3))
    nrm[: n // 2] = [0, 0, 1] + rng.normal(0, 0.15, (n // 2, 3))
    nrm[rng.random(n) < 0.1] = 0                                         # unknown normals
    rgb = np.clip(120 + rng.normal(0, 9, (n, 3)), 0, 255).astype(np.uint8)
    return xyz, nrm.astype(np.float32), rgb


@pytest.mark.parametrize("cfg", [SegmentConfig(), SegmentConfig(k=3, max_edge_voxels=3.0),
                                 SegmentConfig(k=24, normal_deg=40.0, color_tol=0.1, max_extent=0.1)])
def test_segment_kernel_gives_the_reference_labels(cfg):
    from ovaf_app import native

    if native.kernels() is None or not hasattr(native.kernels(), "segment_components"):
        pytest.skip("compiled kernels unavailable")
    clouds = [door_with_handle()[:3], _clutter(), _clutter(3000, seed=1)]
    xyz, nrm, rgb = _clutter(2000, seed=2)
    clouds.append((xyz + [1500.0, -20.0, 3.0], nrm, rgb))                 # far from the origin
    for xyz, nrm, rgb in clouds:
        ref = compute_segments(xyz, nrm, rgb, VOXEL, cfg, use_native=False)
        got = compute_segments(xyz, nrm, rgb, VOXEL, cfg)
        assert 1 < ref.max() + 1 < len(xyz)                              # not trivially one or all segments
        np.testing.assert_array_equal(got, ref)


@pytest.fixture(scope="module")
def scene(tmp_path_factory):
    store = SceneStore(make_scene(tmp_path_factory.mktemp("seg") / "scene"))
    return store, oracle_cache(store, TextEncoder.load(None), noise=0.03)


def test_ensure_segments_caches_per_scene(scene):
    store, _ = scene
    path = segments_path(store, SegmentConfig())
    path.unlink(missing_ok=True)
    lab = ensure_segments(store)
    assert path.is_file() and store.fingerprint in path.name
    assert lab.shape == (len(store.cloud()),)
    np.testing.assert_array_equal(np.load(path), lab)
    np.save(path, lab[:3])                                 # a stale / corrupt entry is rebuilt
    np.testing.assert_array_equal(ensure_segments(store), lab)
    assert np.load(path).shape == lab.shape


def test_engine_applies_the_segment_prior_without_touching_the_callers_cache(scene):
    store, cache = scene
    before = {h: hf.coef.clone() for h, hf in cache.heads.items()}
    plain = QueryEngine.from_cache(store, cache, QueryConfig(segment_alpha=0.0))
    smooth = QueryEngine.from_cache(store, cache)
    for h, hf in cache.heads.items():
        assert torch.equal(hf.coef, before[h])
        assert plain.cache.heads[h].coef is hf.coef
        assert not torch.equal(smooth.cache.heads[h].coef, hf.coef)
    # Points of one segment score closer together with the prior than without.
    lab = ensure_segments(store)
    text = [store.queries()[0]["text"]]
    s0, s1 = plain.run(text)[0].scores, smooth.run(text)[0].scores
    big = np.flatnonzero(np.bincount(lab) >= 20)
    spread = lambda s: np.mean([s[lab == g].std() for g in big])
    assert spread(s1) < spread(s0)

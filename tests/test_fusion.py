"""Fusion internals: block pooling, depth normals, confidence/range filters, bounded memory, threaded store."""
from __future__ import annotations

import numpy as np
import pytest

from capture_fixtures import K_of, default_poses, make_sevenscenes, render, room
from conftest import plane_frame
from ovaf_app.scene.fusion import FusionConfig, VoxelAccumulator, frame_samples, fuse_frames, fused_order, voxel_keys
from ovaf_app.scene.model import Frame, Intrinsics, Scene
from ovaf_app.scene.readers import open_capture
from ovaf_app.scene.store import SceneStore, write_scene


@pytest.fixture(scope="module")
def rm():
    return room()


def _room_frames(rm, n=4, size=(160, 120)):
    K = K_of(*size)
    intr = Intrinsics.from_matrix(K, *size)
    out = []
    for i, c2w in enumerate(default_poses(n)):
        depth, rgb = render(rm, K, *size, c2w)
        out.append(Frame(i, rgb, depth, c2w, intr, intr))
    return out


def _mesh_normals(rm, xyz):
    import open3d as o3d

    ans = rm.scene.compute_closest_points(o3d.core.Tensor(xyz.astype(np.float32)))
    return ans["primitive_normals"].numpy()


def test_pooled_samples_keep_the_pixel_mass_and_centroids():
    fr = plane_frame(0, z=1.0, size=(128, 96))
    xyz, rgb, nrm, wt = frame_samples(fr, FusionConfig(voxel=0.05))
    assert wt is not None and wt.sum() == 128 * 96  # every valid pixel counted once
    assert len(xyz) == 128 * 96 // 4  # a flat plane pools into 2x2 blocks
    np.testing.assert_allclose(xyz[:, 2], 1.0, atol=1e-6)
    _, _, _, wt_fine = frame_samples(fr, FusionConfig(voxel=0.001))
    assert wt_fine is None  # blocks wider than the voxel: no pooling


def test_pooled_fusion_matches_per_pixel_fusion(rm):
    from scipy.spatial import cKDTree

    frames = _room_frames(rm, n=3, size=(160, 120))
    pooled = fuse_frames(frames, FusionConfig(voxel=0.03))
    full = fuse_frames(frames, FusionConfig(voxel=0.03, pool=False))
    assert abs(len(pooled) - len(full)) < 0.03 * len(full)
    d, j = cKDTree(full.xyz).query(pooled.xyz)
    assert np.median(d) < 0.003
    assert np.median(np.abs(pooled.rgb.astype(int) - full.rgb[j].astype(int))) <= 3


def test_depth_edges_are_not_pooled_across():
    fr = plane_frame(0, z=1.0, size=(64, 48))
    fr.depth[:, 31:] = 2.0  # a step edge through the 2x2 blocks of columns 30-31
    xyz, _, _, wt = frame_samples(fr, FusionConfig(voxel=0.1))
    assert wt is not None
    z = xyz[:, 2]
    assert set(np.round(z, 3)) == {1.0, 2.0}  # no sample at a mixed depth
    assert wt.sum() == 64 * 48


def test_depth_normals_match_the_geometry_and_face_the_camera(rm):
    cloud = fuse_frames(_room_frames(rm), FusionConfig(voxel=0.02))
    has = np.linalg.norm(cloud.normals, axis=1) > 0.5
    assert has.mean() > 0.97
    ref = _mesh_normals(rm, cloud.xyz[has])
    cos = np.abs(np.sum(cloud.normals[has] * ref, axis=1))
    assert np.median(cos) > np.cos(np.radians(3))
    # Oriented: each normal points to the side of its surface the cameras are on.
    centres = np.array([p[:3, 3] for p in default_poses(4)])
    toward = (centres[None, :, :] - cloud.xyz[has][:, None, :])
    facing = np.max(np.einsum("nk,nck->nc", cloud.normals[has], toward), axis=1) > 0
    assert facing.mean() > 0.99


def test_pca_normals_option_still_works(rm):
    cloud = fuse_frames(_room_frames(rm, n=2, size=(80, 60)), FusionConfig(voxel=0.03, normals="pca"))
    ref = _mesh_normals(rm, cloud.xyz)
    assert np.median(np.abs(np.sum(cloud.normals * ref, axis=1))) > 0.95


def test_confidence_and_depth_range_filters():
    fr = plane_frame(0, z=1.0, size=(64, 48))
    fr.confidence = np.full(fr.depth.shape, 2, np.uint8)
    fr.confidence[:, :32] = 1
    fr.depth[40:] = 6.0  # beyond max_depth
    cloud = fuse_frames([fr], FusionConfig(voxel=0.01))
    K = fr.depth_intrinsics
    u = cloud.xyz[:, 0] / cloud.xyz[:, 2] * K.fx + K.cx
    assert u.min() > 31 - 1  # nothing from the low-confidence left half
    assert cloud.xyz[:, 2].max() < 1.01
    assert len(fuse_frames([fr], FusionConfig(voxel=0.01, min_confidence=1))) > len(cloud)


def test_a_fused_cloud_is_stored_in_voxel_key_order(rm):
    """The benches build their clouds in this order (fused_order), so it must be the order fusion writes."""
    cloud = fuse_frames(_room_frames(rm, n=2, size=(96, 72)), FusionConfig(voxel=0.02))
    keys = voxel_keys(cloud.xyz, 0.02)
    assert len(keys) > 100 and (np.diff(keys) > 0).all()  # one point per voxel, ascending
    perm = np.random.default_rng(0).permutation(len(keys))
    np.testing.assert_array_equal(cloud.xyz[perm][fused_order(cloud.xyz[perm], 0.02)], cloud.xyz)


def test_memory_grows_with_voxels_not_frames(rm):
    frames = _room_frames(rm, n=2, size=(96, 72))
    acc = VoxelAccumulator(0.02)
    from ovaf_app.scene.fusion import reduce_frame

    cfg = FusionConfig(voxel=0.02)
    for _ in range(30):  # the same views over and over: the voxel count stays, pending work is bounded
        for fr in frames:
            acc.add_reduced(*reduce_frame(acc, fr, cfg))
        assert acc._pending_rows <= max(3_000_000, 2 * len(acc.keys)) + 96 * 72
    n_once = len(fuse_frames(frames, cfg))
    assert len(acc) == n_once


def test_threaded_store_matches_single_thread(tmp_path, rm):
    seq, _ = make_sevenscenes(tmp_path / "seq", rm, n=5, size=(80, 60))
    a = write_scene(open_capture(seq), tmp_path / "a", FusionConfig(voxel=0.02), workers=1)
    b = write_scene(open_capture(seq), tmp_path / "b", FusionConfig(voxel=0.02), workers=3)
    sa, sb = SceneStore(a), SceneStore(b)
    assert [r["id"] for r in sa.frame_records] == [r["id"] for r in sb.frame_records] == [0, 10, 20, 30, 40]
    assert sa.fingerprint == sb.fingerprint
    np.testing.assert_array_equal(sa.cloud().rgb, sb.cloud().rgb)


def test_loader_failure_leaves_nothing(tmp_path):
    def boom():
        raise ValueError("bug in a loader")

    scene = Scene("x", [lambda: plane_frame(0), boom])
    with pytest.raises(ValueError):
        write_scene(scene, tmp_path / "s", FusionConfig(voxel=0.05))
    assert list(tmp_path.iterdir()) == []


def room_colour(p: np.ndarray) -> np.ndarray:
    """The colour capture_fixtures.render paints at world points p (n, 3)."""
    return np.clip(np.stack([128 + 100 * np.sin(4 * p[:, 0]), 128 + 100 * np.sin(4 * p[:, 1] + 1),
                             128 + 100 * np.sin(4 * p[:, 2] + 2)], -1), 0, 255)


@pytest.mark.parametrize("pool", [True, False])
def test_fused_colours_are_the_colours_the_frames_saw_at_each_point(rm, pool):
    """Depth at 80x60, colour at 160x120 (own intrinsics): every fused point's colour is what the colour images
    show at that world point, so a mirrored, transposed or depth-scaled colour lookup is caught."""
    dsize, csize = (80, 60), (160, 120)
    Kd, Kc = K_of(*dsize), K_of(*csize)
    frames = []
    for i, c2w in enumerate(default_poses(3)):
        depth, _ = render(rm, Kd, *dsize, c2w)
        _, rgb = render(rm, Kc, *csize, c2w)
        frames.append(Frame(i, rgb, depth, c2w, Intrinsics.from_matrix(Kc, *csize), Intrinsics.from_matrix(Kd, *dsize)))
    cloud = fuse_frames(frames, FusionConfig(voxel=0.03, pool=pool))
    err = np.abs(cloud.rgb.astype(float) - room_colour(cloud.xyz))
    # Voxel averaging over a 3 cm cell moves the smooth colour by a few levels; a wrong pixel by tens.
    assert np.median(err) < 4 and np.percentile(err, 90) < 12

"""Keyframe selection: frames that add views are labelled, repeats are not; the choice is in the label cache."""
from __future__ import annotations

import numpy as np
import pytest

from ovaf_app.perception.keyframes import KeyframeConfig, select_keyframes, visible
from ovaf_app.scene.fusion import FusionConfig
from ovaf_app.scene.model import PointCloud, Scene
from ovaf_app.scene.store import SceneStore, write_scene
from tests.conftest import plane_frame


def _pose(x: float = 0.0) -> np.ndarray:
    p = np.eye(4)
    p[0, 3] = x
    return p


def test_visible_respects_the_frustum_and_occlusion():
    fr = plane_frame(0, z=1.0)  # a wall at 1 m
    K = fr.depth_intrinsics.to_dict()
    pts = np.array([[0.0, 0.0, 1.0], [0.0, 0.0, 2.0], [0.0, 0.0, -1.0], [5.0, 0.0, 1.0]])
    # on the wall: seen; behind it: occluded; behind the camera and outside the image: not seen
    assert visible(pts, np.eye(4), K, fr.depth, 0.05).tolist() == [0]


def test_repeated_views_are_skipped_and_new_views_kept(tmp_path):
    # Five frames from one spot, then two that each moved 0.6 m sideways (the plane is 1 m away, ~1.3 m wide).
    frames = [plane_frame(i, z=1.0, pose=_pose(0.0)) for i in range(5)]
    frames += [plane_frame(5, z=1.0, pose=_pose(0.6)), plane_frame(6, z=1.0, pose=_pose(1.2))]
    xs, ys = np.meshgrid(np.linspace(-0.6, 1.8, 120), np.linspace(-0.45, 0.45, 45))
    xyz = np.stack([xs.ravel(), ys.ravel(), np.ones(xs.size)], 1).astype(np.float32)
    n = np.zeros_like(xyz)
    n[:, 2] = -1
    cloud = PointCloud(xyz, np.full((len(xyz), 3), 128, np.uint8), n)
    store = SceneStore(write_scene(Scene("planes", frames, cloud), tmp_path / "s", FusionConfig(voxel=0.02),
                                   color_ext=".png"))
    # views=2: the second view of the first spot is wanted once; later repeats add nothing (not moved).
    assert select_keyframes(store, list(range(7)), KeyframeConfig(views=1)) == [0, 5, 6]
    assert select_keyframes(store, [1, 2, 3, 4], KeyframeConfig(views=1)) == [1]
    # Without the pose test every frame of the spot would count again only if it adds unseen points: none do.
    assert select_keyframes(store, list(range(7)), KeyframeConfig(views=1, min_move=0.0, min_turn=0.0)) == [0, 5, 6]


@pytest.mark.slow
def test_auto_keyframes_label_fewer_frames_and_are_recorded(tmp_path, monkeypatch, one_torch_thread):
    from ovaf_app.perception.pipeline import ensure_labels
    from ovaf_app.scene.synthetic import generate_scene

    monkeypatch.setenv("OVAF_CACHE", str(tmp_path / "cache"))
    store = SceneStore(generate_scene("kitchen", tmp_path / "k", seed=0, num_frames=16, width=160, height=120,
                                      progress=False))
    all_ = ensure_labels(store, "annotations", progress=False)
    auto = ensure_labels(store, "annotations", progress=False, keyframes="auto")
    kf = auto.meta["keyframes"]
    assert all_.meta["keyframes"]["mode"] == "all" and all_.meta["frames"] == 16
    assert kf["mode"] == "auto" and kf["candidates"] == 16 and 1 <= len(kf["frames"]) < 16
    assert auto.meta["frames"] == len(kf["frames"]) and kf["params"]["views"] == KeyframeConfig().views
    assert {d["frame"] for d in auto.detections} <= set(kf["frames"])  # only keyframes were labelled
    assert auto.meta["config_hash"] != all_.meta["config_hash"]  # separate cache entries
    again = ensure_labels(store, "annotations", progress=False, keyframes="auto")  # from the cache
    assert again.meta["keyframes"] == kf

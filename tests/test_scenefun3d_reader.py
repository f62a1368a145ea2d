"""The SceneFun3D reader in the toolkit's layout: per-video transforms, crop mask, hires/lowres streams, desc_id."""
from __future__ import annotations

import json
import shutil

import numpy as np
import pytest
from scipy.ndimage import map_coordinates

from capture_fixtures import make_scenefun3d, room
from ovaf_app.errors import InputError
from ovaf_app.scene.fusion import FusionConfig, fuse_frames
from ovaf_app.scene.readers import ingest_capture
from ovaf_app.scene.readers.scenefun3d import read
from ovaf_app.scene.store import SceneStore

VOXEL = 0.02
CLUTTER = 300


def _transform() -> np.ndarray:
    """Laser scan -> ARKit: 35 degrees about z, 10 about x, and a 1.2 m offset (a real video's is of this size)."""
    a, b = np.radians(35.0), np.radians(10.0)
    Rz = np.array([[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1]])
    Rx = np.array([[1, 0, 0], [0, np.cos(b), -np.sin(b)], [0, np.sin(b), np.cos(b)]])
    T = np.eye(4)
    T[:3, :3] = Rz @ Rx
    T[:3, 3] = (1.2, -0.7, 0.3)
    return T


@pytest.fixture(scope="module")
def rm():
    return room()


@pytest.fixture(scope="module")
def visit(tmp_path_factory, rm):
    path, info = make_scenefun3d(tmp_path_factory.mktemp("sf3d"), rm, n=3, points=4000, transform=_transform(),
                                 clutter=CLUTTER)
    # Annotators' "exclude" regions may overlap functional parts: let it take 5 cube-top points.
    ann = info["annotations"]
    ann[2]["indices"] = ann[2]["indices"] + ann[0]["indices"][:5]
    (path / f"{path.name}_annotations.json").write_text(json.dumps({"annotations": ann}))
    return path, info


def _mesh_distance(rm, xyz: np.ndarray) -> np.ndarray:
    import open3d as o3d

    return rm.scene.compute_distance(o3d.core.Tensor(np.asarray(xyz, np.float32))).numpy()


@pytest.mark.parametrize("stream", ["hires", "lowres"])
def test_both_streams_land_in_the_laser_frame(visit, rm, stream):
    path, info = visit
    scene = read(path, stream=stream)
    assert scene.source["streams"] == {"42445198": stream}
    frames = list(scene.iter_frames())
    assert len(frames) == 3
    for fr, want in zip(frames, info["poses"]):
        np.testing.assert_allclose(fr.pose, want, atol=1e-6)
    if stream == "lowres":
        assert frames[0].confidence is not None and frames[0].rgb.shape[:2] == (72, 96)
    # The frames' fused cloud lies on the geometry the laser scan samples, to a fraction of a voxel.
    fused = fuse_frames(frames, FusionConfig(voxel=VOXEL))
    d = _mesh_distance(rm, fused.xyz)
    assert len(d) > 1000
    assert np.median(d) < 0.1 * VOXEL and np.quantile(d, 0.9) < 0.3 * VOXEL
    # Annotated laser-scan points (the cube top) project onto each frame's depth at their own depth.
    p = info["scan_xyz"][info["annotations"][0]["indices"]].astype(np.float64)
    for fr in frames:
        cam = (np.linalg.inv(fr.pose) @ np.c_[p, np.ones(len(p))].T)[:3]
        K = fr.depth_intrinsics
        u, v = cam[0] / cam[2] * K.fx + K.cx, cam[1] / cam[2] * K.fy + K.cy
        ok = (cam[2] > 0.1) & (u >= 0) & (u <= K.width - 1) & (v >= 0) & (v <= K.height - 1)
        assert ok.sum() > 10
        z = map_coordinates(fr.depth.astype(np.float64), [v[ok], u[ok]], order=1)  # bilinear: no pixel rounding
        assert np.median(np.abs(z - cam[2][ok])) < 0.25 * VOXEL


def test_crop_mask_ground_truth_and_desc_ids(visit, tmp_path):
    path, info = visit
    out = SceneStore(ingest_capture(path, tmp_path / "scene", fusion=FusionConfig(voxel=VOXEL)))
    keep = np.flatnonzero(info["keep"])
    np.testing.assert_allclose(out.cloud().xyz, info["xyz"], atol=1e-6)      # the clutter is cropped away
    assert np.array_equal(np.load(out.path / "laser_scan_index.npy"), keep)
    assert out.meta["source"]["laser_scan_points"] == len(info["scan_xyz"])
    assert out.meta["source"]["streams"] == {"42445198": "hires"}         # auto: hires where a video has it
    np.testing.assert_allclose(out.meta["transforms"]["42445198_laser_to_arkit"], _transform())
    ids = out.gt_part_ids()
    top, front, excl = (np.asarray(a["indices"]) - CLUTTER for a in info["annotations"])
    assert np.all(ids[top] == 0) and np.all(ids[front] == 1) and np.all(ids[excl[:-5]] == -1)
    excluded = np.load(out.path / "excluded.npy")
    assert set(np.flatnonzero(excluded)) == set(excl) - set(top) - set(front) and len(set(excl) & set(top)) == 5
    qs = out.queries()
    assert [(q["desc_id"], q["targets"]) for q in qs] == [("d1", [1]), ("d2", [0])]

    # The benchmark's ground truth of this visit indexes the whole scan (crop included).
    from ovaf_app.eval.scenefun3d import write_ground_truth

    write_ground_truth(out, qs, tmp_path / "gt", "420673")
    gt = np.loadtxt(tmp_path / "gt" / "420673_d1.txt", dtype=np.int64)
    assert gt.shape == (len(info["scan_xyz"]),)
    front_scan = np.asarray(info["annotations"][1]["indices"])
    assert np.all(gt[front_scan] == 1) and np.all(gt[:CLUTTER] == 0)
    assert set(np.flatnonzero(gt == 255)) == set(keep[excluded])
    assert np.count_nonzero(gt == 1) == len(front_scan)


def test_lowres_needs_its_transform_and_auto_falls_back(tmp_path, rm):
    path, info = make_scenefun3d(tmp_path, rm, n=2, points=1500, transform=_transform())
    video = path / "42445198"
    shutil.rmtree(video / "hires_wide")
    scene = read(path)                                   # no hires frames: the ARKit stream
    assert scene.source["streams"] == {"42445198": "lowres"}
    np.testing.assert_allclose(next(scene.iter_frames()).pose, info["poses"][0], atol=1e-6)
    (video / "42445198_transform.npy").unlink()
    with pytest.raises(InputError, match="posed"):       # ARKit poses without the transform: never misaligned
        read(path)
    with pytest.raises(InputError, match="stream"):
        read(path, stream="ultrawide")


def test_descriptions_without_annotations_still_give_queries(tmp_path, rm):
    path, _ = make_scenefun3d(tmp_path, rm, n=2, points=1500)
    (path / f"{path.name}_annotations.json").unlink()     # a test-split visit: descriptions only
    scene = read(path)
    assert "labels.json" not in scene.extra_files
    assert scene.extra_files["queries.json"] == [
        {"text": "Open the bottom drawer of the cabinet", "targets": [], "desc_id": "d1"},
        {"text": "Press the button on the microwave", "targets": [], "desc_id": "d2"}]
    data = json.loads((path / f"{path.name}_descriptions.json").read_text())
    assert len(data["descriptions"]) == 2

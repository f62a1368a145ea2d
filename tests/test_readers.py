"""Capture readers on fixtures rendered from known geometry, convention checks by reprojection, bad input."""
from __future__ import annotations

import json
import logging
import subprocess
import sys
import zipfile
from pathlib import Path

import numpy as np
import pytest

from capture_fixtures import (K_of, make_record3d, make_scannet, make_scenefun3d, make_sevenscenes, render, room)
from ovaf_app.errors import InputError
from ovaf_app.scene.fusion import FusionConfig
from ovaf_app.scene.model import Frame
from ovaf_app.scene.readers import detect_format, ingest_capture, open_capture
from ovaf_app.scene.store import SceneStore

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def rm():
    return room()


def reprojection_error(a: Frame, b: Frame, step: int = 1) -> float:
    """Median |z| error of frame a's depth points projected into frame b, against b's depth (metres)."""
    K = a.depth_intrinsics
    v, u = np.nonzero(a.depth[::step, ::step] > 0)
    v, u = v * step, u * step
    z = a.depth[v, u].astype(np.float64)
    cam = np.stack([(u - K.cx) / K.fx * z, (v - K.cy) / K.fy * z, z, np.ones_like(z)])
    pb = np.linalg.inv(b.pose) @ a.pose @ cam
    Kb = b.depth_intrinsics
    zb = pb[2]
    ok = zb > 0.1
    ub = np.rint(pb[0, ok] / zb[ok] * Kb.fx + Kb.cx).astype(int)
    vb = np.rint(pb[1, ok] / zb[ok] * Kb.fy + Kb.cy).astype(int)
    inside = (ub >= 0) & (ub < b.depth.shape[1]) & (vb >= 0) & (vb < b.depth.shape[0])
    db = b.depth[vb[inside], ub[inside]]
    err = np.abs(zb[ok][inside] - db)[db > 0]
    assert len(err) > 100, "frames do not overlap"
    return float(np.median(err))


def surface_distance(rm, xyz: np.ndarray) -> np.ndarray:
    import open3d as o3d

    return rm.scene.compute_distance(o3d.core.Tensor(xyz.astype(np.float32))).numpy()


def run_cli(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, str(ROOT / "app.py"), "ingest", *args], capture_output=True, text=True,
                          timeout=120)


# --- Record3D ---------------------------------------------------------------------------------------
def test_record3d_zip_conventions_and_sizes(tmp_path, rm):
    init = np.eye(4)
    init[:3, 3] = (0.2, -0.1, 0.05)
    c, s = np.cos(0.3), np.sin(0.3)
    init[:3, :3] = [[c, -s, 0], [s, c, 0], [0, 0, 1]]
    path, poses = make_record3d(tmp_path / "cap", rm, rgb_size=(160, 120), depth_size=(96, 72), init_pose=init)
    assert detect_format(path) == "record3d"
    scene = open_capture(path)
    frames = list(scene.iter_frames())
    assert len(frames) == 4
    f0 = frames[0]
    assert f0.depth.shape == (72, 96) and f0.rgb.shape == (120, 160, 3) and f0.confidence.shape == (72, 96)
    assert (f0.depth_intrinsics.width, f0.depth_intrinsics.height) == (96, 72)
    np.testing.assert_allclose(f0.depth_intrinsics.fx, 0.9 * 160 * 96 / 160, rtol=1e-6)
    for fr, want in zip(frames, poses):  # initPose on the left, ARKit -> OpenCV camera axes
        np.testing.assert_allclose(fr.pose, want, atol=1e-6)
    assert set(np.unique(f0.confidence)) == {1, 2}
    assert reprojection_error(frames[0], frames[2]) < 0.01


def test_record3d_folder_ingest_fuses_onto_the_geometry(tmp_path, rm):
    cap = tmp_path / "unzipped"
    cap.mkdir()
    make_record3d(cap, rm, n=3, rgb_size=(128, 96), depth_size=(80, 60), as_zip=False)
    out = ingest_capture(cap, tmp_path / "scene", fusion=FusionConfig(voxel=0.02))
    store = SceneStore(out)
    assert len(store) == 3
    cloud = store.cloud()
    assert len(cloud) > 500
    assert np.median(surface_distance(rm, cloud.xyz)) < 0.01
    # The low-confidence band (top rows, conf 1) is not fused: no point is seen only through it.
    fr = store.load_frame(0)
    assert fr.confidence is not None and fr.confidence[:2].max() == 1
    # Unzipped JPEGs are stored byte for byte.
    assert (out / store.frame_records[0]["color"]).read_bytes() == (cap / "rgbd" / "0.jpg").read_bytes()


def test_record3d_corrupt_frames_are_skipped_with_a_warning(tmp_path, rm, caplog):
    path, _ = make_record3d(tmp_path / "cap", rm, n=6, corrupt={1: "depth_size", 2: "jpg", 3: "depth_bytes"})
    # Damage member data inside the zip too (CRC mismatch on read).
    with zipfile.ZipFile(path) as z:
        info = z.getinfo("rgbd/4.depth")
    data = bytearray(path.read_bytes())
    start = info.header_offset + 30 + len(info.filename) + len(info.extra)
    data[start + 5: start + 25] = bytes(20)
    path.write_bytes(bytes(data))
    with caplog.at_level(logging.WARNING):
        out = ingest_capture(path, tmp_path / "scene", fusion=FusionConfig(voxel=0.03))
    store = SceneStore(out)
    assert [r["id"] for r in store.frame_records] == [0, 5]
    text = caplog.text
    assert "1.depth" in text and "expected 96x72" in text and "2.jpg" in text
    assert "3.depth: not LZFSE" in text and "4.depth: unreadable" in text


def test_record3d_nan_pose_frame_is_skipped(tmp_path, rm, caplog):
    path, poses = make_record3d(tmp_path / "cap", rm, n=3)
    with zipfile.ZipFile(path) as z:
        members = {n: z.read(n) for n in z.namelist()}
    meta = json.loads(members["metadata"])
    meta["poses"][1][0] = float("nan")
    members["metadata"] = json.dumps(meta).encode()
    with zipfile.ZipFile(path, "w") as z:
        for n, d in members.items():
            z.writestr(n, d)
    with caplog.at_level(logging.WARNING):
        scene = open_capture(path)
    assert len(scene) == 2 and "NaN" in caplog.text


def test_record3d_per_frame_intrinsics(tmp_path, rm):
    coeffs = [[144.0, 144.0, 79.5, 59.5], [150.0, 151.0, 80.0, 60.0]]
    path, _ = make_record3d(tmp_path / "cap", rm, n=2, meta_override={"perFrameIntrinsicCoeffs": coeffs})
    f0, f1 = open_capture(path).iter_frames()
    assert f1.color_intrinsics.fx == 150.0 and f1.color_intrinsics.fy == 151.0
    assert f1.depth_intrinsics.fx == pytest.approx(150.0 * 96 / 160)
    assert f0.color_intrinsics.fx == 144.0


def test_record3d_depth_size_inferred_when_dw_dh_missing(tmp_path, rm):
    path, _ = make_record3d(tmp_path / "cap", rm, n=2, rgb_size=(200, 150), depth_size=(120, 90),
                            meta_override={"dw": None, "dh": None})
    fr = next(open_capture(path).iter_frames())
    assert fr.depth.shape == (90, 120)


# --- ScanNet ----------------------------------------------------------------------------------------
def test_scannet_reads_intrinsics_skips_inf_pose_and_copies_files(tmp_path, rm, caplog):
    path, poses = make_scannet(tmp_path / "scan", rm, n=4, bad_pose=1)
    assert detect_format(path) == "scannet"
    with caplog.at_level(logging.WARNING):
        scene = open_capture(path)
    assert len(scene) == 3 and "NaN/inf" in caplog.text
    frames = list(scene.iter_frames())
    assert frames[0].rgb.shape == (120, 160, 3) and frames[0].depth.shape == (60, 80)
    assert frames[0].color_intrinsics.fx == pytest.approx(0.9 * 160)
    assert frames[0].depth_intrinsics.fx == pytest.approx(0.9 * 80)
    np.testing.assert_allclose(frames[1].pose, poses[2], atol=1e-9)
    assert reprojection_error(frames[0], frames[1]) < 0.01
    out = ingest_capture(path, tmp_path / "scene", fusion=FusionConfig(voxel=0.02))
    store = SceneStore(out)
    assert [r["id"] for r in store.frame_records] == [0, 2, 3]
    assert (out / "frames/000002.depth.png").read_bytes() == (path / "depth" / "2.png").read_bytes()
    assert np.median(surface_distance(rm, store.cloud().xyz)) < 0.01


# --- 7-Scenes ---------------------------------------------------------------------------------------
def test_sevenscenes_invalid_depth_gravity_and_reprojection(tmp_path, rm):
    path, poses = make_sevenscenes(tmp_path / "seq", rm, n=3, gravity=(0.0, 0.6, 0.8))
    assert detect_format(path) == "sevenscenes"
    scene = open_capture(path)
    frames = list(scene.iter_frames())
    assert [f.index for f in frames] == [0, 10, 20]
    assert frames[0].depth[:4, :4].max() == 0  # 65535 = no depth
    assert reprojection_error(frames[0], frames[2]) < 0.01
    # Metric depth: millimetres read as metres exactly (the rendered z-depth, to the 1 mm quantisation).
    truth, _ = render(rm, K_of(96, 72), 96, 72, poses[0])
    ok = (truth > 0) & (frames[0].depth > 0)
    assert ok.mean() > 0.9 and np.abs(frames[0].depth[ok] - truth[ok]).max() <= 0.0006
    T = np.array(scene.transforms["gravity_align"])
    np.testing.assert_allclose(T[:3, :3] @ [0.0, 0.6, 0.8], [0, 0, -1], atol=1e-9)
    np.testing.assert_allclose(T[:3, :3] @ T[:3, :3].T, np.eye(3), atol=1e-9)
    out = ingest_capture(path, tmp_path / "scene", fusion=FusionConfig(voxel=0.02), stride=2)
    store = SceneStore(out)
    assert len(store) == 2 and store.meta["transforms"]["gravity_align"] == scene.transforms["gravity_align"]
    assert np.median(surface_distance(rm, store.cloud().xyz)) < 0.01  # fused in the capture's frame, to scale
    # Depth with 65535 markers is re-encoded (0 = invalid), not copied.
    assert store.load_frame(0).depth[:4, :4].max() == 0


def test_real_redkitchen_frames_agree_by_reprojection(redkitchen):
    scene = open_capture(redkitchen, max_frames=12)
    frames = list(scene.iter_frames())
    assert frames[0].depth.shape == (480, 640)
    errs = [reprojection_error(frames[i], frames[i + 1], step=4) for i in (0, 5, 10)]
    assert max(errs) < 0.02, errs
    g = np.array(scene.transforms["gravity_align"])[:3, :3] @ np.loadtxt(redkitchen / "gravity-direction.txt")
    np.testing.assert_allclose(g / np.linalg.norm(g), [0, 0, -1], atol=1e-6)


def test_real_redkitchen_ingest_subset(redkitchen, tmp_path):
    out = ingest_capture(redkitchen, tmp_path / "rk", max_frames=8, stride=10)
    store = SceneStore(out)
    assert len(store) == 8 and len(store.cloud()) > 50_000
    n = store.cloud().normals
    assert np.mean(np.linalg.norm(n, axis=1) > 0.5) > 0.95
    # Depth-image normals agree with a smooth local plane fit (PCA over 8 cm) of the fused cloud.
    from scipy.spatial import cKDTree

    xyz = store.cloud().xyz.astype(np.float64)
    tree = cKDTree(xyz)
    idx = np.random.default_rng(0).choice(len(xyz), 1500, replace=False)
    cos = []
    for i, nb in zip(idx, tree.query_ball_point(xyz[idx], r=0.08)):
        if len(nb) >= 20:
            evals, evecs = np.linalg.eigh(np.cov(xyz[nb].T))
            cos.append(abs(float(evecs[:, 0] @ n[i])))
    assert np.median(cos) > 0.95
    # Colour JPEGs are copied byte for byte.
    assert (out / store.frame_records[0]["color"]).read_bytes() == (redkitchen / "frame-000000.color.jpg").read_bytes()


# --- SceneFun3D -------------------------------------------------------------------------------------
def test_scenefun3d_laser_scan_ground_truth_and_poses(tmp_path, rm):
    path, info = make_scenefun3d(tmp_path, rm, n=3)
    assert detect_format(path) == "scenefun3d"
    scene = open_capture(path)
    frames = list(scene.iter_frames())
    assert len(frames) == 3
    for fr, want in zip(frames, info["poses"]):
        np.testing.assert_allclose(fr.pose, want, atol=1e-6)
    assert reprojection_error(frames[0], frames[2]) < 0.01
    out = ingest_capture(path, tmp_path / "scene")
    store = SceneStore(out)
    cloud = store.cloud()
    np.testing.assert_allclose(cloud.xyz, info["xyz"], atol=1e-6)  # the laser scan is the reference cloud
    assert np.mean(np.linalg.norm(cloud.normals, axis=1) > 0.5) > 0.95
    parts = store.gt_parts()
    assert [(p["part"], p["affordance"]) for p in parts] == [("tip_push", "tip_push"), ("hook_pull", "hook_pull")]
    assert parts[1]["object"] == "drawer" and parts[0]["object"] == "microwave"
    assert parts[1]["description"] == "Open the bottom drawer of the cabinet"
    ids = store.gt_part_ids()
    ann = info["annotations"]
    assert np.all(ids[ann[0]["indices"]] == 0) and np.all(ids[ann[1]["indices"]] == 1)
    assert np.all(ids[ann[2]["indices"]] == -1)  # "exclude" is no part
    assert {q["text"]: q["targets"] for q in store.queries()}["Open the bottom drawer of the cabinet"] == [1]
    # Laser-scan points on the cube top project onto frame depth (poses are in the scan frame).
    fr = store.load_frame(0)
    p = info["xyz"][ann[0]["indices"]].astype(np.float64)
    cam = (np.linalg.inv(fr.pose) @ np.c_[p, np.ones(len(p))].T)[:3]
    K = fr.depth_intrinsics
    u = np.rint(cam[0] / cam[2] * K.fx + K.cx).astype(int)
    v = np.rint(cam[1] / cam[2] * K.fy + K.cy).astype(int)
    ok = (u >= 0) & (u < K.width) & (v >= 0) & (v < K.height)
    assert ok.sum() > 10
    assert np.median(np.abs(fr.depth[v[ok], u[ok]] - cam[2][ok])) < 0.01


def test_scenefun3d_bad_annotation_index_is_an_input_error(tmp_path, rm):
    path, info = make_scenefun3d(tmp_path, rm, n=2, points=2000)
    ann_file = path / f"{path.name}_annotations.json"
    data = json.loads(ann_file.read_text())
    data["annotations"][0]["indices"].append(10**7)
    ann_file.write_text(json.dumps(data))
    with pytest.raises(InputError, match="outside the laser scan"):
        open_capture(path)


# --- bad input through the CLI ------------------------------------------------------------------------
def _bad_inputs(tmp_path: Path, rm) -> dict[str, Path]:
    cases = {}
    (tmp_path / "empty").mkdir()
    cases["empty folder"] = tmp_path / "empty"
    p = tmp_path / "garbage.r3d"
    p.write_bytes(b"this is not a zip file" * 100)
    cases["not a zip"] = p
    good, _ = make_record3d(tmp_path / "good", rm, n=2)
    data = good.read_bytes()
    p = tmp_path / "truncated.r3d"
    p.write_bytes(data[: len(data) // 2])
    cases["truncated zip"] = p
    for name, override in (("missing K", {"K": None}), ("short K", {"K": [1.0] * 8})):
        path, _ = make_record3d(tmp_path / name.replace(" ", "_"), rm, n=2, meta_override=override)
        cases[name] = path
    seq, _ = make_sevenscenes(tmp_path / "nopose", rm, n=2)
    for f in seq.glob("*.pose.txt"):
        f.write_text("nan " * 16)
    cases["no usable poses"] = seq
    path, _ = make_record3d(tmp_path / "allbad", rm, n=2, corrupt={0: "depth_size", 1: "depth_bytes"})
    cases["no usable frames"] = path
    return cases


def test_cli_bad_captures_are_one_line_exit_2_nothing_written(tmp_path, rm):
    for problem, src in _bad_inputs(tmp_path, rm).items():
        out = tmp_path / "out" / problem.replace(" ", "_")
        proc = run_cli(str(src), "--out", str(out))
        assert proc.returncode == 2, (problem, proc.stderr)
        lines = proc.stderr.strip().splitlines()
        assert len(lines) == 1 and "Traceback" not in proc.stderr, (problem, proc.stderr)
        assert str(src.name) in lines[0] or str(src) in lines[0], (problem, lines[0])
        assert not out.exists(), problem
        # Nothing else either: no staging folder beside the output (the parent may not even exist).
        assert not out.parent.exists() or not list(out.parent.iterdir()), (problem, list(out.parent.iterdir()))


def test_cli_ingest_record3d_ok_with_a_corrupt_frame(tmp_path, rm):
    path, _ = make_record3d(tmp_path / "cap", rm, n=4, corrupt={2: "depth_size"})
    proc = run_cli(str(path), "--out", str(tmp_path / "scene"), "--voxel", "0.02")
    assert proc.returncode == 0, proc.stderr
    assert "3 frames" in proc.stdout
    assert proc.stderr.strip().splitlines() == [ln for ln in proc.stderr.strip().splitlines() if "warning" in ln]
    assert "2.depth" in proc.stderr
    assert SceneStore(tmp_path / "scene").meta["source"]["format"] == "record3d"


def test_real_redkitchen_colour_intrinsics_align_edges_better(redkitchen):
    """The Kinect v1 colour estimate puts depth edges on colour edges better than reusing the depth matrix."""
    import cv2

    fr = next(open_capture(redkitchen, stride=30).iter_frames())
    assert fr.color_intrinsics.fx != fr.depth_intrinsics.fx
    grey = cv2.cvtColor(fr.rgb, cv2.COLOR_RGB2GRAY).astype(np.float32)
    g = np.hypot(cv2.Sobel(grey, cv2.CV_32F, 1, 0), cv2.Sobel(grey, cv2.CV_32F, 0, 1))
    gd = np.hypot(cv2.Sobel(fr.depth, cv2.CV_32F, 1, 0), cv2.Sobel(fr.depth, cv2.CV_32F, 0, 1))
    v, u = np.nonzero((gd > 0.5) & (fr.depth > 0))
    K = fr.depth_intrinsics
    xn, yn = (u - K.cx) / K.fx, (v - K.cy) / K.fy

    def edge_score(C):
        cu = np.clip(np.rint(xn * C.fx + C.cx), 0, 639).astype(int)
        cv = np.clip(np.rint(yn * C.fy + C.cy), 0, 479).astype(int)
        return g[cv, cu].mean()

    assert edge_score(fr.color_intrinsics) > 1.05 * edge_score(fr.depth_intrinsics)

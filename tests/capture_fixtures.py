"""Builders of small captures in each supported format, rendered from known geometry.

The geometry is a closed box room (4 x 4 x 2.5 m, z up) with a cube on the floor, raycast with Open3D's
RaycastingScene; colours are a smooth function of the world position. Every builder returns the ground-truth
camera-to-world poses (OpenCV axes) it wrote, so tests can check the readers' conventions.
"""
from __future__ import annotations

import json
import os
import zipfile
from dataclasses import dataclass
from pathlib import Path

os.environ.setdefault("EGL_PLATFORM", "surfaceless")

import cv2
import numpy as np

from ovaf_app.render.views import look_at_pose

GL_TO_CV = np.diag([1.0, -1.0, -1.0, 1.0])
CUBE = ((0.3, -0.3, 0.0), (0.9, 0.3, 0.6))


@dataclass
class Room:
    scene: object       # open3d.t.geometry.RaycastingScene
    mesh: object        # open3d.geometry.TriangleMesh (legacy), outward normals irrelevant


def room() -> Room:
    import open3d as o3d

    walls = o3d.geometry.TriangleMesh.create_box(4.0, 4.0, 2.5)
    walls.translate((-2.0, -2.0, 0.0))
    (x0, y0, z0), (x1, y1, z1) = CUBE
    cube = o3d.geometry.TriangleMesh.create_box(x1 - x0, y1 - y0, z1 - z0)
    cube.translate((x0, y0, z0))
    mesh = walls + cube
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.t.geometry.TriangleMesh.from_legacy(mesh))
    return Room(scene, mesh)


def look_at(eye, target, up=(0.0, 0.0, 1.0)) -> np.ndarray:
    """OpenCV camera-to-world (x right, y down, z forward) at `eye` looking at `target`."""
    return look_at_pose(eye, target, up)


def default_poses(n: int = 4) -> list[np.ndarray]:
    """A short handheld-like arc looking at the cube."""
    out = []
    for i in range(n):
        a = -0.9 + 0.35 * i
        eye = (-0.2 + 1.3 * np.cos(a) - 0.6, 1.3 * np.sin(a), 1.3 + 0.05 * i)
        out.append(look_at(eye, (0.6, 0.0, 0.35)))
    return out


def K_of(w: int, h: int, f_rel: float = 0.9) -> np.ndarray:
    f = f_rel * w
    return np.array([[f, 0, (w - 1) / 2], [0, f, (h - 1) / 2], [0, 0, 1.0]])


def render(rm: Room, K: np.ndarray, w: int, h: int, c2w: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """z-depth (h, w) float32 metres (0 = miss) and RGB (h, w, 3) uint8 colouring the hit points."""
    import open3d as o3d

    u, v = np.meshgrid(np.arange(w, dtype=np.float64), np.arange(h, dtype=np.float64))
    d_cam = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones_like(u)], -1)
    d_world = d_cam @ c2w[:3, :3].T
    rays = np.concatenate([np.broadcast_to(c2w[:3, 3], d_world.shape), d_world], -1).astype(np.float32)
    t = rm.scene.cast_rays(o3d.core.Tensor(rays))["t_hit"].numpy()
    depth = np.where(np.isfinite(t), t, 0).astype(np.float32)  # direction has z = 1: t is z-depth
    p = c2w[:3, 3] + d_world * depth[..., None]
    rgb = np.stack([128 + 100 * np.sin(4 * p[..., 0]), 128 + 100 * np.sin(4 * p[..., 1] + 1),
                    128 + 100 * np.sin(4 * p[..., 2] + 2)], -1)
    return depth, np.clip(rgb, 0, 255).astype(np.uint8)


def _jpg(path: Path, rgb: np.ndarray) -> None:
    cv2.imwrite(str(path), cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, 95])


def _png(path: Path, img: np.ndarray) -> None:
    if img.ndim == 3:
        img = cv2.cvtColor(img, cv2.COLOR_RGB2BGR)
    cv2.imwrite(str(path), img)


def _mm(depth: np.ndarray) -> np.ndarray:
    return np.clip(np.rint(depth * 1000), 0, 65535).astype(np.uint16)


def _quat7(T: np.ndarray) -> list[float]:
    from scipy.spatial.transform import Rotation

    return [*Rotation.from_matrix(T[:3, :3]).as_quat().tolist(), *T[:3, 3].tolist()]  # qx,qy,qz,qw,px,py,pz


def sample_surface(rm: Room, n: int, seed: int = 0) -> np.ndarray:
    """n points uniformly on the room's triangles (deterministic)."""
    V = np.asarray(rm.mesh.vertices)
    T = np.asarray(rm.mesh.triangles)
    a, b, c = V[T[:, 0]], V[T[:, 1]], V[T[:, 2]]
    area = 0.5 * np.linalg.norm(np.cross(b - a, c - a), axis=1)
    rng = np.random.default_rng(seed)
    t = rng.choice(len(T), n, p=area / area.sum())
    r1, r2 = rng.random(n), rng.random(n)
    s = np.sqrt(r1)
    p = (1 - s)[:, None] * a[t] + (s * (1 - r2))[:, None] * b[t] + (s * r2)[:, None] * c[t]
    return p.astype(np.float32)


# --- Record3D -------------------------------------------------------------------------------------
def make_record3d(out: Path, rm: Room | None = None, n: int = 4, rgb_size=(160, 120), depth_size=(96, 72),
                  as_zip: bool = True, init_pose: np.ndarray | None = None, meta_override: dict | None = None,
                  corrupt: dict | None = None) -> tuple[Path, list[np.ndarray]]:
    """A .r3d capture (zip or folder). `corrupt` maps frame index -> "depth_size" | "depth_bytes" | "jpg".
    Returns (path, true OpenCV camera-to-world poses)."""
    import liblzfse

    rm = rm or room()
    w, h = rgb_size
    dw, dh = depth_size
    K = K_of(w, h)
    Kd = K.copy()
    Kd[0] *= dw / w
    Kd[1] *= dh / h
    Kd[0, 2] = (K[0, 2] + 0.5) * dw / w - 0.5
    Kd[1, 2] = (K[1, 2] + 0.5) * dh / h - 0.5
    init = np.eye(4) if init_pose is None else init_pose
    poses = default_poses(n)
    members: dict[str, bytes] = {}
    stored = []
    for i, c2w in enumerate(poses):
        depth, _ = render(rm, Kd, dw, dh, c2w)
        _, rgb = render(rm, K, w, h, c2w)
        conf = np.full((dh, dw), 2, np.uint8)
        conf[: dh // 8] = 1  # a low-confidence band at the top
        members[f"rgbd/{i}.jpg"] = cv2.imencode(".jpg", cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))[1].tobytes()
        blob = depth.astype(np.float32).tobytes()
        kind = (corrupt or {}).get(i)
        if kind == "depth_size":
            blob = blob[: len(blob) // 2]
        members[f"rgbd/{i}.depth"] = liblzfse.compress(blob) if kind != "depth_bytes" else b"garbage"
        members[f"rgbd/{i}.conf"] = liblzfse.compress(conf.tobytes())
        if kind == "jpg":
            members[f"rgbd/{i}.jpg"] = b"not a jpeg"
        stored.append(_quat7(np.linalg.inv(init) @ c2w @ GL_TO_CV))  # ARKit/OpenGL axes, before initPose
    meta = {"w": w, "h": h, "dw": dw, "dh": dh, "K": K.T.ravel().tolist(), "poses": stored,
            "initPose": _quat7(init), "fps": 30}
    meta.update(meta_override or {})
    for k, v in list(meta.items()):
        if v is None:
            del meta[k]
    members["metadata"] = json.dumps(meta).encode()
    if as_zip:
        out = out.with_suffix(".r3d")
        with zipfile.ZipFile(out, "w", zipfile.ZIP_STORED) as z:
            for name, data in members.items():
                z.writestr(name, data)
    else:
        for name, data in members.items():
            (out / name).parent.mkdir(parents=True, exist_ok=True)
            (out / name).write_bytes(data)
    return out, poses


# --- ScanNet ----------------------------------------------------------------------------------------
def make_scannet(out: Path, rm: Room | None = None, n: int = 4, bad_pose: int | None = 1,
                 color_size=(160, 120), depth_size=(80, 60)) -> tuple[Path, list[np.ndarray]]:
    rm = rm or room()
    for d in ("color", "depth", "pose", "intrinsic"):
        (out / d).mkdir(parents=True, exist_ok=True)
    Kc, Kd = K_of(*color_size), K_of(*depth_size)
    for name, K in (("intrinsic_color.txt", Kc), ("intrinsic_depth.txt", Kd)):
        M = np.eye(4)
        M[:3, :3] = K
        np.savetxt(out / "intrinsic" / name, M)
    poses = default_poses(n)
    for i, c2w in enumerate(poses):
        depth, _ = render(rm, Kd, *depth_size, c2w)
        _, rgb = render(rm, Kc, *color_size, c2w)
        _jpg(out / "color" / f"{i}.jpg", rgb)
        _png(out / "depth" / f"{i}.png", _mm(depth))
        np.savetxt(out / "pose" / f"{i}.txt", np.full((4, 4), -np.inf) if i == bad_pose else c2w)
    return out, poses


# --- 7-Scenes ---------------------------------------------------------------------------------------
def make_sevenscenes(out: Path, rm: Room | None = None, n: int = 4, size=(96, 72), gravity=(0.0, 0.0, -1.0),
                     saturate: bool = True) -> tuple[Path, list[np.ndarray]]:
    rm = rm or room()
    out.mkdir(parents=True, exist_ok=True)
    K = K_of(*size)
    np.savetxt(out / "camera-intrinsics.txt", K)
    if gravity is not None:
        np.savetxt(out / "gravity-direction.txt", np.asarray(gravity, np.float64))
    poses = default_poses(n)
    for i, c2w in enumerate(poses):
        depth, rgb = render(rm, K, *size, c2w)
        mm = _mm(depth)
        if saturate:
            mm[:4, :4] = 65535  # Kinect "no depth" marker
        stem = f"frame-{i * 10:06d}"
        _png(out / f"{stem}.color.png", rgb)
        _png(out / f"{stem}.depth.png", mm)
        np.savetxt(out / f"{stem}.pose.txt", c2w)
    return out, poses


# --- SceneFun3D -------------------------------------------------------------------------------------
def make_scenefun3d(root: Path, rm: Room | None = None, n: int = 3, visit: str = "420673", video: str = "42445198",
                    size=(96, 72), points: int = 6000, transform: np.ndarray | None = None,
                    clutter: int = 0) -> tuple[Path, dict]:
    """A visit folder; returns (path, info with 'poses', 'xyz', 'annotations').

    `transform` (4x4, laser scan -> ARKit coordinates, as the toolkit's <video_id>_transform.npy) adds the
    low-resolution ARKit stream (lowres_wide, lowres_depth, confidence, lowres_wide_intrinsics, lowres_poses.traj
    in ARKit coordinates, 1 ms off the hires timestamps). `clutter` > 0 puts that many points outside the room at
    the start of the scan and writes a crop mask dropping them (annotation indices shift by `clutter`); info then
    has 'scan_xyz' (the whole scan) and 'keep'.
    """
    from ovaf_app.scene.ply import write_ply

    rm = rm or room()
    out = root / visit
    vdir = out / video
    for d in ("hires_wide", "hires_depth", "hires_wide_intrinsics"):
        (vdir / d).mkdir(parents=True, exist_ok=True)
    xyz = sample_surface(rm, points)
    scan = xyz
    if clutter:
        junk = np.random.default_rng(1).uniform((5.0, -1.0, 0.0), (6.0, 1.0, 1.0), (clutter, 3)).astype(np.float32)
        scan = np.concatenate([junk, xyz])
        keep = np.r_[np.zeros(clutter, bool), np.ones(len(xyz), bool)]
        np.save(out / f"{visit}_crop_mask.npy", keep)
    rgb = np.full((len(scan), 3), 180, np.uint8)
    write_ply(out / f"{visit}_laser_scan.ply", {"x": scan[:, 0], "y": scan[:, 1], "z": scan[:, 2],
                                                "red": rgb[:, 0], "green": rgb[:, 1], "blue": rgb[:, 2]})
    (x0, y0, z0), (x1, y1, z1) = CUBE
    top = np.flatnonzero((np.abs(xyz[:, 2] - z1) < 1e-4) & (xyz[:, 0] > x0) & (xyz[:, 0] < x1)) + clutter
    front = np.flatnonzero(np.abs(xyz[:, 0] - x0) < 1e-4) + clutter
    floor = np.flatnonzero(np.abs(xyz[:, 2]) < 1e-4)[:50] + clutter
    annotations = [{"annot_id": "a-top", "indices": top.tolist(), "label": "tip_push"},
                   {"annot_id": "a-front", "indices": front.tolist(), "label": "hook_pull"},
                   {"annot_id": "a-excl", "indices": floor.tolist(), "label": "exclude"}]
    (out / f"{visit}_annotations.json").write_text(json.dumps({"visit_id": visit, "annotations": annotations}))
    (out / f"{visit}_descriptions.json").write_text(json.dumps({"visit_id": visit, "descriptions": [
        {"desc_id": "d1", "annot_id": ["a-front"], "description": "Open the bottom drawer of the cabinet"},
        {"desc_id": "d2", "annot_id": ["a-top"], "description": "Press the button on the microwave"}]}))
    K = K_of(*size)
    poses = default_poses(n)
    lines = []
    for i, c2w in enumerate(poses):
        ts = 100.0 + 0.1 * i
        stem = f"{video}_{ts:.3f}"
        depth, rgb = render(rm, K, *size, c2w)
        _jpg(vdir / "hires_wide" / f"{stem}.jpg", rgb)
        _png(vdir / "hires_depth" / f"{stem}.png", _mm(depth))
        (vdir / "hires_wide_intrinsics" / f"{stem}.pincam").write_text(
            f"{size[0]} {size[1]} {K[0, 0]} {K[1, 1]} {K[0, 2]} {K[1, 2]}\n")
        w2c = np.linalg.inv(c2w)
        aa = cv2.Rodrigues(w2c[:3, :3])[0].ravel()
        lines.append(" ".join(f"{v:.9f}" for v in [ts, *aa, *w2c[:3, 3]]))
    (vdir / "hires_poses.traj").write_text("\n".join(lines) + "\n")
    info = {"poses": poses, "xyz": xyz, "annotations": annotations}
    if clutter:
        info.update(scan_xyz=scan, keep=keep)
    if transform is not None:
        _scenefun3d_lowres(vdir, rm, video, poses, np.asarray(transform, np.float64), size)
    return out, info


def _scenefun3d_lowres(vdir: Path, rm: Room, video: str, poses: list[np.ndarray], T: np.ndarray, size) -> None:
    """The ARKit stream of one video: poses in ARKit coordinates (T @ laser-frame pose) and the transform file."""
    for d in ("lowres_wide", "lowres_depth", "lowres_wide_intrinsics", "confidence"):
        (vdir / d).mkdir(parents=True, exist_ok=True)
    np.save(vdir / f"{video}_transform.npy", T)
    K = K_of(*size, f_rel=0.8)
    lines = []
    for i, c2w in enumerate(poses):
        ts = 100.001 + 0.1 * i
        stem = f"{video}_{ts:.3f}"
        depth, rgb = render(rm, K, *size, c2w)
        _png(vdir / "lowres_wide" / f"{stem}.png", rgb)
        _png(vdir / "lowres_depth" / f"{stem}.png", _mm(depth))
        _png(vdir / "confidence" / f"{stem}.png", np.full(depth.shape, 2, np.uint8))
        (vdir / "lowres_wide_intrinsics" / f"{stem}.pincam").write_text(
            f"{size[0]} {size[1]} {K[0, 0]} {K[1, 1]} {K[0, 2]} {K[1, 2]}\n")
        w2c = np.linalg.inv(T @ c2w)
        aa = cv2.Rodrigues(w2c[:3, :3])[0].ravel()
        lines.append(" ".join(f"{v:.9f}" for v in [ts, *aa, *w2c[:3, 3]]))
    (vdir / "lowres_poses.traj").write_text("\n".join(lines) + "\n")

"""A query's answer as a binary glTF (.glb) for any 3D viewer, written with trimesh.

Nodes (all children of NODE_ROOT, whose transform turns the scene's up direction into glTF's +Y, so viewers
show the room upright; every child's coordinates are the scene's cloud.ply frame, metres):
  NODE_SCENE            the cloud minus the selection, in the render's display colours (render/colors.py)
  NODE_REGION           the selected points, in the render's highlight colour
  gripper_NN            (NN = 1-based rank, best first) a two-finger gripper mesh (render/gripper.py, opened to
                        the target's width) whose node transform is the target's pose (z = approach, x = closing)
Vertex colours are stored linear (glTF's COLOR_0 convention): viewers encode them to sRGB, as the renderer does.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from ..io_utils import atomic_path
from ..io_checks import check_writable
from ..render.colors import TARGET_RGB, point_colors, srgb_to_linear
from ..render.gripper import gripper_mesh
from ..render.views import scene_up
from ..scene.store import SceneStore
from .result import QueryResult

NODE_ROOT = "ovaf_world"
NODE_SCENE = "scene"
NODE_REGION = "region"


def gripper_node(rank: int) -> str:
    return f"gripper_{rank + 1:02d}"


def linear_u8(rgb_u8: np.ndarray) -> np.ndarray:
    """sRGB display colours (N, 3) uint8 -> linear RGBA uint8 (N, 4), as stored in COLOR_0."""
    lin = np.rint(srgb_to_linear(rgb_u8) * 255).astype(np.uint8)
    return np.concatenate([lin, np.full((len(lin), 1), 255, np.uint8)], 1)


def up_to_y(up: np.ndarray) -> np.ndarray:
    """A 4x4 rotation that takes the unit vector `up` to +Y (the shortest rotation; 180 deg about X for -Y)."""
    u = np.asarray(up, np.float64) / np.linalg.norm(up)
    y = np.array([0.0, 1.0, 0.0])
    v, c = np.cross(u, y), float(u @ y)
    T = np.eye(4)
    if c < -1 + 1e-9:
        T[:3, :3] = np.diag([1.0, -1.0, -1.0])
        return T
    vx = np.array([[0, -v[2], v[1]], [v[2], 0, -v[0]], [-v[1], v[0], 0]])
    T[:3, :3] = np.eye(3) + vx + vx @ vx / (1 + c)
    return T


def scene_glb(store: SceneStore, result: QueryResult, mode: str = "highlight"):
    """The trimesh.Scene of one answer (see the module docstring)."""
    import trimesh

    cloud = store.cloud()
    colors = point_colors(cloud.rgb, result, mode)
    sel = np.zeros(len(cloud), bool)
    sel[np.asarray(result.selected, np.int64)] = True
    scene = trimesh.Scene()
    scene.graph.update(frame_from=scene.graph.base_frame, frame_to=NODE_ROOT, matrix=up_to_y(scene_up(store)))
    for name, keep in ((NODE_SCENE, ~sel), (NODE_REGION, sel)):
        if keep.any():
            pc = trimesh.PointCloud(np.asarray(cloud.xyz[keep], np.float32), colors=linear_u8(colors[keep]))
            scene.add_geometry(pc, node_name=name, geom_name=name, parent_node_name=NODE_ROOT)
    rgba = linear_u8(TARGET_RGB[None])[0]
    for rank, region in enumerate(result.regions):
        t = region.target
        if t is None:
            continue
        v, f = gripper_mesh(t.width)
        mesh = trimesh.Trimesh(v, f, process=False)
        mesh.visual = trimesh.visual.ColorVisuals(mesh, face_colors=np.tile(rgba, (len(f), 1)))
        scene.add_geometry(mesh, node_name=gripper_node(rank), geom_name=gripper_node(rank),
                           parent_node_name=NODE_ROOT, transform=np.asarray(t.pose, np.float64))
    return scene


def write_glb(path: str | Path, store: SceneStore, result: QueryResult, force: bool = False) -> Path:
    """Write one answer's .glb atomically."""
    path = check_writable(path, force)
    data = scene_glb(store, result).export(file_type="glb")
    with atomic_path(path) as tmp:
        tmp.write_bytes(data)
    return path

"""Open3D geometry for display, shared by the headless renderer and the GUI: the cloud and grasp-target glyphs."""
from __future__ import annotations

import numpy as np

from ..query.result import GraspTarget, QueryResult
from ..registry import Registry
from .colors import TARGET_RGB, srgb_to_linear

# Grasp-target glyphs of renders and the GUI; the help text is the GUI's label.
TARGET_STYLES: Registry = Registry("target style")
TARGET_STYLES.register("gripper", "gripper", "Gripper")
TARGET_STYLES.register("arrows", "arrows", "Arrows")
TARGET_STYLES.register("frames", "frames", "Frames")
TARGET_STYLES.register("none", "none", "Hidden")


def cloud_geometry(xyz: np.ndarray, colors_u8: np.ndarray):
    """A tensor point cloud (fast to update in place) with display colours pre-linearised for Filament."""
    import open3d as o3d

    pc = o3d.t.geometry.PointCloud(o3d.core.Tensor(np.ascontiguousarray(xyz, np.float32)))
    pc.point.colors = o3d.core.Tensor(srgb_to_linear(colors_u8))
    return pc


def level_of_detail(n: int, max_points: int, seed: int = 0) -> np.ndarray | None:
    """Sorted indices (M,) int64 of a subset of at most `max_points` of `n` points, each kept with the same
    chance (a fixed seed: the same subset every time), so the density thins evenly whatever order the cloud is
    stored in; None when all `n` fit."""
    if n <= max_points:
        return None
    keep = np.flatnonzero(np.random.default_rng(seed).random(n, dtype=np.float32) < max_points / n)
    return keep[:max_points].astype(np.int64)


def missing_from(subset: np.ndarray, points: np.ndarray, max_points: int) -> np.ndarray:
    """The indices of `points` (ascending) that the sorted `subset` lacks, at most `max_points` of them (a
    level_of_detail of them beyond that): what a highlight overlay adds to a cloud drawn at a level of detail."""
    points = np.asarray(points, np.int64)
    if len(subset) == 0:
        lacking = points
    else:
        lacking = points[subset[np.minimum(np.searchsorted(subset, points), len(subset) - 1)] != points]
    thin = level_of_detail(len(lacking), max_points)
    return lacking if thin is None else lacking[thin]


def glyph_length(result: QueryResult) -> float:
    """Arrow/frame size from the regions' sizes: visible next to the part, never dwarfing the scene."""
    sizes = [float(np.max(r.extent)) for r in result.regions if r.target is not None]
    return float(np.clip(1.2 * (np.median(sizes) if sizes else 0.1), 0.06, 0.3))


def target_meshes(result: QueryResult | None, style: str = "arrows", max_targets: int = 5) -> list:
    """Geometry for the grasp targets of the best regions: a two-finger gripper to scale at the pose
    (render/gripper.py; its outline, an Open3D LineSet), or triangle meshes: an arrow along the approach direction ending at the contact point, or a small
    coordinate frame at the gripper pose."""
    import open3d as o3d

    if result is None or style == "none":
        return []
    if style not in TARGET_STYLES:
        raise ValueError(f"target style {style!r} not in {TARGET_STYLES.names()}")
    length = glyph_length(result)
    meshes = []
    for t in result.targets[:max_targets]:
        if style == "gripper":  # the boxes' edges (a LineSet: draw it with the unlitLine shader)
            from .gripper import gripper_edges

            v, e = gripper_edges(t.width, _pose(t))
            m = o3d.geometry.LineSet(o3d.utility.Vector3dVector(v), o3d.utility.Vector2iVector(e.astype(np.int32)))
            m.paint_uniform_color(srgb_to_linear(TARGET_RGB).astype(np.float64))
            meshes.append(m)
            continue
        if style == "frames":
            m = o3d.geometry.TriangleMesh.create_coordinate_frame(size=length * 0.6)
            m.transform(_pose(t))
        else:
            r = length * 0.04
            m = o3d.geometry.TriangleMesh.create_arrow(cylinder_radius=r, cone_radius=2.2 * r,
                                                       cylinder_height=length * 0.75, cone_height=length * 0.25)
            shift = np.eye(4)
            shift[2, 3] = -length  # the arrow's tip (at +length along z) sits on the contact point
            m.transform(_pose(t) @ shift)
            m.paint_uniform_color(srgb_to_linear(TARGET_RGB).astype(np.float64))
        m.compute_vertex_normals()
        meshes.append(m)
    return meshes


def box_outline(corners: np.ndarray, rgb=(255, 255, 255)):
    """The 12 edges of a box as a LineSet (draw with the unlitLine shader); `corners` as layout.region_corners
    orders them (corner i's sign bits: x = i & 4, y = i & 2, z = i & 1)."""
    import open3d as o3d

    edges = [(i, i | b) for i in range(8) for b in (1, 2, 4) if not i & b]
    m = o3d.geometry.LineSet(o3d.utility.Vector3dVector(np.asarray(corners, np.float64)),
                             o3d.utility.Vector2iVector(np.array(edges, np.int32)))
    m.paint_uniform_color(srgb_to_linear(np.array(rgb, np.uint8)).astype(np.float64))
    return m


def _pose(t: GraspTarget) -> np.ndarray:
    """The target's pose (z = approach, origin = contact), rebuilt from position + approach if degenerate."""
    pose = np.asarray(t.pose, np.float64).reshape(4, 4)
    if abs(np.linalg.det(pose[:3, :3]) - 1.0) < 1e-3:
        return pose
    z = np.asarray(t.approach, np.float64)
    z = z / max(np.linalg.norm(z), 1e-12)
    x = np.cross([0.0, 0.0, 1.0] if abs(z[2]) < 0.9 else [1.0, 0.0, 0.0], z)
    x /= np.linalg.norm(x)
    pose = np.eye(4)
    pose[:3, 0], pose[:3, 1], pose[:3, 2], pose[:3, 3] = x, np.cross(z, x), z, t.position
    return pose


def material(shader: str = "defaultUnlit", point_size: float = 3.0):
    import open3d as o3d

    m = o3d.visualization.rendering.MaterialRecord()
    m.shader = shader
    m.point_size = float(point_size)
    return m

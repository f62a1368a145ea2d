"""Per region a grasp target: contact point, approach against the surface normal, 6-DoF pose, width, frame.

Axis convention (also written into every targets file, see AXIS_CONVENTION):
  `pose` is the 4x4 gripper-to-world transform in the scene's world frame (cloud.ply, metres).
  Its columns: x = closing direction (the fingers move along +-x), y = z cross x, z = approach
  (the gripper travels along +z into the surface, i.e. against the outward surface normal).
  The origin is the contact point on the surface. `quaternion_xyzw` is the pose's rotation, scalar last.
Normals in cloud.ply face the cameras that saw the surface, so -normal approaches from the observed side.
The contact point is the region point nearest the region's score-weighted geometric median (weights = score
above the threshold). The weighted mean of a region that spans two parts (a microwave handle with the buttons
beside it) lies between them, off both; the median stays on the heavier part, and is as central as the mean on
a single part (sample scenes, targets on small parts: median 0.9 cm from the part's centre either way). A thin
part (a bar) beside a heavy compact neighbour can still pull it off: the bar resists little across its axis.
The closing direction is the region's thinnest in-plane axis (a handle is closed across, not along).
The target's score is the region's mean similarity.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation

from .result import GraspTarget, Region

AXIS_CONVENTION = (
    "pose = 4x4 gripper-to-world in the scene's cloud.ply frame (metres); columns: x = closing direction "
    "(fingers move along +-x), y = z cross x, z = approach direction (gripper moves along +z into the surface, "
    "against the outward surface normal, from the side the cameras saw); origin = contact point; "
    "quaternion_xyzw = rotation of pose (scalar last); width = gripper opening along x (metres)")

WIDTH_CLEARANCE = 0.01   # metres added to the region's extent along the closing axis
MIN_WIDTH, MAX_WIDTH = 0.005, 0.12
MEDIAN_SAMPLE = 4096      # region points the geometric median iterates over (an even stride of larger regions)
MEDIAN_ITERATIONS = 64
MEDIAN_TOLERANCE = 1e-4   # metres: Weiszfeld's iteration stops once a step moves less than this


@dataclass
class FrameViews:
    """Camera poses and colour intrinsics of a scene's frames, for 'which frame saw this point'."""

    ids: np.ndarray          # (F,) frame ids
    world_to_cam: np.ndarray  # (F, 4, 4)
    centres: np.ndarray      # (F, 3) camera centres in world
    K: np.ndarray            # (F, 4) fx, fy, cx, cy
    size: np.ndarray         # (F, 2) width, height

    @staticmethod
    def from_records(records: list[dict]) -> "FrameViews | None":
        if not records:
            return None
        poses = np.stack([np.asarray(r["pose"], np.float64).reshape(4, 4) for r in records])
        intr = [r["color_intrinsics"] for r in records]
        return FrameViews(np.array([int(r["id"]) for r in records]), np.linalg.inv(poses), poses[:, :3, 3],
                          np.array([[i["fx"], i["fy"], i["cx"], i["cy"]] for i in intr], np.float64),
                          np.array([[i["width"], i["height"]] for i in intr], np.float64))

    def best_frame(self, point: np.ndarray, normal: np.ndarray | None = None, margin: float = 0.05) -> int | None:
        """Id of the frame that sees `point` closest and most centrally (front-facing when a normal is known)."""
        p = self.world_to_cam[:, :3, :3] @ point + self.world_to_cam[:, :3, 3]
        z = p[:, 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            u = self.K[:, 0] * p[:, 0] / z + self.K[:, 2]
            v = self.K[:, 1] * p[:, 1] / z + self.K[:, 3]
        w, h = self.size[:, 0], self.size[:, 1]
        ok = (z > 0.05) & (u >= margin * w) & (u <= (1 - margin) * w) & (v >= margin * h) & (v <= (1 - margin) * h)
        if normal is not None and np.linalg.norm(normal) > 0.5:
            ok &= (self.centres - point) @ normal > 0
        if not ok.any():
            return None
        off = np.hypot((u - self.K[:, 2]) / w, (v - self.K[:, 3]) / h)
        cost = np.where(ok, z * (1.0 + 2.0 * off), np.inf)
        return int(self.ids[int(np.argmin(cost))])

    def nearest_centre(self, point: np.ndarray) -> np.ndarray:
        return self.centres[int(np.argmin(np.linalg.norm(self.centres - point, axis=1)))]


def _unit(v: np.ndarray) -> np.ndarray | None:
    n = float(np.linalg.norm(v))
    return v / n if n > 1e-9 else None


def _any_perpendicular(z: np.ndarray) -> np.ndarray:
    a = np.array([1.0, 0.0, 0.0]) if abs(z[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    x = a - z * (a @ z)
    return x / np.linalg.norm(x)


def pose_from_axes(position: np.ndarray, approach: np.ndarray, closing: np.ndarray) -> np.ndarray:
    """Right-handed 4x4 with z = approach, x = closing made orthogonal to it."""
    z = approach / np.linalg.norm(approach)
    x = closing - z * (closing @ z)
    x = _unit(x)
    if x is None:
        x = _any_perpendicular(z)
    y = np.cross(z, x)
    T = np.eye(4)
    T[:3, 0], T[:3, 1], T[:3, 2], T[:3, 3] = x, y, z, position
    return T


def weighted_geometric_median(p: np.ndarray, w: np.ndarray) -> np.ndarray:
    """argmin_c sum_i w_i |p_i - c| by Weiszfeld's iteration from the weighted mean, over at most MEDIAN_SAMPLE
    evenly strided points (the contact is a voxel-spaced cloud point: the sample's median is close enough)."""
    if len(p) > MEDIAN_SAMPLE:
        keep = np.linspace(0, len(p) - 1, MEDIAN_SAMPLE).astype(np.int64)
        p, w = p[keep], w[keep]
    c = (p * w[:, None]).sum(0) / w.sum()
    for _ in range(MEDIAN_ITERATIONS):
        k = w / np.maximum(np.sqrt(((p - c) ** 2).sum(1)), 1e-9)  # a point at c just pulls hard: stays near it
        step = (p * k[:, None]).sum(0) / k.sum()
        moved = float(np.sqrt(((step - c) ** 2).sum()))
        c = step
        if moved < MEDIAN_TOLERANCE:
            break
    return c


def grasp_target(region: Region, xyz: np.ndarray, normals: np.ndarray, scores: np.ndarray, threshold: float,
                 views: FrameViews | None, affordance: str = "", scenefun3d_label: str = "",
                 radius: float = 0.03, part: str = "") -> GraspTarget:
    """The grasp target of one region (see the module docstring for the axes)."""
    idx = region.point_indices
    p = np.asarray(xyz[idx], np.float64)
    w = np.maximum(np.nan_to_num(np.asarray(scores[idx], np.float64), nan=threshold) - threshold, 0.0) + 1e-6
    centre = weighted_geometric_median(p, w)
    ci = int(np.argmin(((p - centre) ** 2).sum(1)))
    contact = p[ci]
    near = ((p - contact) ** 2).sum(1) <= (2 * radius) ** 2
    normal = _unit(np.asarray(normals[idx][near], np.float64).sum(0))
    if normal is None and views is not None:  # no normals: face the nearest camera instead
        normal = _unit(views.nearest_centre(contact) - contact)
    if normal is None:
        normal = np.array([0.0, 0.0, 1.0])
    approach = -normal
    # Thinnest in-plane axis of the region -> closing direction; its extent -> width.
    q = p - p.mean(0)
    q = q - np.outer(q @ approach, approach)
    if len(p) >= 3:
        evals, evecs = np.linalg.eigh(q.T @ q)
        # eigh sorts ascending; evecs[:, 0] is ~ the approach (flattened), so the minor in-plane axis is 1.
        in_plane = [i for i in range(3) if abs(evecs[:, i] @ approach) < 0.9]
        closing = evecs[:, in_plane[0]] if in_plane else _any_perpendicular(approach)
    else:
        closing = _any_perpendicular(approach)
    pose = pose_from_axes(contact, approach, closing)
    along = q @ pose[:3, 0]
    span = float(np.percentile(along, 98) - np.percentile(along, 2)) if len(along) > 1 else 0.0
    width = float(np.clip(span + WIDTH_CLEARANCE, MIN_WIDTH, MAX_WIDTH))
    quat = Rotation.from_matrix(pose[:3, :3]).as_quat()  # x, y, z, w
    frame_id = views.best_frame(contact, normal) if views is not None else None
    return GraspTarget(position=contact, approach=pose[:3, 2].copy(), pose=pose, quaternion_xyzw=quat, width=width,
                       score=float(np.nanmean(scores[idx])) if len(idx) else 0.0, affordance=affordance,
                       scenefun3d_label=scenefun3d_label, frame_id=frame_id, part=part)

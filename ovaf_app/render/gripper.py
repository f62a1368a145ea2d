"""A two-finger parallel gripper drawn to scale at a grasp target, as boxes in the gripper frame.

Gripper frame = the target's pose (query/grasp.py AXIS_CONVENTION): z = approach (the gripper moves along +z
into the surface), x = closing direction, origin = contact point. The fingers stand at x = +-width/2 (inner faces),
their tips FINGER_DEPTH past the contact along +z; the palm joins them behind, the wrist stem runs back along -z.
Sizes are metres, those of a typical parallel-jaw gripper (e.g. a Franka hand's fingers).
"""
from __future__ import annotations

import numpy as np

FINGER_THICKNESS = 0.008   # along x
FINGER_BREADTH = 0.018     # along y
FINGER_LENGTH = 0.045      # along z
FINGER_DEPTH = 0.02        # fingertips this far past the contact point (the insertion depth)
PALM_THICKNESS = 0.012     # along z
STEM_LENGTH = 0.07
STEM_SIDE = 0.016


def gripper_boxes(width: float) -> list[tuple[np.ndarray, np.ndarray]]:
    """(centre (3,), full extents (3,)) of each box of a gripper opened to `width` metres, in the gripper frame."""
    w = float(width)
    tip = FINGER_DEPTH
    back = tip - FINGER_LENGTH                    # z of the fingers' back ends
    fx = w / 2 + FINGER_THICKNESS / 2
    finger = np.array([FINGER_THICKNESS, FINGER_BREADTH, FINGER_LENGTH])
    boxes = [(np.array([s * fx, 0.0, (tip + back) / 2]), finger) for s in (-1.0, 1.0)]
    boxes.append((np.array([0.0, 0.0, back - PALM_THICKNESS / 2]),
                  np.array([w + 2 * FINGER_THICKNESS, FINGER_BREADTH, PALM_THICKNESS])))
    boxes.append((np.array([0.0, 0.0, back - PALM_THICKNESS - STEM_LENGTH / 2]),
                  np.array([STEM_SIDE, STEM_SIDE, STEM_LENGTH])))
    return boxes


_UNIT_CORNERS = np.array([[x, y, z] for x in (-0.5, 0.5) for y in (-0.5, 0.5) for z in (-0.5, 0.5)])
_BOX_FACES = np.array([[0, 1, 3], [0, 3, 2], [4, 6, 7], [4, 7, 5], [0, 4, 5], [0, 5, 1],
                       [2, 3, 7], [2, 7, 6], [0, 2, 6], [0, 6, 4], [1, 5, 7], [1, 7, 3]], np.int64)


def gripper_mesh(width: float, pose: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Vertices (V, 3) float64 and outward-wound triangles (F, 3) int64 of the gripper; in world metres when a
    4x4 `pose` (gripper-to-world) is given, else in the gripper frame."""
    verts, faces = [], []
    for k, (c, e) in enumerate(gripper_boxes(width)):
        verts.append(c + _UNIT_CORNERS * e)
        faces.append(_BOX_FACES + 8 * k)
    v, f = np.concatenate(verts), np.concatenate(faces)
    if pose is not None:
        pose = np.asarray(pose, np.float64)
        v = v @ pose[:3, :3].T + pose[:3, 3]
    return v, f


_BOX_EDGES = np.array([[0, 1], [2, 3], [4, 5], [6, 7], [0, 2], [1, 3], [4, 6], [5, 7], [0, 4], [1, 5], [2, 6], [3, 7]],
                      np.int64)


def gripper_edges(width: float, pose: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Vertices (V, 3) and edges (E, 2) of the gripper's boxes (its outline), posed like gripper_mesh."""
    v, _ = gripper_mesh(width, pose)
    n = len(v) // 8
    return v, np.concatenate([_BOX_EDGES + 8 * k for k in range(n)])

"""Keyframes: the frames worth labelling, those that add views of the scene.

A sparse sample of the fused cloud (one point per `cell` metres) stands for the scene; a frame "sees" the
sample points that project into its image in front of the camera and agree with its depth image there
(within `depth_tol`, so walls occlude). Each point wants `views` labelled views (or as many as the capture
has). Greedy set cover: the next keyframe is the frame that gives the most points a view they still want,
skipping frames whose pose is within `min_move` metres and `min_turn` degrees of a keyframe (the same
viewpoint again adds no view), until `coverage` of the wanted views are given or the best frame adds fewer
than `min_gain` of the points. A camera lingering on one spot, or passing a place twice, adds nothing.
Only depth images and poses are read (no colour). The choice and its parameters go into the LabelSet's meta
(`keyframes`) and the label cache key (perception/pipeline.py).
"""
from __future__ import annotations

import heapq
import math
from dataclasses import asdict, dataclass
from typing import Any

import cv2
import numpy as np

from ..scene.store import DEPTH_SCALE, SceneStore

MODES = ("auto", "all")


@dataclass(frozen=True)
class KeyframeConfig:
    views: int = 2            # labelled views wanted per sample point (or all it has, if fewer)
    coverage: float = 0.85    # stop once this share of the wanted views is labelled
    min_gain: float = 0.002   # ... or once the best frame adds fewer than this share of the sample points
    min_move: float = 0.10    # metres from the last keyframe ...
    min_turn: float = 10.0    # ... or degrees of rotation
    cell: float = 0.05        # metres between cloud sample points
    depth_tol: float = 0.05   # metres (or 3 % of the depth, whichever is larger)
    max_samples: int = 200_000

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


def _samples(store: SceneStore, cfg: KeyframeConfig) -> np.ndarray:
    """(m, 3) cloud points, one per `cell` grid cell (the first in cloud order), at most max_samples."""
    xyz = store.cloud().xyz
    if len(xyz) == 0:
        return xyz.reshape(0, 3)
    cell = np.floor((xyz - xyz.min(0)) / cfg.cell).astype(np.int64)
    dims = cell.max(0) + 1
    key = (cell[:, 0] * dims[1] + cell[:, 1]) * dims[2] + cell[:, 2]
    _, first = np.unique(key, return_index=True)
    pts = xyz[np.sort(first)]
    if len(pts) > cfg.max_samples:
        pts = pts[np.linspace(0, len(pts) - 1, cfg.max_samples).astype(np.int64)]
    return np.ascontiguousarray(pts, np.float64)


def _depth(store: SceneStore, rec: dict[str, Any]) -> np.ndarray:
    img = cv2.imread(str(store.path / rec["depth"]), cv2.IMREAD_UNCHANGED)
    if img is None:
        return np.zeros((1, 1), np.float32)
    return img.astype(np.float32) / float(store.meta.get("depth_scale", DEPTH_SCALE))


def visible(points: np.ndarray, pose: np.ndarray, K: dict[str, Any], depth: np.ndarray, tol: float) -> np.ndarray:
    """Indices of `points` (world) the camera (camera-to-world `pose`, depth intrinsics K) sees in `depth`."""
    R, t = pose[:3, :3], pose[:3, 3]
    pc = (points - t) @ R  # world -> camera: R^T (p - t), row-wise
    z = pc[:, 2]
    front = np.flatnonzero(z > 0.05)
    h, w = depth.shape[:2]
    sx, sy = w / float(K["width"]), h / float(K["height"])  # the depth image may be smaller than K's size
    u = np.round((K["fx"] * pc[front, 0] / z[front] + K["cx"]) * sx).astype(np.int64)
    v = np.round((K["fy"] * pc[front, 1] / z[front] + K["cy"]) * sy).astype(np.int64)
    inside = (u >= 0) & (u < w) & (v >= 0) & (v < h)
    idx, u, v = front[inside], u[inside], v[inside]
    d = depth[v, u]
    zz = z[idx]
    ok = (d > 0) & (np.abs(zz - d) <= np.maximum(tol, 0.03 * zz))
    return idx[ok]


def _pose_close(a: np.ndarray, b: np.ndarray, cfg: KeyframeConfig) -> bool:
    dt = float(np.linalg.norm(a[:3, 3] - b[:3, 3]))
    c = (np.trace(a[:3, :3].T @ b[:3, :3]) - 1.0) / 2.0
    turn = math.degrees(math.acos(max(-1.0, min(1.0, c))))
    return dt < cfg.min_move and turn < cfg.min_turn


def select_keyframes(store: SceneStore, candidates: list[int], cfg: KeyframeConfig | None = None) -> list[int]:
    """The keyframes (positions in the scene's frame list, ascending) among `candidates`."""
    cfg = cfg or KeyframeConfig()
    pts = _samples(store, cfg)
    recs = store.frame_records
    if len(pts) == 0 or not candidates:
        return list(candidates[:1])
    poses = {i: np.asarray(recs[i]["pose"], np.float64).reshape(4, 4) for i in candidates}
    vis = {i: visible(pts, poses[i], recs[i]["depth_intrinsics"], _depth(store, recs[i]), cfg.depth_tol)
           for i in candidates}
    total = np.zeros(len(pts), np.int32)
    for v in vis.values():
        total[v] += 1
    need = np.minimum(total, cfg.views)
    have = np.zeros(len(pts), np.int32)
    deficit, stop = int(need.sum()), (1.0 - cfg.coverage) * int(need.sum())
    min_gain = max(1, int(cfg.min_gain * len(pts)))
    # Lazy greedy: a frame's gain (its points still short of their views) only shrinks as frames are chosen.
    heap = [(-len(v), i) for i, v in vis.items() if len(v)]
    heapq.heapify(heap)
    chosen: list[int] = []
    while heap and deficit > stop:
        neg, i = heapq.heappop(heap)
        if any(_pose_close(poses[i], poses[j], cfg) for j in chosen):
            continue  # the same viewpoint again adds no view
        v = vis[i]
        gain = int(np.count_nonzero(have[v] < need[v]))
        if heap and gain < -heap[0][0]:
            heapq.heappush(heap, (-gain, i))  # stale: re-queue with its current gain
            continue
        if gain < min_gain:
            break
        short = v[have[v] < need[v]]
        have[short] += 1
        deficit -= len(short)
        chosen.append(i)
    return sorted(chosen) or list(candidates[:1])

"""What a query returns; rendering, the GUI, exports and evaluation all read these."""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np


@dataclass
class GraspTarget:
    position: np.ndarray          # (3,) contact point, world metres
    approach: np.ndarray          # (3,) unit approach direction (gripper moves along it, against the surface normal)
    pose: np.ndarray              # (4, 4) gripper pose: z = approach, x = closing direction, origin = contact
    quaternion_xyzw: np.ndarray   # (4,) rotation of `pose`
    width: float                  # gripper opening estimate, metres
    score: float
    affordance: str
    scenefun3d_label: str
    frame_id: int | None          # a frame that saw the region best, for the operator's reference
    part: str = ""                # the part the region was named as ("refrigerator handle"; "" = unknown)

    def to_dict(self) -> dict[str, Any]:
        return {
            "position": [float(x) for x in self.position],
            "approach": [float(x) for x in self.approach],
            "pose": np.asarray(self.pose, float).tolist(),
            "quaternion_xyzw": [float(x) for x in self.quaternion_xyzw],
            "width": float(self.width), "score": float(self.score), "affordance": self.affordance,
            "scenefun3d_label": self.scenefun3d_label, "frame_id": self.frame_id, "part": self.part,
        }


@dataclass
class Region:
    point_indices: np.ndarray     # (M,) int64 indices into the scene's cloud.ply
    score: float                  # score mass used for ranking
    centroid: np.ndarray          # (3,)
    extent: np.ndarray            # (3,) axis-aligned size
    target: GraspTarget | None = None

    @property
    def part(self) -> str:
        """The part the region was named as (by its target's naming; "" without a target)."""
        return self.target.part if self.target is not None else ""


@dataclass
class QueryResult:
    query: str
    scores: np.ndarray            # (N,) float32 combined similarity per cloud point
    threshold: float
    selected: np.ndarray          # (K,) int64 ascending indices answering: above the threshold (or top-k), less
                                  # the weaker parts an automatic selection's regions were cut from
    regions: list[Region]         # best first
    mode: str = "auto"            # "auto" (histogram peak), "manual", "top-k", "fallback"
    timing_ms: dict[str, float] = field(default_factory=dict)
    head_scores: dict[str, np.ndarray] = field(default_factory=dict)  # per-head cosine, for inspection
    room: str | None = None       # the room the instruction named (query/rooms.py); selection made inside it

    @property
    def targets(self) -> list[GraspTarget]:
        return [r.target for r in self.regions if r.target is not None]

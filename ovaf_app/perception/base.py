"""The Labeler interface: what every labeller (simulated from annotations, or real models) produces per frame."""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Iterable, Iterator, Protocol

import numpy as np

from ..registry import Registry
from ..scene.model import Frame


@dataclass
class AffordanceMap:
    """One affordance/part heatmap of one detection, in the colour image's pixels."""

    part: str                 # knowledge part name, e.g. "handle"
    affordance: str           # e.g. "pull"
    description: str          # the text that is embedded, e.g. "pull the refrigerator handle to open it"
    heat: np.ndarray          # (H, W) float32 in [0, 1], zero outside the detection box


@dataclass
class Detection:
    """One detected object instance in one frame."""

    object_name: str
    box: tuple[float, float, float, float]          # x0, y0, x1, y1 in colour pixels
    score: float
    mask: np.ndarray                                # (H, W) bool instance mask
    affordances: list[AffordanceMap] = field(default_factory=list)
    visual_embedding: np.ndarray | None = None      # (Dv,) float32, L2-normalised


@dataclass
class FrameLabels:
    frame_index: int
    detections: list[Detection]


class Labeler(Protocol):
    """Anything that turns frames into FrameLabels. The label cache key is the config file's settings plus
    `cache_key(...)` (known before anything loads); `config()` records everything that changed the output."""

    name: str
    needs_ground_truth: bool  # only runs on scenes with labels.json + part_ids.npy
    visual_encoder: str   # what visual_embedding lives in, e.g. "clip:openai/clip-vit-base-patch32" or "text:<model>"
    visual_dim: int

    @classmethod
    def create(cls, store: Any, config: dict[str, Any], noise: float | None, text: Any) -> "Labeler": ...

    @staticmethod
    def cache_key(store: Any, config: dict[str, Any], noise: float | None) -> dict[str, Any]: ...

    def config(self) -> dict[str, Any]: ...

    def label_frames(self, frames: Iterable[Frame]) -> Iterator[FrameLabels]: ...


# Every labeller, by the name `label --labeler` and `train --labeler` take ("auto" picks annotations on scenes
# with ground truth, else models). A new labeller is one module with a Labeler class plus one line here.
LABELERS: Registry = Registry("labeller")
LABELERS.register("annotations", "ovaf_app.perception.annotations:AnnotationLabeler",
                  "simulated perception from the scene's ground truth (synthetic, SceneFun3D, labelled captures)")
LABELERS.register("models", "ovaf_app.perception.models:ModelLabeler",
                  "real networks through transformers: OWLv2 detector, CLIPSeg parts, CLIP crops")
LABELER_CHOICES = ("auto", *LABELERS.names())

"""The labelled training set: compact per-point records plus embeddings stored once per id.

Per point: xyz, rgb, affordance id, heatmap value, dynamic weight, detection id, and the index of the frame it
came from (labelled sets; a set made by hand may leave it out). Embeddings live in
two small tables (affordance texts, detections), never copied per point. Affordance id 0 is the
explicit background ("no affordance here"); detection id -1 means "outside every detection".
"""
from __future__ import annotations

import json
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np

from ..errors import InputError
from ..io_utils import atomic_path

BACKGROUND_ID = 0
BACKGROUND_TEXT = "background"
ROW_COLUMNS = ("xyz", "rgb", "aff_id", "heat", "weight", "det_id")  # one row per sample
OPTIONAL_ROW_COLUMNS = ("frame",)  # one row per sample where present


@dataclass
class LabelSet:
    xyz: np.ndarray           # (N, 3) float32 world coordinates
    rgb: np.ndarray           # (N, 3) uint8
    aff_id: np.ndarray        # (N,) int32 index into aff_texts; 0 = background
    heat: np.ndarray          # (N,) float32 heatmap value in [0, 1]
    weight: np.ndarray        # (N,) float32 dynamic weight in [0, 1] (eq. 2's sigmoid gate)
    det_id: np.ndarray        # (N,) int32 index into detections; -1 = none
    aff_texts: list[str]      # aff_texts[0] == BACKGROUND_TEXT
    aff_emb: np.ndarray       # (A, Dt) float32, L2-normalised text embeddings of aff_texts
    det_emb: np.ndarray       # (D, Dv) float32, L2-normalised visual embedding per detection
    detections: list[dict[str, Any]] = field(default_factory=list)  # {"frame", "object", "box", "score"}
    meta: dict[str, Any] = field(default_factory=dict)  # text_encoder, visual_encoder, labeler config, hash
    det_aff_emb: np.ndarray | None = None  # (D, Dt) float32 optional: eq. 2 composite affordance embedding per detection
    frame: np.ndarray | None = None  # (N,) int32 optional: the index of the frame each sample came from

    def __len__(self) -> int:
        return int(self.xyz.shape[0])

    def rows(self, keep: np.ndarray) -> "LabelSet":
        """The samples selected by `keep` (a boolean mask or indices); tables, detections and meta unchanged."""
        return replace(self, **{name: getattr(self, name)[keep] for name in ROW_COLUMNS + OPTIONAL_ROW_COLUMNS
                                if getattr(self, name) is not None})

    def validate(self, where: str | Path = "labelset") -> None:
        n = len(self)
        for name in ROW_COLUMNS[1:] + OPTIONAL_ROW_COLUMNS:
            if getattr(self, name) is not None and len(getattr(self, name)) != n:
                raise InputError(where, f"labelset column {name} has {len(getattr(self, name))} rows, expected {n}")
        if self.aff_texts[:1] != [BACKGROUND_TEXT]:
            raise InputError(where, "labelset aff_texts[0] must be the background text")
        if n and (self.aff_id.max() >= len(self.aff_texts) or self.det_id.max() >= len(self.det_emb)):
            raise InputError(where, "labelset ids out of range of the embedding tables")

    def save(self, path: str | Path) -> None:
        """One uncompressed .npz (arrays) with the JSON side data inside, written atomically."""
        side = json.dumps({"aff_texts": self.aff_texts, "detections": self.detections, "meta": self.meta})
        extra = {name: getattr(self, name) for name in ("det_aff_emb",) + OPTIONAL_ROW_COLUMNS
                 if getattr(self, name) is not None}
        with atomic_path(path) as tmp:
            with open(tmp, "wb") as fh:
                np.savez(fh, xyz=self.xyz, rgb=self.rgb, aff_id=self.aff_id, heat=self.heat, weight=self.weight,
                         det_id=self.det_id, aff_emb=self.aff_emb, det_emb=self.det_emb,
                         side=np.frombuffer(side.encode(), np.uint8), **extra)

    @staticmethod
    def load(path: str | Path) -> "LabelSet":
        try:
            z = np.load(path, allow_pickle=False)
            side = json.loads(bytes(z["side"]).decode())
            ls = LabelSet(z["xyz"], z["rgb"], z["aff_id"], z["heat"], z["weight"], z["det_id"], side["aff_texts"],
                          z["aff_emb"], z["det_emb"], side["detections"], side["meta"],
                          z["det_aff_emb"] if "det_aff_emb" in z.files else None,
                          z["frame"] if "frame" in z.files else None)
        except (OSError, KeyError, ValueError) as exc:
            raise InputError(path, f"not a valid labelset ({exc})") from None
        ls.validate(path)
        return ls

"""Training-free baselines on the same labels and the same query engine as the field.

- 2D-to-3D fusion (ConceptFusion / OpenScene style): every cloud point averages the embeddings of the
  labelled samples back-projected onto it (field/observed.py, which the default query scores also use):
  affordance head = mean aff_emb[aff_id] (background included), visual head = mean det_emb[det_id] over
  samples inside a detection. Points no sample reached get zero features.
- Object-level (CLIP-Fields-style labels, no affordance embeddings): the visual head of the same fusion
  alone, i.e. object-name / crop embeddings only.
"""
from __future__ import annotations

from ..field.features import FeatureCache
from ..field.observed import observed_heads
from ..perception.labelset import LabelSet
from ..perception.refine import MATCH_VOXELS
from ..scene.store import SceneStore


def fusion_cache(store: SceneStore, labels: LabelSet, max_dist: float | None = None, object_only: bool = False,
                 rank: int | None = 32) -> FeatureCache:
    """The fusion baseline's FeatureCache on `store`'s cloud (visual head only when object_only)."""
    heads = observed_heads(store.cloud().xyz, labels, max_dist or MATCH_VOXELS * store.voxel,
                           ("visual",) if object_only else ("visual", "affordance"), rank)
    meta = {"scene_fingerprint": store.fingerprint, "text_encoder": labels.meta.get("text_encoder"),
            "visual_encoder": labels.meta.get("visual_encoder"),
            "field_variant": "object_fusion" if object_only else "fusion",
            "aff_texts": list(labels.aff_texts),
            "aff_info": labels.meta.get("aff_info"), "dims": {h: int(v.basis.shape[0]) for h, v in heads.items()}}
    return FeatureCache(heads, meta)

"""Training-free baselines on the same labels and the same query engine as the field.

- 2D-to-3D fusion (ConceptFusion / OpenScene style): every cloud point averages the embeddings of the
  labelled samples back-projected onto it (each LabelSet sample goes to its nearest cloud point within
  `max_dist`, default two voxels): affordance head = mean aff_emb[aff_id] (background included), visual
  head = mean det_emb[det_id] over samples inside a detection. Points no sample reached get zero features.
- Object-level (CLIP-Fields-style labels, no affordance embeddings): the visual head of the same fusion
  alone, i.e. object-name / crop embeddings only.
"""
from __future__ import annotations

import numpy as np
import torch
from scipy.sparse import csr_matrix

from ..field.features import FeatureCache, HeadFeatures
from ..perception.labelset import LabelSet
from ..perception.refine import cloud_indices
from ..scene.store import SceneStore


def _mean_head(point: np.ndarray, ids: np.ndarray, table: np.ndarray, n: int, rank: int | None) -> HeadFeatures:
    """Per cloud point the mean of table[ids] over the samples that landed on it, already compressed.

    Every mean lies in the span of the table's rows, so the basis comes from the (frequency-weighted) table
    and the (n, D) dense matrix is never built: coef = normalise(A @ (table @ B)), A = per-point averaging.
    """
    ok = (point >= 0) & (ids >= 0)
    a = csr_matrix((np.ones(int(ok.sum()), np.float32), (point[ok], ids[ok])), shape=(n, len(table)))
    counts = np.asarray(a.sum(axis=1)).reshape(-1)
    freq = np.asarray(a.sum(axis=0)).reshape(-1)
    t = torch.as_tensor(np.asarray(table, np.float32))
    d = t.shape[1]
    k = d if rank is None else min(rank, d, len(table))
    if k >= d:
        basis = torch.eye(d)
    else:
        _, _, vh = torch.linalg.svd(t * torch.as_tensor(np.sqrt(freq + 1e-3), dtype=torch.float32)[:, None],
                                    full_matrices=False)
        basis = vh[:k].T.contiguous()
    coef = torch.as_tensor(np.asarray(a @ (t @ basis).numpy(), np.float32) / np.maximum(counts, 1.0)[:, None])
    coef = coef / coef.norm(dim=1, keepdim=True).clamp_min(1e-12)
    return HeadFeatures(basis, coef.half().contiguous())


def fusion_cache(store: SceneStore, labels: LabelSet, max_dist: float | None = None, object_only: bool = False,
                 rank: int | None = 32) -> FeatureCache:
    """The fusion baseline's FeatureCache on `store`'s cloud (visual head only when object_only)."""
    cloud = store.cloud()
    voxel = float(store.meta.get("cloud", {}).get("voxel", 0.01) or 0.01)
    point = cloud_indices(cloud.xyz, labels.xyz, max_dist or 2.0 * voxel)
    n = len(cloud)
    heads = {"visual": _mean_head(point, labels.det_id.astype(np.int64), labels.det_emb, n, rank)}
    if not object_only:
        heads["affordance"] = _mean_head(point, labels.aff_id.astype(np.int64), labels.aff_emb, n, rank)
    meta = {"scene_fingerprint": store.fingerprint, "text_encoder": labels.meta.get("text_encoder"),
            "visual_encoder": labels.meta.get("visual_encoder"),
            "field_variant": "object_fusion" if object_only else "fusion",
            "aff_texts": list(labels.aff_texts), "dims": {h: int(v.basis.shape[0]) for h, v in heads.items()}}
    return FeatureCache(heads, meta)

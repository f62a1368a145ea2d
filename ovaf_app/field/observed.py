"""The labels themselves on the cloud: per point and head, the mean embedding of the label samples that landed on it.

Each LabelSet sample goes to its nearest cloud point within `max_dist` (callers pass perception.refine's
MATCH_VOXELS voxels); affordance head = mean aff_emb[aff_id] (background included), visual head = mean
det_emb[det_id] over samples inside a detection. Points no sample reached get zero rows. This is the training-free 2D-to-3D fusion of ConceptFusion / OpenScene
(the benchmark's baseline, eval/baselines.py), and training stores it beside the field's features as the
"observed" heads: the query engine averages the field's cosine with the observations' (query/engine.py).
"""
from __future__ import annotations

import numpy as np
import torch
from scipy.sparse import csr_matrix

from ..perception.labelset import LabelSet
from ..perception.refine import cloud_indices
from .features import HeadFeatures

OBSERVED_PREFIX = "observed_"  # FeatureCache head name of a head's observations: "observed_affordance"


def observed_name(head: str) -> str:
    return OBSERVED_PREFIX + head


def mean_head(point: np.ndarray, ids: np.ndarray, table: np.ndarray, n: int, rank: int | None) -> HeadFeatures:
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


def observed_heads(cloud_xyz: np.ndarray, labels: LabelSet, max_dist: float, heads=("visual", "affordance"),
                   rank: int | None = 32) -> dict[str, HeadFeatures]:
    """{head: the labels' mean embedding per cloud point} for the requested heads."""
    point = cloud_indices(np.asarray(cloud_xyz, np.float32), labels.xyz, max_dist)
    n = len(cloud_xyz)
    columns = {"visual": (labels.det_id, labels.det_emb), "affordance": (labels.aff_id, labels.aff_emb)}
    return {h: mean_head(point, columns[h][0].astype(np.int64), columns[h][1], n, rank) for h in heads}

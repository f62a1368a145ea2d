"""Geometric label refinement: region samples that bleed onto surfaces their label does not own are dropped.

A blurred part heatmap spills past the part's silhouette onto whatever lies behind it, so a fridge handle's
label also lands on a 2-6 cm ring of the door around it (on the sample kitchen 64 % of its samples do), and a
field or a fusion learns that halo. The scene's segments (scene/segments.py: superpoints cut at creases, colour
edges and gaps) tell the surfaces apart. Each labelled cloud point votes for its most frequent label; a label
*owns* a segment when it is the vote of at least `share` of the segment's labelled points. A label that owns
segments holding at least `min_owned` of its samples is anchored: its samples on segments it does not own are
halo and are dropped when a chain of its samples, each a few voxels from the next, joins them to its samples
on owned segments: a halo rings its part. Samples apart from it are another instance (the third burner of
a hob whose segment the stove top shares) and stay where the label is their points' vote; elsewhere they
are strays (a wrong name, a drifted frame) and go. A label that owns no segment (a part smaller than its
segment: the light switch inside the wall's segment) keeps every sample. Background samples are never
dropped.

Before that, region samples no other view confirms are dropped (`unconfirmed_samples`): a spurious box or a
detection named after a confusable object labels a patch in one frame, while every other view of that patch
names something else or nothing. A region sample leaves when none of the samples around it (the 27 cells of
`cell` metres about its own) that came from another frame names its detection's object, though at least
`min_others` of them are there to say so. A part seen by one view only keeps its samples.
"""
from __future__ import annotations

from dataclasses import replace
from typing import Any

import numpy as np

from .labelset import BACKGROUND_ID, LabelSet


MATCH_VOXELS = 2.0  # a label sample lands on the nearest cloud point within this many voxels (refine, observations)


def cloud_indices(cloud_xyz: np.ndarray, xyz: np.ndarray, max_dist: float) -> np.ndarray:
    """Index of the nearest cloud point of each row of `xyz` within `max_dist` metres, else -1."""
    from scipy.spatial import cKDTree

    if len(cloud_xyz) == 0 or len(xyz) == 0:
        return np.full(len(xyz), -1, np.int64)
    dist, nn = cKDTree(cloud_xyz).query(xyz, k=1, distance_upper_bound=max_dist)
    return np.where(np.isfinite(dist), nn, -1).astype(np.int64)


def point_votes(point: np.ndarray, label: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(points, their votes): each cloud point some sample reached and its most frequent label (ties to the
    lower id). point: (n,) cloud index per sample or -1; label: (n,) label id >= 0."""
    ok = point >= 0
    if not ok.any():
        return np.zeros(0, np.int64), np.zeros(0, np.int64)
    p, a = point[ok], label[ok].astype(np.int64)
    n_lab = int(a.max()) + 1
    keys, votes = np.unique(p * n_lab + a, return_counts=True)
    kp, ka = keys // n_lab, keys % n_lab
    order = np.lexsort((ka, -votes, kp))  # per point: most votes first, ties to the lower label id
    first = np.r_[True, kp[order][1:] != kp[order][:-1]]
    return kp[order][first], ka[order][first]


def owned_samples(point: np.ndarray, label: np.ndarray, segment: np.ndarray, share: float,
                  votes: tuple[np.ndarray, np.ndarray] | None = None) -> np.ndarray:
    """Per sample: does its label own the segment of its cloud point? (False where point is -1.)

    point: (n,) cloud index per sample or -1; label: (n,) label id >= 0; segment: (N,) segment id per cloud point;
    votes: point_votes(point, label) when the caller has them.
    """
    ok = point >= 0
    out = np.zeros(len(point), bool)
    if not ok.any():
        return out
    vp, va = votes if votes is not None else point_votes(point, label)
    n_lab = int(label[ok].max()) + 1
    seg = segment[vp].astype(np.int64)
    labelled = np.bincount(seg, minlength=int(segment.max()) + 1)
    seg_keys, seg_votes = np.unique(seg * n_lab + va, return_counts=True)
    owned = seg_keys[seg_votes >= share * labelled[seg_keys // n_lab]]
    sample_keys = segment[point[ok]].astype(np.int64) * n_lab + label[ok].astype(np.int64)
    out[ok] = np.isin(sample_keys, owned)
    return out


def wins_point(point: np.ndarray, label: np.ndarray,
               votes: tuple[np.ndarray, np.ndarray] | None = None) -> np.ndarray:
    """Per sample: is its label its cloud point's vote? (False where point is -1.) votes: as owned_samples."""
    vp, va = votes if votes is not None else point_votes(point, label)
    vote = np.full(int(point.max()) + 1 if len(point) else 0, -1, np.int64)
    vote[vp] = va
    return (point >= 0) & (vote[np.maximum(point, 0)] == label)


def unconfirmed_samples(labels: LabelSet, cell: float, min_others: int) -> np.ndarray:
    """(n,) bool: region samples whose detection's object no sample of another frame in the 3x3x3 cells of
    `cell` metres around names, though at least `min_others` samples of other frames (inside a box or not) are
    in those cells. A set without its samples' frames (`labels.frame` None) has nothing to confirm: all False."""
    from itertools import product

    n = len(labels)
    region = (labels.aff_id != BACKGROUND_ID) & (labels.det_id >= 0)
    if not region.any() or cell <= 0 or labels.frame is None:
        return np.zeros(n, bool)
    names: dict[str, int] = {}
    det_obj = np.array([names.setdefault(str(d.get("object")), len(names)) for d in labels.detections], np.int64)
    det = labels.det_id.astype(np.int64)
    obj = np.where(det >= 0, det_obj[np.maximum(det, 0)], -1) + 1  # 0: outside every box
    frame = np.unique(labels.frame, return_inverse=True)[1].reshape(-1).astype(np.int64)
    obj_frame = np.unique(obj * (int(frame.max()) + 1) + frame, return_inverse=True)[1].reshape(-1).astype(np.int64)
    c = np.floor(labels.xyz.astype(np.float64) / cell).astype(np.int64)
    c -= c.min(0) - 1  # a margin of one cell: every neighbour of a sample's cell indexes inside dims
    dims = tuple(int(v) for v in c.max(0) + 2)
    packed = np.ravel_multi_index(c.T, dims)
    cells, cid = np.unique(packed, return_inverse=True)
    cid = cid.reshape(-1).astype(np.int64)
    n_obj, n_frame, n_of = int(obj.max()) + 1, int(frame.max()) + 1, int(obj_frame.max()) + 1

    def table(key: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        return np.unique(key, return_counts=True)

    def count(tab: tuple[np.ndarray, np.ndarray], key: np.ndarray) -> np.ndarray:
        u, k = tab
        j = np.minimum(np.searchsorted(u, key), len(u) - 1)
        return np.where(u[j] == key, k[j], 0)

    per_cell = np.bincount(cid, minlength=len(cells))
    t_frame, t_obj, t_of = table(cid * n_frame + frame), table(cid * n_obj + obj), table(cid * n_of + obj_frame)
    # Region samples alike in cell, object and frame get one answer; their groups come sorted by cell, so the
    # neighbour keys below are sorted too and the lookups stay in cache.
    q = np.flatnonzero(region)
    _, first, group = np.unique(cid[q] * n_of + obj_frame[q], return_index=True, return_inverse=True)
    g = q[first]
    gp, gf, go, gof = packed[g], frame[g], obj[g], obj_frame[g]
    others = np.zeros(len(g), np.int64)
    agree = np.zeros(len(g), np.int64)
    strides = np.array([dims[1] * dims[2], dims[2], 1], np.int64)  # of the packed (row-major) cell index
    for off in product((-1, 0, 1), repeat=3):
        key = gp + int(np.dot(off, strides))
        j = np.minimum(np.searchsorted(cells, key), len(cells) - 1)
        there = cells[j] == key
        nc = np.where(there, j, -1)  # an absent cell counts nothing (keys of cell -1 match no table row)
        others += np.where(there, per_cell[j] - count(t_frame, nc * n_frame + gf), 0)
        agree += np.where(there, count(t_obj, nc * n_obj + go) - count(t_of, nc * n_of + gof), 0)
    gone = (agree == 0) & (others >= int(min_others))
    out = np.zeros(n, bool)
    out[q] = gone[group.reshape(-1)]
    return out


def drop_halo(labels: LabelSet, point: np.ndarray, segment: np.ndarray, share: float,
              min_owned: int, link: float = 0.0) -> tuple[LabelSet, dict[str, Any]]:
    """`labels` without the region samples of anchored labels on segments they do not own, and counts.

    link: metres; a sample is halo only when a chain of its label's samples, each within `link` of the next,
    joins it to the label's samples on owned segments, or when its label is not its point's vote (0: every
    such sample in the scene is halo).
    """
    aff = labels.aff_id.astype(np.int64)
    votes = point_votes(point, aff)
    owned = owned_samples(point, aff, segment, share, votes)
    anchored = np.bincount(aff[owned], minlength=len(labels.aff_texts)) >= int(min_owned)
    anchored[BACKGROUND_ID] = False
    drop = (point >= 0) & ~owned & anchored[aff]
    if link > 0 and drop.any():  # apart from the part: another instance where it wins its points' votes
        drop &= _connected_to_owned(labels.xyz, aff, owned, drop, link) | ~wins_point(point, aff, votes)
    stats = {"dropped": int(drop.sum()), "region_samples": int((aff != BACKGROUND_ID).sum()),
             "anchored_labels": int(anchored.sum())}
    if not drop.any():
        return labels, stats
    return labels.rows(~drop), stats


def _connected_to_owned(xyz: np.ndarray, label: np.ndarray, owned: np.ndarray, candidate: np.ndarray,
                link: float) -> np.ndarray:
    """(n,) bool: candidate samples connected to a sample of the same label on a segment it owns, through
    that label's samples no farther apart than `link` (a halo rings its part; another instance lies apart)."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components
    from scipy.spatial import cKDTree

    out = np.zeros(len(label), bool)
    involved = np.flatnonzero(candidate | owned)
    involved = involved[np.argsort(label[involved], kind="stable")]  # grouped by label, ascending rows
    starts = np.flatnonzero(np.r_[True, label[involved][1:] != label[involved][:-1]])
    for a, b in zip(starts, np.r_[starts[1:], len(involved)]):
        rows = involved[a:b]
        if not candidate[rows].any():
            continue
        # samples merged per cell of half the link (a node at their mean), nodes within `link` joined
        cell = np.floor(xyz[rows] / (0.5 * link)).astype(np.int64)
        node = np.unique(cell, axis=0, return_inverse=True)[1].reshape(-1)
        m = int(node.max()) + 1
        centres = np.zeros((m, 3))
        np.add.at(centres, node, xyz[rows])
        centres /= np.bincount(node, minlength=m)[:, None]
        pairs = cKDTree(centres).query_pairs(link, output_type="ndarray")
        graph = coo_matrix((np.ones(len(pairs), np.int8), (pairs[:, 0], pairs[:, 1])), shape=(m, m))
        _, comp = connected_components(graph, directed=False)
        anchored = np.zeros(int(comp.max()) + 1, bool)
        anchored[comp[node[owned[rows]]]] = True
        hit = candidate[rows] & anchored[comp[node]]
        out[rows[hit]] = True
    return out


def refine_labels(store, labels: LabelSet, share: float, min_owned: int, link_voxels: float = 0.0,
                  confirm_voxels: float = 0.0, confirm_min_others: int = 1) -> LabelSet:
    """Unconfirmed samples dropped (cells of `confirm_voxels` of `store`'s voxels; 0: off; the count in
    labels.meta["unconfirmed"]), then drop_halo against `store`'s cloud and cached segments (halo chains
    `link_voxels` of its voxels; 0 share: off); the counts go into labels.meta["halo"]."""
    from ..scene.segments import ensure_segments

    if len(labels) and confirm_voxels > 0:
        gone = unconfirmed_samples(labels, confirm_voxels * store.voxel, confirm_min_others)
        labels = replace(labels.rows(~gone) if gone.any() else labels,
                         meta={**labels.meta, "unconfirmed": int(gone.sum())})
    if share <= 0 or len(labels) == 0:
        return labels
    cloud = store.cloud()
    point = cloud_indices(cloud.xyz, labels.xyz, MATCH_VOXELS * store.voxel)
    out, stats = drop_halo(labels, point, ensure_segments(store), share, min_owned, link_voxels * store.voxel)
    out.meta = {**labels.meta, "halo": stats}
    return out

"""Score query answers against a scene's ground-truth part labels.

Per query (target set T = cloud points whose part id is in the query's "targets", selection S):
  iou = |S n T| / |S u T|, precision = |S n T| / |S| (0 when S is empty), recall = |S n T| / |T|,
  all in 0..1; correct = the best region (regions[0]) has more than half of its points on target parts.
Per scene: mIoU, mPrec, mRec = mean over queries, in percent (as the paper's tables);
accuracy = fraction of queries answered correctly, 0..1. Queries whose targets have no points are
reported with "skipped": true and left out of the means.
Grasp targets: "target_distance" per query is the distance (metres) from the best region's grasp target (its
contact point) to the nearest target-part point, and "target_hit" says whether that is within
TARGET_TOLERANCE_VOXELS voxels, i.e. whether a robot acting there touches an acceptable part; per scene
"target_accuracy" (fraction of queries hit, 0..1) and "target_distance_median" (metres). Queries answered without
targets (or without any region) count as misses with no distance.
Diagnostic: "best_iou" per query (and "mIoU_best_threshold" per scene) is the IoU the same scores would
reach with the best possible threshold for that query: it separates threshold errors from feature errors.
"""
from __future__ import annotations

from typing import Any

import numpy as np
from scipy.spatial import cKDTree

from ..errors import OvafError
from ..query.result import QueryResult
from ..scene.store import SceneStore

ACCURACY_FRACTION = 0.5
TARGET_TOLERANCE_VOXELS = 1.5  # a contact point this close to a target part's points is on it (cloud spacing)


def query_metrics(selected: np.ndarray, target_mask: np.ndarray, best_region: np.ndarray | None) -> dict[str, Any]:
    """IoU / precision / recall of one selection against a boolean target mask, plus the accuracy rule."""
    sel = np.zeros(len(target_mask), bool)
    sel[np.asarray(selected, np.int64)] = True
    inter = int(np.count_nonzero(sel & target_mask))
    n_sel, n_tgt = int(sel.sum()), int(target_mask.sum())
    union = n_sel + n_tgt - inter
    on_target = float(target_mask[best_region].mean()) if best_region is not None and len(best_region) else 0.0
    return {
        "iou": inter / union if union else 0.0,
        "precision": inter / n_sel if n_sel else 0.0,
        "recall": inter / n_tgt if n_tgt else 0.0,
        "correct": bool(on_target > ACCURACY_FRACTION),
        "best_region_on_target": on_target,
        "selected": n_sel, "target_points": n_tgt, "intersection": inter,
    }


def best_threshold_iou(scores: np.ndarray, target_mask: np.ndarray) -> float:
    """Max over thresholds of the IoU of {scores > t} with the target mask (NaN never selected)."""
    n_tgt = int(target_mask.sum())
    if n_tgt == 0:
        return 0.0
    s = np.nan_to_num(np.asarray(scores, np.float32), nan=-np.inf)
    order = np.argsort(-s, kind="stable")
    tp = np.cumsum(target_mask[order])
    k = np.arange(1, len(s) + 1)
    return float((tp / (k + n_tgt - tp)).max())


def target_distance(result: QueryResult, target_xyz: np.ndarray) -> float | None:
    """Distance from the best region's grasp target to the nearest target-part point (None: no target)."""
    target = result.regions[0].target if result.regions else None
    if target is None or not len(target_xyz):
        return None
    return float(cKDTree(target_xyz).query(np.asarray(target.position, np.float64))[0])


def summarise(per_query: list[dict[str, Any]]) -> dict[str, Any]:
    used = [q for q in per_query if not q.get("skipped")]
    if not used:
        return {"mIoU": 0.0, "mPrec": 0.0, "mRec": 0.0, "accuracy": 0.0, "mIoU_best_threshold": 0.0, "n_queries": 0,
                "target_accuracy": 0.0, "target_distance_median": None}
    dist = [q["target_distance"] for q in used if q.get("target_distance") is not None]
    return {
        "mIoU": 100.0 * float(np.mean([q["iou"] for q in used])),
        "mPrec": 100.0 * float(np.mean([q["precision"] for q in used])),
        "mRec": 100.0 * float(np.mean([q["recall"] for q in used])),
        "accuracy": float(np.mean([q["correct"] for q in used])),
        "mIoU_best_threshold": 100.0 * float(np.mean([q.get("best_iou", 0.0) for q in used])),
        "n_queries": len(used),
        "target_accuracy": float(np.mean([bool(q.get("target_hit")) for q in used])),
        "target_distance_median": float(np.median(dist)) if dist else None,
    }


def evaluate(store: SceneStore, results: list[QueryResult], queries: list[dict[str, Any]]) -> dict[str, Any]:
    """Per-query and per-scene metrics; results[i] answers queries[i]."""
    if not store.has_ground_truth:
        raise OvafError(f"{store.path}: scene has no ground truth (labels.json + part_ids.npy) to evaluate against")
    if len(results) != len(queries):
        raise OvafError(f"{len(results)} results for {len(queries)} queries")
    pid = store.gt_part_ids()
    xyz = store.cloud().xyz
    tolerance = TARGET_TOLERANCE_VOXELS * store.voxel
    per_query = []
    for res, q in zip(results, queries):
        targets = [int(t) for t in q.get("targets", [])]
        mask = np.isin(pid, targets)
        best = res.regions[0].point_indices if res.regions else None
        m = query_metrics(res.selected, mask, best)
        m["best_iou"] = best_threshold_iou(res.scores, mask) if len(res.scores) == len(mask) else 0.0
        d = target_distance(res, xyz[mask])
        m["target_distance"], m["target_hit"] = d, d is not None and d <= tolerance
        entry = {"query": q["text"], "targets": targets, **m, "mode": res.mode, "threshold": float(res.threshold)}
        if m["target_points"] == 0:
            entry["skipped"] = True
        per_query.append(entry)
    return {"scene": store.name, **summarise(per_query), "queries": per_query}

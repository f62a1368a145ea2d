"""Instance average precision as the SceneFun3D affordance-grounding benchmark defines it.

Each description (query) is one "scan": per-point ground-truth ids (0 none, 1..254 one functional instance each,
EXCLUDED = 255 left out of scoring) and a list of predicted masks with confidences. Points with id 255 are removed
from both sides first; a prediction left empty is dropped. At an IoU threshold t, over all descriptions at once:
  - ground-truth instances are visited in ascending id; each takes the first not-yet-taken prediction (in list
    order) whose IoU with it is > t: a true positive at that prediction's confidence; a later prediction with
    IoU > t for an instance already taken is a false positive at the lower of the two confidences (the instance
    keeps the higher one); an instance that takes none is a false negative;
  - a prediction whose IoU is > t with no instance at all is a false positive at its confidence;
  - AP is the area under the precision/recall curve of all confidences pooled (one point per distinct
    confidence, recall-midpoint weights, closed by precision 1 at recall 0). No ground-truth instance at all:
    NaN; instances but no predictions: 0.
AP = mean over t in IOU_THRESHOLDS (0.50 .. 0.90 step 0.05, as the benchmark's code produces), AP50 at 0.5,
AP25 at 0.25; all in percent.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Sequence

import numpy as np

EXCLUDED = 255
IOU_THRESHOLDS = tuple(float(t) for t in np.arange(0.5, 0.95, 0.05))  # 0.50 .. 0.90, the benchmark's floats
AP25_THRESHOLD = 0.25


@dataclass
class Description:
    """One description's ground truth and predictions.

    gt: (N,) int per-point instance ids (0, 1..254, 255 excluded). masks: list of (N,) bool, best first.
    confidences: one float per mask.
    """
    gt: np.ndarray
    masks: list[np.ndarray] = field(default_factory=list)
    confidences: list[float] = field(default_factory=list)


@dataclass
class _Prepared:
    inter: np.ndarray      # (G, P) intersections of instance g with prediction p
    gt_sizes: np.ndarray   # (G,)
    pred_sizes: np.ndarray  # (P,)
    conf: np.ndarray       # (P,)


def _prepare(d: Description) -> _Prepared:
    gt = np.asarray(d.gt).astype(np.int64).ravel()
    if len(d.masks) != len(d.confidences):
        raise ValueError(f"{len(d.masks)} masks but {len(d.confidences)} confidences")
    keep = gt != EXCLUDED
    gt = gt[keep]
    ids = np.unique(gt[(gt > 0) & (gt < EXCLUDED)])
    slot = np.full(len(gt), -1, np.int64)  # instance position 0..G-1 of each point, -1 none
    inst = np.isin(gt, ids)
    slot[inst] = np.searchsorted(ids, gt[inst])
    gt_sizes = np.bincount(slot[inst], minlength=len(ids))
    inter, sizes, conf = [], [], []
    for m, c in zip(d.masks, d.confidences):
        m = np.asarray(m).ravel()
        if m.shape[0] != keep.shape[0]:
            raise ValueError(f"a mask has {m.shape[0]} points, the ground truth {keep.shape[0]}")
        m = m[keep] != 0
        n = int(np.count_nonzero(m))
        if n == 0:
            continue
        s = slot[m]
        inter.append(np.bincount(s[s >= 0], minlength=len(ids)))
        sizes.append(n)
        conf.append(float(c))
    inter_m = np.array(inter, np.int64).reshape(len(inter), len(ids)).T
    return _Prepared(inter_m, gt_sizes, np.asarray(sizes, np.int64), np.asarray(conf, np.float64))


def _outcomes(p: _Prepared, t: float) -> tuple[list[tuple[bool, float]], int]:
    """(is_true_positive, confidence) for each counted example, and the number of missed instances."""
    out: list[tuple[bool, float]] = []
    missed = 0
    union = p.gt_sizes[:, None] + p.pred_sizes[None, :] - p.inter
    iou = np.where(p.inter > 0, p.inter / np.maximum(union, 1), 0.0)
    taken = np.zeros(len(p.conf), bool)
    for g in range(len(p.gt_sizes)):
        best = None
        for j in np.flatnonzero(p.inter[g] > 0):
            if taken[j] or not iou[g, j] > t:
                continue
            if best is None:
                best = float(p.conf[j])
                taken[j] = True
            else:  # a second match of the same instance: the lower confidence is a false positive
                out.append((False, min(best, float(p.conf[j]))))
                best = max(best, float(p.conf[j]))
        if best is None:
            missed += 1
        else:
            out.append((True, best))
    for j in range(len(p.conf)):
        if not np.any(iou[:, j] > t):
            out.append((False, float(p.conf[j])))
    return out, missed


def _area(examples: list[tuple[bool, float]], missed: int) -> float:
    """Area under the pooled precision/recall curve (see the module docstring)."""
    truth = np.array([e[0] for e in examples], bool)
    score = np.array([e[1] for e in examples], np.float64)
    levels = np.unique(score)  # ascending
    positives = int(truth.sum()) + missed
    prec, rec = [], []
    for s in levels:
        above = score >= s
        tp = int(np.count_nonzero(truth & above))
        prec.append(tp / int(above.sum()))
        rec.append(tp / positives)
    prec.append(1.0)
    rec.append(0.0)
    r = np.array(rec)
    prev = np.concatenate([[r[0]], r[:-1]])
    nxt = np.concatenate([r[1:], [0.0]])
    return float(np.dot(prec, 0.5 * (prev - nxt)))


def ap_at(prepared: Sequence[_Prepared], t: float) -> float:
    """AP (0..1) at IoU threshold t over already prepared descriptions."""
    examples: list[tuple[bool, float]] = []
    missed = 0
    for p in prepared:
        ex, m = _outcomes(p, t)
        examples += ex
        missed += m
    has_gt = any(len(p.gt_sizes) for p in prepared)
    has_pred = any(len(p.conf) for p in prepared)
    if not has_gt:
        return float("nan")
    if not has_pred:
        return 0.0
    return _area(examples, missed)


def average_precision(descriptions: Sequence[Description]) -> dict[str, float]:
    """{"AP", "AP50", "AP25"} in percent (NaN when no description has a ground-truth instance), plus
    "AP_per_threshold" {threshold: percent}."""
    prepared = [_prepare(d) for d in descriptions]
    per = {t: ap_at(prepared, t) for t in (*IOU_THRESHOLDS, AP25_THRESHOLD)}
    main = np.array([per[t] for t in IOU_THRESHOLDS])
    ap = float(np.nanmean(main)) if np.isfinite(main).any() else float("nan")
    return {"AP": 100.0 * ap, "AP50": 100.0 * per[0.5], "AP25": 100.0 * per[AP25_THRESHOLD],
            "AP_per_threshold": {f"{t:.2f}": 100.0 * v for t, v in per.items()}}

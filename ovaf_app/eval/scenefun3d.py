"""SceneFun3D affordance-grounding submissions and ground truth, in the benchmark's file formats.

Submission folder (one visit's files beside other visits'):
  DIR/<visit_id>_<desc_id>.txt              one line per predicted region, best first:
                                            "predicted_masks/<visit_id>_<desc_id>_<k>.txt <confidence>"
  DIR/predicted_masks/<visit_id>_<desc_id>_<k>.txt   the region's run-length encoding (below)
Ground-truth folder: DIR/<visit_id>_<desc_id>.txt, one integer per laser-scan point: 0 none, 1..k the k-th
target instance of the description, 255 excluded from scoring.

RLE (the benchmark's): space-separated pairs "start length" of each run of ones, starts 1-based, ascending.
Masks and ground truth index the laser scan: the scene's cloud.ply points, or, for a SceneFun3D scene whose
cloud was cropped (scene.json source "laser_scan_points", extra file SCAN_INDEX_FILE mapping each cloud point to
its scan index), the full scan, with points outside the crop 0.
desc_id = the query's "desc_id" when present, else its 0-based index in queries.json. One instance per target
part; EXCLUDE_FILE (bool per cloud point, optional) marks the excluded points. A region's confidence is
1 / (1 + its rank) (the same numbers the files hold, so `scene_ap` equals the official scores).
"""
from __future__ import annotations

import os
import re
import shutil
import tempfile
from pathlib import Path
from typing import Any, Sequence

import numpy as np

from ..errors import InputError, OvafError
from ..io_checks import check_name
from ..query.result import QueryResult
from ..scene.schema import read_point_mask
from ..scene.store import SceneStore
from .ap import EXCLUDED, Description, average_precision

SCAN_INDEX_FILE = "laser_scan_index.npy"
EXCLUDE_FILE = "excluded.npy"
MAX_INSTANCES = 254
_ID_RE = re.compile(r"^[A-Za-z0-9.\-]+$")
_DESC_RE = re.compile(r"^[A-Za-z0-9.\-_]+$")


# --- RLE --------------------------------------------------------------------------------------------
def rle_encode(mask: np.ndarray) -> str:
    """(N,) binary mask -> "start length ..." with 1-based starts ("" for an empty mask)."""
    m = np.asarray(mask).ravel() != 0
    edges = np.flatnonzero(np.diff(np.concatenate([[False], m, [False]]).astype(np.int8)))
    starts, ends = edges[0::2], edges[1::2]
    return " ".join(f"{s + 1} {e - s}" for s, e in zip(starts, ends))


def rle_decode(counts: str, length: int) -> np.ndarray:
    """Inverse of rle_encode: (length,) bool."""
    vals = np.array(counts.split(), np.int64)
    if len(vals) % 2:
        raise ValueError("odd number of RLE values")
    out = np.zeros(int(length), bool)
    for s, n in zip(vals[0::2] - 1, vals[1::2]):
        if s < 0 or n < 0 or s + n > length:
            raise ValueError(f"RLE run {s + 1} {n} outside {length} points")
        out[s:s + n] = True
    return out


# --- scene facts ------------------------------------------------------------------------------------
def desc_id(query: dict[str, Any], index: int) -> str:
    d = query.get("desc_id")
    return str(index) if d is None or str(d) == "" else str(d)


def scan_layout(store: SceneStore) -> tuple[np.ndarray | None, int]:
    """(cloud point -> laser-scan index, or None when they coincide; number of laser-scan points)."""
    n_cloud = len(store.cloud())
    p = store.path / SCAN_INDEX_FILE
    if not p.is_file():
        return None, n_cloud
    try:
        index = np.load(p, allow_pickle=False).astype(np.int64)
    except (OSError, ValueError) as exc:
        raise InputError(p, f"cannot read ({exc})") from None
    n_scan = int(store.meta.get("source", {}).get("laser_scan_points", 0))
    if index.shape != (n_cloud,) or n_scan <= 0 or (len(index) and (index.min() < 0 or index.max() >= n_scan)):
        raise InputError(p, f"does not map the {n_cloud} cloud points into the laser scan "
                            f"(scene.json source.laser_scan_points = {n_scan})")
    return index, n_scan


def excluded_points(store: SceneStore) -> np.ndarray:
    """(N_cloud,) bool: points the benchmark leaves out of scoring (none unless the scene has EXCLUDE_FILE)."""
    n = len(store.cloud())
    p = store.path / EXCLUDE_FILE
    if not p.is_file():
        return np.zeros(n, bool)
    return read_point_mask(p, n)


def instance_ids(part_ids: np.ndarray, excluded: np.ndarray, targets: Sequence[int]) -> np.ndarray:
    """(N,) uint8 ground truth of one description: 255 excluded, then target part k -> k + 1 (over excluded)."""
    if len(targets) > MAX_INSTANCES:
        raise OvafError(f"{len(targets)} target parts: the format holds at most {MAX_INSTANCES} instances")
    gt = np.where(excluded, EXCLUDED, 0).astype(np.uint8)
    for k, t in enumerate(targets):
        gt[part_ids == int(t)] = k + 1
    return gt


def region_confidences(result: QueryResult) -> list[float]:
    """Per region (best first): 1 / (1 + rank), rounded as written (6 decimals)."""
    return [round(1.0 / (1 + k), 6) for k in range(len(result.regions))]


def answer_masks(result: QueryResult, n_cloud: int) -> list[tuple[np.ndarray, float]]:
    """(cloud point indices, confidence) per predicted region, best first; never empty (the benchmark's
    evaluator needs a line per description: with no region, the selection, else the best-scoring point)."""
    regions = [(np.asarray(r.point_indices, np.int64), c) for r, c in zip(result.regions, region_confidences(result))]
    regions = [(idx, c) for idx, c in regions if len(idx)]
    if regions:
        return regions
    s = np.nan_to_num(np.asarray(result.scores, np.float64), nan=-np.inf)
    if len(result.selected):
        idx = np.asarray(result.selected, np.int64)
    elif len(s) == n_cloud and n_cloud:
        idx = np.array([int(np.argmax(s))])
    else:
        idx = np.array([0])
    return [(idx, 1.0)]


def _expand(values: np.ndarray, index: np.ndarray | None, n_scan: int) -> np.ndarray:
    if index is None:
        return values
    out = np.zeros(n_scan, values.dtype)
    out[index] = values
    return out


def scene_ap(store: SceneStore, results: Sequence[QueryResult], queries: Sequence[dict[str, Any]]) -> dict[str, float]:
    """The benchmark's AP / AP50 / AP25 (percent) of these answers (results[i] answers queries[i])."""
    pid = store.gt_part_ids()
    ex = excluded_points(store)
    descs = []
    for res, q in zip(results, queries):
        gt = instance_ids(pid, ex, [int(t) for t in q.get("targets", [])])
        masks, conf = [], []
        for idx, c in answer_masks(res, len(pid)):
            m = np.zeros(len(pid), bool)
            m[idx] = True
            masks.append(m)
            conf.append(c)
        descs.append(Description(gt, masks, conf))
    return average_precision(descs)


# --- writers ----------------------------------------------------------------------------------------
def check_visit_id(visit_id: str | None, store: SceneStore) -> str:
    """The visit id to name files with: given, else the SceneFun3D scene's own; no '_' (the evaluator splits
    file names at the first '_')."""
    vid = visit_id or store.meta.get("source", {}).get("visit_id")
    if not vid:
        raise OvafError(f"{store.path}: give --visit-id (the scene is not a SceneFun3D visit)")
    vid = str(vid)
    if not _ID_RE.match(vid):
        raise OvafError(f"--visit-id {vid!r}: use letters, digits, '.' or '-' only (no '_', spaces or '/')")
    return vid


def _desc_ids(queries: Sequence[dict[str, Any]]) -> list[str]:
    ids = [desc_id(q, i) for i, q in enumerate(queries)]
    bad = [d for d in ids if not _DESC_RE.match(d)]
    if bad:
        raise OvafError(f"desc_id {bad[0]!r}: not usable in a file name")
    if len(set(ids)) != len(ids):
        raise OvafError("queries have repeated desc_id values")
    return ids


def check_out_dir(out: str | Path, visit_id: str, force: bool) -> list[Path]:
    """Fail early where `out` cannot take this visit's files: not a folder, not writable, or holding files of the
    same visit (unless `force`). Returns those files."""
    out = Path(out)
    if out.exists() and not out.is_dir():
        raise InputError(out, "is a file, not a folder")
    check_name(out / "probe")
    old = sorted(out.glob(f"{visit_id}_*.txt")) + sorted((out / "predicted_masks").glob(f"{visit_id}_*.txt"))
    if old and not force:
        raise OvafError(f"{old[0]}: files of visit {visit_id} already exist in {out} (use --force to replace them)")
    return old


def _publish(staged: Path, out: Path, visit_id: str, force: bool) -> None:
    """Move the staged files into `out` (masks first, description lists last); refuse to mix with an earlier
    submission of the same visit unless `force` (then that visit's old files go first)."""
    for f in check_out_dir(out, visit_id, force):
        f.unlink()
    if (staged / "predicted_masks").is_dir():
        (out / "predicted_masks").mkdir(parents=True, exist_ok=True)
        for f in sorted((staged / "predicted_masks").iterdir()):
            os.replace(f, out / "predicted_masks" / f.name)
    for f in sorted(staged.glob("*.txt")):
        os.replace(f, out / f.name)


def _stage(out: Path):
    out.mkdir(parents=True, exist_ok=True)
    return Path(tempfile.mkdtemp(prefix=".ovaf-sf3d-", suffix=".tmp", dir=out))


def write_submission(store: SceneStore, results: Sequence[QueryResult], queries: Sequence[dict[str, Any]],
                     out: str | Path, visit_id: str, force: bool = False) -> list[Path]:
    """Write the submission files of one visit into `out`; returns the description list files."""
    out = Path(out)
    ids = _desc_ids(queries)
    index, n_scan = scan_layout(store)
    n_cloud = len(store.cloud())
    staged = _stage(out)
    try:
        (staged / "predicted_masks").mkdir()
        for res, d in zip(results, ids):
            lines = []
            for k, (idx, conf) in enumerate(answer_masks(res, n_cloud)):
                m = np.zeros(n_cloud, bool)
                m[idx] = True
                name = f"{visit_id}_{d}_{k}.txt"
                (staged / "predicted_masks" / name).write_text(rle_encode(_expand(m, index, n_scan)))
                lines.append(f"predicted_masks/{name} {conf:.6f}")
            (staged / f"{visit_id}_{d}.txt").write_text("\n".join(lines) + "\n")
        _publish(staged, out, visit_id, force)
    finally:
        shutil.rmtree(staged, ignore_errors=True)
    return [out / f"{visit_id}_{d}.txt" for d in ids]


def write_ground_truth(store: SceneStore, queries: Sequence[dict[str, Any]], out: str | Path, visit_id: str,
                       force: bool = False) -> list[Path]:
    """Write `<visit_id>_<desc_id>.txt` per query (one id per laser-scan point) into `out`."""
    if not store.has_ground_truth:
        raise OvafError(f"{store.path}: scene has no ground truth (labels.json + part_ids.npy) to write")
    out = Path(out)
    ids = _desc_ids(queries)
    index, n_scan = scan_layout(store)
    pid, ex = store.gt_part_ids(), excluded_points(store)
    staged = _stage(out)
    try:
        for q, d in zip(queries, ids):
            gt = _expand(instance_ids(pid, ex, [int(t) for t in q.get("targets", [])]), index, n_scan)
            (staged / f"{visit_id}_{d}.txt").write_text("\n".join(map(str, gt.tolist())) + "\n")
        _publish(staged, out, visit_id, force)
    finally:
        shutil.rmtree(staged, ignore_errors=True)
    return [out / f"{visit_id}_{d}.txt" for d in ids]

"""Write query answers: results JSON, region PLYs, grasp-target JSON, SceneFun3D masks, GraspNet arrays.

All writes are atomic; an existing file is refused unless force=True (`--force`).
- results JSON: {"results": [{"query", "threshold", "point_indices", "clusters", "targets", "timing_ms"}]}
  with indices into the scene's cloud.ply; clusters best first; targets[i] belongs to clusters[i]; each
  cluster and target has "part", the part name the region was named as ("" when unknown).
- region PLY: the whole cloud (scene layout) plus `score` (float) and `highlight` (uchar 1 = selected) and
  `region` (int, 1-based rank of the point's cluster, 0 = none); `write_region_only_ply` writes the
  selected points alone with the same properties.
- SceneFun3D mask: one point index per line (their annotation masks are index lists into the scan).
- GraspNet array (.npy, float64, (G, 17)): score, width, height, depth, rotation (3x3 row-major),
  translation (3), object id (= cluster rank). GraspNet's gripper frame has x = approach, y = closing,
  z = x cross y, so its rotation is [approach, closing, approach x closing] (columns) of our pose.
"""
from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np

from ..io_utils import atomic_path
from ..io_checks import check_writable
from ..scene.ply import write_cloud_ply
from ..scene.store import SceneStore
from .grasp import AXIS_CONVENTION
from .result import QueryResult, Region

GRASPNET_HEIGHT = 0.02   # finger height, metres (GraspNet's default)
GRASPNET_DEPTH = 0.02    # insertion depth, metres


def _f(x: float) -> float | None:
    x = float(x)
    return x if np.isfinite(x) else None


def cluster_dict(r: Region, rank: int) -> dict[str, Any]:
    return {"point_indices": [int(i) for i in r.point_indices], "score": float(r.score), "rank": rank,
            "size": int(len(r.point_indices)), "centroid": [float(v) for v in r.centroid],
            "extent": [float(v) for v in r.extent], "part": r.part}


def target_dict(r: Region, rank: int) -> dict[str, Any]:
    return {"cluster": rank, **r.target.to_dict()} if r.target is not None else {"cluster": rank}


def result_dict(res: QueryResult) -> dict[str, Any]:
    """One entry of the results JSON (exact keys: query, threshold, point_indices, clusters, targets, timing_ms)."""
    return {
        "query": res.query,
        "threshold": _f(res.threshold),
        "point_indices": [int(i) for i in res.selected],
        "clusters": [cluster_dict(r, i) for i, r in enumerate(res.regions)],
        "targets": [target_dict(r, i) for i, r in enumerate(res.regions) if r.target is not None],
        "timing_ms": {k: round(float(v), 3) for k, v in res.timing_ms.items()},
    }


def _write_text(path: Path, text: str, force: bool) -> Path:
    check_writable(path, force)
    with atomic_path(path) as tmp:
        tmp.write_text(text)
    return path


def write_results_json(path: str | Path, results: list[QueryResult], force: bool = False) -> Path:
    return _write_text(Path(path), json.dumps({"results": [result_dict(r) for r in results]}), force)


def write_targets_json(path: str | Path, results: list[QueryResult], store: SceneStore, force: bool = False) -> Path:
    """Grasp targets of every query, with the axis convention and the scene they refer to."""
    doc = {
        "axis_convention": AXIS_CONVENTION,
        "frame": "world (the scene's cloud.ply coordinates)", "units": "metres",
        "scene": store.name, "scene_fingerprint": store.fingerprint,
        "queries": [{"query": r.query, "threshold": _f(r.threshold), "mode": r.mode,
                     "targets": [target_dict(g, i) for i, g in enumerate(r.regions) if g.target is not None]}
                    for r in results],
    }
    return _write_text(Path(path), json.dumps(doc, indent=1), force)


def _region_column(n: int, result: QueryResult) -> np.ndarray:
    col = np.zeros(n, np.int32)
    for rank, r in reversed(list(enumerate(result.regions))):
        col[r.point_indices] = rank + 1
    return col


def write_region_ply(path: str | Path, store: SceneStore, result: QueryResult, force: bool = False) -> Path:
    """The whole cloud with per-point `score`, `highlight` (selected) and `region` (cluster rank + 1)."""
    path = check_writable(path, force)
    cloud = store.cloud()
    n = len(cloud)
    highlight = np.zeros(n, np.uint8)
    highlight[result.selected] = 1
    score = np.nan_to_num(np.asarray(result.scores, np.float32), nan=-1.0)
    write_cloud_ply(path, cloud.xyz, cloud.rgb, cloud.normals,
                    extra={"score": score, "highlight": highlight, "region": _region_column(n, result)})
    return path


def write_region_only_ply(path: str | Path, store: SceneStore, result: QueryResult, force: bool = False) -> Path:
    """Only the selected points, with `score`, `region` and their `index` into cloud.ply."""
    path = check_writable(path, force)
    cloud = store.cloud()
    idx = np.asarray(result.selected, np.int64)
    score = np.nan_to_num(np.asarray(result.scores, np.float32)[idx], nan=-1.0)
    write_cloud_ply(path, cloud.xyz[idx], cloud.rgb[idx], cloud.normals[idx],
                    extra={"score": score, "highlight": np.ones(len(idx), np.uint8),
                           "region": _region_column(len(cloud), result)[idx], "index": idx.astype(np.int32)})
    return path


def write_scenefun3d_mask(path: str | Path, result: QueryResult, region: int | None = None,
                          force: bool = False) -> Path:
    """Point indices (one per line): the whole selection, or one cluster by rank."""
    idx = result.selected if region is None else result.regions[region].point_indices
    return _write_text(Path(path), "".join(f"{int(i)}\n" for i in idx), force)


def graspnet_array(results: list[QueryResult]) -> np.ndarray:
    """(G, 17) GraspNet GraspGroup rows for every target of every query."""
    rows = []
    for res in results:
        for rank, r in enumerate(res.regions):
            t = r.target
            if t is None:
                continue
            R = np.asarray(t.pose, np.float64)[:3, :3]
            approach, closing = R[:, 2], R[:, 0]
            R_gn = np.stack([approach, closing, np.cross(approach, closing)], axis=1)
            rows.append(np.concatenate([[t.score, t.width, GRASPNET_HEIGHT, GRASPNET_DEPTH], R_gn.reshape(-1),
                                        np.asarray(t.position, np.float64), [rank]]))
    return np.array(rows, np.float64).reshape(-1, 17)


def write_graspnet_npy(path: str | Path, results: list[QueryResult], force: bool = False) -> Path:
    path = check_writable(path, force)
    with atomic_path(path) as tmp:
        with open(tmp, "wb") as fh:
            np.save(fh, graspnet_array(results))
    return path


def per_query_path(path: str | Path, index: int, query: str, count: int) -> Path:
    """OUT.ply for a single query; OUT-NN-<slug>.ply (NN = 1-based query number) when there are several."""
    p = Path(path)
    if count <= 1:
        return p
    slug = "".join(c if c.isalnum() else "-" for c in query.lower()).strip("-")
    slug = "-".join(w for w in slug.split("-") if w)[:40] or "query"
    return p.with_name(f"{p.stem}-{index + 1:02d}-{slug}{p.suffix}")


def region_only_path(path: str | Path) -> Path:
    """OUT.ply -> OUT.region.ply (the selected points alone)."""
    p = Path(path)
    return p.with_name(f"{p.stem}.region{p.suffix}")

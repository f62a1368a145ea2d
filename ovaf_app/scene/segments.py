"""Geometric over-segmentation of a scene cloud (superpoints), used as a prior to denoise per-point features.

Segments = connected components of the cloud's kNN graph after cutting every edge that is
  - longer than `max_edge_voxels` voxels (gaps between surfaces), or
  - between points whose (unoriented) normals differ by more than `normal_deg` degrees (creases: the side
    faces of a handle stand perpendicular to its door), or
  - between points whose colours differ by more than `color_tol` (RGB distance in 0..1 units; a dark handle
    on a white door),
then split by a grid of cell size `max_extent` metres so no segment grows large (a long, gently curving
surface cannot carry one part's features across the room).

`ensure_segments(store)` computes them once per scene and caches them under
SCENE/cache/segments-<fingerprint>-<config hash>.npy (int32 label per cloud point, 0..S-1).
`smooth_coefficients(coef, labels, alpha)` blends each point's feature with its segment's mean.
"""
from __future__ import annotations

import hashlib
import json
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import torch
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components
from scipy.spatial import cKDTree

from .. import native
from ..io_utils import atomic_path, mark_used, prune_cache
from .store import SceneStore


ALGORITHM_VERSION = 2  # part of the cache key: bump when compute_segments changes its output
CHUNK = 262_144        # points per block of edge tests
SMOOTH_BLOCK = 65_536  # rows per block of smooth_coefficients (temporaries stay in cache)
SEGMENT_CACHE_KEEP = 4  # segment caches kept per scene folder, most recently used first


@dataclass(frozen=True)
class SegmentConfig:
    k: int = 10                    # neighbours per point in the graph
    max_edge_voxels: float = 2.0   # edges longer than this many voxels are cut
    normal_deg: float = 15.0       # normals further apart than this are cut (unoriented)
    color_tol: float = 0.06        # RGB distance (0..1 per channel) above which edges are cut
    max_extent: float = 0.25       # metres: segments are split by a grid of this cell size

    def digest(self) -> str:
        key = {**asdict(self), "algorithm": ALGORITHM_VERSION}
        return hashlib.sha1(json.dumps(key, sort_keys=True).encode()).hexdigest()[:10]


def compute_segments(xyz: np.ndarray, normals: np.ndarray, rgb: np.ndarray, voxel: float,
                     cfg: SegmentConfig | None = None, use_native: bool = True) -> np.ndarray:
    """(N,) int32 segment label per point, labels 0..S-1 (see module docstring).

    The graph's components come from the compiled kernel (native/csrc/segments.cpp: a cube-binned exact kNN
    search and a union-find; 2M points 1.6 s against 12 s on 2 cores) when it is available, else from
    `graph_components`, the cKDTree + scipy reference, which gives the same labels except where several
    neighbours tie for the k-th place (the kernel keeps the lowest index, cKDTree any): on the real 7-Scenes
    kitchen, 51 of 933k points have such a tie and the two differ by one component of 156k.
    """
    cfg = cfg or SegmentConfig()
    xyz = np.asarray(xyz, np.float64)
    n = len(xyz)
    if n == 0:
        return np.zeros(0, np.int32)
    k = int(min(cfg.k, n - 1))
    if k < 1:
        return np.zeros(n, np.int32)
    nrm = np.asarray(normals, np.float32)
    norm = np.linalg.norm(nrm, axis=1)
    nrm = nrm / np.maximum(norm, 1e-12)[:, None]
    known = norm > 0.5                          # zero normals (unknown) do not cut edges
    col = np.asarray(rgb, np.float32) / 255.0
    min_cos = float(np.cos(np.deg2rad(cfg.normal_deg)))
    radius = cfg.max_edge_voxels * voxel
    kern = native.kernels() if use_native and k <= 64 else None
    comp = None
    if kern is not None:
        try:
            comp = kern.segment_components(torch.from_numpy(np.ascontiguousarray(xyz)), torch.from_numpy(nrm),
                                           torch.from_numpy(known), torch.from_numpy(np.ascontiguousarray(col)),
                                           k, radius, min_cos, cfg.color_tol).numpy()
        except RuntimeError:  # input the kernel refuses (a span too wide for its 64-bit cube keys): the reference
            comp = None
    if comp is None:
        comp = graph_components(xyz, nrm, known, col, k, radius, min_cos, cfg.color_tol)
    # Split by a coarse grid so segments stay bounded in extent.
    cell = np.floor((xyz - xyz.min(axis=0)) / max(cfg.max_extent, 1e-6)).astype(np.int64)
    dims = cell.max(axis=0) + 1
    cell_id = (cell[:, 0] * dims[1] + cell[:, 1]) * dims[2] + cell[:, 2]
    _, labels = np.unique(comp.astype(np.int64) * int(dims.prod()) + cell_id, return_inverse=True)
    return labels.reshape(-1).astype(np.int32)


def graph_components(xyz: np.ndarray, nrm: np.ndarray, known: np.ndarray, col: np.ndarray, k: int, radius: float,
                     min_cos: float, color_tol: float) -> np.ndarray:
    """(N,) component label of each point in the kNN graph after the cuts (the reference of the kernel):
    unit normals `nrm` (rows where `known` is False never cut), colours `col` in 0..1."""
    n = len(xyz)
    tree = cKDTree(xyz)
    src, dst = [], []
    for a in range(0, n, CHUNK):                # chunks bound the (chunk, k, 3) temporaries' memory
        b = min(n, a + CHUNK)
        dist, nb = tree.query(xyz[a:b], k=k + 1, distance_upper_bound=radius, workers=-1)
        dist, nb = dist[:, 1:], nb[:, 1:]      # drop the point itself
        ok = np.isfinite(dist)                  # missing neighbours come back as (inf, n)
        nbc = np.where(ok, nb, 0)
        cos = np.abs(np.einsum("nkd,nd->nk", nrm[nbc], nrm[a:b]))
        ok &= (cos >= min_cos) | ~known[nbc] | ~known[a:b, None]
        ok &= np.linalg.norm(col[nbc] - col[a:b, None, :], axis=2) <= np.float32(color_tol)
        src.append(np.nonzero(ok)[0] + a)
        dst.append(nb[ok])
    src, dst = np.concatenate(src), np.concatenate(dst)
    graph = coo_matrix((np.ones(len(src), np.int8), (src, dst)), shape=(n, n))
    return connected_components(graph, directed=False)[1]


def segments_path(store: SceneStore, cfg: SegmentConfig) -> Path:
    return store.path / "cache" / f"segments-{store.fingerprint}-{cfg.digest()}.npy"


def ensure_segments(store: SceneStore, cfg: SegmentConfig | None = None) -> np.ndarray:
    """The scene's segment labels, loaded from the cache or computed and cached (best effort: a read-only
    scene folder just means they are recomputed next time)."""
    cfg = cfg or SegmentConfig()
    path = segments_path(store, cfg)
    cloud = store.cloud()
    if path.is_file():
        try:
            lab = np.load(path, allow_pickle=False)
            if lab.shape == (len(cloud),) and lab.dtype == np.int32:
                mark_used(path)
                return lab
        except (OSError, ValueError):
            pass  # a corrupt cache entry is rebuilt
    lab = compute_segments(cloud.xyz, cloud.normals, cloud.rgb, store.voxel, cfg)
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        with atomic_path(path, cache=True) as tmp:
            with open(tmp, "wb") as fh:
                np.save(fh, lab)
    except OSError:
        pass
    prune_cache(path.parent, "segments-*.npy", SEGMENT_CACHE_KEEP)
    return lab


def smooth_coefficients(coef: torch.Tensor, labels: np.ndarray, alpha: float = 0.5,
                        max_size: int | None = None) -> torch.Tensor:
    """Unit rows of alpha * segment mean + (1 - alpha) * own row, same dtype as `coef`.

    Zero rows (points no label reached) stay zero in the blend's own part but receive the segment mean, so a
    hole inside a surface inherits its neighbours' feature. Segments larger than `max_size` are left alone.
    The blend runs in blocks of rows (the same arithmetic per element as the whole-array expression, which the
    tests keep as the reference): a 2M x 32 cache took ~1 s per head as whole-array temporaries.
    """
    if alpha <= 0 or len(coef) == 0:
        return coef
    lab = torch.as_tensor(np.asarray(labels, np.int64))
    s = int(lab.max()) + 1
    sums = torch.zeros(s, coef.shape[1]).index_add_(0, lab, coef.float())
    size = torch.bincount(lab, minlength=s).float()
    mean = sums / size.clamp_min(1)[:, None]
    mean = alpha * (mean / mean.norm(dim=1, keepdim=True).clamp_min(1e-12))
    big = size > max_size if max_size is not None else None
    out = torch.empty(coef.shape, dtype=coef.dtype)
    for a in range(0, len(coef), SMOOTH_BLOCK):
        c = coef[a:a + SMOOTH_BLOCK].float()
        rows = lab[a:a + SMOOTH_BLOCK]
        o = mean[rows].add_(c * (1 - alpha))
        if big is not None:
            keep = big[rows]
            o[keep] = c[keep]
        out[a:a + SMOOTH_BLOCK] = o.div_(o.norm(dim=1, keepdim=True).clamp_min_(1e-12))
    return out

"""Point normals: from depth images (tangents of the box-smoothed vertex map, as in KinectFusion), filled in from
neighbouring voxels where a voxel has none, or by Open3D's local PCA over a cloud, flipped towards the cameras."""
from __future__ import annotations

import cv2
import numpy as np


def depth_normals(depth: np.ndarray, valid: np.ndarray, fx: float, fy: float, cx: float, cy: float,
                   window: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """As `_normals_at`, at the `window` scale, with the 3x3 scale filling pixels the large window cannot
    serve (near depth edges, holes and the image border)."""
    n = _normals_at(depth, valid, fx, fy, cx, cy, window)
    if window <= 3:
        return n
    small = _normals_at(depth, valid, fx, fy, cx, cy, 3)
    gap = (n[0] == 0) & (n[1] == 0) & (n[2] == 0)
    return tuple(np.where(gap, b, a) for a, b in zip(n, small))


def _normals_at(depth: np.ndarray, valid: np.ndarray, fx: float, fy: float, cx: float, cy: float,
                window: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Camera-frame unit normals (nx, ny, nz images) from a box-smoothed vertex map, facing the camera;
    0 where unknown (too little support, a depth edge inside the window, or the image border)."""
    h, w = depth.shape
    k = max(3, int(window) | 1)
    r = k // 2
    m = valid.astype(np.float32)
    d0 = depth * m
    s = cv2.boxFilter(d0, -1, (k, k), normalize=False, borderType=cv2.BORDER_CONSTANT)
    c = cv2.boxFilter(m, -1, (k, k), normalize=False, borderType=cv2.BORDER_CONSTANT)
    ds = s / np.maximum(c, 1)
    ok = valid & (c >= 0.6 * k * k) & (np.abs(ds - depth) < 0.02 + 0.03 * depth)
    uu = ((np.arange(w, dtype=np.float32) - np.float32(cx)) / np.float32(fx))[None, :]
    vv = ((np.arange(h, dtype=np.float32) - np.float32(cy)) / np.float32(fy))[:, None]
    # Central differences over +-r pixels of the smoothed vertex map P = (uu*ds, vv*ds, ds), interior only.
    I = (slice(r, h - r), slice(r, w - r))
    L, Rt = (slice(r, h - r), slice(0, w - 2 * r)), (slice(r, h - r), slice(2 * r, w))
    U, D = (slice(0, h - 2 * r), slice(r, w - r)), (slice(2 * r, h), slice(r, w - r))
    uu_i, vv_i = uu[:, r:w - r], vv[r:h - r]
    dz_u = ds[Rt] - ds[L]
    dz_v = ds[D] - ds[U]
    dux = uu[:, 2 * r:] * ds[Rt] - uu[:, :w - 2 * r] * ds[L]
    duy = vv_i * dz_u
    dvx = uu_i * dz_v
    dvy = vv[2 * r:] * ds[D] - vv[:h - 2 * r] * ds[U]
    nx = duy * dz_v - dz_u * dvy
    ny = dz_u * dvx - dux * dz_v
    nz = dux * dvy - duy * dvx
    dsi = ds[I]
    # Face the camera: n . P < 0.
    sgn = np.where(nx * uu_i + ny * vv_i + nz < 0, np.float32(1), np.float32(-1)) * dsi.astype(bool)
    norm = np.sqrt(nx * nx + ny * ny + nz * nz)
    good = ok[I] & ok[L] & ok[Rt] & ok[U] & ok[D] & (norm > 0)
    scale = np.where(good, sgn / np.maximum(norm, np.float32(1e-20)), np.float32(0))
    out = []
    for comp in (nx, ny, nz):
        full = np.zeros((h, w), np.float32)
        full[I] = comp * scale
        out.append(full)
    return out[0], out[1], out[2]


_NEIGHBOURS = [(dx, dy, dz) for dx in (-1, 0, 1) for dy in (-1, 0, 1) for dz in (-1, 0, 1) if (dx, dy, dz) != (0, 0, 0)]
_FACES = [o for o in _NEIGHBOURS if sum(map(abs, o)) == 1]


def fill_normals(keys: np.ndarray, nrm: np.ndarray, missing: np.ndarray) -> np.ndarray:
    """Voxels no frame gave a normal (seen only at depth edges) take the mean normal of their neighbours:
    the 6 face neighbours first (cheap, fills most), then all 26, twice (in place; `missing` is updated)."""
    for offsets in (_FACES, _NEIGHBOURS, _NEIGHBOURS):
        miss = np.flatnonzero(missing)
        if len(miss) == 0 or len(miss) == len(nrm):
            break
        acc = np.zeros((len(miss), 3), np.float32)
        mk = keys[miss]  # sorted, as keys are
        for dx, dy, dz in offsets:
            q = mk + ((dx << 42) + (dy << 21) + dz)
            j = np.minimum(np.searchsorted(keys, q), len(keys) - 1)
            hit = keys[j] == q
            acc[hit] += nrm[j[hit]]
        new, ok = unit_mask(acc)
        nrm[miss] = new
        missing[miss[ok]] = False
    return nrm


def unit_mask(v: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Rows scaled to unit length (float32; zero rows stay zero) and the mask of non-zero rows."""
    v = np.ascontiguousarray(v, np.float32)
    n = np.sqrt(np.einsum("ij,ij->i", v, v))
    ok = n > 1e-9
    v /= np.maximum(n, np.float32(1e-12))[:, None]
    v[~ok] = 0
    return v, ok


def unit(v: np.ndarray) -> np.ndarray:
    return unit_mask(v)[0]


def estimate_normals(xyz: np.ndarray, view: np.ndarray | None, voxel: float, radius_voxels: float = 3.0,
                     max_nn: int = 30) -> np.ndarray:
    """Normals by local PCA (Open3D), flipped to face the cameras that saw each point."""
    import open3d as o3d

    if len(xyz) < 3:
        return np.zeros_like(xyz, dtype=np.float32)
    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(xyz.astype(np.float64)))
    pcd.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=radius_voxels * voxel, max_nn=max_nn))
    n = np.asarray(pcd.normals, dtype=np.float32)
    if view is not None:
        flip = np.sum(n * view, axis=1) < 0
        n[flip] *= -1
    return n

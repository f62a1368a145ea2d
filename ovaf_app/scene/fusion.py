"""Fuse RGB-D frames into a voxel-downsampled reference cloud, streaming.

Peak memory grows with the number of occupied voxels, not with pixels x frames: each frame is reduced
to its voxels at once (sort + bincount) and merged into running sums now and then.

Normals (default `normals="depth"`) come from each depth image, as in KinectFusion: tangents of the
box-smoothed vertex map, oriented towards the camera, summed per voxel across pixels and frames. This
needs no neighbour search over the fused cloud (and no Open3D import); `normals="pca"` instead runs
Open3D's local PCA on the fused cloud and flips normals towards the cameras that saw each point.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .model import Frame, PointCloud
from .normals import depth_normals, estimate_normals, fill_normals, unit, unit_mask

_OFFSET = 1 << 20  # voxel coordinates are packed into 21 bits per axis
_COLS = 13         # per-voxel sums: xyz(3) rgb(3) view(3) normal(3) count(1)


def voxel_keys(xyz: np.ndarray, voxel: float) -> np.ndarray:
    """(N,) int64 packed voxel key of each point (x, then y, then z, 21 bits each): a fused cloud's points are
    stored in ascending key order."""
    g = np.floor(xyz * np.float32(1.0 / voxel)).astype(np.int64) + _OFFSET
    return (g[:, 0] << 42) | (g[:, 1] << 21) | g[:, 2]


def fused_order(xyz: np.ndarray, voxel: float) -> np.ndarray:
    """The permutation that puts points in the order a fused cloud stores them (ascending voxel key; stable)."""
    return np.argsort(voxel_keys(xyz, voxel), kind="stable")


@dataclass
class FusionConfig:
    """How frames become the scene's cloud (the `[fusion]` table of an ovaf TOML file)."""

    voxel: float = 0.01
    """Voxel edge of the fused cloud, metres."""
    min_depth: float = 0.1
    """Depth below this (metres) is dropped."""
    max_depth: float = 5.0
    """Depth beyond this (metres) is dropped."""
    min_confidence: int = 2
    """Record3D depth confidence to keep (0, 1, 2)."""
    normal_radius_voxels: float = 3.0
    """PCA normals: neighbourhood radius, in voxels."""
    normal_max_nn: int = 30
    """PCA normals: most neighbours."""
    normals: str = "depth"
    """"depth" (per-frame vertex-map normals) or "pca" (Open3D on the fused cloud)."""
    normal_window: int = 9
    """Depth normals: box-smoothing window (pixels, odd; halved on pooled frames)."""
    pool: bool = True
    """2x2 pixel blocks on one surface become one sample when they fit in a voxel."""

    def __post_init__(self) -> None:
        if not (self.voxel > 0 and 0 <= self.min_depth < self.max_depth):
            raise ValueError(f"voxel must be > 0 and 0 <= min_depth < max_depth (got voxel {self.voxel}, "
                             f"depth {self.min_depth}..{self.max_depth})")
        if self.normals not in ("depth", "pca"):
            raise ValueError(f"normals must be 'depth' or 'pca', not {self.normals!r}")


def _valid_mask(frame: Frame, cfg: FusionConfig, depth: np.ndarray, pixel_stride: int) -> np.ndarray:
    valid = np.isfinite(depth) & (depth > cfg.min_depth) & (depth < cfg.max_depth)
    if frame.confidence is not None:
        conf = frame.confidence[::pixel_stride, ::pixel_stride] if pixel_stride > 1 else frame.confidence
        if conf.shape == valid.shape:
            valid &= conf >= cfg.min_confidence
    return valid


def _colours(frame: Frame, x: np.ndarray, y: np.ndarray, z: np.ndarray) -> np.ndarray:
    # Project the camera-frame point into the colour image (same optical centre assumed).
    C = frame.color_intrinsics
    H, W = frame.rgb.shape[:2]
    sx, sy = W / C.width, H / C.height  # tolerate a colour image stored at another size than its intrinsics
    cu = np.clip(np.rint((x / z * C.fx + C.cx) * sx), 0, W - 1).astype(np.int32)
    cv = np.clip(np.rint((y / z * C.fy + C.cy) * sy), 0, H - 1).astype(np.int32)
    return frame.rgb[cv, cu]


def backproject(frame: Frame, cfg: FusionConfig, pixel_stride: int = 1) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Valid depth pixels -> world points (M,3) float32, colours (M,3) uint8, camera centre (3,)."""
    xyz, rgb, _ = backproject_with_normals(frame, cfg, pixel_stride, normals=False)
    return xyz, rgb, frame.pose[:3, 3].astype(np.float32)


def backproject_with_normals(frame: Frame, cfg: FusionConfig, pixel_stride: int = 1, normals: bool = True
                             ) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
    """Valid depth pixels -> world points (M,3) float32, colours (M,3) uint8 and world normals (M,3) float32
    facing the camera (zero where the neighbourhood is too sparse or crosses a depth edge).

    Written with per-component element-wise arithmetic: BLAS (matmul) on (M,3) arrays is slow and
    thread-hungry on a loaded machine."""
    depth = np.asarray(frame.depth, np.float32)
    if pixel_stride > 1:
        depth = depth[::pixel_stride, ::pixel_stride]
    K = frame.depth_intrinsics
    valid = _valid_mask(frame, cfg, depth, pixel_stride)
    v, u = np.nonzero(valid)
    z = depth[v, u]
    fx, fy = K.fx / pixel_stride, K.fy / pixel_stride
    cx, cy = (K.cx + 0.5) / pixel_stride - 0.5, (K.cy + 0.5) / pixel_stride - 0.5
    x = (u.astype(np.float32) - np.float32(cx)) * np.float32(1.0 / fx) * z
    y = (v.astype(np.float32) - np.float32(cy)) * np.float32(1.0 / fy) * z
    rgb = _colours(frame, x, y, z)
    R = frame.pose[:3, :3].astype(np.float32)
    t = frame.pose[:3, 3].astype(np.float32)
    world = _rotate(R, x, y, z, t)
    if not normals:
        return world, rgb, None
    nx, ny, nz = depth_normals(depth, valid, fx, fy, cx, cy, cfg.normal_window)
    return world, rgb, _rotate(R, nx[v, u], ny[v, u], nz[v, u])


def _rotate(R: np.ndarray, x: np.ndarray, y: np.ndarray, z: np.ndarray, t: np.ndarray | None = None) -> np.ndarray:
    out = np.empty((len(x), 3), np.float32)
    for i in range(3):
        col = R[i, 0] * x
        col += R[i, 1] * y
        col += R[i, 2] * z
        if t is not None:
            col += t[i]
        out[:, i] = col
    return out


def frame_samples(frame: Frame, cfg: FusionConfig, normals: bool = True
                  ) -> tuple[np.ndarray, np.ndarray, np.ndarray | None, np.ndarray | None]:
    """Weighted world samples of one frame: (xyz (M,3) float32, rgb (M,3) uint8, normals or None, weights or None).

    When a 2x2 pixel block spans less than a voxel (typical for VGA depth at 1 cm), coherent blocks (all
    four pixels valid, depth spread <= half a voxel) become one sample of weight 4 at their centroid: the
    voxel sums are (almost exactly) those of the four pixels, at a quarter of the cost. Other pixels (depth
    edges, holes, steeply slanted surfaces) stay individual samples, so thin structures keep all their pixels.
    """
    depth = np.asarray(frame.depth, np.float32)
    K = frame.depth_intrinsics
    valid = _valid_mask(frame, cfg, depth, 1)
    h, w = depth.shape
    if not valid.any():
        return np.empty((0, 3), np.float32), np.empty((0, 3), np.uint8), None, None
    zmed = float(np.median(depth[::8, ::8][valid[::8, ::8]])) if valid[::8, ::8].any() else float(depth[valid].mean())
    if not cfg.pool or 2 * zmed / min(K.fx, K.fy) > cfg.voxel or h < 8 or w < 8:
        world, rgb, nrm = backproject_with_normals(frame, cfg, normals=normals)
        return world, rgb, nrm, None
    H2, W2 = h // 2, w // 2
    # The four pixels of each 2x2 block as strided views (multi-axis reductions of a reshape are slow).
    ds4 = [depth[i: 2 * H2: 2, j: 2 * W2: 2] for i in (0, 1) for j in (0, 1)]
    ms4 = [valid[i: 2 * H2: 2, j: 2 * W2: 2] for i in (0, 1) for j in (0, 1)]
    cnt = ms4[0].astype(np.uint8) + ms4[1] + ms4[2] + ms4[3]
    dm = [np.where(m, d, np.float32(0)) for d, m in zip(ds4, ms4)]
    dz = (dm[0] + dm[1] + dm[2] + dm[3]) / np.maximum(cnt, 1).astype(np.float32)  # mean of the valid pixels
    hi = np.maximum(np.maximum(dm[0], dm[1]), np.maximum(dm[2], dm[3]))
    big = np.float32(np.inf)
    lo = np.minimum(np.minimum(np.where(ms4[0], ds4[0], big), np.where(ms4[1], ds4[1], big)),
                    np.minimum(np.where(ms4[2], ds4[2], big), np.where(ms4[3], ds4[3], big)))
    flat = (cnt > 0) & (hi - lo < 0.01 + 0.01 * dz)  # one surface (possibly with holes): for normals
    # Pooled blocks must fit in a voxel (lateral <= voxel by the test above; depth spread <= voxel / 2), or
    # slanted surfaces would get sample gaps wider than a voxel.
    coherent = (cnt == 4) & (hi - lo <= 0.5 * cfg.voxel)
    bi, bj = np.nonzero(coherent)
    single = valid.copy()
    single[: 2 * H2, : 2 * W2] &= ~np.repeat(np.repeat(coherent, 2, 0), 2, 1)
    sv, su = np.nonzero(single)
    u = np.concatenate([bj.astype(np.float32) * 2 + np.float32(0.5), su.astype(np.float32)])
    v = np.concatenate([bi.astype(np.float32) * 2 + np.float32(0.5), sv.astype(np.float32)])
    z = np.concatenate([dz[bi, bj], depth[sv, su]])
    wt = np.concatenate([np.full(len(bi), 4, np.float32), np.ones(len(sv), np.float32)])
    x = (u - np.float32(K.cx)) * np.float32(1.0 / K.fx) * z
    y = (v - np.float32(K.cy)) * np.float32(1.0 / K.fy) * z
    rgb = _colours(frame, x, y, z)
    R = frame.pose[:3, :3].astype(np.float32)
    world = _rotate(R, x, y, z, frame.pose[:3, 3].astype(np.float32))
    if not normals:
        return world, rgb, None, wt
    # Normals on the half-resolution (coherent-block) depth image; single pixels take their block's normal.
    fx2, fy2 = K.fx / 2, K.fy / 2
    cx2, cy2 = (K.cx + 0.5) / 2 - 0.5, (K.cy + 0.5) / 2 - 0.5
    nx, ny, nz = depth_normals(np.where(flat, dz, 0).astype(np.float32), flat, fx2, fy2, cx2, cy2,
                                max(3, (cfg.normal_window // 2) | 1))
    ri = np.concatenate([bi, np.minimum(sv // 2, H2 - 1)])
    rj = np.concatenate([bj, np.minimum(su // 2, W2 - 1)])
    return world, rgb, _rotate(R, nx[ri, rj], ny[ri, rj], nz[ri, rj]), wt


class VoxelAccumulator:
    """Running per-voxel sums of position, colour, viewing direction and (optional) normal.

    Sums are stored column-major ((13, M): xyz, rgb, view, normal, count) so merges work one column at a
    time: merging never materialises more than one float64 column of all pending rows.
    """

    def __init__(self, voxel: float):
        self.voxel = float(voxel)
        self.keys = np.empty(0, np.int64)
        self.sums = np.empty((_COLS, 0), np.float64)
        self._pending: list[tuple[np.ndarray, np.ndarray]] = []
        self._pending_rows = 0
        self._has_view = False  # view sums are only kept (and merged) when some frame supplied them

    def _pack(self, xyz: np.ndarray) -> np.ndarray:
        return voxel_keys(xyz, self.voxel)

    @staticmethod
    def _group(keys: np.ndarray) -> tuple[np.ndarray, np.ndarray, int]:
        """Sorted unique keys, each row's group index, and the number of groups."""
        order = np.argsort(keys)
        sk = keys[order]
        start = np.empty(len(sk), bool)
        start[:1] = True
        np.not_equal(sk[1:], sk[:-1], out=start[1:])
        inv = np.empty(len(sk), np.intp)
        inv[order] = np.cumsum(start) - 1
        return sk[start], inv, int(start.sum())

    @classmethod
    def _reduce(cls, keys: np.ndarray, cols, dtype=np.float64) -> tuple[np.ndarray, np.ndarray]:
        """Sum values with equal keys: sorted unique keys and (C, k) sums. `cols` is a sequence of C
        length-N columns (None = count of rows, 0 = all-zero column)."""
        uniq, inv, n = cls._group(keys)
        out = np.empty((len(cols), n), dtype)
        for c, col in enumerate(cols):
            if isinstance(col, int):
                out[c] = col  # a constant-zero column: no work
            else:
                out[c] = np.bincount(inv, weights=col, minlength=n)
        return uniq, out

    def reduce_frame(self, xyz: np.ndarray, rgb: np.ndarray, cam_centre: np.ndarray,
                     normals: np.ndarray | None = None, weights: np.ndarray | None = None,
                     view: bool = True) -> tuple[np.ndarray, np.ndarray]:
        """One frame's (weighted) samples -> (voxel keys, (13, k) float32 sums); thread-safe (no state).
        `view=False` skips the viewing-direction sums (only PCA normals need them)."""
        wt = weights

        def wcol(a):
            return a if wt is None else a * wt

        cols = [wcol(xyz[:, 0]), wcol(xyz[:, 1]), wcol(xyz[:, 2]),
                wcol(rgb[:, 0].astype(np.float32)), wcol(rgb[:, 1].astype(np.float32)),
                wcol(rgb[:, 2].astype(np.float32))]
        if view:
            c = np.asarray(cam_centre, np.float32).reshape(3)
            vd = [c[i] - xyz[:, i] for i in range(3)]
            inv_len = 1.0 / (np.sqrt(vd[0] * vd[0] + vd[1] * vd[1] + vd[2] * vd[2]) + np.float32(1e-9))
            cols += [wcol(vd[0] * inv_len), wcol(vd[1] * inv_len), wcol(vd[2] * inv_len)]
        else:
            cols += [0, 0, 0]
        cols += [0, 0, 0] if normals is None else [wcol(normals[:, 0]), wcol(normals[:, 1]), wcol(normals[:, 2])]
        cols.append(wt)  # count (None: unweighted)
        return self._reduce(self._pack(xyz), cols, np.float32)

    def add(self, xyz: np.ndarray, rgb: np.ndarray, cam_centre: np.ndarray, normals: np.ndarray | None = None) -> None:
        if len(xyz) == 0:
            return
        self.add_reduced(*self.reduce_frame(xyz, rgb, cam_centre, normals))

    def add_reduced(self, keys: np.ndarray, sums: np.ndarray) -> None:
        """Merge a frame already reduced by `reduce_frame`."""
        if len(keys) == 0:
            return
        self._has_view = self._has_view or bool(sums[6].any())
        self._pending.append((keys, sums))
        self._pending_rows += len(keys)
        # Merge when pending rows outgrow the voxels: memory stays O(voxels), merges stay rare.
        if self._pending_rows > max(3_000_000, 2 * len(self.keys)):
            self._merge()

    def _merge(self) -> None:
        if not self._pending:
            return
        keys = np.concatenate([self.keys] + [k for k, _ in self._pending])
        uniq, inv, n = self._group(keys)
        del keys
        out = np.empty((_COLS, n), np.float64)
        for c in range(_COLS):
            if 6 <= c < 9 and not self._has_view:
                out[c] = 0
                continue
            col = np.concatenate([self.sums[c]] + [s[c] for _, s in self._pending]).astype(np.float64, copy=False)
            out[c] = np.bincount(inv, weights=col, minlength=n)
        self.keys, self.sums = uniq, out
        self._pending, self._pending_rows = [], 0

    def __len__(self) -> int:
        self._merge()
        return len(self.keys)

    def result(self, min_count: int = 1) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Mean xyz (float32), mean rgb (uint8), mean unit view direction (float32) per voxel."""
        xyz, rgb, view, _ = self.result_full(min_count)
        return xyz, rgb, view

    def result_full(self, min_count: int = 1) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """As `result`, plus the mean unit normal per voxel (zero where no frame gave one)."""
        self._merge()
        cnt = self.sums[12]
        keep = cnt >= min_count
        s = self.sums[:, keep]
        inv = 1.0 / s[12]
        xyz = (s[0:3] * inv).T.astype(np.float32)
        rgb = np.clip(np.rint(s[3:6] * inv), 0, 255).T.astype(np.uint8)
        nrm, has = unit_mask(s[9:12].T)
        if has.any():
            nrm = fill_normals(self.keys[keep], nrm, ~has)
        view = unit(s[6:9].T) if self._has_view else np.zeros_like(nrm)
        return xyz, rgb, view, nrm


def reduce_frame(acc: VoxelAccumulator, frame: Frame, cfg: FusionConfig) -> tuple[np.ndarray, np.ndarray]:
    """Back-project one frame (with depth normals unless cfg.normals == "pca") and reduce it to voxel sums."""
    pca = cfg.normals == "pca"
    xyz, rgb, nrm, wt = frame_samples(frame, cfg, normals=not pca)
    if len(xyz) == 0:
        return np.empty(0, np.int64), np.empty((0, _COLS), np.float32)
    return acc.reduce_frame(xyz, rgb, frame.pose[:3, 3], nrm, wt, view=pca)


def finish(acc: VoxelAccumulator, cfg: FusionConfig, min_count: int = 1) -> PointCloud:
    """The fused cloud: mean position/colour per voxel and normals per cfg.normals."""
    xyz, rgb, view, nrm = acc.result_full(min_count)
    if cfg.normals == "pca":
        nrm = estimate_normals(xyz, view, cfg.voxel, cfg.normal_radius_voxels, cfg.normal_max_nn)
    return PointCloud(xyz, rgb, nrm)


def fuse_frames(frames, cfg: FusionConfig | None = None, min_count: int = 1) -> PointCloud:
    """Fuse an iterable of Frames into a PointCloud (streaming)."""
    cfg = cfg or FusionConfig()
    acc = VoxelAccumulator(cfg.voxel)
    for fr in frames:
        acc.add_reduced(*reduce_frame(acc, fr, cfg))
    return finish(acc, cfg, min_count)

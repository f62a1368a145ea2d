"""Clean renders of a layout with Open3D's RaycastingScene: depth, part/instance ids, shaded colour.

Every piece of every object is its own geometry, so a ray's geometry id gives its part and object. Colour
is Lambert + Blinn-Phong from one ceiling light and a soft window light, with procedural textures
evaluated in world space (so they stay put from frame to frame).
"""
from __future__ import annotations

import os
from dataclasses import dataclass

import numpy as np

from ..model import Intrinsics
from .objects import Material
from .layout import Layout

os.environ.setdefault("EGL_PLATFORM", "surfaceless")


@dataclass
class Render:
    """One clean frame. depth is z in metres (0 = nothing hit); ids are -1 where none."""

    depth: np.ndarray        # (h, w) float32
    part: np.ndarray         # (h, w) int32 part id, -1 none
    instance: np.ndarray     # (h, w) int32 labelled-object index, -1 none
    rgb: np.ndarray          # (h, w, 3) float32 0..1, noise-free
    cos_incidence: np.ndarray  # (h, w) float32 |cos| between ray and surface normal
    dropout: np.ndarray      # (h, w) float32 material depth-dropout probability


class Renderer:
    """Owns the ray-casting scene of a layout and the geometry -> part/object/material tables."""

    def __init__(self, layout: Layout, piece_parts: dict[tuple[int, int], int]):
        import open3d as o3d

        self.layout = layout
        self.scene = o3d.t.geometry.RaycastingScene()
        geom_part, geom_inst, geom_mat = [], [], []
        self.materials: list[Material] = []
        mat_index: dict[Material, int] = {}
        labelled = {id(o): i for i, o in enumerate(layout.labelled_objects())}
        for oi, obj in enumerate(layout.objects):
            for pi, piece in enumerate(obj.pieces):
                gid = self.scene.add_triangles(o3d.core.Tensor(piece.mesh.vertices.astype(np.float32)),
                                               o3d.core.Tensor(piece.mesh.triangles.astype(np.uint32)))
                assert gid == len(geom_part)
                geom_part.append(piece_parts.get((oi, pi), -1))
                geom_inst.append(labelled.get(id(obj), -1))
                if piece.material not in mat_index:
                    mat_index[piece.material] = len(self.materials)
                    self.materials.append(piece.material)
                geom_mat.append(mat_index[piece.material])
        # A trailing -1 entry so INVALID_ID (a miss) maps to "none" after clipping.
        self.geom_part = np.array(geom_part + [-1], np.int32)
        self.geom_inst = np.array(geom_inst + [-1], np.int32)
        self.geom_mat = np.array(geom_mat + [-1], np.int32)
        self.n_geom = len(geom_part)
        self.light = np.asarray(layout.light, np.float64)
        self.window_dir = np.array([0.55, -0.35, 0.76]) / np.linalg.norm([0.55, -0.35, 0.76])

    def _gid(self, raw: np.ndarray) -> np.ndarray:
        g = raw.astype(np.int64)
        return np.where((g < 0) | (g >= self.n_geom), self.n_geom, g)

    def closest(self, xyz: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(distance to the nearest surface, its part id) for points (N,3)."""
        import open3d as o3d

        if len(xyz) == 0:
            return np.zeros(0, np.float32), np.zeros(0, np.int32)
        ans = self.scene.compute_closest_points(o3d.core.Tensor(np.ascontiguousarray(xyz, np.float32)))
        pts = ans["points"].numpy()
        gid = self._gid(ans["geometry_ids"].numpy())
        dist = np.linalg.norm(pts - xyz, axis=1).astype(np.float32)
        return dist, self.geom_part[gid]

    def render(self, pose: np.ndarray, K: Intrinsics) -> Render:
        import open3d as o3d

        h, w = K.height, K.width
        d_cam = self._pixel_rays(K)
        R = pose[:3, :3].astype(np.float32)
        o = pose[:3, 3].astype(np.float32)
        rays = np.empty((len(d_cam), 6), np.float32)
        rays[:, :3] = o
        rays[:, 3:] = np.einsum("ij,kj->ik", d_cam, R)  # unnormalised: t_hit is the depth along the optical axis
        d = rays[:, 3:]
        ans = self.scene.cast_rays(o3d.core.Tensor(rays))
        t = ans["t_hit"].numpy()
        hit = np.isfinite(t)
        gid = self._gid(ans["geometry_ids"].numpy())
        gid[~hit] = self.n_geom
        depth = np.where(hit, t, 0.0).astype(np.float32)
        n = ans["primitive_normals"].numpy().astype(np.float32)
        dn = d / np.sqrt(np.einsum("ij,ij->i", d, d))[:, None]
        cosang = np.einsum("ij,ij->i", n, dn)
        n[cosang > 0] *= -1  # normals face the camera
        cos_inc = np.abs(cosang)
        p = o + d * np.where(hit, t, 0.0)[:, None]
        rgb = np.zeros((len(d), 3), np.float32)
        drop = np.zeros(len(d), np.float32)
        mats = self.geom_mat[gid]
        order = np.argsort(mats, kind="stable")
        bounds = np.searchsorted(mats[order], np.arange(len(self.materials) + 1))
        for mi in range(len(self.materials)):
            sel = order[bounds[mi]:bounds[mi + 1]]
            if len(sel) == 0:
                continue
            m = self.materials[mi]
            albedo = texture(m, p[sel], n[sel])
            rgb[sel] = self._shade(albedo, m, p[sel], n[sel], -dn[sel])
            drop[sel] = m.dropout
        rgb[~hit] = 0.0
        return Render(depth.reshape(h, w), self.geom_part[gid].reshape(h, w), self.geom_inst[gid].reshape(h, w),
                      rgb.reshape(h, w, 3), cos_inc.reshape(h, w).astype(np.float32), drop.reshape(h, w))

    def _pixel_rays(self, K: Intrinsics) -> np.ndarray:
        if getattr(self, "_rays_key", None) != K:
            u, v = np.meshgrid(np.arange(K.width, dtype=np.float32), np.arange(K.height, dtype=np.float32))
            self._rays = np.stack([(u - K.cx) / K.fx, (v - K.cy) / K.fy, np.ones_like(u)], -1).reshape(-1, 3)
            self._rays_key = K
        return self._rays

    def _shade(self, albedo: np.ndarray, m: Material, p: np.ndarray, n: np.ndarray, view: np.ndarray) -> np.ndarray:
        to_l = self.light[None, :].astype(np.float32) - p
        dist2 = np.einsum("ij,ij->i", to_l, to_l)[:, None]
        L = to_l / np.sqrt(dist2)
        diff = np.clip(np.einsum("ij,ij->i", n, L)[:, None], 0, 1) * (3.5 / (2.0 + dist2))
        win = np.clip(n @ self.window_dir.astype(np.float32), 0, 1)[:, None] * 0.25
        light = 0.32 + 0.55 * diff + win
        Hv = L + view
        Hv /= np.sqrt(np.einsum("ij,ij->i", Hv, Hv))[:, None] + 1e-9
        spec = m.specular * np.clip(np.einsum("ij,ij->i", n, Hv)[:, None], 0, 1) ** 40
        return np.clip(albedo * light + spec, 0, 1)


# ---------------------------------------------------------------------------------------- textures
def _hash(ix: np.ndarray, iy: np.ndarray, iz: np.ndarray) -> np.ndarray:
    """Deterministic per-cell noise in [0, 1)."""
    h = (ix.astype(np.int64) * 73856093) ^ (iy.astype(np.int64) * 19349663) ^ (iz.astype(np.int64) * 83492791)
    h = (h ^ (h >> 13)) * 1274126177
    return ((h ^ (h >> 16)) & 0xFFFF).astype(np.float32) / 65536.0


def _cell_noise(p: np.ndarray, cell: float) -> np.ndarray:
    g = np.floor(p / cell).astype(np.int64)
    return _hash(g[:, 0], g[:, 1], g[:, 2])


def _plane_coords(p: np.ndarray, n: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Two in-surface coordinates: drop the axis the normal is closest to."""
    ax = np.argmax(np.abs(n), axis=1)
    a = np.where(ax == 0, p[:, 1], p[:, 0])
    b = np.where(ax == 2, p[:, 1], p[:, 2])
    return a, b


def texture(m: Material, p: np.ndarray, n: np.ndarray) -> np.ndarray:
    """Per-point albedo (N,3) of material m at world points p with normals n."""
    base = np.asarray(m.colour, np.float32)[None, :]
    k = m.texture
    if k == "plain":
        f = 1.0 + 0.03 * (_cell_noise(p, 0.01) - 0.5)
    elif k == "paint":
        f = 1.0 + 0.04 * (_cell_noise(p, 0.02) - 0.5) + 0.02 * (_cell_noise(p, 0.004) - 0.5)
    elif k == "wood":
        a, b = _plane_coords(p, n)
        ring = np.sin(2 * np.pi * (b / 0.011 + 2.5 * np.sin(a * 3.1 + b * 1.3)))
        f = 0.9 + 0.1 * ring + 0.05 * (_cell_noise(p, 0.05) - 0.5)
    elif k == "tiles":
        a, b = _plane_coords(p, n)
        fa, fb = np.mod(a / 0.3, 1.0), np.mod(b / 0.3, 1.0)
        grout = (np.minimum(fa, 1 - fa) < 0.02) | (np.minimum(fb, 1 - fb) < 0.02)
        tile = np.floor(a / 0.3) * 7 + np.floor(b / 0.3) * 13
        f = np.where(grout, 0.62, 0.94 + 0.1 * (_hash(tile, tile * 3, tile * 5) - 0.5))
    elif k == "speckle":
        f = 0.85 + 0.3 * _cell_noise(p, 0.004) * (_cell_noise(p + 0.37, 0.004) > 0.55)
    elif k == "brushed":
        a, b = _plane_coords(p, n)
        f = 0.93 + 0.07 * _hash(np.floor(b / 0.0015), np.zeros_like(a), np.zeros_like(a))
    elif k == "glass":
        f = 1.0 + 0.2 * (_cell_noise(p, 0.05) - 0.5)
    elif k == "fabric":
        f = 0.88 + 0.2 * _cell_noise(p, 0.003)
    elif k == "skin":
        f = 0.9 + 0.15 * _cell_noise(p, 0.006) + 0.05 * (_cell_noise(p, 0.03) - 0.5)
    elif k == "keys":
        a, b = _plane_coords(p, n)
        fa, fb = np.mod(a / 0.019, 1.0), np.mod(b / 0.019, 1.0)
        gap = (np.minimum(fa, 1 - fa) < 0.12) | (np.minimum(fb, 1 - fb) < 0.12)
        key = np.where(gap, 0.35, 1.0)
        return np.clip(base * key[:, None] + np.where(gap, 0.0, 0.06)[:, None], 0, 1)
    elif k == "screen":
        a, b = _plane_coords(p, n)
        grad = 0.6 + 0.4 * np.mod(b / 0.35, 1.0)
        win = (np.mod(a / 0.21, 1.0) < 0.55) & (np.mod(b / 0.17, 1.0) < 0.6)
        col = base * grad[:, None]
        return np.where(win[:, None], np.array([[0.92, 0.93, 0.95]], np.float32), col).astype(np.float32)
    else:
        f = np.ones(len(p), np.float32)
    return np.clip(base * np.asarray(f, np.float32)[:, None], 0, 1)

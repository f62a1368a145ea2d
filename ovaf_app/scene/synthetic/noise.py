"""Sensor realism for clean renders: Kinect/LiDAR-like depth noise and holes, colour noise, pose drift.

Depth: axial noise sigma(z) = a + b (z - 0.4)^2 (Nguyen et al. 2012, Kinect) plus a grazing-angle term and
a slow per-frame wobble; holes where the surface is grazing, shiny or dark, too near or too far, random
dropout blobs; at depth edges most pixels drop out and some become "flying pixels" between the two
surfaces. Depth is quantised to 1 mm as stored. Poses: the stored poses drift slowly and jitter a little
around the true ones, as a SLAM/VIO trajectory would.
"""
from __future__ import annotations

import functools
from dataclasses import dataclass

import cv2
import numpy as np

from .camera import _small_rotation
from .render import Render


@dataclass(frozen=True)
class CaptureNoise:
    sigma_a: float = 0.0012          # metres, axial noise at 0.4 m
    sigma_b: float = 0.0019          # metres per m^2
    sigma_max: float = 0.05
    near: float = 0.3                # metres: nearer is invalid
    far: float = 2.5                 # metres: farther is invalid (the useful range of handheld RGB-D sensors)
    far_fade: float = 1.9            # dropouts grow from here to `far`
    grazing_cos: float = 0.12        # below: always dropped; up to 2x: sometimes
    hole_fraction: float = 0.012     # area of random dropout blobs
    edge_drop: float = 0.55          # at depth edges: dropped ...
    edge_flying: float = 0.15        # ... or a flying pixel between the surfaces
    wobble: float = 0.001            # relative low-frequency depth error per frame
    colour_sigma: float = 0.012      # colour noise (0..1 units)
    exposure: float = 0.06           # per-frame exposure variation
    pose_trans_m: float = 0.0015     # stored-pose error (drift + jitter), 0 = exact poses
    pose_rot_deg: float = 0.08
    enabled: bool = True             # False: clean depth and colour (still quantised)


def _to_mm(z: np.ndarray) -> np.ndarray:
    return np.clip(np.rint(z * 1000.0), 0, 65535).astype(np.uint16)


def noisy_depth(r: Render, rng: np.random.Generator, cfg: CaptureNoise) -> np.ndarray:
    """Sensor depth (h,w) uint16 millimetres, 0 = invalid."""
    z = r.depth.astype(np.float32)
    valid = z > 0
    if not cfg.enabled:
        return _to_mm(np.where(valid, z, 0))
    h, w = z.shape
    cos = np.clip(r.cos_incidence, 1e-3, 1.0)
    theta = np.arccos(cos)
    sigma = cfg.sigma_a + cfg.sigma_b * (z - 0.4) ** 2
    sigma += 0.0001 / np.sqrt(np.maximum(z, 0.1)) * theta ** 2 / np.maximum(np.pi / 2 - theta, 0.05) ** 2
    sigma = np.minimum(sigma, cfg.sigma_max)
    # Slightly correlated noise: white plus a 3-px blurred component, renormalised.
    white = rng.standard_normal((h, w), dtype=np.float32)
    corr = cv2.GaussianBlur(white, (0, 0), 1.2)
    noise = 0.6 * white + 0.8 * corr / (float(corr.std()) + 1e-9)
    wob = cv2.resize(rng.standard_normal((3, 4)).astype(np.float32), (w, h), interpolation=cv2.INTER_CUBIC)
    out = z * (1 + cfg.wobble * wob) + sigma * noise

    drop = ~valid | (z < cfg.near) | (z > cfg.far)
    fade = np.clip((z - cfg.far_fade) / max(cfg.far - cfg.far_fade, 1e-6), 0, 1) * 0.6
    p_graze = np.clip((2 * cfg.grazing_cos - cos) / cfg.grazing_cos, 0, 1)
    p = np.maximum.reduce([fade, p_graze, r.dropout * (0.5 + 0.5 * (1 - cos))])
    drop |= rng.random((h, w)) < p
    # Dropout blobs: threshold a smooth random field so holes come in clumps.
    field = cv2.resize(rng.random((max(h // 12, 2), max(w // 12, 2))).astype(np.float32), (w, h),
                       interpolation=cv2.INTER_CUBIC)
    drop |= field > np.quantile(field, 1 - cfg.hole_fraction)

    # Depth edges: compare each pixel with its 3x3 neighbourhood (misses count as far away).
    zz = np.where(valid, z, 10.0).astype(np.float32)
    k = np.ones((3, 3), np.uint8)
    zmax, zmin = cv2.dilate(zz, k), cv2.erode(zz, k)
    edge = (zmax - zmin) > (0.03 + 0.02 * zz)
    u = rng.random((h, w))
    drop |= edge & (u < cfg.edge_drop)
    flying = edge & valid & (u >= cfg.edge_drop) & (u < cfg.edge_drop + cfg.edge_flying) & (zmax < 10.0)
    mix = rng.random((h, w)).astype(np.float32)
    out = np.where(flying, zmin + mix * (zmax - zmin), out)

    out = np.where(drop, 0.0, out)
    return _to_mm(np.maximum(out, 0))


@functools.lru_cache(maxsize=4)
def _vignette(h: int, w: int) -> np.ndarray:
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float32)
    return (1 - 0.12 * (((xx - w / 2) / (w / 2)) ** 2 + ((yy - h / 2) / (h / 2)) ** 2)).astype(np.float32)


def noisy_colour(r: Render, rng: np.random.Generator, cfg: CaptureNoise) -> np.ndarray:
    """Sensor colour (h,w,3) uint8: exposure, vignetting, noise."""
    rgb = r.rgb
    if cfg.enabled:
        gain = np.float32(1 + cfg.exposure * rng.uniform(-1, 1)) * _vignette(*rgb.shape[:2])
        rgb = rgb * gain[..., None] + rng.standard_normal(rgb.shape, dtype=np.float32) * np.float32(cfg.colour_sigma)
    return np.clip(np.rint(np.clip(rgb, 0, 1) * 255), 0, 255).astype(np.uint8)


def drift_poses(poses: list[np.ndarray], rng: np.random.Generator, cfg: CaptureNoise) -> list[np.ndarray]:
    """The poses a tracker would report: slow drift plus per-frame jitter around the true poses."""
    n = len(poses)
    if not cfg.enabled or (cfg.pose_trans_m <= 0 and cfg.pose_rot_deg <= 0) or n == 0:
        return [p.copy() for p in poses]
    s = np.linspace(0, 1, n)[:, None]

    def slow(dims: int) -> np.ndarray:
        f, ph = rng.uniform(0.3, 1.2, dims), rng.uniform(0, 2 * np.pi, dims)
        return np.sin(2 * np.pi * f * s + ph)

    dt = slow(3) * cfg.pose_trans_m + rng.normal(0, cfg.pose_trans_m * 0.3, (n, 3))
    dr = np.deg2rad(slow(3) * cfg.pose_rot_deg + rng.normal(0, cfg.pose_rot_deg * 0.3, (n, 3)))
    out = []
    for T, t, r in zip(poses, dt, dr):
        E = T.copy()
        E[:3, :3] = _small_rotation(r) @ T[:3, :3]
        E[:3, 3] = T[:3, 3] + t
        out.append(E)
    return out

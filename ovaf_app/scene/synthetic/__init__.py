"""Deterministic procedural sample scenes ("kitchen", "lab", and the held-out "home") with part-level ground truth.

`generate_scene` builds a seeded room of objects made from named parts (layout.py, inventory.py), renders a
handheld-like RGB-D sequence with Open3D's RaycastingScene (camera.py, render.py), adds sensor noise
(noise.py), fuses and stores it as a scene folder (scene/store.py) together with:
  labels.json        {"parts": [{"id", "object", "instance", "part", "affordance", "description"}], "objects": [...]}
  part_ids.npy       int32 per cloud point: the part whose surface is nearest, if within 1 cm, else -1
  queries.json       [{"text", "targets": [part ids], "type"}] (queries.py documents the target choices)
  gt/NNNNNN.part.png uint16 per frame, part id + 1 (0 = none), from the clean render
  gt/NNNNNN.instance.png  uint16 per frame, labelled object id + 1 (0 = none)
The same (kind, seed, sizes) always gives byte-identical output; the world is metres with z up.
OVAF_SYNTHETIC_FRAMES / OVAF_SYNTHETIC_WIDTH (height = 3/4 width) override the default frame count and
size when the caller gives none (used by tests to run the CLI on tiny scenes).
"""
from __future__ import annotations

import os
from dataclasses import asdict
from pathlib import Path

import numpy as np

from ...errors import OvafError
from ..fusion import FusionConfig
from ..model import Scene
from .camera import camera_path, intrinsics
from .capture import fuse_capture, render_frames
from .labels import LABEL_RADIUS, label_points, part_table
from .layout import KINDS, build_layout
from .noise import CaptureNoise, drift_poses
from .queries import build_queries
from .render import Renderer

__all__ = ["generate_scene", "build_layout", "part_table", "Renderer", "CaptureNoise", "KINDS", "DEFAULT_FRAMES",
           "DEV_SEEDS", "TEST_SEEDS", "TEST_FAMILIES"]

# The evaluation protocol, in one place. Dev seeds are the layouts the method may be tuned on (seed 0 is the
# bundled sample scene, tuned on since the start); test seeds are reported and never tuned on. A test family
# has no tuning at all: its dev seeds exist for debugging the generator only.
DEV_SEEDS = (0, 1, 2, 3)
TEST_SEEDS = (100, 101, 102)
TEST_FAMILIES = ("home",)

DEFAULT_FRAMES = 60
FRAMES = {"home": 100}  # kinds whose camera path is longer than DEFAULT_FRAMES covers
GENERATOR_VERSION = 1


def _env_default(name: str, default: int) -> int:
    """A default overridable from the environment (tests drive the CLI with tiny scenes this way)."""
    raw = os.environ.get(name, "").strip()
    try:
        return int(raw) if raw else default
    except ValueError:
        raise OvafError(f"{name}={raw!r}: expected an integer") from None


def generate_scene(kind: str, out: str | Path, seed: int = 0, fusion: FusionConfig | None = None,
                   num_frames: int | None = None, width: int = 640, height: int = 480, progress: bool = True,
                   noise: CaptureNoise | None = None, overwrite: bool = True) -> Path:
    """Render, fuse and write the synthetic scene `kind` (kitchen|lab|home) with layout `seed` to `out`."""
    from tqdm import tqdm

    from ..store import write_scene

    if width == 640 and height == 480 and os.environ.get("OVAF_SYNTHETIC_WIDTH"):
        width = _env_default("OVAF_SYNTHETIC_WIDTH", 640)
        height = width * 3 // 4
    if kind not in KINDS:
        raise OvafError(f"unknown synthetic scene {kind!r} (choose from {', '.join(KINDS)})")
    n = (_env_default("OVAF_SYNTHETIC_FRAMES", FRAMES.get(kind, DEFAULT_FRAMES)) if num_frames is None
         else int(num_frames))
    if n < 1 or width < 16 or height < 12:
        raise OvafError(f"synthetic scene needs >= 1 frame and >= 16x12 pixels (got {n} frames, {width}x{height})")
    fusion = fusion or FusionConfig()
    noise = noise or CaptureNoise()
    layout = build_layout(kind, seed)
    parts, piece_parts, objects = part_table(layout)
    renderer = Renderer(layout, piece_parts)
    K = intrinsics(width, height)
    rng = np.random.default_rng([seed, 7, n, width, height])
    true_poses = camera_path(layout.views, n, rng)
    poses = drift_poses(true_poses, rng, noise)

    loaders, extra = render_frames(renderer, true_poses, poses, K, rng, noise, f"rendering {kind}", progress)
    cloud = fuse_capture(loaders, fusion, width, height, f"synthetic {kind}")
    part_ids = label_points(renderer, cloud.xyz)
    extra.update({
        "labels.json": {"parts": parts, "objects": objects, "label_radius_m": LABEL_RADIUS,
                        "world": {"units": "m", "up": [0, 0, 1]}},
        "part_ids.npy": part_ids,
        "queries.json": build_queries(kind, parts, objects),
    })
    source = {"format": "synthetic", "kind": kind, "seed": int(seed), "generator_version": GENERATOR_VERSION,
              "frames": n, "width": width, "height": height, "noise": asdict(noise),
              "room_size_m": list(layout.size)}
    scene = Scene(f"synthetic-{kind}-{seed}", loaders, cloud, source,
                  {"gravity_align": np.eye(4).tolist()})
    bar = tqdm(total=n, desc="writing scene", unit="frame", disable=None if progress else True)
    try:
        return write_scene(scene, out, fusion, color_ext=".png", extra_files=extra, on_frame=lambda _i: bar.update(),
                           overwrite=overwrite)
    finally:
        bar.close()

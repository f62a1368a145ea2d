"""A small tabletop scene with parts, plus a hand-made feature cache, for render/GUI tests and benches.

Analytic surfaces (table, mug + handle, drawer front + knob, bottle + cap) sampled to any point count,
three frame cameras in front, ground truth (labels.json, part_ids.npy, queries.json), and a FeatureCache
whose per-point features are the Sentence-BERT embeddings of each part's description plus noise: the
query engine then finds the parts without a trained field. World: z up, metres.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from ..field.features import FeatureCache, features_path_for
from ..field.io import save_header_only_field
from ..scene.model import Frame, Intrinsics, PointCloud, Scene
from ..scene.store import SceneStore, write_scene
from .views import look_at

PARTS = [  # id, object, part, affordance, description, rgb
    (0, "mug", "body", "contain", "the body of the mug that holds the coffee", (235, 235, 228)),
    (1, "mug", "handle", "grasp", "grasp the handle of the mug to lift it", (225, 225, 218)),
    (2, "cabinet", "drawer front", "push", "push the front of the drawer to close it", (120, 140, 165)),
    (3, "cabinet", "knob", "pull", "pull the knob to open the drawer", (70, 70, 75)),
    (4, "bottle", "body", "pour", "hold the bottle body to pour water", (40, 150, 70)),
    (5, "bottle", "cap", "rotate", "twist the bottle cap to open the bottle", (30, 80, 200)),
]
BACKGROUND = ("table", "background", "the wooden table top, background", (150, 110, 70))
QUERIES = [
    {"text": "open the drawer", "targets": [3]},
    {"text": "pick up the mug by its handle", "targets": [1]},
    {"text": "twist off the bottle cap", "targets": [5]},
]
_SHARE = [0.09, 0.03, 0.12, 0.02, 0.10, 0.03]  # point share per part (small parts get enough to be seen)


def _cylinder(rng, n, centre, r, h, top=False):
    a = rng.uniform(0, 2 * np.pi, n)
    z = rng.uniform(0, h, n)
    xyz = np.stack([centre[0] + r * np.cos(a), centre[1] + r * np.sin(a), centre[2] + z], 1)
    nrm = np.stack([np.cos(a), np.sin(a), np.zeros(n)], 1)
    if top:  # a third of the points on the top disc
        k = n // 3
        rr = r * np.sqrt(rng.uniform(0, 1, k))
        xyz[:k] = np.stack([centre[0] + rr * np.cos(a[:k]), centre[1] + rr * np.sin(a[:k]), np.full(k, centre[2] + h)], 1)
        nrm[:k] = [0, 0, 1]
    return xyz, nrm


def _sample(n: int, seed: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    counts = [max(50, int(s * n)) for s in _SHARE]
    n_table = max(100, n - sum(counts))
    pieces = []
    # table top z = 0
    t = np.stack([rng.uniform(-0.7, 0.7, n_table), rng.uniform(-0.45, 0.45, n_table), np.zeros(n_table)], 1)
    pieces.append((t, np.tile([0.0, 0.0, 1.0], (n_table, 1)), -1))
    pieces.append((*_cylinder(rng, counts[0], (-0.35, -0.05, 0.0), 0.045, 0.10), 0))
    # mug handle: a tube arc on the mug's -y side (towards the cameras), in the y-z plane
    a = rng.uniform(-np.pi / 2, np.pi / 2, counts[1])
    b = rng.uniform(0, 2 * np.pi, counts[1])
    ring = np.stack([np.zeros_like(a), -np.cos(a), np.sin(a)], 1)  # unit direction from the arc centre
    c = np.array([-0.35, -0.05 - 0.045, 0.05])
    tube = ring * np.cos(b)[:, None] + np.array([1.0, 0, 0]) * np.sin(b)[:, None]
    pieces.append((c + 0.032 * ring + 0.009 * tube, tube, 1))
    # cabinet drawer front: the -y face of a box at y = 0.0, x in [0.15, 0.45], z in [0, 0.25]
    k = counts[2]
    front = np.stack([rng.uniform(0.15, 0.45, k), np.zeros(k), rng.uniform(0.0, 0.25, k)], 1)
    pieces.append((front, np.tile([0.0, -1.0, 0.0], (k, 1)), 2))
    # knob: a sphere in front of the drawer centre
    d = rng.normal(size=(counts[3], 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    d[:, 1] = -np.abs(d[:, 1])  # the visible front half
    pieces.append((np.array([0.30, -0.02, 0.125]) + 0.018 * d, d, 3))
    pieces.append((*_cylinder(rng, counts[4], (0.0, 0.15, 0.0), 0.035, 0.22), 4))
    pieces.append((*_cylinder(rng, counts[5], (0.0, 0.15, 0.22), 0.018, 0.03, top=True), 5))
    xyz = np.concatenate([p[0] for p in pieces]).astype(np.float32)
    nrm = np.concatenate([p[1] for p in pieces]).astype(np.float32)
    ids = np.concatenate([np.full(len(p[0]), p[2], np.int32) for p in pieces])
    palette = np.array([BACKGROUND[3]] + [p[5] for p in PARTS], np.float32)
    rgb = palette[ids + 1]
    rgb = np.clip(rgb + rng.normal(0, 6, rgb.shape), 0, 255).astype(np.uint8)
    return xyz, rgb, nrm, ids


def make_scene(out: str | Path, n_points: int = 20000, seed: int = 0, num_frames: int = 3) -> Path:
    """Write the tabletop scene folder (with ground truth) to `out`."""
    xyz, rgb, nrm, ids = _sample(n_points, seed)
    K = Intrinsics(64, 48, 55.0, 55.0, 31.5, 23.5)
    frames = []
    for i, x in enumerate(np.linspace(-0.4, 0.4, num_frames)):
        pose = np.linalg.inv(look_at([x, -1.0, 0.6], [0.0, 0.05, 0.08], [0, 0, 1]))
        frames.append(Frame(i, np.zeros((48, 64, 3), np.uint8), np.zeros((48, 64), np.float32), pose, K, K, name=f"cam{i}"))
    parts = [{"id": p[0], "object": p[1], "instance": 0, "part": p[2], "affordance": p[3], "description": p[4]}
             for p in PARTS]
    return write_scene(Scene("tabletop", frames, PointCloud(xyz, rgb, nrm), source={"format": "ovaf-test"}), out,
                       color_ext=".png", extra_files={"labels.json": {"parts": parts}, "part_ids.npy": ids,
                                                      "queries.json": QUERIES})


def make_field(store: SceneStore, field_path: str | Path, noise: float = 0.02, seed: int = 0) -> Path:
    """Write a placeholder field file and, beside it, a FeatureCache built from the ground-truth parts."""
    from ..perception.text import TextEncoder

    enc = TextEncoder.load("all-MiniLM-L6-v2")
    ids = store.gt_part_ids()
    aff_texts = [BACKGROUND[2]] + [p[4] for p in PARTS]
    obj_texts = [f"a photo of a {BACKGROUND[0]}"] + [f"a photo of a {p[1]}" for p in PARTS]
    rng = np.random.default_rng(seed)
    feats = {}
    for head, texts in (("affordance", aff_texts), ("visual", obj_texts)):
        e = enc.encode(texts)[ids + 1]
        feats[head] = e + noise * rng.normal(size=e.shape).astype(np.float32)
    meta = {"scene_fingerprint": store.fingerprint, "text_encoder": enc.name,
            "visual_encoder": f"text:{enc.name}", "field_variant": "full",
            "dims": {h: int(v.shape[1]) for h, v in feats.items()},
            "aff_texts": aff_texts}
    field_path = Path(field_path)
    field_path.parent.mkdir(parents=True, exist_ok=True)
    save_header_only_field(field_path, meta)
    FeatureCache.from_dense(feats, meta, rank=16).save(features_path_for(field_path))
    return field_path

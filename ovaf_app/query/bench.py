"""Query-stage benchmark: one instruction -> scores, threshold, regions, targets, with the model loaded.

Synthetic feature caches of 200k and 2M points with realistic structure: the cloud is a surface sampled at
~1 cm spacing, split into 0.3 m cells; 70 % of the cells are background (floor, wall, ...) and the rest
carry one of 34 part/affordance descriptions (40 phrases in all), and each point's
feature is that description's Sentence-BERT embedding plus noise (cosine ~0.8 to its centre), compressed
to rank 32 as FeatureCache does for trained fields; the observation heads a trained cache also holds are a
second draw of the same kind, so a query reads twice the coefficients, as on a trained field. Each timed run
uses a new instruction, so the text encoder really encodes. `query_floor_ms_2m` = bytes of the 2M feature
matrices / measured memory read bandwidth (numpy sum over a 512 MB array, best of 5): the time to read the
features once.
"""
from __future__ import annotations

import os
import statistics
import tempfile
import time
from pathlib import Path

import numpy as np

PHRASES = [
    "open the refrigerator door", "pull the refrigerator handle", "turn the tap handle", "press the light switch",
    "open the microwave door", "turn the stove knob", "pull the drawer handle", "open the cabinet door",
    "grasp the mug handle", "hold the knife handle", "pick up the banana", "pick up the apple",
    "open the bottle cap", "lift the kettle handle", "sit on the chair", "push the chair back",
    "open the door handle", "type on the keyboard", "click the mouse", "open the laptop lid",
    "write on the whiteboard", "pick up the marker", "cut with the scissors", "press the monitor button",
    "the floor", "the wall", "the ceiling", "the table top", "the counter top", "the window",
    "pull the oven handle", "rotate the faucet", "press the elevator button", "unplug the charger",
    "plug in the lamp", "step on the bin pedal", "open the dishwasher", "pull the blind cord",
    "turn the thermostat dial", "hold the pan handle",
]
QUERIES = ["open the fridge", "I want to cook something on the hob", "give me the knife", "switch on the light",
           "get some water from the tap", "pick up the cup", "open the drawer", "sit down", "write a note",
           "heat up my lunch"]


def _bandwidth_gbs() -> float:
    a = np.ones(128 * 1024 * 1024 // 2, np.float64)  # 512 MB
    best = float("inf")
    for _ in range(5):
        t = time.perf_counter()
        a.sum()
        best = min(best, time.perf_counter() - t)
    return a.nbytes / best / 1e9


def _build(n: int, root: Path, encoder, noise: float = 0.035, rank: int = 32):
    """A scene folder with n points and its synthetic FeatureCache."""
    import torch

    from ..field.features import FeatureCache, HeadFeatures
    from ..field.observed import observed_name
    from ..scene.fusion import FusionConfig, fused_order
    from ..scene.model import Frame, Intrinsics, PointCloud, Scene
    from ..scene.store import SceneStore, write_scene

    rng = np.random.default_rng(0)
    side = float(np.sqrt(n * 1e-4))  # a surface sampled at ~1 cm spacing, like a fused cloud
    xyz = np.concatenate([rng.random((n, 2)) * side, rng.normal(0, 0.002, (n, 1))], 1).astype(np.float32)
    xyz = xyz[fused_order(xyz, 0.01)]  # stored as fusion stores a cloud: by voxel key
    cell = np.floor(xyz[:, :2] / 0.3).astype(np.int64)
    h = ((cell[:, 0] * 73856093) ^ (cell[:, 1] * 19349663)) % 1000
    # 70 % of the surface is background (floor, wall, ...), the rest spread over the part phrases.
    n_bg = sum(p.startswith("the ") for p in PHRASES)
    parts = [i for i, p in enumerate(PHRASES) if not p.startswith("the ")]
    bgs = [i for i, p in enumerate(PHRASES) if p.startswith("the ")]
    label = np.where(h < 700, np.array(bgs)[h % n_bg], np.array(parts)[h % len(parts)])
    normals = np.zeros_like(xyz)
    normals[:, 2] = 1.0
    K = Intrinsics(64, 48, 40.0, 40.0, 31.5, 23.5)
    pose = np.eye(4)
    pose[:3, :3] = np.diag([1.0, -1.0, -1.0])  # looking down at the surface
    pose[:3, 3] = (side / 2, side / 2, 2.0)
    frame = Frame(0, np.zeros((48, 64, 3), np.uint8), np.full((48, 64), 2.0, np.float32), pose, K, K)
    store = SceneStore(write_scene(Scene("bench", [frame], PointCloud(xyz, np.full((n, 3), 128, np.uint8), normals)),
                                   root / f"scene{n}", FusionConfig(voxel=0.01), color_ext=".png"))
    centres = encoder.encode(PHRASES)
    heads = {}
    for h in ("affordance", "visual", observed_name("affordance"), observed_name("visual")):
        sample = np.sort(rng.choice(n, min(n, 100_000), replace=False))
        basis = HeadFeatures.compress(centres[label[sample]] + rng.normal(0, noise, (len(sample), centres.shape[1])),
                                      rank).basis
        coef = torch.empty((n, basis.shape[1]), dtype=torch.float16)
        for s in range(0, n, 200_000):  # stream: the dense 2M x 384 matrix would need 3 GB
            f = centres[label[s:s + 200_000]] + rng.normal(0, noise, (len(label[s:s + 200_000]), centres.shape[1]))
            c = torch.as_tensor(f.astype(np.float32)) @ basis
            coef[s:s + len(c)] = (c / c.norm(dim=1, keepdim=True).clamp_min(1e-12)).half()
        heads[h] = HeadFeatures(basis, coef)
    meta = {"scene_fingerprint": store.fingerprint, "text_encoder": encoder.name,
            "visual_encoder": f"text:{encoder.name}", "field_variant": "full", "aff_texts": ["background", *PHRASES]}
    return store, FeatureCache(heads, meta)


def _time_queries(engine, runs: int, tag: str) -> dict[str, float]:
    totals, parts = [], {}
    engine.run([f"warm up {tag}"])
    for i in range(runs):
        text = f"{QUERIES[i % len(QUERIES)]} ({tag} run {i})"  # new text: the encoder really encodes
        t = time.perf_counter()
        res = engine.run([text])[0]
        totals.append((time.perf_counter() - t) * 1e3)
        for k, v in res.timing_ms.items():
            parts.setdefault(k, []).append(v)
    return {"total": statistics.median(totals), "best": min(totals),
            **{k: statistics.median(v) for k, v in parts.items()}}


def run(quick: bool = False) -> dict:
    from ..perception.text import TextEncoder, flush_all

    from .engine import QueryEngine

    runs = 5 if quick else 21
    out: dict = {}
    with tempfile.TemporaryDirectory(prefix="ovaf-qbench-") as tmp:
        os.environ["OVAF_CACHE"] = str(Path(tmp) / "cache")  # fresh embedding cache: no hits, small file
        encoder = TextEncoder.load(None)
        for n, key in ((200_000, "200k"), (2_000_000, "2m")):
            store, cache = _build(n, Path(tmp), encoder)
            t0 = time.perf_counter()
            engine = QueryEngine.from_cache(store, cache)  # includes the segment prior (computed, cached)
            out[f"engine_load_s_{key}"] = round(time.perf_counter() - t0, 2)
            t = _time_queries(engine, runs, key)
            out[f"query_ms_p50_{key}"] = round(t["total"], 2)
            out[f"query_ms_min_{key}"] = round(t["best"], 2)  # least disturbed run (shared, busy machines)
            for k in ("encode", "similarity", "threshold", "regions", "targets"):
                out[f"query_{k}_ms_p50_{key}"] = round(t.get(k, 0.0), 2)
            if n == 2_000_000:
                nbytes = sum(h.coef.numel() * h.coef.element_size() + h.basis.numel() * 4 for h in cache.heads.values())
                bw = _bandwidth_gbs()
                out["memory_read_gb_s"] = round(bw, 2)
                out["query_floor_ms_2m"] = round(nbytes / (bw * 1e9) * 1e3, 2)
                out["query_2m_over_floor"] = round(out["query_ms_p50_2m"] / out["query_floor_ms_2m"], 2)
            del engine, cache, store
        flush_all()  # the new embeddings go to this folder now, not into its removed path at exit
    return out

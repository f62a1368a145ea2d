"""Bench figures of headless rendering: `render_ms_720p_200k` (goal <= 1500 ms on software EGL).

A 200k-point tabletop scene with one highlighted part, rendered as `render` does by default (the overview with
the close-up inset, labels and gripper glyphs: two renders of the uploaded cloud) at 1280x720 with legend and
PNG write, renderer warm (median of repeats); the first render, with the EGL probe and renderer creation, apart.
"""
from __future__ import annotations

import os
import tempfile
import time
from pathlib import Path

import numpy as np

os.environ.setdefault("EGL_PLATFORM", "surfaceless")


def run(quick: bool = False) -> dict:
    from ..query.result import QueryResult, Region
    from ..scene.store import SceneStore
    from . import offscreen, testscene

    repeats = 3 if quick else 7
    with tempfile.TemporaryDirectory(prefix="ovaf-render-bench-") as tmp:
        store = SceneStore(testscene.make_scene(Path(tmp) / "scene", n_points=200_000))
        ids = store.gt_part_ids()
        xyz = store.cloud().xyz
        idx = np.flatnonzero(ids == 3)
        scores = np.where(ids == 3, 0.9, 0.2).astype(np.float32)
        result = QueryResult("open the drawer", scores, 0.5, idx,
                             [Region(idx, float(scores[idx].sum()), xyz[idx].mean(0), np.ptp(xyz[idx], 0))])
        t0 = time.perf_counter()
        offscreen.probe_egl()
        probe_ms = (time.perf_counter() - t0) * 1e3
        times, parts = [], []
        for i in range(repeats + 1):
            t = time.perf_counter()
            timings: dict[str, float] = {}
            offscreen.render_scene(store, Path(tmp) / f"r{i}.png", result, 1280, 720, view="auto", timings=timings,
                                   targets="gripper", layout="inset")
            times.append((time.perf_counter() - t) * 1e3)
            parts.append(timings)
    warm = times[1:]
    return {
        "render_ms_720p_200k": float(np.median(warm)),
        "render_first_ms_720p_200k": float(times[0]),
        "render_gpu_ms_720p_200k": float(np.median([p["render_ms"] for p in parts[1:]])),
        "render_egl_probe_ms": float(probe_ms),
        "render_repeats": repeats,
    }

"""Log a scene and query answers to a rerun recording (.rrd) for inspection in the rerun viewer.

Entity paths (all under world/): the cloud in its captured colours, each query's per-point scores (as a
heatmap, with the raw values attached), its highlighted regions (points + boxes) and grasp targets (arrows).
"""
from __future__ import annotations

import re
from pathlib import Path

import numpy as np

from ..errors import OvafError
from ..io_utils import atomic_path, check_writable
from ..query.result import QueryResult
from ..scene.store import SceneStore
from .colors import HIGHLIGHT_RGB, TARGET_RGB, heatmap
from .geometry import glyph_length
from .views import scene_up

APP_ID = "ovaf"
CLOUD = "world/cloud"
CAMERAS = "world/cameras"
QUERIES = "world/queries"                 # world/queries/<slug>/...
SCORES = "scores"                         # per query: heatmap points + AnyValues(score=...)
REGIONS = "regions"                       # per query: regions/<rank>/points, regions/<rank>/box
TARGETS = "targets"                       # per query: arrows along the approach directions
LEGEND = "legend"                         # per query: a text document with the query, threshold and regions


def slug(text: str, index: int) -> str:
    """An entity-path-safe name for a query: its index and first words."""
    words = re.sub(r"[^a-z0-9]+", "_", text.lower()).strip("_")[:40]
    return f"q{index}_{words or 'query'}"


def log_results(path: str | Path, store: SceneStore, results: list[QueryResult], force: bool = True) -> Path:
    """Write a .rrd recording with the cloud, the frame cameras and each result; atomic."""
    try:
        import rerun as rr
    except ImportError:
        raise OvafError("--rerun needs rerun-sdk (pip install rerun-sdk)") from None
    out = check_writable(path, force)
    cloud = store.cloud()
    radius = store.voxel * 0.5
    with atomic_path(out) as tmp:
        rec = rr.RecordingStream(APP_ID)
        rec.save(str(tmp))
        rec.log("world", _view_coordinates(rr, scene_up(store)), static=True)
        rec.log(CLOUD, rr.Points3D(cloud.xyz, colors=cloud.rgb, radii=radius), static=True)
        cams = [np.asarray(r["pose"], np.float64).reshape(4, 4)[:3, 3] for r in store.frame_records]
        if cams:
            rec.log(CAMERAS, rr.Points3D(np.array(cams), colors=[255, 255, 255], radii=radius * 4,
                                        labels=[str(r.get("name") or r["id"]) for r in store.frame_records]),
                    static=True)
        for qi, res in enumerate(results):
            base = f"{QUERIES}/{slug(res.query, qi)}"
            rec.log(f"{base}/{SCORES}", rr.Points3D(cloud.xyz, colors=heatmap(res.scores), radii=radius), static=True)
            rec.log(f"{base}/{SCORES}", rr.AnyValues(score=np.asarray(res.scores, np.float32)), static=True)
            lines = [f"query: {res.query}", f"threshold: {res.threshold:.4f} ({res.mode})",
                     f"selected: {len(res.selected)} points"]
            for rank, reg in enumerate(res.regions):
                idx = np.asarray(reg.point_indices, np.int64)
                rec.log(f"{base}/{REGIONS}/{rank}/points", rr.Points3D(cloud.xyz[idx], colors=HIGHLIGHT_RGB,
                                                                        radii=radius * 1.5), static=True)
                rec.log(f"{base}/{REGIONS}/{rank}/box", rr.Boxes3D(centers=[reg.centroid], half_sizes=[np.asarray(reg.extent) / 2],
                                                                    labels=[f"#{rank + 1} {reg.score:.3f}"]), static=True)
                lines.append(f"#{rank + 1}: score {reg.score:.4f}, {len(idx)} points")
            if res.targets:
                length = glyph_length(res)
                origins = np.array([t.position - length * np.asarray(t.approach) for t in res.targets])
                vectors = np.array([length * np.asarray(t.approach) for t in res.targets])
                rec.log(f"{base}/{TARGETS}", rr.Arrows3D(origins=origins, vectors=vectors, colors=TARGET_RGB,
                                                         labels=[t.affordance or "target" for t in res.targets]),
                        static=True)
            rec.log(f"{base}/{LEGEND}", rr.TextDocument("\n".join(lines)), static=True)
        rec.flush()
        rec.disconnect()
    return out


def _view_coordinates(rr, up: np.ndarray):
    """The rerun world convention whose up axis is nearest the capture's up."""
    axis = int(np.argmax(np.abs(up)))
    name = f"RIGHT_HAND_{'XYZ'[axis]}_{'UP' if up[axis] > 0 else 'DOWN'}"
    return getattr(rr.ViewCoordinates, name)


def write_recording(path: str | Path, store: SceneStore, results: list[QueryResult], force: bool = True) -> Path:
    """The query stage's rerun logger (ovaf_app.query.rerun_log) when present, so `query`, `render` and `gui`
    write the same entities; else this module's."""
    try:
        from ..query.rerun_log import log_results as query_log_results
    except ImportError:
        return log_results(path, store, results, force=force)
    return query_log_results(path, store, results, force=force)

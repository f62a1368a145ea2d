"""Log a scene and query answers to Rerun (a .rrd file and/or a running viewer), in ovaf's one entity tree
(ovaf_app/rerun_tree.py: paths, default blueprint). `query`, `render` and the GUI all write through here.

The file is written to a temp path and renamed onto the target when complete; a viewer that cannot be reached
(`connect`) is an OvafError and leaves no file behind.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from .. import rerun_tree as tree
from ..io_utils import atomic_path
from ..io_checks import check_writable
from ..scene.store import SceneStore
from .result import QueryResult
from .threshold import histogram

# Kept for callers of the earlier flat names: the same tree.
ENTITY_CLOUD = tree.CLOUD
HISTOGRAM_BINS = 128


def _log_scene(rr, rec, store: SceneStore) -> None:
    from ..render.views import scene_up

    cloud = store.cloud()
    radius = store.voxel * 0.5
    rec.log(tree.WORLD, tree.view_coordinates(rr, scene_up(store)), static=True)
    rec.log(tree.CLOUD, rr.Points3D(cloud.xyz, colors=cloud.rgb, radii=radius), static=True)
    records = store.frame_records
    if records:
        cams = np.array([np.asarray(r["pose"], np.float64).reshape(4, 4)[:3, 3] for r in records])
        rec.log(tree.CAMERAS, rr.Points3D(cams, colors=[255, 255, 255], radii=radius * 4,
                                          labels=[str(r.get("name") or r["id"]) for r in records]), static=True)


def _log_query(rr, rec, store: SceneStore, res: QueryResult, slug: str) -> None:
    from ..render.colors import HIGHLIGHT_RGB, TARGET_RGB, heatmap
    from ..render.geometry import glyph_length
    from ..render.gripper import gripper_mesh

    cloud = store.cloud()
    radius = store.voxel * 0.5
    scores = np.asarray(res.scores, np.float32)
    e = lambda leaf: tree.query_entity(slug, leaf)  # noqa: E731
    rec.log(e(tree.SCORES), rr.Points3D(cloud.xyz, colors=heatmap(scores), radii=radius),
            rr.AnyValues(score=scores), static=True)
    lines = [f"query: {res.query}", f"threshold: {res.threshold:.4f} ({res.mode})",
             f"selected: {len(res.selected)} points", ""]
    for rank, reg in enumerate(res.regions):
        idx = np.asarray(reg.point_indices, np.int64)
        rec.log(f"{e(tree.REGIONS)}/{rank}/points",
                rr.Points3D(cloud.xyz[idx], colors=HIGHLIGHT_RGB, radii=radius * 1.5,
                            class_ids=np.full(len(idx), rank + 1, np.uint16)), static=True)
        rec.log(f"{e(tree.REGIONS)}/{rank}/box", rr.Boxes3D(centers=[reg.centroid], half_sizes=[np.asarray(reg.extent) / 2],
                                                             labels=[f"#{rank + 1} {reg.score:.3f}"]), static=True)
        t = reg.target
        where = (f", target {t.affordance or '?'} at ({t.position[0]:.3f}, {t.position[1]:.3f}, {t.position[2]:.3f}) "
                 f"width {t.width:.3f} m" if t is not None else "")
        lines.append(f"#{rank + 1}: score {reg.score:.4f}, {len(idx)} points{where}")
        if t is not None:
            v, f = gripper_mesh(t.width)
            rec.log(f"{e(tree.GRIPPERS)}/{rank}",
                    rr.Transform3D(translation=np.asarray(t.position, np.float64),
                                   mat3x3=np.asarray(t.pose, np.float64)[:3, :3]),
                    rr.Mesh3D(vertex_positions=v.astype(np.float32), triangle_indices=f.astype(np.uint32),
                              albedo_factor=np.append(TARGET_RGB, 255).astype(np.uint8)), static=True)
    if res.targets:
        length = glyph_length(res)
        origins = np.array([t.position - length * np.asarray(t.approach) for t in res.targets])
        vectors = np.array([length * np.asarray(t.approach) for t in res.targets])
        rec.log(e(tree.TARGETS), rr.Arrows3D(origins=origins, vectors=vectors, colors=TARGET_RGB,
                                             labels=[t.affordance or "target" for t in res.targets]), static=True)
    counts, edges = histogram(scores, HISTOGRAM_BINS)
    if counts.sum() > 0:
        rec.log(tree.panel_entity(slug, tree.HISTOGRAM),
                rr.BarChart(np.asarray(counts, np.float64), abscissa=0.5 * (edges[:-1] + edges[1:])), static=True)
    rec.log(tree.panel_entity(slug, tree.LEGEND), rr.TextDocument("\n".join(lines)), static=True)


def log_results(path: str | Path | None, store: SceneStore, results: list[QueryResult], force: bool = False,
                connect: str | None = None) -> Path | None:
    """Log the scene and every result to `path` (.rrd, atomic) and/or the viewer at `connect`; returns `path`."""
    rr = tree.import_rerun()
    slugs = [(tree.query_slug(r.query, i), r.query) for i, r in enumerate(results)]
    bp = tree.blueprint(slugs)

    def write(file: Path | None) -> None:
        rec = tree.open_stream(file, connect, bp)
        _log_scene(rr, rec, store)
        for res, (slug, _) in zip(results, slugs):
            _log_query(rr, rec, store, res, slug)
        tree.close_stream(rec, connect)

    if path is None:
        write(None)
        return None
    out = check_writable(path, force)
    with atomic_path(out) as tmp:
        write(tmp)
    return out

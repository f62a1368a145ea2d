"""What the GUI shows, with no widgets: the scene, its field's query engine, the current answer.

Everything heavy here (loading, querying, picking lookups) is called from the worker thread; the
window only reads the results it is handed.
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..errors import OvafError
from ..query.result import QueryResult
from ..scene.store import SceneStore


PICK_CHUNK = 1 << 20  # nearest_point scans the cloud this many points at a time


@dataclass
class Loaded:
    store: SceneStore
    engine: object | None          # QueryEngine, None without a field
    field_path: Path | None
    seconds: float


@dataclass
class Answer:
    result: QueryResult
    enter_time: float              # perf_counter when the instruction was entered
    query_ms: float
    threshold: float | None = None  # the manual override it was computed with
    timings: dict[str, float] = field(default_factory=dict)
    overview: object | None = None  # views.Camera of the room for the inset (the answer in context); None without a region


class SessionModel:
    def __init__(self) -> None:
        self.store: SceneStore | None = None
        self.engine = None
        self.field_path: Path | None = None
        self.answer: Answer | None = None

    # --- worker-thread calls -------------------------------------------------------------------
    @staticmethod
    def load_scene(scene: str | Path) -> SceneStore:
        store = SceneStore(scene)
        store.cloud()  # read now, off the GUI thread
        return store

    @staticmethod
    def display(store: SceneStore, width: int, height: int, max_points: int):
        """(tensor point cloud with display colours of at most `max_points` of the scene's points, the indices
        of the points it holds or None for all, overview Camera for a width x height view)."""
        from ..render.geometry import cloud_geometry, level_of_detail
        from ..render.views import overview_camera

        cloud = store.cloud()
        lod = level_of_detail(len(cloud), max_points)
        xyz, rgb = (cloud.xyz, cloud.rgb) if lod is None else (cloud.xyz[lod], cloud.rgb[lod])
        return cloud_geometry(xyz, rgb), lod, overview_camera(store, width, height)

    @staticmethod
    def load_field(store: SceneStore, field_path: str | Path | None) -> object | None:
        if field_path is None:
            return None
        from ..query.engine import QueryEngine

        engine = QueryEngine(store, Path(field_path))
        engine.warm_up()  # first-call costs (models, kernels, allocations) paid here, not on the user's first Enter
        return engine

    def run_query(self, engine, text: str, threshold: float | None, enter_time: float,
                  sizes: tuple[tuple[int, int], tuple[int, int]] | None = None) -> Answer:
        """The answer, with the room's overview camera for the inset when `sizes` ((width, height) of the main
        view and of the inset) are given."""
        if engine is None:
            raise OvafError("no field loaded: open a field (File > Open field...) to run instructions")
        t0 = time.perf_counter()
        result = engine.run([text], threshold=threshold)[0]
        ans = Answer(result, enter_time, (time.perf_counter() - t0) * 1e3, threshold, dict(result.timing_ms))
        if sizes is not None and result.regions:
            from ..render.views import overview_camera

            ans.overview = overview_camera(self.store, *sizes[1])
        return ans

    def nearest_point(self, xyz: np.ndarray) -> tuple[int, float]:
        """Index of the cloud point nearest a picked world position (the lowest on ties), and its distance:
        all of the scene's points, drawn or not, in chunks (no search tree to build for one click)."""
        pts = self.store.cloud().xyz
        p = np.asarray(xyz, np.float32).reshape(1, 3)
        best, best_d2 = -1, np.inf
        for start in range(0, len(pts), PICK_CHUNK):
            d2 = np.square(pts[start:start + PICK_CHUNK] - p).sum(1)
            k = int(np.argmin(d2))
            if d2[k] < best_d2:
                best, best_d2 = start + k, float(d2[k])
        return best, float(np.sqrt(best_d2))

    @staticmethod
    def gt_part(store: SceneStore, index: int) -> int | None:
        """Ground-truth part id at a point (for reports), when the scene has ground truth."""
        try:
            return int(store.gt_part_ids()[index]) if store.has_ground_truth else None
        except OvafError:
            return None

    @staticmethod
    def write_rerun(path: Path | None, store: SceneStore, results: list[QueryResult],
                    connect: str | None = None) -> Path | None:
        from ..query.rerun_log import log_results
        return log_results(path, store, results, force=True, connect=connect)

    def describe(self, engine, index: int, k: int = 5) -> list[tuple[str, float]]:
        if engine is None:
            raise OvafError("no field loaded: Ctrl-click needs a field to describe points")
        return engine.describe_point(index, k)

    # --- GUI-thread bookkeeping ----------------------------------------------------------------
    def set_loaded(self, loaded: Loaded) -> None:
        self.store, self.engine, self.field_path = loaded.store, loaded.engine, loaded.field_path
        self.answer = None

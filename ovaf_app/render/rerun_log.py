"""The renderer's and the GUI's Rerun output: the query stage's logger (ovaf_app/query/rerun_log.py), so every
command writes the one entity tree of ovaf_app/rerun_tree.py."""
from __future__ import annotations

from pathlib import Path

from ..query.result import QueryResult
from ..scene.store import SceneStore


def write_recording(path: str | Path | None, store: SceneStore, results: list[QueryResult], force: bool = True,
                    connect: str | None = None) -> Path | None:
    """Write the scene and `results` to `path` (.rrd) and/or stream them to the viewer at `connect`."""
    from ..query.rerun_log import log_results

    return log_results(path, store, results, force=force, connect=connect)

"""The one Rerun entity tree of ovaf (labels, scenes and query answers), its default blueprint and its sinks.

Entity paths (every recording uses these; 3D data lies under world/, the 2D panels of queries under queries/):
  world                                   ViewCoordinates: the scene's up axis (static)
  world/cloud                             the scene cloud in its captured colours (static)
  world/cameras                           the frames' camera centres, labelled by frame name (static)
  world/labels                            labelled points coloured by affordance id (label recordings, static)
  world/camera, world/camera/image        per frame (timeline "frame"): camera pose + pinhole, RGB image,
  world/camera/image/{detections,heatmap} its detections and affordance heatmap (label recordings)
  world/queries/<slug>/scores             per query: every point coloured by score + AnyValues(score=...)
  world/queries/<slug>/regions/<rank>/{points,box}   its regions, best first (rank 0 = best)
  world/queries/<slug>/targets            arrows along the approach directions, ending at the contacts
  world/queries/<slug>/grippers/<rank>    Transform3D = the target's pose + the two-finger gripper Mesh3D
  queries/<slug>/histogram                BarChart of the similarity histogram (abscissa = bin centres)
  queries/<slug>/legend                   TextDocument: query, threshold, regions and their scores
<slug> = q<index>_<first words> (query_slug). Query entities are static: each query has its own subtree.
"""
from __future__ import annotations

import re
from pathlib import Path

import numpy as np

from .errors import OvafError

APP_ID = "ovaf"
FRAME_TIMELINE = "frame"
WORLD = "world"
CLOUD = "world/cloud"
CAMERAS = "world/cameras"
LABELS = "world/labels"
CAMERA = "world/camera"
IMAGE = "world/camera/image"
DETECTIONS = "world/camera/image/detections"
HEATMAP = "world/camera/image/heatmap"
QUERIES = "world/queries"
PANELS = "queries"
SCORES, REGIONS, TARGETS, GRIPPERS = "scores", "regions", "targets", "grippers"
HISTOGRAM, LEGEND = "histogram", "legend"
CONNECT_TIMEOUT_S = 10.0


def query_slug(text: str, index: int) -> str:
    """An entity-path-safe name for a query: its index and first words."""
    words = re.sub(r"[^a-z0-9]+", "_", text.lower()).strip("_")[:40]
    return f"q{index}_{words or 'query'}"


def query_entity(slug: str, leaf: str) -> str:
    """world/queries/<slug>/<leaf> (3D data of one query)."""
    return f"{QUERIES}/{slug}/{leaf}"


def panel_entity(slug: str, leaf: str) -> str:
    """queries/<slug>/<leaf> (2D panels of one query: histogram, legend)."""
    return f"{PANELS}/{slug}/{leaf}"


def import_rerun():
    """The rerun module, imported on first use (it costs ~0.3 s of start-up for commands that log nothing)."""
    import rerun as rr

    return rr


def view_coordinates(rr, up: np.ndarray):
    """The Rerun world convention whose up axis is nearest `up`."""
    up = np.asarray(up, np.float64)
    axis = int(np.argmax(np.abs(up)))
    return getattr(rr.ViewCoordinates, f"RIGHT_HAND_{'XYZ'[axis]}_{'UP' if up[axis] > 0 else 'DOWN'}")


def blueprint(queries: list[tuple[str, str]] = (), frames: bool = False):
    """The default layout: the 3D scene (regions and targets of every query), the frame images of a label
    recording, and one tab per query (its scores in 3D, its score histogram, its legend).
    `queries`: (slug, text) pairs in order."""
    import rerun.blueprint as rrb

    scene = rrb.Spatial3DView(name="scene", origin=WORLD,
                              contents=["+ world/**", "- world/queries/*/scores"] if queries else ["+ world/**"])
    left = [scene]
    if frames:
        left.append(rrb.Spatial2DView(name="frame", origin=IMAGE))
    panels = []
    for i, (slug, text) in enumerate(queries):
        panels.append(rrb.Vertical(
            rrb.Spatial3DView(name=f"{i + 1}: {text}"[:60], origin=WORLD,
                              contents=[f"+ {CLOUD}", f"+ {QUERIES}/{slug}/**"]),
            rrb.Horizontal(rrb.BarChartView(name="score histogram", origin=panel_entity(slug, HISTOGRAM)),
                           rrb.TextDocumentView(name="regions", origin=panel_entity(slug, LEGEND))),
            row_shares=[3, 2], name=f"{i + 1}: {text}"[:40]))
    root = rrb.Vertical(*left) if len(left) > 1 else scene
    if panels:
        root = rrb.Horizontal(root, rrb.Tabs(*panels), column_shares=[3, 2])
    return rrb.Blueprint(root, collapse_panels=False)


def connect_url(addr: str) -> str:
    """--rerun-connect ADDR -> a gRPC proxy URL: PORT, HOST:PORT, or a rerun://, rerun+http(s):// URL as is."""
    a = addr.strip()
    if re.fullmatch(r"rerun(\+https?)?://\S+", a):
        return a
    if re.fullmatch(r"\d{1,5}", a):
        return f"rerun+http://127.0.0.1:{a}/proxy"
    m = re.fullmatch(r"(\[[0-9a-fA-F:]+\]|[A-Za-z0-9.\-]+):(\d{1,5})", a)
    if m:
        return f"rerun+http://{m.group(1)}:{m.group(2)}/proxy"
    raise OvafError(f"--rerun-connect {addr!r}: expected PORT, HOST:PORT or a rerun+http://HOST:PORT/proxy URL")


def open_stream(file: str | Path | None, connect: str | None = None, bp=None):
    """A RecordingStream writing to `file` (.rrd) and/or streaming to the viewer at `connect`, with blueprint `bp`."""
    rr = import_rerun()
    rec = rr.RecordingStream(APP_ID)
    sinks = []
    if file is not None:
        sinks.append(rr.FileSink(str(file)))
    if connect is not None:
        sinks.append(rr.GrpcSink(connect_url(connect)))
    rec.set_sinks(*sinks, default_blueprint=bp)
    return rec


def close_stream(rec, connect: str | None = None) -> None:
    """Flush every sink; a viewer that could not be reached is one OvafError naming its address."""
    try:
        rec.flush(timeout_sec=CONNECT_TIMEOUT_S)
    except RuntimeError as exc:
        try:
            rec.disconnect()
        except RuntimeError:
            pass
        raise OvafError(f"--rerun-connect {connect}: {exc}") from None
    rec.disconnect()

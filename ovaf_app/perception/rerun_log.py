"""`--rerun FILE.rrd`: log frames, detections, heatmaps and labelled points with rerun-sdk (headless save).

Entity paths are those of ovaf's one tree (ovaf_app/rerun_tree.py; open the file with `rerun FILE.rrd`):
  world/cloud                      the scene's reference cloud (static)
  world/labels                     labelled points coloured by affordance id (background grey, static)
  world/camera                     Transform3D (camera-to-world) + Pinhole of the colour image, per frame
  world/camera/image               RGB frame
  world/camera/image/detections    Boxes2D with "object score" labels
  world/camera/image/heatmap       max over the frame's affordance heatmaps, colour-mapped
The timeline is "frame" (sequence = the frame's position in the labelling run).
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from .. import rerun_tree as tree
from ..errors import OvafError
from ..scene.model import Frame
from ..scene.store import SceneStore
from .base import FrameLabels
from .labelset import LabelSet

APP_ID = tree.APP_ID
TIMELINE = tree.FRAME_TIMELINE
CLOUD, LABELS, CAMERA, IMAGE = tree.CLOUD, tree.LABELS, tree.CAMERA, tree.IMAGE
DETECTIONS, HEATMAP = tree.DETECTIONS, tree.HEATMAP
MAX_LOGGED_POINTS = 300_000
JPEG_QUALITY = 85  # images are stored JPEG-compressed: a 60-frame capture stays a few MB


def affordance_colours(n: int) -> np.ndarray:
    """(n, 3) uint8 distinct colours per affordance id; id 0 (background) grey."""
    import matplotlib

    cmap = matplotlib.colormaps["tab20"]
    cols = np.array([cmap(i % 20)[:3] for i in range(max(n, 1))]) * 255
    cols[0] = (90, 90, 90)
    return cols.astype(np.uint8)


class RerunLogger:
    """Writes one .rrd recording; call log_frame per labelled frame, log_labels at the end, close()."""

    def __init__(self, path: str | Path, store: SceneStore | None = None):
        rr = tree.import_rerun()
        self.rr = rr
        from ..io_utils import atomic_path

        self.path = Path(path)
        self._staged = atomic_path(self.path)  # the one output writer: a staging file, renamed by close()
        self.tmp = self._staged.__enter__()
        self.rec = tree.open_stream(self.tmp, None, tree.blueprint(frames=True))
        self.step = 0
        if store is None:
            self.rec.log(tree.WORLD, rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)
        else:
            from ..render.views import scene_up

            self.rec.log(tree.WORLD, tree.view_coordinates(rr, scene_up(store)), static=True)
            cloud = store.cloud()
            idx = _subsample(len(cloud), MAX_LOGGED_POINTS)
            self.rec.log(CLOUD, rr.Points3D(cloud.xyz[idx], colors=cloud.rgb[idx], radii=0.004), static=True)

    def log_frame(self, frame: Frame, labels: FrameLabels) -> None:
        rr, rec = self.rr, self.rec
        rec.set_time(TIMELINE, sequence=self.step)
        self.step += 1
        C = frame.color_intrinsics
        R, t = frame.pose[:3, :3], frame.pose[:3, 3]
        rec.log(CAMERA, rr.Transform3D(translation=t, mat3x3=R))
        rec.log(CAMERA, rr.Pinhole(image_from_camera=C.matrix, resolution=[C.width, C.height],
                                   camera_xyz=rr.ViewCoordinates.RDF))
        rec.log(IMAGE, rr.Image(np.ascontiguousarray(frame.rgb)).compress(jpeg_quality=JPEG_QUALITY))
        dets = labels.detections
        if dets:
            rec.log(DETECTIONS, rr.Boxes2D(array=np.array([d.box for d in dets], np.float32),
                                           array_format=rr.Box2DFormat.XYXY,
                                           labels=[f"{d.object_name} {d.score:.2f}" for d in dets]))
        else:
            rec.log(DETECTIONS, rr.Clear(recursive=False))
        heat = np.zeros(frame.rgb.shape[:2], np.float32)
        for d in dets:
            for m in d.affordances:
                np.maximum(heat, m.heat, out=heat)
        import cv2

        hm = cv2.applyColorMap(np.clip(heat * 255, 0, 255).astype(np.uint8), cv2.COLORMAP_JET)[..., ::-1]
        rec.log(HEATMAP, rr.Image(np.ascontiguousarray(hm)).compress(jpeg_quality=JPEG_QUALITY))

    def log_labels(self, ls: LabelSet) -> None:
        idx = _subsample(len(ls), MAX_LOGGED_POINTS)
        cols = affordance_colours(len(ls.aff_texts))[ls.aff_id[idx]]
        self.rec.log(LABELS, self.rr.Points3D(ls.xyz[idx], colors=cols, radii=0.006,
                                              class_ids=ls.aff_id[idx].astype(np.uint16)), static=True)

    def close(self) -> None:
        self.rec.flush()
        self.rec.disconnect()
        self._staged.__exit__(None, None, None)

    def abort(self) -> None:
        try:
            self.rec.disconnect()
        finally:
            self._staged.__exit__(OvafError, OvafError("recording abandoned"), None)


def _subsample(n: int, k: int) -> np.ndarray:
    if n <= k:
        return np.arange(n)
    return np.sort(np.random.default_rng(0).choice(n, k, replace=False))

"""Answers in context: the overview of the room with the answer marked and a close-up inset, and region labels.

Layout "inset" (render_image(layout="inset")): the main picture is the whole scene from the front (overview_camera)
with the highlight over the scene's dimmed colours, a frame around the best region and a leader line to the
close-up, which is the auto view of the answer (region_camera) scaled to INSET_SCALE of the picture in its lower
right corner. Regions are labelled "#rank part: affordance (SceneFun3D label)" in both, at their projected
centroids. The GUI shows an answer with the same pieces (gui/view3d.py), the roles swapped: its 3D view is the close-up with
these labels, and a second 3D view placed at `inset_box` is the overview with the answer's box (`region_corners`).
"""
from __future__ import annotations

import cv2
import numpy as np

from ..query.result import QueryResult, Region
from .legend import ascii_text
from .views import Camera

LAYOUTS = ("single", "inset")
INSET_SCALE = 0.42       # inset width and height as a share of the picture's
INSET_MARGIN = 12        # pixels between the inset and the picture's edges
MAX_LABELS = 3
FRAME_RGB = (255, 255, 255)


def region_label(result: QueryResult, rank: int) -> str:
    """'#1 refrigerator handle: pull (hook_pull)': the region's rank (1 = best), the part it was named as, its
    affordance and SceneFun3D label, as far as its target knows them ('#1 pull (hook_pull)' without a part)."""
    t = result.regions[rank].target
    name = ""
    if t is not None and (t.affordance or t.scenefun3d_label):
        name = f" {t.affordance or '?'}" + (f" ({t.scenefun3d_label})" if t.scenefun3d_label else "")
    if t is not None and t.part:
        name = f" {t.part}:{name}" if name else f" {t.part}"
    return ascii_text(f"#{rank + 1}{name}")


def draw_labels(img: np.ndarray, cam: Camera, result: QueryResult | None, scale: float = 1.0,
                max_labels: int = MAX_LABELS) -> list[tuple[int, int]]:
    """Label the best regions at their projected centroids (in place); returns the anchor pixels drawn.
    `scale` maps the camera's pixels to `img`'s (an inset drawn smaller than its camera)."""
    if result is None or not result.regions:
        return []
    h, w = img.shape[:2]
    font, fs = cv2.FONT_HERSHEY_SIMPLEX, max(0.4, 0.5 * h / 720)
    thick = 1
    anchors = []
    for rank, reg in enumerate(result.regions[:max_labels]):
        uv, z = cam.project(np.asarray(reg.centroid, np.float64)[None])
        if not (z[0] > 1e-6 and np.isfinite(uv).all()):
            continue
        u, v = int(round(uv[0, 0] * scale)), int(round(uv[0, 1] * scale))
        if not (0 <= u < w and 0 <= v < h):
            continue
        text = region_label(result, rank)
        (tw, th), base = cv2.getTextSize(text, font, fs, thick)
        x = int(np.clip(u + 14, 2, w - tw - 8))
        y = int(np.clip(v - 14 - 18 * rank, th + 6, h - base - 4))
        d = np.array([x - u, y - th // 2 - v], np.float64)
        start = (np.array([u, v]) + 6 * d / max(np.linalg.norm(d), 1e-6)).round().astype(int)  # leave the part visible
        cv2.line(img, tuple(int(a) for a in start), (x, y - th // 2), (255, 255, 255), 1, cv2.LINE_AA)
        roi = img[max(0, y - th - 4):min(h, y + base + 3), max(0, x - 4):min(w, x + tw + 4)]
        roi[:] = (roi.astype(np.float32) * 0.25 + np.array([10, 10, 14], np.float32) * 0.75).astype(np.uint8)
        cv2.putText(img, text, (x, y), font, fs, (255, 255, 255), thick, cv2.LINE_AA)
        anchors.append((u, v))
    return anchors


def region_corners(region: Region) -> np.ndarray:
    """(8, 3) corners of the region's axis-aligned box; corner i has the sign bits (x, y, z) = (i & 4, i & 2, i & 1)."""
    c = np.asarray(region.centroid, np.float64)
    e = np.asarray(region.extent, np.float64) / 2
    return c + np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)]) * e


def inset_box(width: int, height: int) -> tuple[int, int, int, int]:
    """(x0, y0, x1, y1) of the close-up inset in a width x height picture (lower right corner)."""
    iw, ih = int(round(width * INSET_SCALE)), int(round(height * INSET_SCALE))
    x1, y1 = width - INSET_MARGIN, height - INSET_MARGIN
    return x1 - iw, y1 - ih, x1, y1


def compose(main: np.ndarray, main_cam: Camera, close: np.ndarray, close_cam: Camera,
            result: QueryResult) -> np.ndarray:
    """The overview `main` (in place) with the answer framed, its labels, and `close` as the inset."""
    h, w = main.shape[:2]
    x0, y0, x1, y1 = inset_box(w, h)
    # Frame the best region on the overview, and lead from it to the inset.
    frame = None
    if result.regions:
        uv, z = main_cam.project(region_corners(result.regions[0]))
        if (z > 1e-6).all() and np.isfinite(uv).all():
            (u0, v0), (u1, v1) = uv.min(0), uv.max(0)
            pad = 10
            frame = (int(max(0, u0 - pad)), int(max(0, v0 - pad)), int(min(w - 1, u1 + pad)), int(min(h - 1, v1 + pad)))
    draw_labels(main, main_cam, result)
    if frame is not None:
        cv2.rectangle(main, frame[:2], frame[2:], FRAME_RGB, 2, cv2.LINE_AA)
        corner = (frame[2], frame[3]) if frame[2] < x0 else (frame[0], frame[3])
        cv2.line(main, corner, (x0, y0), FRAME_RGB, 1, cv2.LINE_AA)
    small = cv2.resize(close, (x1 - x0, y1 - y0), interpolation=cv2.INTER_AREA)
    draw_labels(small, close_cam, result, scale=(x1 - x0) / close.shape[1])
    main[y0:y1, x0:x1] = small
    cv2.rectangle(main, (x0 - 1, y0 - 1), (x1, y1), FRAME_RGB, 2, cv2.LINE_AA)
    cv2.putText(main, "close-up", (x0 + 8, y0 + 20), cv2.FONT_HERSHEY_SIMPLEX, max(0.4, 0.5 * h / 720),
                (255, 255, 255), 1, cv2.LINE_AA)
    return main

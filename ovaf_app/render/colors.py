"""Per-point display colours shared by the headless renderer and the GUI: RGB, highlight, score heatmap."""
from __future__ import annotations

import cv2
import numpy as np

from ..query.result import QueryResult
from ..registry import Registry

# Point colour modes of renders and the GUI; the help text is the GUI's label.
COLOR_MODES: Registry = Registry("colour mode")
COLOR_MODES.register("highlight", "highlight", "Highlight")
COLOR_MODES.register("heatmap", "heatmap", "Similarity heatmap")
COLOR_MODES.register("rgb", "rgb", "RGB")
HIGHLIGHT_RGB = np.array([255, 90, 0], np.uint8)     # selected points: saturated orange
TARGET_RGB = np.array([0, 200, 255], np.uint8)       # grasp-target arrows/frames: cyan, far from the highlight hue
BACKGROUND_RGB = np.array([28, 30, 34], np.uint8)
# Filament maps the clear colour through its own curve (neither linear nor sRGB): these values, measured
# with the OffscreenRenderer, come out as about BACKGROUND_RGB.
BACKGROUND_O3D = (0.185, 0.19, 0.2, 1.0)


DIM_SATURATION = 0.45   # share of each point's own chroma kept around the highlight
DIM_GAIN, DIM_OFFSET = 0.6, 40.0


def dimmed(rgb: np.ndarray) -> np.ndarray:
    """The scene's own colours, desaturated and darkened: the context stays recognisable, and no dimmed colour
    can pass for the highlight (red minus blue stays below highlight_pixel_mask's 80: 0.6 * 0.45 * 255 = 69)."""
    c = rgb.astype(np.float32)
    grey = (c @ np.array([0.299, 0.587, 0.114], np.float32))[:, None]
    out = DIM_OFFSET + DIM_GAIN * (grey + DIM_SATURATION * (c - grey))
    return out.clip(0, 255).astype(np.uint8)


def heatmap(scores: np.ndarray, lo: float | None = None, hi: float | None = None) -> np.ndarray:
    """Scores -> turbo colour map (N,3) uint8; range defaults to [2nd percentile, max]."""
    s = np.asarray(scores, np.float32)
    if s.size == 0:
        return np.zeros((0, 3), np.uint8)
    lo = float(np.percentile(s, 2)) if lo is None else lo
    hi = float(s.max()) if hi is None else hi
    t = np.clip((s - lo) / max(hi - lo, 1e-6), 0, 1)
    lut = cv2.applyColorMap(np.arange(256, dtype=np.uint8)[:, None], cv2.COLORMAP_TURBO)[:, 0, ::-1]
    return lut[np.rint(t * 255).astype(np.int32)]


def point_colors(rgb: np.ndarray, result: QueryResult | None, mode: str = "highlight",
                 threshold: float | None = None, indices: np.ndarray | None = None) -> np.ndarray:
    """Display colours (N,3) uint8 for the cloud under `mode`, or (len(indices),3) for the points `indices`
    only (a displayed subset: gui level of detail).

    highlight: the result's selected points (or, with `threshold`, points scoring above it) in HIGHLIGHT_RGB,
    every other point dimmed; heatmap: all points by score (its range from the points coloured); rgb (or no
    result): the captured colours.
    """
    if mode not in COLOR_MODES:
        raise ValueError(f"colour mode {mode!r} not in {COLOR_MODES.names()}")
    rgb = np.asarray(rgb, np.uint8)
    if indices is not None:
        rgb = rgb[indices]
    if result is None or mode == "rgb":
        return rgb
    if mode == "heatmap":
        return heatmap(result.scores if indices is None else np.asarray(result.scores)[indices])
    out = dimmed(rgb)
    sel = selected_indices(result, threshold)
    if indices is None:
        out[sel] = HIGHLIGHT_RGB
    else:
        mask = np.zeros(len(result.scores), bool)
        mask[sel] = True
        out[mask[indices]] = HIGHLIGHT_RGB
    return out


def selected_indices(result: QueryResult, threshold: float | None = None) -> np.ndarray:
    """The highlighted points: the result's selection, or the points at/above an overriding threshold."""
    if threshold is None:
        return np.asarray(result.selected, np.int64)
    return np.flatnonzero(np.asarray(result.scores) >= threshold).astype(np.int64)


def srgb_to_linear(rgb_u8: np.ndarray) -> np.ndarray:
    """Open3D/Filament treat vertex colours as linear and encode to sRGB on output: pre-linearise so
    the rendered pixels show exactly these colours."""
    c = np.asarray(rgb_u8, np.float32) / 255.0
    return np.where(c <= 0.04045, c / 12.92, ((c + 0.055) / 1.055) ** 2.4).astype(np.float32)


def highlight_pixel_mask(image: np.ndarray) -> np.ndarray:
    """Pixels of a rendered RGB image that show highlighted points (HIGHLIGHT_RGB, possibly antialiased).

    Dimmed points are grey and targets cyan, so "much more red than blue" identifies the highlight."""
    img = np.asarray(image, np.int16)
    r, g, b = img[..., 0], img[..., 1], img[..., 2]
    return (r > 110) & (r - b > 80) & (g < r)

"""Display probing: whether an X window can open, what the X server shows of the window (grabbing its
pixels, projecting world points onto them), and waiting until a change is on screen (the scene's first
frame, a highlighted answer).

"Drawn" means seen in the X server's framebuffer (what a screenshot or a person sees), not merely
submitted to the renderer: on a software GL driver the first frame with a large cloud can take seconds.
"""
from __future__ import annotations

import os
import time
from typing import Callable

import numpy as np

from ..render.colors import BACKGROUND_RGB, highlight_pixel_mask

COLOUR_TOLERANCE = 40     # max per-channel difference (0-255) for a pixel to show a given point colour
SCENE_SHARE = 0.25        # share of informative sample points whose pixel must show their own colour
SAMPLE_POINTS = 4000      # cloud points projected to find where the scene shows on screen ...
SCENE_BOX = 200           # ... in a box this many pixels a side (grabbing the whole view costs Xvfb ~0.2 s)
SCENE_PIXELS = 400        # ... at most this many of them tested
POLL_S = 0.015            # seconds between two grabs of a small box (Xvfb also has to take the GUI's frames)
SCENE_POLL_S = 0.1        # ... of the scene's box (no timing figure depends on it being finer)


def _display() -> str | None:
    return os.environ.get("DISPLAY") or None


def grab_box(bbox: tuple[int, int, int, int]) -> np.ndarray:
    """RGB uint8 pixels of the screen box (x0, y0, x1, y1) (x1, y1 exclusive)."""
    from PIL import ImageGrab

    return np.asarray(ImageGrab.grab(bbox=bbox, xdisplay=_display()).convert("RGB"))


def grab_available() -> bool:
    """Whether the X server's pixels can be read here (PIL with XCB and a reachable display)."""
    try:
        grab_box((0, 0, 1, 1))
    except Exception:  # no XCB support or no X server
        return False
    return True


def grab_window(window) -> np.ndarray | None:
    """The window's pixels from the X server (the whole window, panel included); None when unavailable."""
    try:
        from PIL import ImageGrab

        shot = ImageGrab.grab(xdisplay=_display())
    except Exception:  # no XCB support or no X server: callers fall back to the 3D view
        return None
    r = window.os_frame
    x0, y0 = max(0, r.x), max(0, r.y)
    x1, y1 = min(shot.width, r.x + r.width), min(shot.height, r.y + r.height)
    if x1 <= x0 or y1 <= y0:
        return None
    return np.asarray(shot.convert("RGB").crop((x0, y0, x1, y1)))


def capture(app, window, widget3d, done: Callable[[np.ndarray, dict], None], inset3d=None) -> None:
    """`done(image, camera)` on the GUI thread: the window's pixels from the X server (else the 3D view alone,
    rendered offscreen) and the 3D view's camera: OpenGL `view` and `projection` matrices and the
    `viewport` [x, y, width, height] of the 3D view in that image; with a visible `inset3d` (and the window's
    pixels), `camera["inset"]` holds the same for the inset view."""
    view, proj = camera_matrices(widget3d)
    wf = widget3d.frame
    camera = {"view": view.tolist(), "projection": proj.tolist()}
    img = grab_window(window)
    if img is None:  # no X grab available: the 3D view alone
        camera["viewport"] = [0, 0, wf.width, wf.height]
        widget3d.scene.scene.render_to_image(
            lambda im: app.post_to_main_thread(window, lambda: done(np.asarray(im), camera)))
        return
    of = window.os_frame
    for key, widget in (("", widget3d), ("inset", inset3d)):
        if widget is None or not widget.visible:
            continue
        f = widget.frame
        cam = camera if not key else camera.setdefault(key, {})
        if key:
            v, p = camera_matrices(widget)
            cam.update(view=v.tolist(), projection=p.tolist())
        cam["viewport"] = [f.x + min(of.x, 0), f.y + min(of.y, 0), f.width, f.height]
    done(img, camera)


def camera_matrices(widget3d) -> tuple[np.ndarray, np.ndarray]:
    """(view, projection) 4x4 OpenGL matrices of the widget's current camera."""
    cam = widget3d.scene.camera
    return np.asarray(cam.get_view_matrix(), np.float64), np.asarray(cam.get_projection_matrix(), np.float64)


def project(view: np.ndarray, proj: np.ndarray, width: int, height: int,
            xyz: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Pixels (N,2) (x right, y down, in a width x height viewport) of world points (N,3), and a mask
    of those in front of the camera and inside the viewport."""
    p = np.c_[np.asarray(xyz, np.float64).reshape(-1, 3), np.ones(len(xyz))] @ (proj @ view).T
    front = p[:, 3] > 1e-9
    w = np.where(front, p[:, 3], 1.0)
    x = (p[:, 0] / w + 1) / 2 * width
    y = (1 - p[:, 1] / w) / 2 * height
    ok = front & (x >= 0) & (x < width - 1) & (y >= 0) & (y < height - 1)
    return np.stack([x, y], 1), ok


def project_widget(widget3d, xyz: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """`project` under the widget's current camera and size: widget pixels (N,2) and the inside mask."""
    view, proj = camera_matrices(widget3d)
    f = widget3d.frame
    return project(view, proj, f.width, f.height, xyz)


def screen_samples(window, widget3d, xyz: np.ndarray, max_box: int | None = None, max_points: int | None = None):
    """(screen bbox, pixels (M,2) inside it, mask (N,) of the points kept) for world points drawn in the
    3D view, or None when fewer than 5 land inside it. With `max_box`, only the points inside a box of at
    most that many pixels a side around their median are kept (a small box is cheap to grab often); with
    `max_points`, at most that many (evenly spaced)."""
    px, ok = project_widget(widget3d, xyz)
    if max_box is not None and ok.sum():
        mid = np.median(px[ok], axis=0)
        ok &= np.all(np.abs(px - mid) <= max_box / 2, axis=1)
    if max_points is not None and ok.sum() > max_points:
        keep = np.flatnonzero(ok)
        ok[:] = False
        ok[keep[np.linspace(0, len(keep) - 1, max_points).astype(np.int64)]] = True
    if ok.sum() < 5:
        return None
    of, wf = window.os_frame, widget3d.frame
    sx = np.rint(px[ok, 0] + of.x + wf.x).astype(int)
    sy = np.rint(px[ok, 1] + of.y + wf.y).astype(int)
    x0, y0 = int(sx.min()) - 1, int(sy.min()) - 1
    return (x0, y0, int(sx.max()) + 2, int(sy.max()) + 2), np.stack([sx - x0, sy - y0], 1), ok


def wait_until(bbox, pix: np.ndarray, shown: Callable[[np.ndarray], bool], deadline_s: float,
               stop: Callable[[], bool] = lambda: False, interval_s: float = POLL_S) -> float | None:
    """Grab the screen box every `interval_s` until `shown(pixel values (M,3) at pix)` holds; blocking (run
    it on a thread). Returns the perf_counter time it was first seen, None at the deadline or when `stop()`."""
    deadline = time.perf_counter() + deadline_s
    while time.perf_counter() < deadline and not stop():
        img = grab_box(bbox)
        if shown(img[pix[:, 1], pix[:, 0]]):
            return time.perf_counter()
        time.sleep(interval_s)
    return None


def shows_colours(expected: np.ndarray) -> Callable[[np.ndarray], bool]:
    """A `shown` test: enough sample pixels show their own point's colour (uint8 RGB, (M,3)).

    Only informative samples count: colours far from both the background and black (the two things an
    undrawn view shows), so neither an empty frame nor a not-yet-drawn window passes. With fewer than 10
    of those (a scene drawn in the background's colour), any departure from the background counts."""
    exp = np.asarray(expected, np.int16)
    bg = BACKGROUND_RGB.astype(np.int16)
    informative = (np.abs(exp - bg).max(1) > COLOUR_TOLERANCE) & (exp.max(1) > COLOUR_TOLERANCE)

    def shown(pixels: np.ndarray) -> bool:
        px = np.asarray(pixels, np.int16)
        if informative.sum() >= 10:
            match = np.abs(px[informative] - exp[informative]).max(1) <= COLOUR_TOLERANCE
            return bool(match.mean() >= SCENE_SHARE)
        return bool((np.abs(px - bg).max(1) > 12).mean() >= SCENE_SHARE)
    return shown


def shows_highlight(need: int) -> Callable[[np.ndarray], bool]:
    """A `shown` test: at least `need` sample pixels show the highlight colour."""
    return lambda pixels: int(highlight_pixel_mask(pixels[None])[0].sum()) >= need


def x_display_error() -> str | None:
    """Why no X window can open (None when it can): DISPLAY unset or its server unreachable."""
    display = os.environ.get("DISPLAY")
    if not display:
        return "no display (DISPLAY is not set)"
    import ctypes
    import ctypes.util

    name = ctypes.util.find_library("X11")
    if name is None:
        return None  # cannot check here; GLFW will report
    x11 = ctypes.CDLL(name)
    x11.XOpenDisplay.restype = ctypes.c_void_p
    x11.XOpenDisplay.argtypes = [ctypes.c_char_p]
    handle = x11.XOpenDisplay(display.encode())
    if not handle:
        return f"cannot open the X display {display!r}"
    x11.XCloseDisplay.argtypes = [ctypes.c_void_p]
    x11.XCloseDisplay(handle)
    return None

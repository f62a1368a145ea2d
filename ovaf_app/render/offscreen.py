"""Headless rendering of a scene (and a query's answer) to PNG with Open3D's OffscreenRenderer over EGL.

Hazards handled here: a missing or broken EGL driver can crash the process instead of raising, so the
renderer is first created in a throw-away subprocess (once per process, result cached; `start_probe` lets a
command run it beside its own loading) and a failure becomes a one-line OvafError; two OffscreenRenderers
alive at once abort the process, so this module keeps exactly one and replaces it only when the image size
changes.
"""
from __future__ import annotations

import atexit
import contextlib
import gc
import os
import signal
import stat
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Iterator

import cv2
import numpy as np

from ..errors import OvafError
from ..io_utils import atomic_path
from ..io_checks import check_writable
from ..query.result import QueryResult
from ..scene.store import SceneStore
from .colors import BACKGROUND_O3D, point_colors
from .geometry import cloud_geometry, material, target_meshes
from .legend import draw_legend, legend_lines
from .views import Camera, choose_camera

os.environ.setdefault("EGL_PLATFORM", "surfaceless")  # before open3d is imported anywhere below

_PROBE_CODE = """
import os
os.environ.setdefault("EGL_PLATFORM", "surfaceless")
import open3d as o3d
r = o3d.visualization.rendering.OffscreenRenderer(16, 16)
r.render_to_image()
print("OVAF_EGL_OK", flush=True)
"""
_probe_error: str | None = None   # cached: "" = EGL works, text = why not
_probe_proc: tuple[subprocess.Popen, float] | None = None  # a probe started early (start_probe), its start time
_renderer = None                  # the one OffscreenRenderer of this process
_renderer_size: tuple[int, int] | None = None


def ensure_runtime_dir() -> str:
    """$XDG_RUNTIME_DIR when it is a private folder of this user, else a private one (mode 0700) under the temp
    folder, set in the environment (Mesa otherwise prints "error: XDG_RUNTIME_DIR is invalid or not set")."""
    def private(d: str) -> bool:
        try:
            st = os.stat(d)
        except OSError:
            return False
        return stat.S_ISDIR(st.st_mode) and st.st_uid == os.getuid() and not st.st_mode & 0o077

    cur = os.environ.get("XDG_RUNTIME_DIR", "")
    if cur and private(cur):
        return cur
    d = os.path.join(tempfile.gettempdir(), f"ovaf-runtime-{os.getuid()}")
    try:
        os.mkdir(d, 0o700)
    except FileExistsError:
        pass
    except OSError:
        d = ""
    if not d or not private(d):  # someone else's, or not a folder: a fresh one
        d = tempfile.mkdtemp(prefix=f"ovaf-runtime-{os.getuid()}-")
    os.environ["XDG_RUNTIME_DIR"] = d
    return d


@contextlib.contextmanager
def quiet_native() -> Iterator[None]:
    """Open3D's C++ side (Filament, EGL) prints a banner on stdout and notes on stderr that no caller can turn
    off: file descriptors 1 and 2 point at /dev/null inside the block, unless OVAF_DEBUG is set (--debug).
    Python's own sys.stdout / sys.stderr keep writing where they did (the GUI's one-line errors)."""
    if os.environ.get("OVAF_DEBUG"):
        yield
        return
    import ctypes

    libc = ctypes.CDLL(None)
    streams = {1: "stdout", 2: "stderr"}
    old = {fd: getattr(sys, name) for fd, name in streams.items()}
    for f in old.values():
        f.flush()
    libc.fflush(None)
    saved = {fd: os.dup(fd) for fd in streams}
    null = os.open(os.devnull, os.O_WRONLY)
    try:
        for fd, name in streams.items():
            try:
                real = old[fd].fileno() == fd
            except (AttributeError, OSError, ValueError):  # a capture object (tests): leave it
                real = False
            if real:
                setattr(sys, name, open(saved[fd], "w", buffering=1, closefd=False, encoding=old[fd].encoding,
                                        errors=getattr(old[fd], "errors", None)))
            os.dup2(null, fd)
        yield
    finally:
        libc.fflush(None)  # what C++ buffered goes to /dev/null, not to the restored descriptors
        for fd, name in streams.items():
            cur = getattr(sys, name)
            if cur is not old[fd]:
                cur.flush()
                cur.close()
                setattr(sys, name, old[fd])
            os.dup2(saved[fd], fd)
            os.close(saved[fd])
        os.close(null)


def _spawn_probe(env: dict[str, str] | None) -> subprocess.Popen:
    ensure_runtime_dir()
    run_env = dict(os.environ if env is None else env)
    run_env.setdefault("EGL_PLATFORM", "surfaceless")
    return subprocess.Popen([sys.executable, "-c", _PROBE_CODE], env=run_env, stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT, text=True)


def start_probe() -> None:
    """Start the default-environment probe in the background (a command overlaps its ~2-3 s with loading and
    querying); the next `probe_egl()` waits for it. A no-op once the result is known or a probe is running."""
    global _probe_proc
    if _probe_error is None and _probe_proc is None:
        _probe_proc = (_spawn_probe(None), time.monotonic())
        atexit.register(_stop_probe)  # a command that fails before awaiting it leaves no probe behind


def _stop_probe() -> None:
    global _probe_proc
    if _probe_proc is not None:
        proc, _ = _probe_proc
        _probe_proc = None
        if proc.poll() is None:
            proc.kill()
        proc.communicate()


def probe_egl(env: dict[str, str] | None = None, timeout: float = 90.0) -> None:
    """Raise OvafError (one line) unless an OffscreenRenderer can be created; run in a subprocess because
    a broken driver may segfault. Cached per process for the default environment."""
    global _probe_error, _probe_proc
    if env is None and _probe_error is not None:
        if _probe_error:
            raise OvafError(_probe_error)
        return
    if env is None and _probe_proc is not None:
        proc, started = _probe_proc
        _probe_proc = None
        left = max(1.0, timeout - (time.monotonic() - started))
    else:
        proc, left = _spawn_probe(env), timeout
    try:
        out, _ = proc.communicate(timeout=left)
        ok = proc.returncode == 0 and "OVAF_EGL_OK" in out
        why = "" if ok else _failure_reason(proc.returncode, out)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.communicate()
        why = f"the EGL renderer did not start within {timeout:.0f} s"
    msg = "" if not why else (
        f"headless rendering unavailable: Open3D could not create an EGL renderer ({why}); install Mesa's EGL "
        "(libegl1, libgl1-mesa-dri), check EGL_PLATFORM=surfaceless, or use a display: xvfb-run -a ovaf gui ...")
    if env is None:
        _probe_error = msg
    if msg:
        raise OvafError(msg)


def _failure_reason(rc: int, output: str) -> str:
    if rc < 0:
        try:
            return f"the probe process crashed with {signal.Signals(-rc).name}"
        except ValueError:
            return f"the probe process died with signal {-rc}"
    lines = [ln.strip() for ln in output.splitlines() if ln.strip()]
    pick = [ln for ln in lines if "EGL" in ln or "rror" in ln] or lines or [f"exit code {rc}"]
    return pick[-1][:200]


def import_open3d():
    """open3d, imported quietly (safe before the probe: creating a renderer is what a broken EGL crashes on)."""
    ensure_runtime_dir()
    import open3d as o3d

    o3d.utility.set_verbosity_level(o3d.utility.VerbosityLevel.Error)
    return o3d


def _get_renderer(width: int, height: int):
    """The process's single OffscreenRenderer at this size (the old one is freed first)."""
    global _renderer, _renderer_size
    if _renderer is not None and _renderer_size == (width, height):
        return _renderer
    probe_egl()
    if _renderer is not None:
        _renderer = None
        gc.collect()
    o3d = import_open3d()
    with quiet_native():
        _renderer = o3d.visualization.rendering.OffscreenRenderer(int(width), int(height))
    _renderer_size = (width, height)
    return _renderer


def default_point_size(height: int) -> float:
    """Pixels per point: dense enough to read as surfaces at 720p; scales with the image height."""
    return float(max(2, round(3 * height / 720)))


def focus_indices(result: QueryResult | None) -> np.ndarray | None:
    """The points the auto view frames: the best region, else the whole selection."""
    if result is None:
        return None
    if result.regions:
        return np.asarray(result.regions[0].point_indices, np.int64)
    return np.asarray(result.selected, np.int64) if len(result.selected) else None


def camera_for(store: SceneStore, result: QueryResult | None = None, width: int = 1280, height: int = 720,
               view: str = "auto") -> Camera:
    """The camera render_scene uses for these arguments."""
    return choose_camera(store, view, width, height, focus_indices(result))


def project_points(store: SceneStore, xyz: np.ndarray, result: QueryResult | None = None, width: int = 1280,
                   height: int = 720, view: str = "auto") -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Where world points land in the image render_scene draws for these arguments (same camera):
    pixel coordinates (N,2), depth (N,), and whether each is in front of the camera and inside the image."""
    cam = camera_for(store, result, width, height, view)
    uv, z = cam.project(xyz)
    return uv, z, cam.in_image(xyz)


INSET_POINT_GROWTH = 0.7   # share of the inset's downscaling made up by larger points in the close-up


def render_image(store: SceneStore, result: QueryResult | None = None, width: int = 1280, height: int = 720,
                 view: str = "auto", point_size: float | None = None, mode: str | None = None,
                 targets: str = "arrows", legend: bool = True, threshold: float | None = None,
                 timings: dict[str, float] | None = None, layout: str = "single") -> tuple[np.ndarray, Camera]:
    """Render to an RGB array (height, width, 3) uint8; also returns the camera used (the main picture's).

    layout "inset" (with a result and view "auto"): the room's overview with the answer framed and labelled,
    and the auto view's close-up as an inset (render/layout.py); "single": the view alone."""
    from .layout import LAYOUTS, compose, draw_labels

    t0 = time.perf_counter()
    if width < 16 or height < 16 or width > 8192 or height > 8192:
        raise OvafError(f"image size {width}x{height}: width and height must be within 16..8192")
    if layout not in LAYOUTS:
        raise OvafError(f"layout {layout!r} not in {LAYOUTS}")
    mode = mode or ("highlight" if result is not None else "rgb")
    cloud = store.cloud()
    if result is not None and len(result.scores) != len(cloud):
        raise OvafError(f"query result has {len(result.scores)} scores but {store.path} has {len(cloud)} points")
    inset = layout == "inset" and result is not None and view == "auto"
    cam = camera_for(store, result, width, height, view)
    cams = [choose_camera(store, "front", width, height), cam] if inset else [cam]
    colours = point_colors(cloud.rgb, result, mode, threshold)
    renderer = _get_renderer(width, height)
    t1 = time.perf_counter()
    scene = renderer.scene
    scene.clear_geometry()
    scene.set_background(list(BACKGROUND_O3D))
    size = point_size or default_point_size(height)
    scene.add_geometry("cloud", cloud_geometry(cloud.xyz, colours), material(point_size=size))
    glyph = material()
    if targets == "gripper":  # an outline: the gripper straddles the part it grasps and must not hide it
        glyph = material("unlitLine")
        glyph.line_width = max(1.5, 2.0 * height / 720)
    for i, mesh in enumerate(target_meshes(result, targets)):
        scene.add_geometry(f"target{i}", mesh, glyph)
    t2 = time.perf_counter()
    imgs = []
    for k, c in enumerate(cams):
        if k == 1:  # the close-up is shown at INSET_SCALE: thicker points keep its surfaces closed
            from .layout import INSET_SCALE

            scene.modify_geometry_material("cloud", material(point_size=size / INSET_SCALE * INSET_POINT_GROWTH))
        renderer.setup_camera(c.K, c.extrinsic, width, height)
        imgs.append(np.array(renderer.render_to_image(), dtype=np.uint8)[..., :3])
    scene.clear_geometry()  # release the cloud's GPU buffers between renders
    t3 = time.perf_counter()
    if inset:
        img, cam = compose(imgs[0], cams[0], imgs[1], cams[1], result), cams[0]
    else:
        img = imgs[0]
        if result is not None and layout == "inset":  # a fixed view: its regions labelled, no inset
            draw_labels(img, cam, result)
    if legend:
        lo_hi = (float(np.percentile(result.scores, 2)), float(np.max(result.scores))) if result is not None and len(result.scores) else None
        draw_legend(img, legend_lines(result, len(cloud), store.name, mode, threshold), mode, lo_hi)
    if timings is not None:
        timings.update(setup_ms=(t1 - t0) * 1e3, upload_ms=(t2 - t1) * 1e3, render_ms=(t3 - t2) * 1e3,
                       legend_ms=(time.perf_counter() - t3) * 1e3)
    return img, cam


def write_png(path: str | Path, img: np.ndarray, force: bool = True) -> Path:
    """Write an RGB array as PNG atomically."""
    out = check_writable(path, force)
    ok, buf = cv2.imencode(".png", cv2.cvtColor(img, cv2.COLOR_RGB2BGR))
    if not ok:
        raise OvafError(f"{out}: could not encode PNG")
    with atomic_path(out) as tmp:
        tmp.write_bytes(buf.tobytes())
    return out


def render_scene(store: SceneStore, out_png: str | Path, result: QueryResult | None = None, width: int = 1280,
                 height: int = 720, view: str = "auto", point_size: float | None = None, mode: str | None = None,
                 targets: str = "arrows", legend: bool = True, threshold: float | None = None,
                 force: bool = True, timings: dict[str, float] | None = None, layout: str = "single") -> Path:
    """Render the scene (highlight, grasp targets and legend when `result` is given) to `out_png`."""
    out = check_writable(out_png, force)
    img, _ = render_image(store, result, width, height, view, point_size, mode, targets, legend, threshold, timings,
                          layout)
    return write_png(out, img, force=True)

"""The Open3D app: `run_gui` opens the window and runs its event loop.

The package is split by job: window.py (the window, its panels, menu and dialogs), view3d.py (the 3D
view's cloud, glyphs, camera and picking), controller.py (what the window does), automation.py (the
harness that drives it for scripts, tests and the bench), screen.py (display probing: X display, pixel
grabs, projection), with settings.py, model.py and worker.py below them.
"""
from __future__ import annotations

import threading
from concurrent.futures import Future
from pathlib import Path
from typing import Any, Callable

from .automation import Automation
from .controller import Controller
from .model import SessionModel
from .screen import x_display_error
from .settings import Settings

__all__ = ["Automation", "Controller", "run_gui", "x_display_error"]


def run_gui(scene: str | Path | None, field_path: str | Path | None, settings: Settings | None = None,
            automation: Automation | None = None, rerun: str | Path | None = None,
            size: tuple[int, int] = (1280, 800), sample: str | None = None, rerun_connect: str | None = None) -> int:
    """Open the window and run the event loop until it closes; returns the exit code. Each answer is logged to
    the Rerun file `rerun` and/or streamed to the viewer at `rerun_connect`."""
    prefetched = None
    if scene is not None:  # read the cloud while Open3D loads and starts
        prefetched = Future()
        threading.Thread(target=_run_into, args=(prefetched, SessionModel.load_scene, scene), daemon=True).start()
    import open3d as o3d

    o3d.utility.set_verbosity_level(o3d.utility.VerbosityLevel.Error)
    app = o3d.visualization.gui.Application.instance
    app.initialize()
    ctl = Controller(scene, field_path, settings, automation, rerun, size, sample, prefetched, rerun_connect)
    app.run()
    return ctl.exit_code


def _run_into(future: Future, fn: Callable[..., Any], *args: Any) -> None:
    try:
        future.set_result(fn(*args))
    except BaseException as exc:  # noqa: BLE001 - handed to whoever waits on the future
        future.set_exception(exc)

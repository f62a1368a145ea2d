"""The controller: what the window does. Loading, instructions -> answers, settings, camera, picking,
exports, errors and quitting; heavy work runs on the worker thread and comes back through
post_to_main_thread (Open3D's online_processing.py pattern).

Settings live in settings.Settings and reach the widgets and the 3D view through one `apply_settings()`
(vis_gui.py); widget callbacks only change Settings and call it. Ctrl-click picks a point with
render_to_depth_image + unproject (mouse_and_point_coord.py). With an Automation plan, a Harness drives
the same code paths (automation.py).
"""
from __future__ import annotations

import sys
import threading
import time
import traceback
from concurrent.futures import Future
from pathlib import Path
from typing import Any, Callable

import numpy as np

from ..errors import OvafError
from ..render import views
from ..render.colors import HIGHLIGHT_RGB, point_colors, selected_indices
from ..render.geometry import missing_from, target_meshes
from ..render.layout import region_label
from .automation import Automation, Harness
from .exports import Exports
from .model import Answer, Loaded, SessionModel
from .settings import COLOR_MODES, TARGET_STYLES, THRESHOLD_MODES, Settings
from .view3d import CloudView
from .window import MainWindow
from .worker import Worker


class Controller(Exports):
    def __init__(self, scene: str | Path | None, field_path: str | Path | None, settings: Settings | None = None,
                 automation: Automation | None = None, rerun: str | Path | None = None,
                 size: tuple[int, int] = (1280, 800), sample: str | None = None, prefetched: Future | None = None,
                 rerun_connect: str | None = None):
        import open3d as o3d

        self.gui = o3d.visualization.gui
        self.app = self.gui.Application.instance
        self.settings = settings or Settings()
        self.settings.validate()
        self.model = SessionModel()
        self.rerun = Path(rerun) if rerun else None
        self.rerun_connect = rerun_connect  # a Rerun viewer's address: each answer is streamed to it too
        self.exit_code = 0
        self.report: dict[str, Any] = {"enter_to_drawn_ms": [], "query_ms": [], "apply_ms": []}
        self.closed = False
        self.last_screenshot_camera: dict | None = None  # view/projection/viewport of the last screenshot
        self._colour_key = None          # (id(answer), colour mode, threshold) the cloud's colours show; None: RGB
        self._colour_answer = None
        self._applying = False
        self.harness = Harness(self, automation) if automation is not None else None

        self.view = MainWindow(self.app, self, size)
        self.cloud_view = CloudView(self.app, self.view.window, self.view.widget3d, self.view.inset3d)
        self.worker = Worker(lambda cb: self.app.post_to_main_thread(self.view.window, self.guard(cb)))
        self.apply_settings()
        if sample is not None:
            self._start_sample(sample)
        elif scene is not None:
            self.start_load(scene, field_path, prefetched)
        else:
            self.status("Open a scene (File > Open scene...) and its field (File > Open field...)")

    # --- the one place settings reach widgets and the scene -----------------------------------
    def apply_settings(self) -> None:
        s = self.settings
        s.validate()
        ans = self.model.answer
        self._applying = True  # widget setters below must not re-enter the callbacks
        try:
            score_range = None
            if ans is not None and len(ans.result.scores):
                score_range = (float(ans.result.scores.min()), float(ans.result.scores.max()))
            self.view.show_settings(s, score_range)
        finally:
            self._applying = False
        if self.cloud_view.geom is not None:
            self.cloud_view.set_point_size(s.point_size)
            self._recolor()
            self.cloud_view.show_targets(target_meshes(ans.result if ans else None, s.target_style))
            if ans is not None and ans.overview is not None and s.color_mode == "highlight":
                self.cloud_view.show_context(ans.result, ans.overview, s.inset)  # the answer in context (view3d.py)
            else:
                self.cloud_view.hide_context(keep_inset=ans is None and s.color_mode == "highlight")
        thr = None if ans is None else (self._threshold() if self._threshold() is not None else ans.result.threshold)
        self.view.show_histogram(ans.result.scores if ans else None, thr)
        self.view.window.post_redraw()

    def _threshold(self) -> float | None:
        return self.settings.threshold_override()

    def _recolor(self) -> None:
        ans = self.model.answer
        key = None if ans is None else (id(ans), self.settings.color_mode, self._threshold())
        if key == self._colour_key:
            return  # the cloud already shows these colours: no second upload of a big cloud
        self._colour_key, self._colour_answer = key, ans  # holding the answer keeps its id from being reused
        cloud, lod, mode = self.model.store.cloud(), self.cloud_view.lod, self.settings.color_mode
        res = ans.result if ans else None
        overlay = None
        if lod is not None and res is not None and mode == "highlight":  # the highlight at full resolution
            sel = missing_from(lod, selected_indices(res, self._threshold()), self.settings.display_points)
            overlay = (cloud.xyz[sel], np.broadcast_to(HIGHLIGHT_RGB, (len(sel), 3)))
        self.cloud_view.set_colours(point_colors(cloud.rgb, res, mode, self._threshold(), indices=lod), overlay)

    def _show_regions(self) -> None:
        ans = self.model.answer
        items = []
        if ans is not None:
            for rank, r in enumerate(ans.result.regions, 1):
                items.append(f"{region_label(ans.result, rank - 1)}  {r.score:.3f}  {len(r.point_indices):,} pts")
        self.view.show_regions(items)

    # --- loading ---------------------------------------------------------------------------------
    def _start_sample(self, kind: str) -> None:
        self.status(f"Building and training the sample {kind} (first run only; progress in the terminal)...")

        def build():
            from ..pipeline import ensure_sample_field
            return ensure_sample_field(kind, progress=True)

        self.worker.submit("load", build, lambda paths: self.start_load(*paths), self.on_error)

    def start_load(self, scene: str | Path, field_path: str | Path | None, prefetched: Future | None = None) -> None:
        """Load a scene on the worker (taking it from `prefetched`, a read started earlier, when given), then
        show it and load its field."""
        self.status(f"Loading {scene} ...")
        t0 = time.perf_counter()
        width, height = self.cloud_view.size()

        def load():
            store = prefetched.result() if prefetched is not None else SessionModel.load_scene(scene)
            return store, SessionModel.display(store, width, height, self.settings.display_points)
        self.worker.submit("load", load, lambda loaded: self._on_scene(*loaded, field_path, t0), self.on_error)

    def _on_scene(self, store, display, field_path, t0: float) -> None:
        self.model.set_loaded(Loaded(store, None, None, time.perf_counter() - t0))
        cloud = store.cloud()
        geom, lod, cam = display
        self._colour_key = None
        self.cloud_view.show_cloud(geom, cam, self.settings.point_size, lod)
        self._show_regions()
        self.apply_settings()
        self.report.update(scene=str(store.path), points=len(cloud), load_scene_s=time.perf_counter() - t0,
                           displayed_points=len(cloud) if lod is None else len(lod))
        if field_path is None:
            self.status(f"{store.name}: {len(cloud):,} points. No field: open one (File > Open field...) to run instructions.")
            if self.harness:
                self.harness.on_scene(has_field=False)
            return
        if self.harness:
            self.harness.on_scene(has_field=True)
        self.status(f"{store.name}: {len(cloud):,} points. Loading the field {Path(field_path).name} ...")
        self._load_field(store, field_path)

    def _load_field(self, store, field_path) -> None:
        t1 = time.perf_counter()
        self.worker.submit("field", lambda: SessionModel.load_field(store, field_path),
                           lambda eng: self._on_field(eng, field_path, t1), self.on_error)

    def _on_field(self, engine, field_path, t1: float) -> None:
        self.model.engine, self.model.field_path = engine, Path(field_path)
        self.report.update(field=str(field_path), load_field_s=time.perf_counter() - t1)
        self.status(f"{self.model.store.name}: {len(self.model.store.cloud()):,} points, field {Path(field_path).name} "
                    f"ready (loaded in {time.perf_counter() - t1:.1f} s). Type an instruction and press Enter.")
        if self.harness:
            self.harness.on_field()

    # --- instruction -> answer ------------------------------------------------------------------
    def type_instruction(self, text: str) -> None:
        """Type `text` into the instruction box and press Enter."""
        self.view.instruction.text_value = text
        self.on_instruction(text)

    def on_instruction(self, text: str) -> None:
        text = (text or "").strip()
        if not text:
            return
        if self.model.engine is None:
            self.status("No field loaded: open one (File > Open field...) first.")
            return
        t_enter = time.perf_counter()
        if self.harness:
            self.harness.enter_time = t_enter
        engine, thr = self.model.engine, self._threshold()
        self.status(f"Running {text!r} ...")
        sizes = self._view_sizes()
        self.worker.submit("query", lambda: self.model.run_query(engine, text, thr, t_enter, sizes),
                           lambda ans: self._on_answer(ans, follow=self.settings.follow_answer), self.on_error)

    def _on_answer(self, ans: Answer, follow: bool = False) -> None:
        t0 = time.perf_counter()
        self.model.answer = ans
        if self.settings.threshold_mode == "auto":
            self.settings.manual_threshold = float(ans.result.threshold)
        self.apply_settings()
        self._show_regions()
        apply_ms = (time.perf_counter() - t0) * 1e3
        self.report["query_ms"].append(ans.query_ms)
        self.report["apply_ms"].append(apply_ms)
        r, t, thr = ans.result, ans.timings, self._threshold()
        self.status(f"{r.query!r}: {len(selected_indices(r, thr)):,} points, {len(r.regions)} regions, "
                    f"threshold {thr if thr is not None else r.threshold:.3f} ({r.mode}). "
                    f"Query {ans.query_ms:.0f} ms (encode {t.get('encode', 0):.0f}, similarity {t.get('similarity', 0):.0f}, "
                    f"regions {t.get('regions', 0):.0f}, targets {t.get('targets', 0):.0f}), display {apply_ms:.0f} ms")
        if self.rerun is not None or self.rerun_connect:
            store, results, path, addr = self.model.store, [r], self.rerun, self.rerun_connect
            self.worker.submit("rerun", lambda: SessionModel.write_rerun(path, store, results, addr), lambda p: None,
                               self.on_error)
        if follow and r.regions:  # the close-up (in highlight mode the inset shows the room's overview)
            self.fly_to_region(0, steps=1 if self.harness is not None else 12)
        if self.harness:
            self.harness.on_answer(ans)
        self.view.window.post_redraw()

    def on_clear(self) -> None:
        self.model.answer = None
        self.view.instruction.text_value = ""
        self._show_regions()
        self.apply_settings()
        self.status("Cleared.")

    # --- settings callbacks: change Settings, then apply ----------------------------------------
    def on_threshold_mode(self, index: int) -> None:
        if self._applying or THRESHOLD_MODES[index] == self.settings.threshold_mode:
            return
        self.settings.threshold_mode = THRESHOLD_MODES[index]
        self.apply_settings()
        self._requery()

    def on_threshold_value(self, value: float) -> None:
        # Open3D may report programmatic changes (set_limits clamping) on a later frame: act only on real moves.
        if self._applying or self.settings.threshold_mode != "manual" or abs(value - self.settings.manual_threshold) < 1e-9:
            return
        self.settings.manual_threshold = float(value)
        self.apply_settings()   # instant recolour from the scores; regions and targets follow from the worker
        self._requery()

    def _requery(self) -> None:
        ans = self.model.answer
        if ans is not None:
            engine, thr, text, sizes = self.model.engine, self._threshold(), ans.result.query, self._view_sizes()
            self.worker.submit("query", lambda: self.model.run_query(engine, text, thr, time.perf_counter(), sizes),
                               self._on_answer, self.on_error)

    def on_color_mode(self, text: str, index: int) -> None:
        if self._applying or COLOR_MODES[index] == self.settings.color_mode:
            return
        self.settings.color_mode = COLOR_MODES[index]
        self.apply_settings()

    def on_target_style(self, text: str, index: int) -> None:
        if self._applying or TARGET_STYLES[index] == self.settings.target_style:
            return
        self.settings.target_style = TARGET_STYLES[index]
        self.apply_settings()

    def on_point_size(self, value: float) -> None:
        if self._applying or int(value) == self.settings.point_size:
            return
        self.settings.point_size = int(value)
        self.apply_settings()

    # --- camera ---------------------------------------------------------------------------------
    def _view_sizes(self) -> tuple[tuple[int, int], tuple[int, int]]:
        """(width, height) of the main view and of the inset, for the cameras of an answer."""
        f = self.view.inset3d.frame
        return self.cloud_view.size(), (max(f.width, 64), max(f.height, 64))

    def on_region_selected(self, value: str, is_double_click: bool) -> None:
        ans = self.model.answer
        i = self.view.regions.selected_index
        if ans is None or not 0 <= i < len(ans.result.regions):
            return
        self.fly_to_region(i)

    def fly_to_region(self, rank: int, steps: int = 12, seconds: float = 0.4) -> None:
        """Animate the camera to frame region `rank`."""
        region = self.model.answer.result.regions[rank]
        goal = views.region_camera(self.model.store, region.point_indices, *self.cloud_view.size())
        self.cloud_view.fly_to(goal, region.centroid, steps, seconds)

    # --- picking (Ctrl-click) -------------------------------------------------------------------
    def on_mouse(self, event):
        gui = self.gui
        if event.type == gui.MouseEvent.Type.BUTTON_DOWN and event.is_modifier_down(gui.KeyModifier.CTRL):
            f = self.view.widget3d.frame
            self.pick_at(event.x - f.x, event.y - f.y)
            return gui.Widget.EventCallbackResult.HANDLED
        return gui.Widget.EventCallbackResult.IGNORED

    def pick_at(self, x: int, y: int, on_done: Callable[[dict], None] | None = None) -> None:
        """Describe the cloud point drawn at view pixel (x, y): depth image -> unproject -> nearest point."""
        if self.model.store is None:
            return

        def on_hit(world: np.ndarray, hx: int, hy: int) -> None:
            store, engine = self.model.store, self.model.engine

            def lookup() -> dict:
                idx, dist = self.model.nearest_point(world)
                desc = self.model.describe(engine, idx) if engine is not None else []
                return {"hit": True, "index": idx, "distance": dist, "xyz": world.tolist(), "descriptions": desc,
                        "part": SessionModel.gt_part(store, idx), "hit_pixel": [hx, hy]}
            self.worker.submit("pick", lookup, lambda info: self._on_picked(info, on_done), self.on_error)

        self.cloud_view.depth_pick(x, y, lambda: self._on_picked({"hit": False}, on_done), on_hit)

    def _on_picked(self, info: dict, on_done) -> None:
        if not info.get("hit"):
            self.view.show_pick("(no point there)")
        else:
            lines = [f"point #{info['index']} ({info['distance'] * 1000:.1f} mm from the click)"]
            lines += [f"{s:.2f}  {d}" for d, s in info["descriptions"][:5]] or ["(no field: no descriptions)"]
            self.view.show_pick("\n".join(lines))
        if on_done:
            on_done(info)

    # --- the ACTIONS of the menu and the buttons (window.ACTIONS) ---------------------------------
    def ask_export_region(self) -> None:
        self.view.ask_save("Export region PLY", ".ply", self.export_region)

    def ask_export_targets(self) -> None:
        self.view.ask_save("Export targets JSON", ".json", self.export_targets)

    def ask_screenshot(self) -> None:
        self.view.ask_save("Save screenshot", ".png", self.save_screenshot)

    def ask_open_scene(self) -> None:
        self.view.ask_open("Open scene folder", lambda path: self.start_load(path, None))

    def ask_open_field(self) -> None:
        if self.model.store is None:
            self.status("Open a scene first.")
            return

        def load(path: str) -> None:
            self.status(f"Loading the field {Path(path).name} ...")
            self._load_field(self.model.store, path)
        self.view.ask_open("Open field", load, ".ovaf", "ovaf fields (.ovaf)")

    # --- status, errors, quitting ---------------------------------------------------------------
    def status(self, text: str) -> None:
        self.view.show_status(text)
        if self.harness:
            self.harness.on_status(text)

    def guard(self, fn: Callable[..., Any]) -> Callable[..., Any]:
        """Errors in callbacks go to the status line (and end an automated run), never kill the loop."""
        def run(*a):
            try:
                return fn(*a)
            except Exception as exc:  # noqa: BLE001 - reported, not swallowed
                self.on_error(exc)
        return run

    def on_error(self, exc: BaseException) -> None:
        msg = str(exc) if isinstance(exc, OvafError) else f"{type(exc).__name__}: {exc}"
        self.status(f"Error: {msg}")
        print(f"ovaf gui: error: {' '.join(msg.split())}", file=sys.stderr, flush=True)  # one line, as the CLI's
        if not isinstance(exc, OvafError):
            print(getattr(exc, "__traceback_text__", None) or "".join(traceback.format_exception(exc)), flush=True)
        if self.harness:
            self.harness.on_error(msg, 2 if isinstance(exc, OvafError) else 1)

    def quit(self) -> None:
        """Close the window from the top of the event loop (not from inside a render callback)."""
        if not self.closed:
            self.closed = True
            self.worker.stop()
            self.worker.join(30.0)  # let queued writes (the rerun log) finish
            self.cloud_view.closing()
            window = self.view.window
            threading.Thread(target=lambda: self.app.post_to_main_thread(window, window.close), daemon=True).start()

    def on_close(self) -> bool:
        self.closed = True
        self.cloud_view.closing()
        self.worker.stop()
        self.cloud_view.clear()
        return True

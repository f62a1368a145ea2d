"""The Open3D app window: the scene, an instruction box, the ranked answer, exports (view + controller).

Structure follows Open3D's examples: settings live in settings.Settings and reach the widgets and the
3D scene through one `apply_settings()` (vis_gui.py); loading, training and querying run on the worker
thread and come back through post_to_main_thread (online_processing.py); Ctrl-click picks a point with
render_to_depth_image + unproject (mouse_and_point_coord.py). An Automation plan drives the same code
paths for scripts and tests (query as if typed, exports, screenshot, report, quit).
"""
from __future__ import annotations

import os
import sys
import threading
import time
import traceback
from concurrent.futures import Future
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

import numpy as np

from ..errors import OvafError
from ..render import views
from ..render.colors import BACKGROUND_O3D, HIGHLIGHT_RGB, point_colors, selected_indices, srgb_to_linear
from ..render.geometry import material, target_meshes
from .histogram import histogram_image
from . import screen
from .model import Answer, Loaded, SessionModel
from .settings import (COLOR_LABELS, COLOR_MODES, TARGET_LABELS, TARGET_STYLES, THRESHOLD_LABELS, THRESHOLD_MODES,
                       Settings)
from .worker import Worker

WINDOW_TITLE = "ovaf: open-vocabulary affordance fields"
CLOUD = "cloud"
SCENE_DEADLINE_S = 120.0    # automation waits this long for the scene's first frame before going on
ANSWER_DEADLINE_S = 30.0    # ... and this long for an answer's highlight (it may be hidden behind other points)
BENCH_QUERIES = ["open the drawer", "pick up the mug by its handle", "twist off the bottle cap",
                 "pull the knob", "pour some water", "close the drawer", "lift the cup"]


@dataclass
class Automation:
    """What to do without a user: for scripts, tests and the bench."""
    query: str | None = None
    screenshot: Path | None = None
    export_dir: Path | None = None
    report: Path | None = None
    quit: bool = False
    repeat: int = 0                 # bench: this many more instructions, each timed from Enter to drawn
    force: bool = False
    timeout_s: float = 600.0
    log: list[str] = field(default_factory=list)


class OvafWindow:
    def __init__(self, scene: str | Path | None, field_path: str | Path | None, settings: Settings | None = None,
                 automation: Automation | None = None, rerun: str | Path | None = None,
                 size: tuple[int, int] = (1280, 800), sample: str | None = None, prefetched: Future | None = None):
        import open3d as o3d

        self.o3d = o3d
        self.gui = gui = o3d.visualization.gui
        self.rendering = o3d.visualization.rendering
        self.app = gui.Application.instance
        self.settings = settings or Settings()
        self.settings.validate()
        self.model = SessionModel()
        self.auto = automation
        self.rerun = Path(rerun) if rerun else None
        self.exit_code = 0
        self.report: dict[str, Any] = {"enter_to_drawn_ms": [], "query_ms": [], "apply_ms": []}
        self._geom = None                # the displayed tensor point cloud
        self._colour_key = None          # (id(answer), colour mode, threshold) the cloud's colours show; None: RGB
        self._colour_answer = None
        self._n_targets = 0
        self._fly_gen = 0
        self._pending_draw: Answer | None = None
        self._closed = False
        self._applying = False
        self._auto_enter = -1.0
        self.last_screenshot_camera: dict | None = None  # view/projection/viewport of the last screenshot
        self._t_start = _process_start()  # perf_counter time the process started
        self._scene_gen = 0               # bumped per loaded scene: stale screen watches drop their result
        self._scene_shown = False         # the current scene's first frame has been seen on screen
        self._after_scene: list[Callable[[], None]] = []

        self.window = w = self.app.create_window(WINDOW_TITLE, *size)
        self.worker = Worker(lambda cb: self.app.post_to_main_thread(w, self._guard(cb)))
        em = w.theme.font_size
        self.em = em
        self.widget3d = gui.SceneWidget()
        self.widget3d.scene = self.rendering.Open3DScene(w.renderer)
        self.widget3d.scene.set_background(list(BACKGROUND_O3D))
        self.widget3d.set_on_mouse(self._on_mouse)
        self.panel = self._build_panel(gui, em)
        w.add_child(self.widget3d)
        w.add_child(self.panel)
        w.set_on_layout(self._on_layout)
        w.set_on_close(self._on_close)
        self._build_menu(gui)
        self._on_layout(None)  # frames known now: the first load frames the camera for the real view size
        self.apply_settings()
        if self.auto and self.auto.quit:
            threading.Thread(target=self._watchdog, daemon=True).start()
        if sample is not None:
            self._start_sample(sample)
        elif scene is not None:
            self.start_load(scene, field_path, prefetched)
        else:
            self._status("Open a scene (File > Open scene...) and its field (File > Open field...)")

    # --- widgets -------------------------------------------------------------------------------
    def _build_panel(self, gui, em):
        panel = gui.ScrollableVert(0.4 * em, gui.Margins(0.8 * em, 0.8 * em, 0.8 * em, 0.8 * em))
        panel.add_child(gui.Label("Instruction (Enter runs it)"))
        self.instruction = gui.TextEdit()
        self.instruction.placeholder_text = "e.g. open the drawer"
        self.instruction.set_on_value_changed(self._on_instruction)
        panel.add_child(self.instruction)
        row = gui.Horiz(0.4 * em)
        run = gui.Button("Run")
        run.set_on_clicked(lambda: self._on_instruction(self.instruction.text_value))
        clear = gui.Button("Clear")
        clear.set_on_clicked(self._on_clear)
        row.add_child(run)
        row.add_child(clear)
        row.add_stretch()
        panel.add_child(row)

        panel.add_child(gui.Label("Threshold"))
        self.threshold_mode = gui.RadioButton(gui.RadioButton.VERT)
        self.threshold_mode.set_items([THRESHOLD_LABELS[m] for m in THRESHOLD_MODES])
        self.threshold_mode.set_on_selection_changed(self._on_threshold_mode)
        panel.add_child(self.threshold_mode)
        self.threshold_slider = gui.Slider(gui.Slider.DOUBLE)
        self.threshold_slider.set_limits(-1.0, 1.0)
        self.threshold_slider.set_on_value_changed(self._on_threshold_value)
        panel.add_child(self.threshold_slider)

        grid = gui.VGrid(2, 0.4 * em)
        self.color_combo = _labelled_combo(gui, grid, "Colours", [COLOR_LABELS[m] for m in COLOR_MODES],
                                           self._on_color_mode)
        self.target_combo = _labelled_combo(gui, grid, "Grasp targets", [TARGET_LABELS[s] for s in TARGET_STYLES],
                                            self._on_target_style)
        grid.add_child(gui.Label("Point size"))
        self.point_slider = gui.Slider(gui.Slider.INT)
        self.point_slider.set_limits(1, 10)
        self.point_slider.set_on_value_changed(self._on_point_size)
        grid.add_child(self.point_slider)
        panel.add_child(grid)

        panel.add_child(gui.Label("Regions (click one to fly there)"))
        self.regions = gui.ListView()
        self.regions.set_max_visible_items(6)
        self.regions.set_on_selection_changed(self._on_region_selected)
        panel.add_child(self.regions)

        panel.add_child(gui.Label("Similarity histogram"))
        self.histogram = gui.ImageWidget(self.o3d.geometry.Image(histogram_image(None, None)))
        panel.add_child(self.histogram)

        exports = gui.Horiz(0.3 * em)
        for text, cb in (("Region PLY...", lambda: self._ask_save("Export region PLY", ".ply", self.export_region)),
                         ("Targets JSON...", lambda: self._ask_save("Export targets JSON", ".json", self.export_targets)),
                         ("Screenshot...", lambda: self._ask_save("Save screenshot", ".png", self.save_screenshot))):
            b = gui.Button(text)
            b.set_on_clicked(cb)
            exports.add_child(b)
        panel.add_child(gui.Label("Export"))
        panel.add_child(exports)
        opens = gui.Horiz(0.3 * em)
        for text, cb in (("Open scene...", self._ask_open_scene), ("Open field...", self._ask_open_field)):
            b = gui.Button(text)
            b.set_on_clicked(cb)
            opens.add_child(b)
        panel.add_child(opens)

        panel.add_child(gui.Label("Ctrl-click a point: what does it afford?"))
        self.pick_label = gui.Label(_lines("(none yet)", PICK_LINES))  # fixed height: labels keep their first size
        panel.add_child(self.pick_label)
        self.status = gui.Label(_lines("", STATUS_LINES))
        panel.add_child(self.status)
        return panel

    def _build_menu(self, gui) -> None:
        items = [("Open scene...", self._ask_open_scene), ("Open field...", self._ask_open_field),
                 ("Export region PLY...", lambda: self._ask_save("Export region PLY", ".ply", self.export_region)),
                 ("Export targets JSON...", lambda: self._ask_save("Export targets JSON", ".json", self.export_targets)),
                 ("Save screenshot...", lambda: self._ask_save("Save screenshot", ".png", self.save_screenshot)),
                 ("Quit", self.quit)]
        if self.app.menubar is None:
            file_menu = gui.Menu()
            for i, (name, _) in enumerate(items, 1):
                if name == "Quit":
                    file_menu.add_separator()
                file_menu.add_item(name, i)
            menubar = gui.Menu()
            menubar.add_menu("File", file_menu)
            self.app.menubar = menubar
        for i, (_, cb) in enumerate(items, 1):
            self.window.set_on_menu_item_activated(i, self._guard(cb))

    def _on_layout(self, ctx) -> None:
        r = self.window.content_rect
        width = min(int(24 * self.em), r.width // 2)
        self.widget3d.frame = self.gui.Rect(r.x, r.y, r.width - width, r.height)
        self.panel.frame = self.gui.Rect(r.get_right() - width, r.y, width, r.height)

    # --- the one place settings reach widgets and the scene -----------------------------------
    def apply_settings(self) -> None:
        s = self.settings
        s.validate()
        self._applying = True  # widget setters below must not re-enter the callbacks
        try:
            self._push_widgets(s)
        finally:
            self._applying = False
        if self._geom is not None:
            self.widget3d.scene.modify_geometry_material(CLOUD, material(point_size=s.point_size))
            self._recolor()
            self._show_targets()
        self._show_histogram()
        self.window.post_redraw()

    def _push_widgets(self, s: Settings) -> None:
        self.color_combo.selected_index = COLOR_MODES.index(s.color_mode)
        self.target_combo.selected_index = TARGET_STYLES.index(s.target_style)
        self.threshold_mode.selected_index = THRESHOLD_MODES.index(s.threshold_mode)
        ans = self.model.answer
        if ans is not None and len(ans.result.scores):
            self.threshold_slider.set_limits(float(ans.result.scores.min()), float(ans.result.scores.max()) + 1e-6)
        self.threshold_slider.enabled = s.threshold_mode == "manual"
        self.threshold_slider.double_value = s.manual_threshold
        self.point_slider.int_value = s.point_size

    def _threshold(self) -> float | None:
        return self.settings.threshold_override()

    def _recolor(self) -> None:
        ans = self.model.answer
        key = None if ans is None else (id(ans), self.settings.color_mode, self._threshold())
        if key == self._colour_key:
            return  # the cloud already shows these colours: no second upload of a big cloud
        self._colour_key, self._colour_answer = key, ans  # holding the answer keeps its id from being reused
        colours = point_colors(self.model.store.cloud().rgb, ans.result if ans else None, self.settings.color_mode,
                               self._threshold())
        self._geom.point.colors = self.o3d.core.Tensor(srgb_to_linear(colours))
        self.widget3d.scene.scene.update_geometry(CLOUD, self._geom, self.rendering.Scene.UPDATE_COLORS_FLAG)

    def _show_targets(self) -> None:
        for i in range(self._n_targets):
            self.widget3d.scene.remove_geometry(f"target{i}")
        ans = self.model.answer
        meshes = target_meshes(ans.result if ans else None, self.settings.target_style)
        for i, m in enumerate(meshes):
            self.widget3d.scene.add_geometry(f"target{i}", m, material())
        self._n_targets = len(meshes)

    def _show_histogram(self) -> None:
        ans = self.model.answer
        thr = None if ans is None else (self._threshold() if self._threshold() is not None else ans.result.threshold)
        img = histogram_image(ans.result.scores if ans else None, thr, width=int(21 * self.em), height=int(8 * self.em))
        self.histogram.update_image(self.o3d.geometry.Image(np.ascontiguousarray(img)))

    def _show_regions(self) -> None:
        ans = self.model.answer
        items = []
        if ans is not None:
            for rank, r in enumerate(ans.result.regions, 1):
                aff = f"  {r.target.affordance}" if r.target is not None and r.target.affordance else ""
                items.append(f"#{rank}  {r.score:.3f}  {len(r.point_indices):,} pts{aff}")
        self.regions.set_items(items or ["(no region)"])

    # --- loading ---------------------------------------------------------------------------------
    def _start_sample(self, kind: str) -> None:
        self._status(f"Building and training the sample {kind} (first run only; progress in the terminal)...")

        def build():
            from ..pipeline import ensure_sample_field
            return ensure_sample_field(kind, progress=True)

        self.worker.submit("load", build, lambda paths: self.start_load(*paths), self._on_error)

    def start_load(self, scene: str | Path, field_path: str | Path | None, prefetched: Future | None = None) -> None:
        """Load a scene on the worker (taking it from `prefetched`, a read started earlier, when given), then
        show it and load its field."""
        self._status(f"Loading {scene} ...")
        t0 = time.perf_counter()
        f = self.widget3d.frame
        width, height = max(f.width, 64), max(f.height, 64)

        def load():
            store = prefetched.result() if prefetched is not None else SessionModel.load_scene(scene)
            return store, SessionModel.display(store, width, height)
        self.worker.submit("load", load, lambda loaded: self._on_scene(*loaded, field_path, t0), self._on_error)

    def _on_scene(self, store, display, field_path, t0: float) -> None:
        self.model.set_loaded(Loaded(store, None, None, time.perf_counter() - t0))
        cloud = store.cloud()
        self.widget3d.scene.clear_geometry()
        self._n_targets = 0
        self._geom, cam = display
        self._colour_key = None
        self.widget3d.scene.add_geometry(CLOUD, self._geom, material(point_size=self.settings.point_size))
        self.widget3d.setup_camera(50.0, self.widget3d.scene.bounding_box, self.widget3d.scene.bounding_box.get_center())
        self._look(cam)
        self._show_regions()
        self.apply_settings()
        self.report.update(scene=str(store.path), points=len(cloud), load_scene_s=time.perf_counter() - t0)
        if self.auto is not None:  # only automated steps wait for it
            self._watch_scene()
        if field_path is None:
            self._status(f"{store.name}: {len(cloud):,} points. No field: open one (File > Open field...) to run instructions.")
            self._automation_next("no field")
            return
        self._status(f"{store.name}: {len(cloud):,} points. Loading the field {Path(field_path).name} ...")
        t1 = time.perf_counter()
        self.worker.submit("field", lambda: SessionModel.load_field(store, field_path),
                           lambda eng: self._on_field(eng, field_path, t1), self._on_error)

    def _on_field(self, engine, field_path, t1: float) -> None:
        self.model.engine, self.model.field_path = engine, Path(field_path)
        self.report.update(field=str(field_path), load_field_s=time.perf_counter() - t1)
        self._status(f"{self.model.store.name}: {len(self.model.store.cloud()):,} points, field {Path(field_path).name} "
                     f"ready (loaded in {time.perf_counter() - t1:.1f} s). Type an instruction and press Enter.")
        if self.auto and self.auto.query:
            def type_query() -> None:
                self.instruction.text_value = self.auto.query
                self._on_instruction(self.auto.query)  # exactly what Enter does
            self._when_scene_shown(type_query)
        else:
            self._automation_next("field loaded")

    # --- the scene on screen ---------------------------------------------------------------------
    def _watch_scene(self) -> None:
        """Record when the loaded scene is first seen on screen (`first_frame_s`), then run what waited
        for it: poll the X server's pixels where sample points land until enough show their colour;
        without an X grab, once the renderer has drawn a frame with it."""
        self._scene_gen += 1
        self._scene_shown = False
        gen, cloud = self._scene_gen, self.model.store.cloud()
        rng = np.random.default_rng(0)
        idx = np.unique(rng.integers(0, len(cloud), min(len(cloud), screen.SAMPLE_POINTS)))
        probe = (screen.screen_samples(self.window, self.widget3d, cloud.xyz[idx], screen.SCENE_BOX, screen.SCENE_PIXELS)
                 if screen.grab_available() else None)
        if probe is None:
            self.widget3d.scene.scene.render_to_image(lambda _img: self.app.post_to_main_thread(
                self.window, self._guard(lambda: self._scene_seen(gen, time.perf_counter(), "render"))))
            return
        bbox, pix, ok = probe
        shown = screen.shows_colours(cloud.rgb[idx][ok])

        def poll() -> None:
            t = screen.wait_until(bbox, pix, shown, SCENE_DEADLINE_S, stop=lambda: gen != self._scene_gen or self._closed,
                                  interval_s=screen.SCENE_POLL_S)
            self.app.post_to_main_thread(self.window, self._guard(lambda: self._scene_seen(gen, t, "screen")))
        threading.Thread(target=poll, daemon=True).start()
        self.window.post_redraw()

    def _scene_seen(self, gen: int, t: float | None, how: str) -> None:
        if gen != self._scene_gen:
            return
        self._scene_shown = True
        self.report["first_frame_s"] = None if t is None else t - self._t_start
        self.report["first_frame_check"] = how if t is not None else f"not seen within {SCENE_DEADLINE_S:.0f} s"
        if t is None:
            self._status(f"The scene was not seen on screen within {SCENE_DEADLINE_S:.0f} s.")
        waiting, self._after_scene = self._after_scene, []
        for fn in waiting:
            self._guard(fn)()

    def _when_scene_shown(self, fn: Callable[[], None]) -> None:
        """Run fn now if the current scene has been seen on screen, else once it is."""
        if self._scene_shown:
            fn()
        else:
            self._after_scene.append(fn)

    # --- instruction -> answer ------------------------------------------------------------------
    def _on_instruction(self, text: str) -> None:
        text = (text or "").strip()
        if not text:
            return
        if self.model.engine is None:
            self._status("No field loaded: open one (File > Open field...) first.")
            return
        t_enter = time.perf_counter()
        self._auto_enter = t_enter  # only the answer to the latest Enter counts as "drawn" for automation
        engine, thr = self.model.engine, self._threshold()
        self._status(f"Running {text!r} ...")
        self.worker.submit("query", lambda: self.model.run_query(engine, text, thr, t_enter),
                           lambda ans: self._on_answer(ans, follow=self.settings.follow_answer), self._on_error)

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
        r = ans.result
        t = ans.timings
        self._status(f"{r.query!r}: {len(selected_indices(r, self._threshold())):,} points, {len(r.regions)} regions, "
                     f"threshold {self._threshold() if self._threshold() is not None else r.threshold:.3f} ({r.mode}). "
                     f"Query {ans.query_ms:.0f} ms (encode {t.get('encode', 0):.0f}, similarity {t.get('similarity', 0):.0f}, "
                     f"regions {t.get('regions', 0):.0f}, targets {t.get('targets', 0):.0f}), display {apply_ms:.0f} ms")
        if self.rerun is not None:
            store, results, path = self.model.store, [r], self.rerun
            self.worker.submit("rerun", lambda: _write_rerun(path, store, results), lambda p: None, self._on_error)
        if follow and r.regions:
            self.fly_to_region(0, steps=1 if self.auto is not None else 12)
        if self.auto is not None and ans.enter_time == self._auto_enter:
            self._pending_draw = ans
            self._watch_drawn(ans)
        self.window.post_redraw()

    def _watch_drawn(self, ans: Answer) -> None:
        """Call _drawn once the highlight is on screen: poll the X server's pixels where sample points of the
        best region land (true "drawn" time); without an X grab, once a frame with it has been rendered."""
        probe = None
        if ans.result.regions and screen.grab_available():
            idx = np.asarray(ans.result.regions[0].point_indices)
            idx = idx[np.linspace(0, len(idx) - 1, min(len(idx), 200)).astype(np.int64)]
            probe = screen.screen_samples(self.window, self.widget3d, self.model.store.cloud().xyz[idx], screen.SCENE_BOX)
        if probe is None:
            self.widget3d.scene.scene.render_to_image(lambda _img: self.app.post_to_main_thread(
                self.window, self._guard(self._drawn)))
            return
        bbox, pix, _ = probe
        shown = screen.shows_highlight(max(3, len(pix) // 20))

        def poll() -> None:
            t = screen.wait_until(bbox, pix, shown, ANSWER_DEADLINE_S, stop=lambda: self._closed)
            # t None: never seen (occluded or off screen), not timed
            self.app.post_to_main_thread(self.window, self._guard(lambda: self._drawn(t, timed=t is not None)))
        threading.Thread(target=poll, daemon=True).start()

    def _drawn(self, t: float | None = None, timed: bool = True) -> None:
        ans, self._pending_draw = self._pending_draw, None
        if ans is None:
            return
        self.report["drawn_count"] = self.report.get("drawn_count", 0) + 1
        self.report.setdefault("drawn", []).append({"query": ans.result.query, "seen": timed,
                                                    "ms": ((t or time.perf_counter()) - ans.enter_time) * 1e3})
        if timed:
            self.report["enter_to_drawn_ms"].append(((t or time.perf_counter()) - ans.enter_time) * 1e3)
        else:
            self.report["drawn_not_seen"] = self.report.get("drawn_not_seen", 0) + 1
        self._automation_next("drawn")

    def _on_clear(self) -> None:
        self.model.answer = None
        self.instruction.text_value = ""
        self._show_regions()
        self.apply_settings()
        self._status("Cleared.")

    # --- settings callbacks: change Settings, then apply ----------------------------------------
    def _on_threshold_mode(self, index: int) -> None:
        if self._applying or THRESHOLD_MODES[index] == self.settings.threshold_mode:
            return
        self.settings.threshold_mode = THRESHOLD_MODES[index]
        self.apply_settings()
        self._requery()

    def _on_threshold_value(self, value: float) -> None:
        # Open3D may report programmatic changes (set_limits clamping) on a later frame: act only on real moves.
        if self._applying or self.settings.threshold_mode != "manual" or abs(value - self.settings.manual_threshold) < 1e-9:
            return
        self.settings.manual_threshold = float(value)
        self.apply_settings()   # instant recolour from the scores; regions and targets follow from the worker
        self._requery()

    def _requery(self) -> None:
        ans = self.model.answer
        if ans is not None:
            engine, thr, text = self.model.engine, self._threshold(), ans.result.query
            self.worker.submit("query", lambda: self.model.run_query(engine, text, thr, time.perf_counter()),
                               self._on_answer, self._on_error)

    def _on_color_mode(self, text: str, index: int) -> None:
        if self._applying or COLOR_MODES[index] == self.settings.color_mode:
            return
        self.settings.color_mode = COLOR_MODES[index]
        self.apply_settings()

    def _on_target_style(self, text: str, index: int) -> None:
        if self._applying or TARGET_STYLES[index] == self.settings.target_style:
            return
        self.settings.target_style = TARGET_STYLES[index]
        self.apply_settings()

    def _on_point_size(self, value: float) -> None:
        if self._applying or int(value) == self.settings.point_size:
            return
        self.settings.point_size = int(value)
        self.apply_settings()

    # --- camera ---------------------------------------------------------------------------------
    def _look(self, cam: views.Camera) -> None:
        centre = cam.eye + cam.forward * 1.0
        self.widget3d.look_at(centre.astype(np.float32), cam.eye.astype(np.float32), cam.up.astype(np.float32))

    def _on_region_selected(self, value: str, is_double_click: bool) -> None:
        ans = self.model.answer
        i = self.regions.selected_index
        if ans is None or not 0 <= i < len(ans.result.regions):
            return
        self.fly_to_region(i)

    def fly_to_region(self, rank: int, steps: int = 12, seconds: float = 0.4) -> None:
        """Animate the camera to frame region `rank` (posting look-ats from a timer thread)."""
        region = self.model.answer.result.regions[rank]
        f = self.widget3d.frame
        goal = views.region_camera(self.model.store, region.point_indices, max(f.width, 64), max(f.height, 64))
        m = np.asarray(self.widget3d.scene.camera.get_model_matrix(), np.float64)  # OpenGL: looks along -z
        eye0, fwd0, up0 = m[:3, 3], -m[:3, 2], m[:3, 1]
        goal_centre = np.asarray(region.centroid, np.float64)
        dist0 = float(np.linalg.norm(goal_centre - eye0))
        centre0 = eye0 + fwd0 * dist0
        self._fly_gen += 1
        gen = self._fly_gen

        def step(t: float) -> None:
            if gen != self._fly_gen:
                return
            a = 0.5 - 0.5 * np.cos(np.pi * t)  # ease in and out
            eye = (1 - a) * eye0 + a * goal.eye
            centre = (1 - a) * centre0 + a * goal_centre
            up = (1 - a) * up0 + a * goal.up
            self.widget3d.look_at(centre.astype(np.float32), eye.astype(np.float32), up.astype(np.float32))
            self.window.post_redraw()

        if steps <= 1:
            step(1.0)
            return

        def run() -> None:
            for k in range(1, steps + 1):
                time.sleep(seconds / steps)
                self.app.post_to_main_thread(self.window, lambda t=k / steps: step(t))
        threading.Thread(target=run, daemon=True).start()

    # --- picking (Ctrl-click) -------------------------------------------------------------------
    def _on_mouse(self, event):
        gui = self.gui
        if event.type == gui.MouseEvent.Type.BUTTON_DOWN and event.is_modifier_down(gui.KeyModifier.CTRL):
            self.pick_at(event.x - self.widget3d.frame.x, event.y - self.widget3d.frame.y)
            return gui.Widget.EventCallbackResult.HANDLED
        return gui.Widget.EventCallbackResult.IGNORED

    def pick_at(self, x: int, y: int, on_done: Callable[[dict], None] | None = None) -> None:
        """Describe the cloud point under widget pixel (x, y): depth image -> unproject -> nearest point."""
        if self.model.store is None:
            return
        f = self.widget3d.frame

        def on_depth(depth_image) -> None:
            depth = np.asarray(depth_image)
            r = PICK_RADIUS_PX
            x0, x1 = max(0, x - r), min(depth.shape[1], x + r + 1)
            y0, y1 = max(0, y - r), min(depth.shape[0], y + r + 1)
            win = depth[y0:y1, x0:x1]
            if win.size == 0 or float(win.min()) >= 1.0:  # clicked on the background
                self.app.post_to_main_thread(self.window, lambda: self._on_picked({"hit": False}, on_done))
                return
            # the drawn pixel nearest the click (a sparse cloud has gaps between its points), frontmost on ties
            yy, xx = np.mgrid[y0:y1, x0:x1]
            cost = np.where(win < 1.0, (xx - x) ** 2 + (yy - y) ** 2 + win, np.inf)
            k = np.unravel_index(int(np.argmin(cost)), win.shape)
            hx, hy, d = int(xx[k]), int(yy[k]), float(win[k])
            world = np.asarray(self.widget3d.scene.camera.unproject(hx, hy, d, f.width, f.height))
            store, engine = self.model.store, self.model.engine

            def lookup() -> dict:
                idx, dist = self.model.nearest_point(world)
                desc = self.model.describe(engine, idx) if engine is not None else []
                return {"hit": True, "index": idx, "distance": dist, "xyz": world.tolist(), "descriptions": desc,
                        "part": _gt_part(store, idx), "hit_pixel": [hx, hy]}
            self.worker.submit("pick", lookup, lambda info: self._on_picked(info, on_done), self._on_error)

        self.widget3d.scene.scene.render_to_depth_image(on_depth)

    def _on_picked(self, info: dict, on_done) -> None:
        if not info.get("hit"):
            self.pick_label.text = _lines("(no point there)", PICK_LINES)
        else:
            lines = [f"point #{info['index']} ({info['distance'] * 1000:.1f} mm from the click)"]
            lines += [f"{s:.2f}  {d}" for d, s in info["descriptions"][:5]] or ["(no field: no descriptions)"]
            self.pick_label.text = _lines("\n".join(lines), PICK_LINES)
        self.window.post_redraw()
        if on_done:
            on_done(info)

    # --- exports --------------------------------------------------------------------------------
    def _need_answer(self):
        if self.model.answer is None:
            raise OvafError("nothing to export yet: run an instruction first")
        return self.model.answer.result

    def _result_now(self):
        """The current answer, with a manual threshold applied to its selection."""
        r = self._need_answer()
        thr = self._threshold()
        if thr is None:
            return r
        import dataclasses
        return dataclasses.replace(r, threshold=float(thr), selected=selected_indices(r, thr), mode="manual")

    def export_region(self, path: str | Path) -> Path:
        from ..query.export import write_region_ply
        out = write_region_ply(Path(path), self.model.store, self._result_now(), force=True)
        self._status(f"Wrote {out}")
        return out

    def export_targets(self, path: str | Path) -> Path:
        from ..query.export import write_targets_json
        out = write_targets_json(Path(path), [self._result_now()], self.model.store, force=True)
        self._status(f"Wrote {out}")
        return out

    def save_screenshot(self, path: str | Path, on_done: Callable[[Path], None] | None = None) -> None:
        """Save the window as PNG once pending frames are drawn (a few redraws are posted first)."""
        path = Path(path)

        def grab() -> None:
            view, proj = screen.camera_matrices(self.widget3d)
            wf = self.widget3d.frame
            camera = {"view": view.tolist(), "projection": proj.tolist()}
            img = screen.grab_window(self.window)
            if img is None:  # no X grab available: the 3D view alone
                camera["viewport"] = [0, 0, wf.width, wf.height]
                self.widget3d.scene.scene.render_to_image(lambda im: self.app.post_to_main_thread(
                    self.window, self._guard(lambda: finish(np.asarray(im), camera))))
            else:
                of = self.window.os_frame
                camera["viewport"] = [wf.x + min(of.x, 0), wf.y + min(of.y, 0), wf.width, wf.height]
                finish(img, camera)

        def finish(img: np.ndarray, camera: dict) -> None:
            from ..render.offscreen import write_png
            self.last_screenshot_camera = camera
            out = write_png(path, np.ascontiguousarray(img[..., :3]), force=True)
            self._status(f"Wrote {out}")
            if on_done:
                on_done(out)

        def redraws() -> None:
            for _ in range(12):
                self.app.post_to_main_thread(self.window, self.window.post_redraw)
                time.sleep(0.08)
            self.app.post_to_main_thread(self.window, self._guard(grab))
        threading.Thread(target=redraws, daemon=True).start()

    # --- dialogs ----------------------------------------------------------------------------------
    def _ask_save(self, title: str, ext: str, action: Callable[[str], Any]) -> None:
        gui = self.gui
        dlg = gui.FileDialog(gui.FileDialog.SAVE, title, self.window.theme)
        dlg.add_filter(ext, f"{ext[1:].upper()} files ({ext})")
        dlg.set_on_cancel(self.window.close_dialog)

        def done(path: str) -> None:
            self.window.close_dialog()
            p = path if path.lower().endswith(ext) else path + ext
            self._guard(lambda: action(p))()
        dlg.set_on_done(done)
        self.window.show_dialog(dlg)

    def _ask_open_scene(self) -> None:
        gui = self.gui
        dlg = gui.FileDialog(gui.FileDialog.OPEN_DIR, "Open scene folder", self.window.theme)
        dlg.set_on_cancel(self.window.close_dialog)

        def done(path: str) -> None:
            self.window.close_dialog()
            self.start_load(path, None)
        dlg.set_on_done(done)
        self.window.show_dialog(dlg)

    def _ask_open_field(self) -> None:
        gui = self.gui
        if self.model.store is None:
            self._status("Open a scene first.")
            return
        dlg = gui.FileDialog(gui.FileDialog.OPEN, "Open field", self.window.theme)
        dlg.add_filter(".ovaf", "ovaf fields (.ovaf)")
        dlg.set_on_cancel(self.window.close_dialog)

        def done(path: str) -> None:
            self.window.close_dialog()
            store, t1 = self.model.store, time.perf_counter()
            self._status(f"Loading the field {Path(path).name} ...")
            self.worker.submit("field", lambda: SessionModel.load_field(store, path),
                               lambda eng: self._on_field(eng, path, t1), self._on_error)
        dlg.set_on_done(done)
        self.window.show_dialog(dlg)

    # --- status, errors, automation, quitting ---------------------------------------------------
    def _status(self, text: str) -> None:
        self.status.text = _lines(_wrap(text, 46), STATUS_LINES)
        if self.auto is not None:
            self.auto.log.append(text)
        self.window.set_needs_layout()

    def _guard(self, fn: Callable[..., Any]) -> Callable[..., Any]:
        """Errors in callbacks go to the status line (and end an automated run), never kill the loop."""
        def run(*a):
            try:
                return fn(*a)
            except Exception as exc:  # noqa: BLE001 - reported, not swallowed
                self._on_error(exc)
        return run

    def _on_error(self, exc: BaseException) -> None:
        msg = str(exc) if isinstance(exc, OvafError) else f"{type(exc).__name__}: {exc}"
        self._status(f"Error: {msg}")
        print(f"ovaf gui: error: {' '.join(msg.split())}", file=sys.stderr, flush=True)  # one line, as the CLI's
        if not isinstance(exc, OvafError):
            print(getattr(exc, "__traceback_text__", None) or "".join(traceback.format_exception(exc)), flush=True)
        if self.auto is not None and self.auto.quit:
            self.report["error"] = msg
            self.exit_code = 2 if isinstance(exc, OvafError) else 1
            self._finish()

    def _automation_next(self, event: str) -> None:
        a = self.auto
        if a is None:
            return
        done = self.report.get("drawn_count", 0)
        if event == "drawn" and a.repeat > done - 1:
            # Clear first (the highlight leaves the screen), so the next timing starts from no highlight.
            text = BENCH_QUERIES[done % len(BENCH_QUERIES)]
            self._on_clear()

            def type_next() -> None:
                self.instruction.text_value = text
                self._on_instruction(text)

            def later() -> None:
                time.sleep(1.0)  # let the cleared frame reach the screen before the next Enter
                self.app.post_to_main_thread(self.window, self._guard(type_next))
            threading.Thread(target=later, daemon=True).start()
            return
        self._when_scene_shown(self._run_exports)

    def _run_exports(self) -> None:
        a = self.auto
        ans = self.model.answer
        if ans is not None:
            res = self._result_now()
            cloud_colours = np.asarray(self._geom.point.colors.numpy())
            hl = np.all(np.abs(cloud_colours - srgb_to_linear(HIGHLIGHT_RGB)[None]) < 1e-4, axis=1)
            self.report.update(query=res.query, threshold=float(res.threshold), mode=res.mode,
                               selected=int(len(res.selected)), highlighted=int(hl.sum()),
                               regions=[{"score": float(r.score), "points": int(len(r.point_indices)),
                                         "affordance": r.target.affordance if r.target else None}
                                        for r in res.regions])
        steps: list[Callable[[Callable[[], None]], None]] = []
        if a.export_dir is not None and ans is not None:
            d = Path(a.export_dir)
            steps.append(lambda nxt: (self.report.setdefault("exports", []).append(str(self.export_region(d / "region.ply"))), nxt()))
            steps.append(lambda nxt: (self.report.setdefault("exports", []).append(str(self.export_targets(d / "targets.json"))), nxt()))
            steps.append(lambda nxt: self.save_screenshot(d / "screenshot.png", lambda p: (self.report.setdefault("exports", []).append(str(p)), nxt())))
        if ans is not None and ans.result.regions and a.report is not None:
            steps.append(self._pick_best_region)
        if a.screenshot is not None:
            steps.append(lambda nxt: self.save_screenshot(a.screenshot, lambda p: (
                self.report.update(screenshot=str(p), screenshot_camera=self.last_screenshot_camera), nxt())))

        def chain(i: int) -> None:
            if i == len(steps):
                self._finish()
            else:
                self._guard(lambda: steps[i](lambda: chain(i + 1)))()
        chain(0)

    def _pick_best_region(self, nxt: Callable[[], None]) -> None:
        """Ctrl-click, programmatically: pick the pixel where the best region's centroid is drawn."""
        region = self.model.answer.result.regions[0]
        px, ok = screen.project_widget(self.widget3d, np.asarray(region.centroid)[None])
        px = px[0] if ok[0] else None
        if px is None:
            self.report["pick"] = {"hit": False, "reason": "region centroid off screen"}
            nxt()
            return
        def done(info: dict) -> None:
            info = dict(info, pixel=[int(px[0]), int(px[1])])  # where it clicked, in 3D-view pixels
            info["descriptions"] = [[d, float(s)] for d, s in info.get("descriptions", [])]
            self.report["pick"] = info
            nxt()
        self.pick_at(int(px[0]), int(px[1]), done)

    def _finish(self) -> None:
        a = self.auto
        if a is None or self._closed:
            return
        if a.report is not None:
            self.report["status_log"] = a.log[-20:]
            self.report["exit_code"] = self.exit_code
            from ..io_utils import write_json
            write_json(a.report, self.report)
        if a.quit:
            self.quit()

    def _watchdog(self) -> None:
        time.sleep(self.auto.timeout_s)
        if not self._closed:
            def stop():
                self.report["error"] = f"automation did not finish within {self.auto.timeout_s:.0f} s"
                self.exit_code = 1
                self._finish()
            self.app.post_to_main_thread(self.window, stop)

    def quit(self) -> None:
        """Close the window from the top of the event loop (not from inside a render callback)."""
        if not self._closed:
            self._closed = True
            self.worker.stop()
            self.worker.join(30.0)  # let queued writes (the rerun log) finish
            threading.Thread(target=lambda: self.app.post_to_main_thread(self.window, self.window.close),
                             daemon=True).start()

    def _on_close(self) -> bool:
        self._closed = True
        self.worker.stop()
        self.widget3d.scene.clear_geometry()
        self._geom = None  # free the cloud's tensors before Open3D's exit-time leak check
        return True


# --- helpers ----------------------------------------------------------------------------------------
PICK_LINES, STATUS_LINES = 6, 4
PICK_RADIUS_PX = 8  # Ctrl-click: take the drawn point nearest the cursor within this many pixels


def _labelled_combo(gui, grid, label: str, items: list[str], on_change: Callable) -> Any:
    """A label and a combobox of `items` added to a two-column grid; returns the combobox."""
    grid.add_child(gui.Label(label))
    combo = gui.Combobox()
    for text in items:
        combo.add_item(text)
    combo.set_on_selection_changed(on_change)
    grid.add_child(combo)
    return combo


def _lines(text: str, n: int) -> str:
    """Exactly n lines (padded or cut): an Open3D Label keeps the height of its first text."""
    rows = (text.splitlines() or [""])[:n]
    return "\n".join(rows + [" "] * (n - len(rows)))


def _wrap(text: str, width: int) -> str:
    import textwrap
    return "\n".join(textwrap.wrap(text, width)) or text


def _write_rerun(path: Path, store, results) -> Path:
    from ..render.rerun_log import write_recording
    return write_recording(path, store, results, force=True)


def _gt_part(store, index: int) -> int | None:
    """Ground-truth part id at a point (for reports), when the scene has ground truth."""
    try:
        return int(store.gt_part_ids()[index]) if store.has_ground_truth else None
    except OvafError:
        return None


def _process_start() -> float:
    """The perf_counter time at which this process started (now, if the OS cannot say)."""
    try:
        import psutil

        return time.perf_counter() - max(0.0, time.time() - psutil.Process().create_time())
    except Exception:  # noqa: BLE001 - a timing reference only
        return time.perf_counter()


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


def run_gui(scene: str | Path | None, field_path: str | Path | None, settings: Settings | None = None,
            automation: Automation | None = None, rerun: str | Path | None = None,
            size: tuple[int, int] = (1280, 800), sample: str | None = None) -> int:
    """Open the window and run the event loop until it closes; returns the exit code."""
    prefetched = None
    if scene is not None:  # read the cloud while Open3D loads and starts
        prefetched = Future()
        threading.Thread(target=_run_into, args=(prefetched, SessionModel.load_scene, scene), daemon=True).start()
    import open3d as o3d

    o3d.utility.set_verbosity_level(o3d.utility.VerbosityLevel.Error)
    app = o3d.visualization.gui.Application.instance
    app.initialize()
    win = OvafWindow(scene, field_path, settings, automation, rerun, size, sample, prefetched)
    app.run()
    return win.exit_code


def _run_into(future: Future, fn: Callable[..., Any], *args: Any) -> None:
    try:
        future.set_result(fn(*args))
    except BaseException as exc:  # noqa: BLE001 - handed to whoever waits on the future
        future.set_exception(exc)

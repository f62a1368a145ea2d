"""The automation harness: drives the controller through the same code paths a user would (an
instruction typed and Enter pressed, exports, a screenshot), for scripts, tests and the bench.

It waits for what is on screen, not for what was submitted to the renderer: the scene's first frame
(`first_frame_s`) before anything else, each answer's highlight (`enter_to_drawn_ms`); then runs the
export chain, writes the report and quits. A watchdog ends a run that does not finish in time.
"""
from __future__ import annotations

import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Callable

import numpy as np

from ..render.colors import HIGHLIGHT_RGB, srgb_to_linear
from . import screen

if TYPE_CHECKING:
    from .controller import Controller
    from .model import Answer

SCENE_DEADLINE_S = 120.0    # wait this long for the scene's first frame before going on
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


class Harness:
    """Runs an Automation plan on a controller; the controller reports its events to the `on_*` methods."""

    def __init__(self, ctl: "Controller", plan: Automation):
        self.ctl, self.plan = ctl, plan
        self.t_start = process_start()   # perf_counter time the process started
        self.enter_time = -1.0           # only the answer to the latest Enter counts as "drawn"
        self._pending_draw: "Answer | None" = None
        self._scene_gen = 0              # bumped per loaded scene: stale screen watches drop their result
        self._scene_shown = False        # the current scene's first frame has been seen on screen
        self._after_scene: list[Callable[[], None]] = []
        if plan.quit:
            threading.Thread(target=self._watchdog, daemon=True).start()

    def _post(self, fn: Callable[[], None]) -> None:
        if self.ctl.closed:  # nothing may be posted to a window that is closing (Open3D then never returns)
            return
        self.ctl.app.post_to_main_thread(self.ctl.view.window, self.ctl.guard(fn))

    # --- controller events ---------------------------------------------------------------------------
    def on_status(self, text: str) -> None:
        self.plan.log.append(text)

    def on_scene(self, has_field: bool) -> None:
        self._watch_scene()
        if not has_field:
            self._next("no field")

    def on_field(self) -> None:
        if self.plan.query:
            self._when_scene_shown(lambda: self.ctl.type_instruction(self.plan.query))
        else:
            self._next("field loaded")

    def on_answer(self, ans: "Answer") -> None:
        if ans.enter_time == self.enter_time:
            self._pending_draw = ans
            self._watch_drawn(ans)

    def on_error(self, msg: str, exit_code: int) -> None:
        if self.plan.quit:
            self.ctl.report["error"] = msg
            self.ctl.exit_code = exit_code
            self._finish()

    # --- the scene on screen -------------------------------------------------------------------------
    def _watch_scene(self) -> None:
        """Record when the loaded scene is first seen on screen (`first_frame_s`), then run what waited
        for it: poll the X server's pixels where sample points land until enough show their colour;
        without an X grab, once the renderer has drawn a frame with it."""
        ctl = self.ctl
        self._scene_gen += 1
        self._scene_shown = False
        gen, cloud = self._scene_gen, ctl.model.store.cloud()
        drawn = ctl.cloud_view.lod  # the points drawn (a level of detail), None: all of them
        n = len(cloud) if drawn is None else len(drawn)
        rng = np.random.default_rng(0)
        idx = np.unique(rng.integers(0, n, min(n, screen.SAMPLE_POINTS)))
        idx = idx if drawn is None else np.asarray(drawn)[idx]
        probe = (screen.screen_samples(ctl.view.window, ctl.view.widget3d, cloud.xyz[idx], screen.SCENE_BOX,
                                       screen.SCENE_PIXELS) if screen.grab_available() else None)
        if probe is None:
            ctl.view.widget3d.scene.scene.render_to_image(
                lambda _img: self._post(lambda: self._scene_seen(gen, time.perf_counter(), "render")))
            return
        bbox, pix, ok = probe
        shown = screen.shows_colours(cloud.rgb[idx][ok])

        def poll() -> None:
            t = screen.wait_until(bbox, pix, shown, SCENE_DEADLINE_S, stop=lambda: gen != self._scene_gen or ctl.closed,
                                  interval_s=screen.SCENE_POLL_S)
            self._post(lambda: self._scene_seen(gen, t, "screen"))
        threading.Thread(target=poll, daemon=True).start()
        ctl.view.window.post_redraw()

    def _scene_seen(self, gen: int, t: float | None, how: str) -> None:
        if gen != self._scene_gen:
            return
        self._scene_shown = True
        self.ctl.report["first_frame_s"] = None if t is None else t - self.t_start
        self.ctl.report["first_frame_check"] = how if t is not None else f"not seen within {SCENE_DEADLINE_S:.0f} s"
        if t is None:
            self.ctl.status(f"The scene was not seen on screen within {SCENE_DEADLINE_S:.0f} s.")
        waiting, self._after_scene = self._after_scene, []
        for fn in waiting:
            self.ctl.guard(fn)()

    def _when_scene_shown(self, fn: Callable[[], None]) -> None:
        """Run fn now if the current scene has been seen on screen, else once it is."""
        if self._scene_shown:
            fn()
        else:
            self._after_scene.append(fn)

    # --- an answer on screen -------------------------------------------------------------------------
    def _watch_drawn(self, ans: "Answer") -> None:
        """Call _drawn once the highlight is on screen: poll the X server's pixels where sample points of the
        best region land (true "drawn" time); without an X grab, once a frame with it has been rendered."""
        ctl = self.ctl
        probe = None
        if ans.result.regions and screen.grab_available():
            idx = np.asarray(ans.result.regions[0].point_indices)
            idx = idx[np.linspace(0, len(idx) - 1, min(len(idx), 200)).astype(np.int64)]
            probe = screen.screen_samples(ctl.view.window, ctl.view.widget3d, ctl.model.store.cloud().xyz[idx],
                                          screen.SCENE_BOX)
        if probe is None:
            ctl.view.widget3d.scene.scene.render_to_image(lambda _img: self._post(self._drawn))
            return
        bbox, pix, _ = probe
        shown = screen.shows_highlight(max(3, len(pix) // 20))

        def poll() -> None:
            t = screen.wait_until(bbox, pix, shown, ANSWER_DEADLINE_S, stop=lambda: ctl.closed)
            # t None: never seen (occluded or off screen), not timed
            self._post(lambda: self._drawn(t, timed=t is not None))
        threading.Thread(target=poll, daemon=True).start()

    def _drawn(self, t: float | None = None, timed: bool = True) -> None:
        ans, self._pending_draw = self._pending_draw, None
        if ans is None:
            return
        report = self.ctl.report
        report["drawn_count"] = report.get("drawn_count", 0) + 1
        report.setdefault("drawn", []).append({"query": ans.result.query, "seen": timed,
                                               "ms": ((t or time.perf_counter()) - ans.enter_time) * 1e3})
        if timed:
            report["enter_to_drawn_ms"].append(((t or time.perf_counter()) - ans.enter_time) * 1e3)
        else:
            report["drawn_not_seen"] = report.get("drawn_not_seen", 0) + 1
        self._next("drawn")

    # --- the plan's steps ----------------------------------------------------------------------------
    def _next(self, event: str) -> None:
        done = self.ctl.report.get("drawn_count", 0)
        if event == "drawn" and self.plan.repeat > done - 1:
            # Clear first (the highlight leaves the screen), so the next timing starts from no highlight.
            text = BENCH_QUERIES[done % len(BENCH_QUERIES)]
            self.ctl.on_clear()

            def later() -> None:
                time.sleep(1.0)  # let the cleared frame reach the screen before the next Enter
                self._post(lambda: self.ctl.type_instruction(text))
            threading.Thread(target=later, daemon=True).start()
            return
        self._when_scene_shown(self._run_exports)

    def _run_exports(self) -> None:
        ctl, a = self.ctl, self.plan
        ans = ctl.model.answer
        if ans is not None:
            res = ctl.result_now()
            drawn = np.concatenate([ctl.cloud_view.colours_linear(), ctl.cloud_view.overlay_colours_linear()])
            hl = np.all(np.abs(drawn - srgb_to_linear(HIGHLIGHT_RGB)[None]) < 1e-4, axis=1)
            ctl.report.update(query=res.query, threshold=float(res.threshold), mode=res.mode,
                              selected=int(len(res.selected)), highlighted=int(hl.sum()),
                              regions=[{"score": float(r.score), "points": int(len(r.point_indices)),
                                        "affordance": r.target.affordance if r.target else None, "part": r.part}
                                       for r in res.regions], labels=ctl.cloud_view.labels_shown())
        exports = ctl.report.setdefault("exports", []) if a.export_dir is not None and ans is not None else None
        steps: list[Callable[[Callable[[], None]], None]] = []
        if exports is not None:
            d = Path(a.export_dir)
            steps.append(lambda nxt: (exports.append(str(ctl.export_region(d / "region.ply"))), nxt()))
            steps.append(lambda nxt: (exports.append(str(ctl.export_targets(d / "targets.json"))), nxt()))
            steps.append(lambda nxt: ctl.save_screenshot(d / "screenshot.png", lambda p: (exports.append(str(p)), nxt())))
        if ans is not None and ans.result.regions and a.report is not None:
            steps.append(self._pick_best_region)
        if a.screenshot is not None:
            steps.append(lambda nxt: ctl.save_screenshot(a.screenshot, lambda p: (
                ctl.report.update(screenshot=str(p), screenshot_camera=ctl.last_screenshot_camera), nxt())))

        def chain(i: int) -> None:
            if i == len(steps):
                self._finish()
            else:
                ctl.guard(lambda: steps[i](lambda: chain(i + 1)))()
        chain(0)

    def _pick_best_region(self, nxt: Callable[[], None]) -> None:
        """Ctrl-click, programmatically: pick the pixel where the best region's centroid is drawn."""
        ctl = self.ctl
        region = ctl.model.answer.result.regions[0]
        px, ok = screen.project_widget(ctl.view.widget3d, np.asarray(region.centroid)[None])
        if not ok[0]:
            ctl.report["pick"] = {"hit": False, "reason": "region centroid off screen"}
            nxt()
            return
        px = px[0]

        def done(info: dict) -> None:
            info = dict(info, pixel=[int(px[0]), int(px[1])])  # where it clicked, in 3D-view pixels
            info["descriptions"] = [[d, float(s)] for d, s in info.get("descriptions", [])]
            ctl.report["pick"] = info
            nxt()
        ctl.pick_at(int(px[0]), int(px[1]), done)

    def _finish(self) -> None:
        ctl, a = self.ctl, self.plan
        if ctl.closed:
            return
        if a.report is not None:
            ctl.report["status_log"] = a.log[-20:]
            ctl.report["exit_code"] = ctl.exit_code
            from ..io_utils import write_json
            write_json(a.report, ctl.report)
        if a.quit:
            ctl.quit()

    def _watchdog(self) -> None:
        time.sleep(self.plan.timeout_s)
        if not self.ctl.closed:
            def stop():
                self.ctl.report["error"] = f"automation did not finish within {self.plan.timeout_s:.0f} s"
                self.ctl.exit_code = 1
                self._finish()
            self.ctl.app.post_to_main_thread(self.ctl.view.window, stop)


def process_start() -> float:
    """The perf_counter time at which this process started (now, if the OS cannot say)."""
    try:
        import psutil

        return time.perf_counter() - max(0.0, time.time() - psutil.Process().create_time())
    except Exception:  # noqa: BLE001 - a timing reference only
        return time.perf_counter()

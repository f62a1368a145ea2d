"""The 3D view's content: the cloud (a tensor point cloud updated in place), the grasp-target glyphs,
the camera (look-at, animated flights) and depth picking (render_to_depth_image + unproject).

A cloud of more points than the GUI draws (Settings.display_points) is drawn at a level of detail: a subset
(render.geometry.level_of_detail) with its highlighted points added on top at full resolution (OVERLAY).
Picking unprojects the drawn depth and takes the nearest of all the scene's points (model.nearest_point).

An answer in highlight mode is shown in context with render's pieces (render/layout.py), the two pictures'
roles swapped: the main view flies to the close-up of the best region (views.region_camera) and labels the
regions (layout.region_label); the inset view (a second SceneWidget at layout.inset_box of the main view) is
the room's overview (views.overview_camera) with the best region's box (layout.region_corners), the same cloud,
colours and glyphs. (With the overview in the main view, Enter to pixels would not stay within the GUI's
latency goal on a software renderer: docs/DECISIONS.md, #21.) The inset draws a subset of the drawn cloud
(level_of_detail, INSET_MAX_POINTS, uploaded on the first answer); its refresh is posted to the main thread
right after the main view's update, so both reach the screen in the answer's frame (a delayed refresh held
that frame back: docs/DECISIONS.md, #21)."""
from __future__ import annotations

import threading
import time
from typing import Callable

import numpy as np

from ..query.result import QueryResult
from ..render import views
from ..render.colors import srgb_to_linear
from ..render.geometry import box_outline, level_of_detail, material
from ..render.layout import FRAME_RGB, MAX_LABELS, region_corners, region_label

CLOUD = "cloud"
OVERLAY = "highlight_overlay"  # a cloud drawn at a level of detail: its highlighted points, all of them, on top
BOX = "answer_box"
INSET_MAX_POINTS = 50_000  # the inset's overview draws a subset (level_of_detail) of at most this many points
INSET_DELAY_S = 0.0        # the inset's refresh is posted at once: a later one held the answer's frame back


def _nudge(widget) -> None:
    """Redraw a SceneWidget on the next frame. A recolour through the low-level scene alone reaches the screen
    late or not at all while the camera stays put (force_redraw is not enough): the camera is set again, a
    micrometre off, which the widget takes as a change."""
    m = np.asarray(widget.scene.camera.get_model_matrix(), np.float64)
    eye, fwd, up = m[:3, 3], -m[:3, 2], m[:3, 1]
    widget.look_at((eye + fwd).astype(np.float32), (eye + 1e-6 * up).astype(np.float32), up.astype(np.float32))
    widget.force_redraw()
PICK_RADIUS_PX = 8  # Ctrl-click: take the drawn point nearest the cursor within this many pixels


class CloudView:
    def __init__(self, app, window, widget3d, inset3d):
        import open3d as o3d

        self.o3d, self.app, self.window, self.widget3d, self.inset3d = o3d, app, window, widget3d, inset3d
        self.rendering = o3d.visualization.rendering
        self.geom = None       # the displayed tensor point cloud
        self.lod = None        # indices (M,) of the cloud's points it holds (a level of detail); None: all of them
        self._overlay = None   # the OVERLAY tensor point cloud, or None
        self._n_targets = 0
        self._fly_gen = 0
        self._inset_cloud = False  # whether the inset holds its subset of the cloud (_inset_idx, _inset_geom)
        self._inset_geom, self._inset_idx = None, None
        self._inset_want = None    # (result or None, overview camera or None, visible) for `_refresh_inset`
        self._inset_gen = 0        # the latest scheduled inset refresh
        self._closing = False      # set by `closing()`: nothing more is posted to the window
        self._inset_targets, self._meshes, self._point_size = 0, [], 3.0
        self._context = None       # the result the labels, box and inset camera show
        self._labels: list = []    # the main view's Label3Ds

    @property
    def scene(self):
        return self.widget3d.scene

    def _scenes(self) -> list:
        """The scenes that show the cloud: the main view's, and the inset's once it has a copy."""
        return [self.scene] + ([self.inset3d.scene] if self._inset_cloud else [])

    def _reset(self) -> None:
        """Nothing shown: the labels go, the inset is hidden and emptied now (pending refreshes dropped)."""
        self.hide_context()
        self._inset_gen += 1
        self._inset_want, self._meshes, self._inset_targets = None, [], 0
        if self.inset3d.visible:
            self.inset3d.visible = False
            self.window.set_needs_layout()
        for scene in self._scenes():
            scene.clear_geometry()
        self._inset_cloud, self._n_targets, self._overlay = False, 0, None

    def closing(self) -> None:
        """The window is about to close: no inset refresh is posted to it from now on."""
        self._closing = True
        self._inset_gen += 1

    def show_cloud(self, geom, cam: views.Camera, point_size: float, lod: np.ndarray | None = None) -> None:
        """Replace everything shown by `geom` (colours already set), seen from `cam`; `lod`: the indices of the
        scene's points `geom` holds, None when it holds them all."""
        self._reset()
        self._point_size = point_size
        self.geom, self.lod = geom, lod
        self.scene.add_geometry(CLOUD, geom, material(point_size=point_size))
        self.widget3d.setup_camera(50.0, self.scene.bounding_box, self.scene.bounding_box.get_center())
        self.look(cam)

    def clear(self) -> None:
        self._reset()
        self.geom = self._inset_geom = self.lod = None  # free the tensors before Open3D's exit-time leak check

    def set_point_size(self, size: float) -> None:
        self._point_size = size
        self.scene.modify_geometry_material(CLOUD, material(point_size=size))
        if self._overlay is not None:
            self.scene.modify_geometry_material(OVERLAY, material(point_size=size))

    def set_colours(self, colours_u8: np.ndarray, overlay: tuple[np.ndarray, np.ndarray] | None = None) -> None:
        """Display colours (M,3) uint8 sRGB of the drawn points (all, or `lod`'s), and `overlay` ((K,3) xyz,
        (K,3) uint8 sRGB) or None: points drawn on top of them (the highlight of a cloud drawn at a level of
        detail). The inset's colours follow in `_refresh_inset`."""
        self.geom.point.colors = self.o3d.core.Tensor(srgb_to_linear(colours_u8))
        self.scene.scene.update_geometry(CLOUD, self.geom, self.rendering.Scene.UPDATE_COLORS_FLAG)
        if self._overlay is not None:
            self.scene.remove_geometry(OVERLAY)
            self._overlay = None
        if overlay is not None and len(overlay[0]):
            xyz = self.o3d.core.Tensor(np.ascontiguousarray(overlay[0], np.float32))
            self._overlay = self.o3d.t.geometry.PointCloud(xyz)
            self._overlay.point.colors = self.o3d.core.Tensor(srgb_to_linear(overlay[1]))
            self.scene.add_geometry(OVERLAY, self._overlay, material(point_size=self._point_size))
        self._redraw()

    def _redraw(self) -> None:
        """Redraw the main view on the next frame (the inset follows in `_refresh_inset`)."""
        _nudge(self.widget3d)
        if self._inset_cloud:
            self._schedule_inset()

    def colours_linear(self) -> np.ndarray:
        """The colours the cloud is drawn with (M,3) float, linear (the overlay's not included)."""
        return np.asarray(self.geom.point.colors.numpy())

    def overlay_colours_linear(self) -> np.ndarray:
        """The colours the overlay's points are drawn with (K,3) float, linear; (0,3) without an overlay."""
        return np.zeros((0, 3), np.float32) if self._overlay is None else np.asarray(self._overlay.point.colors.numpy())

    def show_targets(self, meshes: list) -> None:
        for i in range(self._n_targets):
            self.scene.remove_geometry(f"target{i}")
        for i, m in enumerate(meshes):
            self.scene.add_geometry(f"target{i}", m, material())
        self._n_targets, self._meshes = len(meshes), meshes  # the inset's follow in `_refresh_inset`

    # --- the answer in context ---------------------------------------------------------------------
    def show_context(self, result: QueryResult, overview: views.Camera, inset: bool = True) -> None:
        """Labels of `result` in the main view now, and, with `inset`, the inset (refreshed next) seen from
        `overview` with the best region's box (a no-op when they already show this result)."""
        if self._context is result:
            return
        self.hide_context(keep_inset=True)
        for rank, reg in enumerate(result.regions[:MAX_LABELS]):  # (Open3D 0.19 draws none in a second view)
            label = self.widget3d.add_3d_label(np.asarray(reg.centroid, np.float32), region_label(result, rank))
            label.color = self.o3d.visualization.gui.Color(*(c / 255 for c in FRAME_RGB))
            self._labels.append(label)
        self._context = result
        if inset:
            self._inset_want = (result, overview, True)
            self._schedule_inset()

    def hide_context(self, keep_inset: bool = False) -> None:
        """Remove the labels and the box; hide the inset unless `keep_inset` (between two answers it stays up:
        hiding and showing a SceneWidget again made the next answers' frames slow, by seconds at 200k points)."""
        for label in self._labels:
            self.widget3d.remove_3d_label(label)
        self._labels = []
        self._context = None
        if self._inset_want is not None:
            self._inset_want = (None, None, keep_inset and self._inset_want[2])
            self._schedule_inset()

    def _schedule_inset(self) -> None:
        """Bring the inset up to date on the main thread, INSET_DELAY_S from now (the latest request wins)."""
        if self._closing:
            return
        self._inset_gen += 1
        gen = self._inset_gen

        def later() -> None:
            time.sleep(INSET_DELAY_S)
            if gen == self._inset_gen:  # nothing is posted once a newer request or `clear` (window closing) came
                self.app.post_to_main_thread(self.window, lambda: self._refresh_inset() if gen == self._inset_gen else None)
        threading.Thread(target=later, daemon=True).start()

    def _refresh_inset(self) -> None:
        """The inset as `_inset_want` (result or None, overview camera or None, visible) and the main view's
        colours and glyphs say."""
        if self._inset_want is None or self.geom is None:
            return
        result, cam, visible = self._inset_want
        inset = self.inset3d
        if not visible:
            if inset.visible:
                inset.visible = False
                self.window.set_needs_layout()
            return
        if not self._inset_cloud:  # first answer: the inset gets its subset of the cloud
            n = len(self.geom.point.positions)
            self._inset_idx = level_of_detail(n, INSET_MAX_POINTS)
            if self._inset_idx is None:
                self._inset_idx = np.arange(n)
            self._inset_geom = self.o3d.t.geometry.PointCloud(
                self.o3d.core.Tensor(self.geom.point.positions.numpy()[self._inset_idx]))
            self._inset_geom.point.colors = self.o3d.core.Tensor(self.colours_linear()[self._inset_idx])
            inset.scene.add_geometry(CLOUD, self._inset_geom, material(point_size=self._point_size))
            self._inset_cloud = True
        else:
            self._inset_geom.point.colors = self.o3d.core.Tensor(np.ascontiguousarray(self.colours_linear()[self._inset_idx]))
            inset.scene.scene.update_geometry(CLOUD, self._inset_geom, self.rendering.Scene.UPDATE_COLORS_FLAG)
            inset.scene.modify_geometry_material(CLOUD, material(point_size=self._point_size))
        for i in range(self._inset_targets):
            inset.scene.remove_geometry(f"target{i}")
        for i, m in enumerate(self._meshes):
            inset.scene.add_geometry(f"target{i}", m, material())
        self._inset_targets = len(self._meshes)
        if inset.scene.has_geometry(BOX):
            inset.scene.remove_geometry(BOX)
        if result is not None and result.regions:
            line = material("unlitLine")
            line.line_width = 2.0
            inset.scene.add_geometry(BOX, box_outline(region_corners(result.regions[0]), FRAME_RGB), line)
        if cam is not None:
            bbox = self.scene.bounding_box
            inset.setup_camera(float(np.degrees(2 * np.arctan(cam.height / 2 / cam.K[1, 1]))), bbox, bbox.get_center())
            centre = cam.eye + cam.forward * 1.0
            inset.look_at(centre.astype(np.float32), cam.eye.astype(np.float32), cam.up.astype(np.float32))
        if not inset.visible:
            inset.visible = True
            self.window.set_needs_layout()
        _nudge(inset)

    def labels_shown(self) -> list[str]:
        """The texts of the region labels on screen (in the main view)."""
        return [label.text for label in self._labels]

    def size(self) -> tuple[int, int]:
        """The view's size in pixels (at least 64 x 64, for cameras computed before the first layout)."""
        f = self.widget3d.frame
        return max(f.width, 64), max(f.height, 64)

    # --- camera ----------------------------------------------------------------------------------
    def look(self, cam: views.Camera) -> None:
        centre = cam.eye + cam.forward * 1.0
        self.widget3d.look_at(centre.astype(np.float32), cam.eye.astype(np.float32), cam.up.astype(np.float32))

    def fly_to(self, goal: views.Camera, goal_centre: np.ndarray, steps: int = 12, seconds: float = 0.4) -> None:
        """Animate the camera to `goal`, looking at `goal_centre` (posting look-ats from a timer thread)."""
        m = np.asarray(self.scene.camera.get_model_matrix(), np.float64)  # OpenGL: looks along -z
        eye0, fwd0, up0 = m[:3, 3], -m[:3, 2], m[:3, 1]
        goal_centre = np.asarray(goal_centre, np.float64)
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

    # --- picking ---------------------------------------------------------------------------------
    def depth_pick(self, x: int, y: int, on_miss: Callable[[], None],
                   on_hit: Callable[[np.ndarray, int, int], None]) -> None:
        """The world position drawn nearest view pixel (x, y): `on_hit(world xyz, hit x, hit y)` from the
        depth callback, or `on_miss()` on the GUI thread when only background lies within PICK_RADIUS_PX."""
        f = self.widget3d.frame

        def on_depth(depth_image) -> None:
            depth = np.asarray(depth_image)
            r = PICK_RADIUS_PX
            x0, x1 = max(0, x - r), min(depth.shape[1], x + r + 1)
            y0, y1 = max(0, y - r), min(depth.shape[0], y + r + 1)
            win = depth[y0:y1, x0:x1]
            if win.size == 0 or float(win.min()) >= 1.0:  # clicked on the background
                self.app.post_to_main_thread(self.window, on_miss)
                return
            # the drawn pixel nearest the click (a sparse cloud has gaps between its points), frontmost on ties
            yy, xx = np.mgrid[y0:y1, x0:x1]
            cost = np.where(win < 1.0, (xx - x) ** 2 + (yy - y) ** 2 + win, np.inf)
            k = np.unravel_index(int(np.argmin(cost)), win.shape)
            hx, hy, d = int(xx[k]), int(yy[k]), float(win[k])
            on_hit(np.asarray(self.scene.camera.unproject(hx, hy, d, f.width, f.height)), hx, hy)

        self.scene.scene.render_to_depth_image(on_depth)

"""The 3D view's content: the cloud (a tensor point cloud updated in place), the grasp-target glyphs,
the camera (look-at, animated flights) and depth picking (render_to_depth_image + unproject)."""
from __future__ import annotations

import threading
import time
from typing import Callable

import numpy as np

from ..render import views
from ..render.colors import srgb_to_linear
from ..render.geometry import material

CLOUD = "cloud"
PICK_RADIUS_PX = 8  # Ctrl-click: take the drawn point nearest the cursor within this many pixels


class CloudView:
    def __init__(self, app, window, widget3d):
        import open3d as o3d

        self.o3d, self.app, self.window, self.widget3d = o3d, app, window, widget3d
        self.rendering = o3d.visualization.rendering
        self.geom = None       # the displayed tensor point cloud
        self._n_targets = 0
        self._fly_gen = 0

    @property
    def scene(self):
        return self.widget3d.scene

    def show_cloud(self, geom, cam: views.Camera, point_size: float) -> None:
        """Replace everything shown by `geom` (colours already set), seen from `cam`."""
        self.scene.clear_geometry()
        self._n_targets = 0
        self.geom = geom
        self.scene.add_geometry(CLOUD, geom, material(point_size=point_size))
        self.widget3d.setup_camera(50.0, self.scene.bounding_box, self.scene.bounding_box.get_center())
        self.look(cam)

    def clear(self) -> None:
        self.scene.clear_geometry()
        self.geom = None  # free the cloud's tensors before Open3D's exit-time leak check

    def set_point_size(self, size: float) -> None:
        self.scene.modify_geometry_material(CLOUD, material(point_size=size))

    def set_colours(self, colours_u8: np.ndarray) -> None:
        """Per-point display colours (N,3) uint8, sRGB."""
        self.geom.point.colors = self.o3d.core.Tensor(srgb_to_linear(colours_u8))
        self.scene.scene.update_geometry(CLOUD, self.geom, self.rendering.Scene.UPDATE_COLORS_FLAG)

    def colours_linear(self) -> np.ndarray:
        """The colours the cloud is drawn with (N,3) float, linear."""
        return np.asarray(self.geom.point.colors.numpy())

    def show_targets(self, meshes: list) -> None:
        for i in range(self._n_targets):
            self.scene.remove_geometry(f"target{i}")
        for i, m in enumerate(meshes):
            self.scene.add_geometry(f"target{i}", m, material())
        self._n_targets = len(meshes)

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

"""The GUI's exports of the current answer (region PLY, targets JSON) and its screenshots, as the Controller's
methods (it inherits them): `model`, `view`, `app`, `status` and `guard` are the controller's."""
from __future__ import annotations

import dataclasses
import threading
import time
from pathlib import Path
from typing import Callable

import numpy as np

from ..errors import OvafError
from ..render.colors import selected_indices
from . import screen


class Exports:
    def result_now(self):
        """The current answer, with a manual threshold applied to its selection."""
        if self.model.answer is None:
            raise OvafError("nothing to export yet: run an instruction first")
        r = self.model.answer.result
        thr = self._threshold()
        if thr is None:
            return r
        return dataclasses.replace(r, threshold=float(thr), selected=selected_indices(r, thr), mode="manual")

    def export_region(self, path: str | Path) -> Path:
        from ..query.export import write_region_ply
        out = write_region_ply(Path(path), self.model.store, self.result_now(), force=True)
        self.status(f"Wrote {out}")
        return out

    def export_targets(self, path: str | Path) -> Path:
        from ..query.export import write_targets_json
        out = write_targets_json(Path(path), [self.result_now()], self.model.store, force=True)
        self.status(f"Wrote {out}")
        return out

    def save_screenshot(self, path: str | Path, on_done: Callable[[Path], None] | None = None) -> None:
        """Save the window as PNG once pending frames are drawn (a few redraws are posted first)."""
        path, window = Path(path), self.view.window

        def grab() -> None:
            screen.capture(self.app, window, self.view.widget3d, lambda img, cam: self.guard(finish)(img, cam),
                           self.view.inset3d)

        def finish(img: np.ndarray, camera: dict) -> None:
            from ..render.offscreen import write_png
            self.last_screenshot_camera = camera
            out = write_png(path, np.ascontiguousarray(img[..., :3]), force=True)
            self.status(f"Wrote {out}")
            if on_done:
                on_done(out)

        def redraws() -> None:
            for _ in range(12):
                self.app.post_to_main_thread(window, window.post_redraw)
                time.sleep(0.08)
            self.app.post_to_main_thread(window, self.guard(grab))
        threading.Thread(target=redraws, daemon=True).start()

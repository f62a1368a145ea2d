"""The window and its panels: the 3D view, the side panel (one builder per section), the File menu and
the file dialogs. Widgets call the controller's handlers; the controller pushes state back through the
`show_*` methods. Every action of the menu and the buttons is defined once, in ACTIONS.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Callable

import numpy as np

from ..render.colors import BACKGROUND_O3D
from ..render.layout import inset_box
from .histogram import histogram_image
from .settings import (COLOR_LABELS, COLOR_MODES, TARGET_LABELS, TARGET_STYLES, THRESHOLD_LABELS, THRESHOLD_MODES,
                       Settings)

WINDOW_TITLE = "ovaf: open-vocabulary affordance fields"
PICK_LINES, STATUS_LINES = 6, 4


@dataclass(frozen=True)
class Action:
    handler: str            # the controller's method it calls (no arguments)
    menu: str               # its File menu item
    button: str | None      # its panel button (None: menu only)
    row: str                # the panel row of its button: "export" or "open"


ACTIONS = (
    Action("ask_open_scene", "Open scene...", "Open scene...", "open"),
    Action("ask_open_field", "Open field...", "Open field...", "open"),
    Action("ask_export_region", "Export region PLY...", "Region PLY...", "export"),
    Action("ask_export_targets", "Export targets JSON...", "Targets JSON...", "export"),
    Action("ask_screenshot", "Save screenshot...", "Screenshot...", "export"),
    Action("quit", "Quit", None, "export"),
)


class MainWindow:
    """The Open3D window. `handler` (the controller) provides the widget callbacks, `guard` (wraps an
    action so its errors reach the status line) and the ACTIONS' methods."""

    def __init__(self, app, handler, size: tuple[int, int]):
        import open3d as o3d

        self.o3d, self.app, self.handler = o3d, app, handler
        self.gui = gui = o3d.visualization.gui
        self.window = w = app.create_window(WINDOW_TITLE, *size)
        self.em = em = w.theme.font_size
        self.widget3d = gui.SceneWidget()
        self.widget3d.scene = o3d.visualization.rendering.Open3DScene(w.renderer)
        self.widget3d.scene.set_background(list(BACKGROUND_O3D))
        self.widget3d.set_on_mouse(handler.on_mouse)
        self.inset3d = gui.SceneWidget()  # the close-up of an answer (view3d.CloudView.show_context)
        self.inset3d.scene = o3d.visualization.rendering.Open3DScene(w.renderer)
        self.inset3d.scene.set_background([c + 0.04 for c in BACKGROUND_O3D[:3]] + [1.0])  # set off from the view
        self.inset3d.visible = False
        self.panel = gui.ScrollableVert(0.4 * em, gui.Margins(0.8 * em, 0.8 * em, 0.8 * em, 0.8 * em))
        for section in (self._instruction_section, self._threshold_section, self._display_section,
                        self._regions_section, self._histogram_section, self._actions_section, self._pick_section):
            section(self.panel)
        w.add_child(self.widget3d)
        w.add_child(self.inset3d)  # after the main view: drawn over it
        w.add_child(self.panel)
        w.set_on_layout(self._on_layout)
        w.set_on_close(handler.on_close)
        self._build_menu()
        self._on_layout(None)  # frames known now: the first load frames the camera for the real view size

    # --- panel sections ----------------------------------------------------------------------------
    def _instruction_section(self, panel) -> None:
        gui, h = self.gui, self.handler
        panel.add_child(gui.Label("Instruction (Enter runs it)"))
        self.instruction = gui.TextEdit()
        self.instruction.placeholder_text = "e.g. open the drawer"
        self.instruction.set_on_value_changed(h.on_instruction)
        panel.add_child(self.instruction)
        row = gui.Horiz(0.4 * self.em)
        run = gui.Button("Run")
        run.set_on_clicked(lambda: h.on_instruction(self.instruction.text_value))
        clear = gui.Button("Clear")
        clear.set_on_clicked(h.on_clear)
        row.add_child(run)
        row.add_child(clear)
        row.add_stretch()
        panel.add_child(row)

    def _threshold_section(self, panel) -> None:
        gui, h = self.gui, self.handler
        panel.add_child(gui.Label("Threshold"))
        self.threshold_mode = gui.RadioButton(gui.RadioButton.VERT)
        self.threshold_mode.set_items([THRESHOLD_LABELS[m] for m in THRESHOLD_MODES])
        self.threshold_mode.set_on_selection_changed(h.on_threshold_mode)
        panel.add_child(self.threshold_mode)
        self.threshold_slider = gui.Slider(gui.Slider.DOUBLE)
        self.threshold_slider.set_limits(-1.0, 1.0)
        self.threshold_slider.set_on_value_changed(h.on_threshold_value)
        panel.add_child(self.threshold_slider)

    def _display_section(self, panel) -> None:
        gui, h = self.gui, self.handler
        grid = gui.VGrid(2, 0.4 * self.em)
        self.color_combo = _labelled_combo(gui, grid, "Colours", [COLOR_LABELS[m] for m in COLOR_MODES],
                                           h.on_color_mode)
        self.target_combo = _labelled_combo(gui, grid, "Grasp targets", [TARGET_LABELS[s] for s in TARGET_STYLES],
                                            h.on_target_style)
        grid.add_child(gui.Label("Point size"))
        self.point_slider = gui.Slider(gui.Slider.INT)
        self.point_slider.set_limits(1, 10)
        self.point_slider.set_on_value_changed(h.on_point_size)
        grid.add_child(self.point_slider)
        panel.add_child(grid)

    def _regions_section(self, panel) -> None:
        gui = self.gui
        panel.add_child(gui.Label("Regions (click one to fly there)"))
        self.regions = gui.ListView()
        self.regions.set_max_visible_items(6)
        self.regions.set_on_selection_changed(self.handler.on_region_selected)
        panel.add_child(self.regions)

    def _histogram_section(self, panel) -> None:
        panel.add_child(self.gui.Label("Similarity histogram"))
        self.histogram = self.gui.ImageWidget(self.o3d.geometry.Image(histogram_image(None, None)))
        panel.add_child(self.histogram)

    def _actions_section(self, panel) -> None:
        gui = self.gui
        rows = {"export": gui.Horiz(0.3 * self.em), "open": gui.Horiz(0.3 * self.em)}
        for a in ACTIONS:
            if a.button is not None:
                b = gui.Button(a.button)
                b.set_on_clicked(self.handler.guard(getattr(self.handler, a.handler)))
                rows[a.row].add_child(b)
        panel.add_child(gui.Label("Export"))
        panel.add_child(rows["export"])
        panel.add_child(rows["open"])

    def _pick_section(self, panel) -> None:
        gui = self.gui
        panel.add_child(gui.Label("Ctrl-click a point: what does it afford?"))
        self.pick_label = gui.Label(_lines("(none yet)", PICK_LINES))  # fixed height: labels keep their first size
        panel.add_child(self.pick_label)
        self.status = gui.Label(_lines("", STATUS_LINES))
        panel.add_child(self.status)

    def _build_menu(self) -> None:
        gui = self.gui
        if self.app.menubar is None:
            file_menu = gui.Menu()
            for i, a in enumerate(ACTIONS, 1):
                if a.handler == "quit":
                    file_menu.add_separator()
                file_menu.add_item(a.menu, i)
            menubar = gui.Menu()
            menubar.add_menu("File", file_menu)
            self.app.menubar = menubar
        for i, a in enumerate(ACTIONS, 1):
            self.window.set_on_menu_item_activated(i, self.handler.guard(getattr(self.handler, a.handler)))

    def _on_layout(self, ctx) -> None:
        r = self.window.content_rect
        width = min(int(24 * self.em), r.width // 2)
        self.widget3d.frame = f = self.gui.Rect(r.x, r.y, r.width - width, r.height)
        x0, y0, x1, y1 = inset_box(f.width, f.height)  # where `render` puts its close-up
        self.inset3d.frame = self.gui.Rect(f.x + x0, f.y + y0, x1 - x0, y1 - y0)
        self.panel.frame = self.gui.Rect(r.get_right() - width, r.y, width, r.height)

    # --- what the controller shows -------------------------------------------------------------------
    def show_settings(self, s: Settings, score_range: tuple[float, float] | None) -> None:
        """Widgets to `s` (the controller keeps their callbacks from re-entering meanwhile)."""
        self.color_combo.selected_index = COLOR_MODES.index(s.color_mode)
        self.target_combo.selected_index = TARGET_STYLES.index(s.target_style)
        self.threshold_mode.selected_index = THRESHOLD_MODES.index(s.threshold_mode)
        if score_range is not None:
            self.threshold_slider.set_limits(score_range[0], score_range[1] + 1e-6)
        self.threshold_slider.enabled = s.threshold_mode == "manual"
        self.threshold_slider.double_value = s.manual_threshold
        self.point_slider.int_value = s.point_size

    def show_histogram(self, scores: np.ndarray | None, threshold: float | None) -> None:
        img = histogram_image(scores, threshold, width=int(21 * self.em), height=int(8 * self.em))
        self.histogram.update_image(self.o3d.geometry.Image(np.ascontiguousarray(img)))

    def show_regions(self, items: list[str]) -> None:
        self.regions.set_items(items or ["(no region)"])

    def show_pick(self, text: str) -> None:
        self.pick_label.text = _lines(text, PICK_LINES)
        self.window.post_redraw()

    def show_status(self, text: str) -> None:
        self.status.text = _lines(_wrap(text, 46), STATUS_LINES)
        self.window.set_needs_layout()

    # --- dialogs -------------------------------------------------------------------------------------
    def ask_save(self, title: str, ext: str, action: Callable[[str], Any]) -> None:
        """A save dialog; `action(path)` (with `ext` appended if missing) runs guarded."""
        gui = self.gui
        dlg = gui.FileDialog(gui.FileDialog.SAVE, title, self.window.theme)
        dlg.add_filter(ext, f"{ext[1:].upper()} files ({ext})")
        dlg.set_on_cancel(self.window.close_dialog)

        def done(path: str) -> None:
            self.window.close_dialog()
            p = path if path.lower().endswith(ext) else path + ext
            self.handler.guard(lambda: action(p))()
        dlg.set_on_done(done)
        self.window.show_dialog(dlg)

    def ask_open(self, title: str, on_path: Callable[[str], None], ext: str | None = None,
                 description: str = "") -> None:
        """An open dialog: a folder without `ext`, else a file with that extension."""
        gui = self.gui
        kind = gui.FileDialog.OPEN_DIR if ext is None else gui.FileDialog.OPEN
        dlg = gui.FileDialog(kind, title, self.window.theme)
        if ext is not None:
            dlg.add_filter(ext, description)
        dlg.set_on_cancel(self.window.close_dialog)

        def done(path: str) -> None:
            self.window.close_dialog()
            on_path(path)
        dlg.set_on_done(done)
        self.window.show_dialog(dlg)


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

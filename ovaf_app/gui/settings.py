"""The GUI's settings state, apart from the widgets (Open3D's vis_gui.py pattern).

The window reads this object in one `apply_settings()` function that pushes it to the widgets and the
3D scene; widget callbacks only change fields here and call that function.
"""
from __future__ import annotations

from dataclasses import dataclass

from ..render import colors, geometry

# The renderer's registries (one definition each); their help texts are the widgets' labels.
COLOR_MODES = colors.COLOR_MODES.names()
COLOR_LABELS = {m: colors.COLOR_MODES.help(m) for m in COLOR_MODES}
THRESHOLD_MODES = ("auto", "manual")
DISPLAY_POINTS = 1_000_000  # the most points the GUI draws of a cloud by default
MIN_DISPLAY_POINTS = 1_000
THRESHOLD_LABELS = {"auto": "Automatic (histogram)", "manual": "Manual"}
TARGET_STYLES = geometry.TARGET_STYLES.names()
TARGET_LABELS = {s: geometry.TARGET_STYLES.help(s) for s in TARGET_STYLES}


@dataclass
class Settings:
    color_mode: str = "highlight"
    threshold_mode: str = "auto"
    manual_threshold: float = 0.5
    target_style: str = "arrows"
    point_size: int = 3
    follow_answer: bool = True   # a new answer flies the camera to its close-up
    inset: bool = True           # highlight mode: the room's overview with the answer marked in an inset
    #                              (`gui --no-inset` turns it off)
    display_points: int = DISPLAY_POINTS  # a bigger cloud is drawn at a level of detail of this many points,
    #                              its highlight at full resolution (`gui --display-points`; read when a scene opens)

    def threshold_override(self) -> float | None:
        """The threshold to apply over the query's own (None = the query's automatic one)."""
        return self.manual_threshold if self.threshold_mode == "manual" else None

    def validate(self) -> None:
        if self.color_mode not in COLOR_MODES:
            raise ValueError(f"colour mode {self.color_mode!r} not in {COLOR_MODES}")
        if self.threshold_mode not in THRESHOLD_MODES:
            raise ValueError(f"threshold mode {self.threshold_mode!r} not in {THRESHOLD_MODES}")
        if self.target_style not in TARGET_STYLES:
            raise ValueError(f"target style {self.target_style!r} not in {TARGET_STYLES}")
        if int(self.display_points) < MIN_DISPLAY_POINTS:
            raise ValueError(f"display points {self.display_points} below {MIN_DISPLAY_POINTS:,}")
        self.point_size = int(min(max(self.point_size, 1), 10))

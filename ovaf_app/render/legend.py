"""The legend drawn onto a rendered image: query, threshold, top regions with scores (cv2, after rendering)."""
from __future__ import annotations

import textwrap
import unicodedata

import cv2
import numpy as np

from ..query.result import QueryResult
from .colors import heatmap


def ascii_text(text: str) -> str:
    """cv2's Hershey fonts are ASCII only: strip accents, replace the rest."""
    t = unicodedata.normalize("NFKD", text).encode("ascii", "ignore").decode("ascii")
    return "".join(c if 32 <= ord(c) < 127 else "?" for c in t)


def legend_lines(result: QueryResult | None, num_points: int, scene_name: str, mode: str,
                 threshold: float | None = None, max_regions: int = 3) -> list[str]:
    """The legend's text, one entry per line (also shown by the GUI's status)."""
    if result is None:
        return [f"{scene_name}: {num_points:,} points"]
    lines = [f'"{ln}"' if i == 0 and len(ln) == len(result.query) else ln
             for i, ln in enumerate(textwrap.wrap(ascii_text(result.query), 56)[:2])]
    thr = result.threshold if threshold is None else threshold
    n_sel = len(result.selected) if threshold is None else int((result.scores >= threshold).sum())
    how = result.mode if threshold is None else "manual"
    lines.append(f"threshold {thr:.3f} ({how}): {n_sel:,} of {num_points:,} points")
    for rank, reg in enumerate(result.regions[:max_regions], 1):
        name = " ".join(x for x in (reg.part, reg.target.affordance if reg.target is not None else "") if x)
        extra = f"  {ascii_text(name)}" if name else ""
        lines.append(f"#{rank}  score {reg.score:.3f}  {len(reg.point_indices):,} pts{extra}")
    if not result.regions:
        lines.append("no region above the threshold")
    return lines


def draw_legend(img: np.ndarray, lines: list[str], mode: str = "highlight",
                score_range: tuple[float, float] | None = None) -> np.ndarray:
    """Draw a translucent box with `lines` at the top-left of an RGB image (in place; returns it)."""
    h, w = img.shape[:2]
    scale = max(0.4, 0.55 * h / 720)
    thick = 1 if h < 900 else 2
    font = cv2.FONT_HERSHEY_SIMPLEX
    line_h = int(30 * scale / 0.55 * 0.75) + 4
    sizes = [cv2.getTextSize(t, font, scale, thick)[0][0] for t in lines]
    bar_h = line_h if mode == "heatmap" and score_range else 0
    box_w = min(w - 8, max(sizes + [int(200 * scale / 0.55)]) + 24)
    box_h = line_h * len(lines) + 14 + bar_h
    x0, y0 = 8, 8
    roi = img[y0:y0 + box_h, x0:x0 + box_w]
    roi[:] = (roi.astype(np.float32) * 0.3 + np.array([10, 10, 14], np.float32) * 0.7).astype(np.uint8)
    y = y0 + line_h
    for i, t in enumerate(lines):
        colour = (255, 255, 255) if i == 0 else (215, 215, 215)
        cv2.putText(img, t, (x0 + 12, y), font, scale, colour, thick, cv2.LINE_AA)
        y += line_h
    if bar_h:  # "lo [colour bar] hi" on one extra line
        lo, hi = score_range
        small = scale * 0.8
        lo_t, hi_t = f"{lo:.2f}", f"{hi:.2f}"
        lo_w = cv2.getTextSize(lo_t, font, small, thick)[0][0]
        hi_w = cv2.getTextSize(hi_t, font, small, thick)[0][0]
        bx0, bx1 = x0 + 12 + lo_w + 8, x0 + box_w - 12 - hi_w - 8
        if bx1 > bx0:
            bar = heatmap(np.linspace(0, 1, bx1 - bx0, dtype=np.float32), 0.0, 1.0)
            img[y - int(line_h * 0.6):y - int(line_h * 0.15), bx0:bx1] = bar[None]
        cv2.putText(img, lo_t, (x0 + 12, y), font, small, (215, 215, 215), thick, cv2.LINE_AA)
        cv2.putText(img, hi_t, (bx1 + 8, y), font, small, (215, 215, 215), thick, cv2.LINE_AA)
    return img


"""Headless rendering (EGL, no display): size, content, where the highlight lands, views, EGL failure, CLI."""
from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest

from ovaf_app.errors import OvafError
from ovaf_app.query.result import GraspTarget, QueryResult, Region
from ovaf_app.render import offscreen, testscene
from ovaf_app.render.colors import TARGET_RGB, highlight_pixel_mask
from ovaf_app.scene.store import SceneStore

ROOT = Path(__file__).resolve().parents[1]
KNOB = 3  # testscene part id of the drawer knob


_BUILT: dict[str, object] = {}  # shared with test_gui.py (which imports these fixtures): build once per run


@pytest.fixture(scope="session")
def tabletop(tmp_path_factory) -> SceneStore:
    if "scene" not in _BUILT:
        _BUILT["scene"] = SceneStore(testscene.make_scene(tmp_path_factory.mktemp("render") / "tabletop", n_points=20000))
    return _BUILT["scene"]


@pytest.fixture(scope="session")
def tabletop_field(tabletop) -> Path:
    """A feature cache (Sentence-BERT embeddings of the part descriptions) beside a placeholder .ovaf."""
    if "field" not in _BUILT:
        _BUILT["field"] = testscene.make_field(tabletop, tabletop.path.parent / "tabletop.ovaf")
    return _BUILT["field"]


def part_result(store: SceneStore, part: int, with_target: bool = False) -> QueryResult:
    """A QueryResult built by hand: the ground-truth points of `part` selected, as one region."""
    ids = store.gt_part_ids()
    xyz, nrm = store.cloud().xyz, store.cloud().normals
    idx = np.flatnonzero(ids == part)
    scores = np.where(ids == part, 0.9, 0.2).astype(np.float32)
    target = None
    if with_target:
        pos = xyz[idx].mean(axis=0)
        approach = -nrm[idx].mean(axis=0)
        approach /= np.linalg.norm(approach)
        target = GraspTarget(pos, approach, np.zeros((4, 4)), np.array([0, 0, 0, 1.0]), 0.03, 0.9, "pull",
                             "hook_pull", 0)
    region = Region(idx, float(scores[idx].sum()), xyz[idx].mean(axis=0), np.ptp(xyz[idx], axis=0), target)
    return QueryResult("open the drawer", scores, 0.5, idx, [region])


def projected_mask(uv: np.ndarray, ok: np.ndarray, shape: tuple[int, int], grow: int) -> np.ndarray:
    mask = np.zeros(shape, np.uint8)
    pix = np.rint(uv[ok]).astype(int)
    mask[pix[:, 1], pix[:, 0]] = 1
    return cv2.dilate(mask, np.ones((2 * grow + 1, 2 * grow + 1), np.uint8)).astype(bool)


def test_auto_view_highlight_falls_where_the_target_part_projects(tabletop):
    res = part_result(tabletop, KNOB)
    img, cam = offscreen.render_image(tabletop, res, 640, 480, view="auto", targets="none")
    assert img.shape == (480, 640, 3) and img.dtype == np.uint8
    assert img.std() > 10, "image is blank"
    hl = highlight_pixel_mask(img)
    gt = tabletop.cloud().xyz[tabletop.gt_part_ids() == KNOB]
    uv, z, ok = offscreen.project_points(tabletop, gt, res, 640, 480, view="auto")
    assert ok.all(), "auto view must frame the whole answer"
    # The answer is framed: large on screen, near the middle.
    assert hl.sum() > 0.003 * hl.size
    ys, xs = np.nonzero(hl)
    assert np.hypot(xs.mean() - 320, ys.mean() - 240) < 80
    # Every highlighted pixel lies on the ground-truth part's projection (points are drawn a few px wide),
    # and the projection is covered by the highlight (nothing in front of the knob hides it).
    near = projected_mask(uv, ok, hl.shape, grow=int(offscreen.default_point_size(480)) + 2)
    assert hl[near].sum() / hl.sum() > 0.98
    assert np.hypot(xs.mean() - uv[:, 0].mean(), ys.mean() - uv[:, 1].mean()) < 6
    covered = projected_mask(uv, ok, hl.shape, grow=0)
    hl_grown = cv2.dilate(hl.astype(np.uint8), np.ones((5, 5), np.uint8)).astype(bool)
    assert hl_grown[covered].mean() > 0.9


def test_views_sizes_and_frame_camera_projection(tabletop):
    res = part_result(tabletop, KNOB)
    gt = tabletop.cloud().xyz[tabletop.gt_part_ids() == KNOB]
    for view, (w, h) in [("front", (320, 240)), ("top", (300, 300)), ("cam1", (400, 300))]:
        img, _ = offscreen.render_image(tabletop, res, w, h, view=view, targets="none", legend=False)
        assert img.shape == (h, w, 3) and img.std() > 10, view
        hl = highlight_pixel_mask(img)
        uv, _, ok = offscreen.project_points(tabletop, gt, res, w, h, view=view)
        assert ok.all() and hl.sum() > 0, view
        near = projected_mask(uv, ok, hl.shape, grow=int(offscreen.default_point_size(h)) + 2)
        assert hl[near].sum() / hl.sum() > 0.95, view
    with pytest.raises(OvafError, match="view 'nope'"):
        offscreen.render_image(tabletop, res, 64, 64, view="nope")


def test_heatmap_legend_and_arrow_target(tabletop, tmp_path):
    res = part_result(tabletop, KNOB, with_target=True)
    out = offscreen.render_scene(tabletop, tmp_path / "h.png", res, 480, 360, view="auto", mode="heatmap")
    img = cv2.cvtColor(cv2.imread(str(out)), cv2.COLOR_BGR2RGB)
    assert img.shape == (360, 480, 3)
    cyan = np.all(np.abs(img.astype(int) - TARGET_RGB.astype(int)) < 40, axis=2)
    assert cyan.sum() > 30, "grasp-target arrow not drawn"
    # The arrow ends at the contact point: some cyan pixels are close to its projection.
    uv, _, _ = offscreen.project_points(tabletop, res.targets[0].position[None], res, 480, 360)
    ys, xs = np.nonzero(cyan)
    assert np.min(np.hypot(xs - uv[0, 0], ys - uv[0, 1])) < 8
    assert img[:40, :200].mean() != pytest.approx(img[-40:, -200:].mean(), abs=1)  # legend box drawn
    with pytest.raises(OvafError, match="already exists"):
        offscreen.render_scene(tabletop, out, res, 64, 64, force=False)


@pytest.mark.parametrize("with_query", [False, True])
def test_broken_egl_gives_one_line_error(tabletop, tabletop_field, tmp_path, with_query):
    """The probe runs beside the query; its failure still ends the command in one line with nothing written."""
    env = {**os.environ, "__EGL_VENDOR_LIBRARY_FILENAMES": "/nonexistent/egl_vendor.json", "EGL_PLATFORM": "surfaceless"}
    cmd = [sys.executable, "app.py", "render", str(tabletop.path), "--out", str(tmp_path / "x.png")]
    if with_query:
        cmd += ["--field", str(tabletop_field), "--text", "open the drawer", "--rerun", str(tmp_path / "r.rrd")]
    proc = subprocess.run(cmd, cwd=ROOT, env=env, capture_output=True, text=True, timeout=120)
    assert proc.returncode == 2, proc.stderr
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and "headless rendering unavailable" in lines[0] and "Traceback" not in proc.stderr
    assert not (tmp_path / "x.png").exists() and not list(tmp_path.iterdir())


def test_cli_render_answers_a_query(tabletop, tabletop_field, tmp_path):
    out = tmp_path / "drawer.png"
    cmd = [sys.executable, "app.py", "render", str(tabletop.path), "--field", str(tabletop_field), "--text",
           "open the drawer", "--out", str(out), "--width", "320", "--height", "240", "--rerun", str(tmp_path / "r.rrd"),
           "--layout", "single"]  # the close-up alone (the default inset layout: test_render_context.py)
    proc = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-2000:]
    img = cv2.imread(str(out))
    assert img.shape == (240, 320, 3)
    assert highlight_pixel_mask(img[..., ::-1]).sum() > 100
    assert (tmp_path / "r.rrd").stat().st_size > 1000
    again = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert again.returncode == 2 and "already exists" in again.stderr

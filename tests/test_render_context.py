"""Answers in context: the highlight over the scene's own (dimmed) colours, the overview + close-up inset layout,
region labels, and the two-finger gripper glyph."""
from __future__ import annotations

import numpy as np
import pytest

from ovaf_app.query.result import GraspTarget
from ovaf_app.render import layout, offscreen
from ovaf_app.render.colors import HIGHLIGHT_RGB, TARGET_RGB, dimmed, highlight_pixel_mask, point_colors
from ovaf_app.render.geometry import target_meshes
from ovaf_app.render.gripper import FINGER_THICKNESS
from test_render import KNOB, part_result, tabletop, tabletop_field  # noqa: F401  (shared session fixtures)


def test_dimmed_context_keeps_the_scene_colours_and_never_looks_like_the_highlight():
    grid = np.stack(np.meshgrid(*[np.arange(0, 256, 15)] * 3, indexing="ij"), -1).reshape(-1, 3).astype(np.uint8)
    d = dimmed(grid)
    assert not highlight_pixel_mask(d[None]).any()
    assert (d.astype(int).sum(1) <= grid.astype(int).sum(1) + 3 * 40).all()
    # Hue survives: saturated colours keep their dominant channel (grey would lose it), and are not grey.
    for c in ([200, 40, 40], [40, 180, 40], [40, 40, 200], [220, 200, 30]):
        out = dimmed(np.array([c], np.uint8))[0].astype(int)
        assert int(np.argmax(out)) == int(np.argmax(c)) and out.max() - out.min() >= 25, (c, out)
    rgb = np.array([[200, 40, 40], [40, 40, 200]], np.uint8)
    from ovaf_app.query.result import QueryResult

    res = QueryResult("q", np.array([0.9, 0.1], np.float32), 0.5, np.array([0]), [])
    cols = point_colors(rgb, res, "highlight")
    assert (cols[0] == HIGHLIGHT_RGB).all() and (cols[1] == dimmed(rgb[1:2])[0]).all()


def test_gripper_glyph_is_to_scale_at_the_target_pose(tabletop):
    res = part_result(tabletop, KNOB, with_target=True)
    t = res.targets[0]
    # part_result's target has no pose: the glyph rebuilds it from position + approach.
    outline = target_meshes(res, "gripper")[0]   # the four boxes' edges
    v = np.asarray(outline.points)
    assert len(v) == 32 and len(outline.lines) == 48
    from ovaf_app.render.geometry import _pose

    pose = _pose(t)
    local = (v - pose[:3, 3]) @ pose[:3, :3]
    tips = local[local[:, 2] > 0]           # only the fingers reach past the contact
    assert len(tips) == 8
    assert np.abs(tips[:, 0]).min() == pytest.approx(t.width / 2, abs=1e-6)
    assert np.abs(tips[:, 0]).max() == pytest.approx(t.width / 2 + FINGER_THICKNESS, abs=1e-6)
    np.testing.assert_allclose(pose[:3, 2], t.approach / np.linalg.norm(t.approach), atol=1e-9)


def test_inset_layout_overview_marks_the_answer_and_the_close_up_shows_it(tabletop):
    res = part_result(tabletop, KNOB, with_target=True)
    res.regions[0].target = GraspTarget(**{**res.targets[0].__dict__, "affordance": "pull",
                                           "scenefun3d_label": "hook_pull"})
    w, h = 640, 360
    img, cam = offscreen.render_image(tabletop, res, w, h, view="auto", targets="gripper", layout="inset")
    single, close_cam = offscreen.render_image(tabletop, res, w, h, view="auto", targets="none", legend=False)
    front = offscreen.choose_camera(tabletop, "front", w, h)
    np.testing.assert_allclose(cam.extrinsic, front.extrinsic)     # the main picture is the room's overview
    x0, y0, x1, y1 = layout.inset_box(w, h)
    hl = highlight_pixel_mask(img)
    inset = np.zeros_like(hl)
    inset[y0:y1, x0:x1] = True
    # The knob is highlighted in the overview, where it projects, and large in the close-up.
    gt = tabletop.cloud().xyz[tabletop.gt_part_ids() == KNOB]
    uv, _ = front.project(gt)
    ys, xs = np.nonzero(hl & ~inset)
    assert len(xs) > 0 and np.hypot(xs.mean() - uv[:, 0].mean(), ys.mean() - uv[:, 1].mean()) < 12
    assert (hl & inset).sum() > 1.5 * (hl & ~inset).sum()   # larger in the close-up, at 0.42 of the size
    # The close-up is the auto view, scaled into the corner: its highlight sits where the single view's does.
    sy, sx = np.nonzero(highlight_pixel_mask(single))
    iy, ix = np.nonzero(hl & inset)
    k = (x1 - x0) / w
    assert np.hypot(x0 + k * sx.mean() - ix.mean(), y0 + k * sy.mean() - iy.mean()) < 10
    # A white frame around the inset and around the answer in the overview.
    white = np.all(img > 235, axis=2)
    assert white[y0 - 1, x0:x1].mean() > 0.9 and white[y0:y1, x1 - 1].mean() > 0.9
    u0, v0 = uv.min(0)
    u1, v1 = uv.max(0)
    box = white[int(v0) - 20:int(v1) + 20, int(u0) - 20:int(u1) + 20]
    assert box.sum() > 2 * (u1 - u0 + v1 - v0)
    # The gripper glyph is drawn (cyan) and the region labelled.
    cyan = np.all(np.abs(img.astype(int) - TARGET_RGB.astype(int)) < 40, axis=2)
    assert cyan.sum() > 20
    assert layout.region_label(res, 0) == "#1 pull (hook_pull)"


def test_cli_render_default_is_the_inset_layout_with_a_gripper(tabletop, tabletop_field, tmp_path):
    import subprocess
    import sys

    import cv2

    from test_render import ROOT

    out = tmp_path / "drawer.png"
    cmd = [sys.executable, "app.py", "render", str(tabletop.path), "--field", str(tabletop_field), "--text",
           "open the drawer", "--out", str(out), "--width", "640", "--height", "360"]
    proc = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-2000:]
    img = cv2.imread(str(out))[..., ::-1]
    x0, y0, x1, y1 = layout.inset_box(640, 360)
    white = np.all(img > 235, axis=2)
    assert white[y0 - 1, x0:x1].mean() > 0.9          # the close-up inset's frame
    hl = highlight_pixel_mask(img)
    assert hl[y0:y1, x0:x1].sum() > 0 and hl[:y0].sum() > 0   # the answer in the close-up and in the overview
    cyan = np.all(np.abs(img.astype(int) - TARGET_RGB.astype(int)) < 40, axis=2)
    assert cyan.sum() > 10                            # the gripper outline

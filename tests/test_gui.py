"""The GUI under Xvfb, on real geometry and a really trained field: the screenshot shows the scene where
its points project (a >1M-point synthetic cloud, the 7-Scenes kitchen when present), and an instruction
highlights the pixels where its selected points project; exports, Ctrl-click, no display."""
from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest

from conftest import REDKITCHEN
from ovaf_app.render.colors import BACKGROUND_RGB, highlight_pixel_mask
from ovaf_app.scene.ply import read_ply
from ovaf_app.scene.store import SceneStore

ROOT = Path(__file__).resolve().parents[1]
XVFB = ["xvfb-run", "-a", "-s", "-screen 0 1600x1000x24"]
FRIDGE, FRIDGE_PARTS = "open the fridge", (0, 1)  # eval.oracle: the door and its handle


def _gui_cmd(*args: str) -> list[str]:
    cmd = [sys.executable, "app.py", "--threads", "1", "gui", *args]
    if os.environ.get("DISPLAY"):
        return cmd
    if shutil.which("xvfb-run") is None or shutil.which("Xvfb") is None:
        pytest.skip("no X server can run here: DISPLAY is unset and Xvfb/xvfb-run is not installed")
    return XVFB + cmd


def _run_gui(tmp_path: Path, scene: Path, *args: str, timeout: int = 150) -> tuple[dict, np.ndarray]:
    """Run the GUI with --screenshot/--report/--quit; returns the report and the screenshot (RGB)."""
    report, shot = tmp_path / "report.json", tmp_path / "window.png"
    cmd = _gui_cmd(str(scene), *args, "--screenshot", str(shot), "--report", str(report), "--quit",
                   "--size", "1200x800", "--timeout", str(timeout - 20))
    proc = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=timeout)
    assert proc.returncode == 0, (proc.stdout + proc.stderr)[-3000:]
    rep = json.loads(report.read_text())
    assert "error" not in rep, rep
    img = cv2.imread(str(shot))
    assert img is not None and img.shape[0] >= 700 and img.shape[1] >= 1100
    return rep, img[..., ::-1].astype(np.int16)


def _project(camera: dict, xyz: np.ndarray) -> tuple[np.ndarray, tuple[int, int, int, int]]:
    """Integer screenshot pixels (M,2) of the world points that land in the 3D view, under the camera the
    GUI reported for its screenshot (OpenGL view and projection, viewport x, y, w, h in the screenshot)."""
    x0, y0, w, h = camera["viewport"]
    m = np.asarray(camera["projection"], np.float64) @ np.asarray(camera["view"], np.float64)
    p = np.c_[np.asarray(xyz, np.float64), np.ones(len(xyz))] @ m.T
    p = p[p[:, 3] > 1e-9]
    u = np.rint((p[:, 0] / p[:, 3] + 1) / 2 * w).astype(int)
    v = np.rint((1 - p[:, 1] / p[:, 3]) / 2 * h).astype(int)
    keep = (u >= 0) & (u < w) & (v >= 0) & (v < h)
    return np.stack([u[keep] + x0, v[keep] + y0], 1), (x0, y0, w, h)


def _assert_scene_shown(rep: dict, img: np.ndarray, store: SceneStore, min_cover: float = 0.05) -> None:
    """The 3D view shows the cloud where its points project, and the background everywhere far from them;
    the points cover at least `min_cover` of the view."""
    assert rep["points"] == len(store.cloud())
    px, (x0, y0, w, h) = _project(rep["screenshot_camera"], store.cloud().xyz)
    mask = np.zeros(img.shape[:2], np.uint8)
    mask[px[:, 1], px[:, 0]] = 1
    differs = np.abs(img - BACKGROUND_RGB.astype(np.int16)).max(-1) > 8
    cloud = mask.astype(bool)
    assert cloud.sum() > min_cover * w * h, "the scene covers too little of the view"
    assert differs[cloud].mean() > 0.85, f"only {differs[cloud].mean():.0%} of the cloud's pixels are drawn"
    far = np.zeros_like(cloud)
    far[y0:y0 + h, x0:x0 + w] = cv2.dilate(mask, np.ones((9, 9), np.uint8))[y0:y0 + h, x0:x0 + w] == 0
    assert (~differs[far]).mean() > 0.98, "points drawn where none project: not the reported camera"
    assert rep["first_frame_s"] > 0 and rep["first_frame_check"] in ("screen", "render")


@pytest.fixture(scope="module")
def oracle_scene(tmp_path_factory) -> SceneStore:
    from ovaf_app.eval.oracle import make_scene

    return SceneStore(make_scene(tmp_path_factory.mktemp("gui") / "oracle"))


@pytest.fixture(scope="module")
def trained_field(oracle_scene, one_torch_thread) -> Path:
    """A tiny field trained here on the oracle scene's (simulated-perception) labels."""
    from ovaf_app.pipeline import ensure_field

    return ensure_field(oracle_scene.path, oracle_scene.path.parent / "oracle-tiny.ovaf", preset="tiny",
                        progress=False)


@pytest.mark.gui
def test_gui_query_highlights_where_the_selection_projects(oracle_scene, trained_field, tmp_path):
    exports = tmp_path / "exports"
    rep, img = _run_gui(tmp_path, oracle_scene.path, "--field", str(trained_field), "--query", FRIDGE,
                        "--export", str(exports), "--targets", "none")  # no arrow hiding highlighted points
    _assert_scene_shown(rep, img, oracle_scene, min_cover=0.001)  # a sparse cloud, seen from close by
    # The window coloured exactly the selected points.
    assert rep["query"] == FRIDGE and rep["highlighted"] == rep["selected"] > 0 and rep["regions"]
    assert rep["enter_to_drawn_ms"] and rep["enter_to_drawn_ms"][0] > 0
    # The exported region PLY holds the selection; the highlight lies where those points project.
    cols = read_ply(exports / "region.ply")
    selected = np.flatnonzero(cols["highlight"])
    assert len(selected) == rep["selected"]
    px, (x0, y0, w, h) = _project(rep["screenshot_camera"], oracle_scene.cloud().xyz[selected])
    want = np.zeros(img.shape[:2], np.uint8)
    want[px[:, 1], px[:, 0]] = 1
    near = cv2.dilate(want, np.ones((5, 5), np.uint8)).astype(bool)  # point size 3, plus a pixel of rounding
    lit = np.zeros_like(near)
    lit[y0:y0 + h, x0:x0 + w] = highlight_pixel_mask(img[y0:y0 + h, x0:x0 + w])
    assert lit.sum() >= 0.5 * want.sum() > 0, (lit.sum(), want.sum())
    assert lit[near].sum() >= 0.95 * lit.sum(), "highlighted pixels away from the selected points"
    assert lit[want.astype(bool)].mean() > 0.6, "selected points drawn without the highlight"
    # The trained field found the fridge.
    xyz, best = oracle_scene.cloud().xyz, cols["region"] == 1
    assert rep["regions"][0]["points"] == best.sum()
    assert np.isin(oracle_scene.gt_part_ids()[best], FRIDGE_PARTS).mean() > 0.5
    # Ctrl-click on the best region (done programmatically) picks the point drawn under the cursor.
    pick = rep["pick"]
    assert pick["hit"] and pick["descriptions"]
    (picked,), (x0, y0, _, _) = _project(rep["screenshot_camera"], xyz[pick["index"]][None])
    assert np.abs(np.subtract(pick["hit_pixel"], pick["pixel"])).max() <= 8
    assert np.abs(picked - np.add(pick["hit_pixel"], (x0, y0))).max() <= 2, (picked, pick)
    # The targets export holds this answer's targets, each on its region.
    doc = json.loads((exports / "targets.json").read_text())
    assert [q["query"] for q in doc["queries"]] == [FRIDGE] and doc["queries"][0]["targets"]
    xyz = oracle_scene.cloud().xyz
    for t in doc["queries"][0]["targets"]:
        on = xyz[cols["region"] == t["cluster"] + 1]
        assert np.linalg.norm(on - np.asarray(t["position"]), axis=1).min() < 0.03
    export_png = cv2.imread(str(exports / "screenshot.png"))
    assert export_png is not None and export_png.shape == img.shape[:2] + (3,)


@pytest.mark.gui
def test_gui_shows_a_cloud_of_over_a_million_points(tmp_path):
    from ovaf_app.render import testscene

    store = SceneStore(testscene.make_scene(tmp_path / "dense", n_points=1_100_000))
    assert len(store.cloud()) > 1_000_000
    rep, img = _run_gui(tmp_path, store.path)
    _assert_scene_shown(rep, img, store)


@pytest.mark.gui
def test_gui_shows_the_real_kitchen(tmp_path):
    if not (REDKITCHEN / "camera-intrinsics.txt").is_file():
        pytest.skip(f"real 7-Scenes capture not present at {REDKITCHEN}")
    scene = tmp_path / "redkitchen"
    proc = subprocess.run([sys.executable, "app.py", "--threads", "1", "ingest", str(REDKITCHEN), "--out", str(scene)],
                          cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-2000:]
    rep, img = _run_gui(tmp_path, scene, timeout=240)
    _assert_scene_shown(rep, img, SceneStore(scene))


def test_gui_without_display_says_how_to_run_headless(oracle_scene):
    env = {k: v for k, v in os.environ.items() if k != "DISPLAY"}
    proc = subprocess.run([sys.executable, "app.py", "gui", str(oracle_scene.path)], cwd=ROOT, env=env,
                          capture_output=True, text=True, timeout=60)
    assert proc.returncode == 2
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and "ovaf render" in lines[0] and "xvfb-run" in lines[0]

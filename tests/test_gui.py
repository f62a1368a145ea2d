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


def _inset_mask(rep: dict, shape: tuple[int, ...]) -> np.ndarray:
    """Screenshot pixels covered by the close-up inset (none when it was not shown)."""
    out = np.zeros(shape[:2], bool)
    inset = rep["screenshot_camera"].get("inset")
    if inset:
        x0, y0, w, h = inset["viewport"]
        out[y0:y0 + h, x0:x0 + w] = True
    return out


def _assert_scene_shown(rep: dict, img: np.ndarray, store: SceneStore, min_cover: float = 0.05) -> None:
    """The 3D view shows the cloud where its points project, and the background everywhere far from them
    (outside the close-up inset); the points cover at least `min_cover` of the view."""
    assert rep["points"] == len(store.cloud())
    px, (x0, y0, w, h) = _project(rep["screenshot_camera"], store.cloud().xyz)
    mask = np.zeros(img.shape[:2], np.uint8)
    mask[px[:, 1], px[:, 0]] = 1
    mask[_inset_mask(rep, img.shape)] = 0
    differs = np.abs(img - BACKGROUND_RGB.astype(np.int16)).max(-1) > 8
    cloud = mask.astype(bool)
    assert cloud.sum() > min_cover * w * h, "the scene covers too little of the view"
    assert differs[cloud].mean() > 0.85, f"only {differs[cloud].mean():.0%} of the cloud's pixels are drawn"
    far = np.zeros_like(cloud)
    far[y0:y0 + h, x0:x0 + w] = cv2.dilate(mask, np.ones((9, 9), np.uint8))[y0:y0 + h, x0:x0 + w] == 0
    far &= ~cv2.dilate(_inset_mask(rep, img.shape).astype(np.uint8), np.ones((5, 5), np.uint8)).astype(bool)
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


def _assert_overview_inset(rep: dict, img: np.ndarray, selected_xyz: np.ndarray) -> None:
    """The inset is the room's overview with the answer marked (render's overview, the roles swapped with the
    main view's close-up): its highlight lies where the selected points project under the inset's own camera,
    and it shows the answer smaller than the main view does."""
    inset = rep["screenshot_camera"].get("inset")
    assert inset, "no overview inset on screen"
    cam = {"view": inset["view"], "projection": inset["projection"], "viewport": inset["viewport"]}
    px, (x0, y0, w, h) = _project(cam, selected_xyz)
    want = np.zeros(img.shape[:2], np.uint8)
    want[px[:, 1], px[:, 0]] = 1
    near = cv2.dilate(want, np.ones((9, 9), np.uint8)).astype(bool)
    lit = np.zeros_like(near)
    lit[y0:y0 + h, x0:x0 + w] = highlight_pixel_mask(img[y0:y0 + h, x0:x0 + w])
    assert lit.sum() > 20 and lit[near].sum() >= 0.9 * lit.sum(), (lit.sum(), lit[near].sum())
    mx, my, mw, mh = rep["screenshot_camera"]["viewport"]
    main = np.zeros_like(lit)
    main[my:my + mh, mx:mx + mw] = highlight_pixel_mask(img[my:my + mh, mx:mx + mw])
    main[y0:y0 + h, x0:x0 + w] = False
    def spread(mask: np.ndarray, area: int) -> float:  # the highlight's bounding box, as a share of the view
        ys, xs = np.nonzero(mask)
        return float(np.ptp(xs) * np.ptp(ys)) / area if len(xs) else 0.0
    share, share_main = spread(lit, w * h), spread(main, mw * mh)
    assert share_main > 1.5 * share, (share_main, share)  # the main view is the close-up
    # The overview holds the whole answer: every selected point lands inside the inset.
    assert len(px) == len(selected_xyz)


@pytest.mark.gui
def test_gui_query_highlights_where_the_selection_projects(oracle_scene, trained_field, tmp_path):
    exports = tmp_path / "exports"
    rep, img = _run_gui(tmp_path, oracle_scene.path, "--field", str(trained_field), "--query", FRIDGE,
                        "--export", str(exports), "--targets", "none")  # no arrow hiding highlighted points
    _assert_scene_shown(rep, img, oracle_scene, min_cover=0.001)  # a sparse cloud, seen from close by
    # The window coloured exactly the selected points.
    assert rep["query"] == FRIDGE and rep["highlighted"] == rep["selected"] > 0 and rep["regions"]
    # Each region is labelled in the view with its rank, part name and affordance (render's region_label).
    assert rep["regions"][0]["part"] and rep["labels"][0].startswith(f"#1 {rep['regions'][0]['part']}: ")
    assert rep["regions"][0]["affordance"] in rep["labels"][0]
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
    inset = _inset_mask(rep, img.shape)
    _assert_overview_inset(rep, img, oracle_scene.cloud().xyz[selected])
    lit &= ~inset
    want[inset] = 0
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
def test_gui_draws_a_big_cloud_at_a_level_of_detail_and_its_highlight_whole(oracle_scene, trained_field, tmp_path):
    """Above --display-points the window draws a subset of the cloud, yet every selected point highlighted where
    it projects, and Ctrl-click picks among all the scene's points."""
    from ovaf_app.query.engine import QueryEngine

    n = len(oracle_scene.cloud())
    # The overlay adds every selected point the subset lacks, up to the limit: a limit of at least the selection
    # thins none of them.
    selected = np.asarray(QueryEngine(oracle_scene, trained_field).run([FRIDGE])[0].selected)
    limit = max(1000, n // 5, len(selected))
    assert limit < n // 2
    rep, img = _run_gui(tmp_path, oracle_scene.path, "--field", str(trained_field), "--query", FRIDGE,
                        "--targets", "none", "--no-inset", "--display-points", str(limit))
    assert rep["points"] == n and 0.9 * limit <= rep["displayed_points"] <= limit < n
    assert rep["first_frame_s"] is not None, rep["first_frame_check"]  # the drawn subset is seen on screen
    assert rep["highlighted"] == rep["selected"] > 0  # the subset's share of the selection and the overlay's
    assert len(selected) == rep["selected"]  # the GUI's answer is the headless one, computed above
    sel = oracle_scene.cloud().xyz[selected]
    px, (x0, y0, w, h) = _project(rep["screenshot_camera"], sel)
    want = np.zeros(img.shape[:2], np.uint8)
    want[px[:, 1], px[:, 0]] = 1
    lit = np.zeros(img.shape[:2], bool)
    lit[y0:y0 + h, x0:x0 + w] = highlight_pixel_mask(img[y0:y0 + h, x0:x0 + w])
    assert lit[want.astype(bool)].mean() > 0.6, "selected points drawn without the highlight"
    near = cv2.dilate(want, np.ones((5, 5), np.uint8)).astype(bool)
    assert lit[near].sum() >= 0.95 * lit.sum()
    pick = rep["pick"]
    assert pick["hit"] and 0 <= pick["index"] < n
    (picked,), (x0, y0, _, _) = _project(rep["screenshot_camera"], oracle_scene.cloud().xyz[pick["index"]][None])
    assert np.abs(picked - np.add(pick["hit_pixel"], (x0, y0))).max() <= 2, (picked, pick)


def test_gui_display_points_below_the_minimum_is_one_line_exit_2(oracle_scene):
    proc = subprocess.run([sys.executable, "app.py", "gui", str(oracle_scene.path), "--display-points", "10"],
                          cwd=ROOT, capture_output=True, text=True, timeout=60)
    lines = proc.stderr.strip().splitlines()
    assert proc.returncode == 2 and len(lines) == 1 and "--display-points" in lines[0], proc.stderr


@pytest.mark.gui
def test_gui_shows_a_cloud_of_over_a_million_points(tmp_path):
    from ovaf_app.render import testscene

    store = SceneStore(testscene.make_scene(tmp_path / "dense", n_points=1_100_000))
    assert len(store.cloud()) > 1_000_000
    rep, img = _run_gui(tmp_path, store.path, "--display-points", "2000000")  # all of them drawn
    assert rep["displayed_points"] == len(store.cloud())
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


@pytest.mark.gui
@pytest.mark.filterwarnings("ignore:RRD file has no footer")  # the server, stopped, leaves no footer
def test_gui_streams_each_answer_to_a_rerun_viewer(trained_kitchen, tmp_path):
    """`gui --rerun-connect ADDR` sends each answer, in the one entity tree, to a running viewer (Rerun's own
    server saving what it receives stands in for it); the window labels the answer with its part name."""
    pytest.importorskip("rerun")
    from ovaf_app import rerun_tree as tree
    from test_handoff import _free_port, _rrd, _start_viewer, _stop_viewer, _wait_listening

    scene, field = trained_kitchen
    port, received = _free_port(), tmp_path / "viewer.rrd"
    server = _start_viewer(port, received)
    text = "take out some food from the refrigerator"
    try:
        _wait_listening(port, server)
        rep, _ = _run_gui(tmp_path, scene, "--field", str(field), "--query", text,
                          "--rerun-connect", f"127.0.0.1:{port}")
    finally:
        _stop_viewer(server, saving=received)
    assert "refrigerator" in rep["regions"][0]["part"] and rep["labels"][0].startswith("#1 ")
    got = _rrd(received)
    slug = tree.query_slug(text, 0)
    n = len(SceneStore(scene).cloud())
    assert len(got[f"/{tree.CLOUD}"]["Points3D:positions"][0]) == n
    assert len(got[f"/{tree.query_entity(slug, tree.SCORES)}"]["score"][0]) == n
    assert text in got[f"/{tree.panel_entity(slug, tree.LEGEND)}"]["TextDocument:text"][0][0]


def test_gui_rerun_connect_bad_address_is_one_line_exit_2(trained_kitchen):
    scene, field = trained_kitchen
    proc = subprocess.run([sys.executable, "app.py", "gui", str(scene), "--field", str(field), "--rerun-connect",
                           "not an address"], cwd=ROOT, capture_output=True, text=True, timeout=60)
    lines = proc.stderr.strip().splitlines()
    assert proc.returncode == 2 and len(lines) == 1 and "--rerun-connect" in lines[0], proc.stderr

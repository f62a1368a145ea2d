"""Hand-off exports of `ovaf query`: the ROS 2 bag, the glTF scene and the Rerun recording, read back with each
format's own library."""
from __future__ import annotations

import contextlib
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from ovaf_app.cli import main as cli_main
from ovaf_app.eval.oracle import make_scene, oracle_cache
from ovaf_app.field.features import features_path_for
from ovaf_app.field.io import save_header_only_field
from ovaf_app.query import export
from ovaf_app.perception.text import TextEncoder
from ovaf_app.scene.ply import read_ply
from ovaf_app.scene.store import SceneStore

TEXTS = ["pull the handle of the refrigerator", "give me the knife"]


@pytest.fixture(scope="module")
def oracle(tmp_path_factory):
    """A tiny labelled scene and a field file with its oracle feature cache beside it (as in test_query)."""
    d = tmp_path_factory.mktemp("oracle")
    store = SceneStore(make_scene(d / "scene"))
    cache = oracle_cache(store, TextEncoder.load(None), noise=0.03)
    field = save_header_only_field(d / "oracle.ovaf", {"scene_fingerprint": store.fingerprint})
    cache.save(features_path_for(field))
    return store, field


def _query(store, field, tmp_path, *extra) -> list[str]:
    argv = ["query", str(store.path), "--field", str(field)]
    for t in TEXTS:
        argv += ["--text", t]
    return argv + ["--targets", str(tmp_path / "targets.json"), "--ply", str(tmp_path / "q.ply"), *extra]


# --- ROS 2 ----------------------------------------------------------------------------------------
def test_ros2_bag_round_trip_equals_targets_json_and_region_ply(tmp_path, oracle, capsys):
    pytest.importorskip("rosbags")
    from rosbags.rosbag2 import Reader

    from ovaf_app.query import ros2

    store, field = oracle
    bag = tmp_path / "bag"
    # A low manual threshold gives several regions per query: every target, best first, must reach the bag.
    argv = _query(store, field, tmp_path, "--ros2-bag", str(bag), "--frame-id", "map", "--threshold", "0.3")
    assert cli_main(argv) == 0
    assert (bag / "metadata.yaml").is_file() and list(bag.glob("*.mcap"))
    with Reader(bag) as reader:
        assert reader.connections and {c.topic: c.msgtype for c in reader.connections} == {
            "/ovaf/query": "std_msgs/msg/String", "/ovaf/grasp_targets": "geometry_msgs/msg/PoseArray",
            "/ovaf/region": "sensor_msgs/msg/PointCloud2"}
        stamps = [t for _, t, _ in reader.messages()]
    assert stamps == sorted(stamps) and len(set(stamps)) == len(stamps)
    msgs = ros2.read_ros2_bag(bag)
    assert [m[0] for m in msgs] == ["/ovaf/query", "/ovaf/grasp_targets", "/ovaf/region"] * len(TEXTS)
    doc = json.loads((tmp_path / "targets.json").read_text())
    counts = []
    for i, text in enumerate(TEXTS):
        (_, _, q), (_, _, pa), (_, _, pc) = msgs[3 * i: 3 * i + 3]
        assert q.data == text == doc["queries"][i]["query"]
        targets = doc["queries"][i]["targets"]
        assert targets and len(pa.poses) == len(targets) and pa.header.frame_id == "map"
        for pose, t in zip(pa.poses, targets):
            p, o = pose.position, pose.orientation
            np.testing.assert_allclose([p.x, p.y, p.z], t["position"], rtol=0, atol=1e-6)
            np.testing.assert_allclose([o.x, o.y, o.z, o.w], t["quaternion_xyzw"], rtol=0, atol=1e-6)
            R = Rotation.from_quat([o.x, o.y, o.z, o.w]).as_matrix()
            np.testing.assert_allclose(R, np.array(t["pose"])[:3, :3], atol=1e-6)
            np.testing.assert_allclose(R[:, 2], t["approach"], atol=1e-6)  # z = approach, as targets.json says
        counts.append(len(targets))
        # The region cloud: same points, same order, same scores as the region PLY.
        ply = read_ply(export.region_only_path(export.per_query_path(tmp_path / "q.ply", i, text, len(TEXTS))))
        assert pc.header.frame_id == "map" and pc.height == 1 and pc.width == len(ply["x"]) > 0
        assert [f.name for f in pc.fields] == ["x", "y", "z", "score"] and all(f.datatype == 7 for f in pc.fields)
        assert pc.point_step == 16 and pc.row_step == 16 * pc.width and not pc.is_bigendian
        pts = np.frombuffer(pc.data.tobytes(), "<f4").reshape(-1, 4)
        for k, name in enumerate(["x", "y", "z", "score"]):
            np.testing.assert_array_equal(pts[:, k], np.asarray(ply[name], np.float32))
    assert min(counts) >= 2
    # A second run is refused without --force (bag untouched), replaces it with --force.
    mtime = (bag / "metadata.yaml").stat().st_mtime_ns
    assert cli_main(argv) == 2
    assert (bag / "metadata.yaml").stat().st_mtime_ns == mtime
    assert cli_main(argv + ["--force"]) == 0
    assert [m[0] for m in ros2.read_ros2_bag(bag)] == [m[0] for m in msgs]
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".")], "staged files left behind"


def test_ros2_bag_refuses_to_replace_a_folder_that_is_not_a_bag(tmp_path, oracle, capsys):
    pytest.importorskip("rosbags")
    store, field = oracle
    folder = tmp_path / "notes"
    folder.mkdir()
    (folder / "keep.txt").write_text("mine")
    rc = cli_main(_query(store, field, tmp_path, "--ros2-bag", str(folder), "--force"))
    err = capsys.readouterr().err
    assert rc == 2 and "not a rosbag2 folder" in err and len(err.strip().splitlines()) == 1
    assert (folder / "keep.txt").read_text() == "mine" and not (tmp_path / "targets.json").exists()
    rc = cli_main(_query(store, field, tmp_path, "--ros2-bag", str(tmp_path / "b"), "--frame-id", " "))
    assert rc == 2 and "--frame-id" in capsys.readouterr().err and not (tmp_path / "b").exists()


# --- glTF -----------------------------------------------------------------------------------------
def test_glb_holds_the_rendered_cloud_the_region_and_a_gripper_per_target(tmp_path, oracle):
    import trimesh

    from ovaf_app.query import gltf
    from ovaf_app.query.engine import QueryEngine
    from ovaf_app.render.colors import point_colors
    from ovaf_app.render.gripper import FINGER_DEPTH, FINGER_THICKNESS
    from ovaf_app.render.views import scene_up

    store, field = oracle
    argv = _query(store, field, tmp_path, "--glb", str(tmp_path / "a.glb"), "--threshold", "0.3")
    assert cli_main(argv) == 0
    doc = json.loads((tmp_path / "targets.json").read_text())
    results = QueryEngine(store, field).run(TEXTS, threshold=0.3)
    cloud = store.cloud()
    root = gltf.up_to_y(scene_up(store))
    np.testing.assert_allclose(root[:3, :3] @ scene_up(store), [0, 1, 0], atol=1e-9)
    for i, text in enumerate(TEXTS):
        path = export.per_query_path(tmp_path / "a.glb", i, text, len(TEXTS))
        sc = trimesh.load(path)
        assert isinstance(sc, trimesh.Scene)
        targets = doc["queries"][i]["targets"]
        names = {gltf.NODE_SCENE, gltf.NODE_REGION} | {gltf.gripper_node(t["cluster"]) for t in targets}
        assert set(sc.graph.nodes_geometry) == names and len(targets) >= 2
        sel = np.asarray(results[i].selected)
        region, rest = sc.geometry[gltf.NODE_REGION], sc.geometry[gltf.NODE_SCENE]
        assert len(region.vertices) == len(sel) and len(rest.vertices) + len(sel) == len(cloud)
        np.testing.assert_array_equal(region.vertices, cloud.xyz[sel].astype(np.float32))
        colors = point_colors(cloud.rgb, results[i], "highlight")
        np.testing.assert_array_equal(region.colors, gltf.linear_u8(colors[sel]))
        rest_idx = np.setdiff1d(np.arange(len(cloud)), sel)
        np.testing.assert_array_equal(rest.colors, gltf.linear_u8(colors[rest_idx]))
        # The stored linear colours display (sRGB-encoded) as the render's colours, to quantisation.
        shown = np.where(rest.colors[:, :3] / 255 <= 0.0031308, rest.colors[:, :3] / 255 * 12.92,
                         1.055 * (rest.colors[:, :3] / 255) ** (1 / 2.4) - 0.055) * 255
        mid = colors[rest_idx] > 60
        assert np.abs(shown - colors[rest_idx])[mid].max() <= 4
        for t in targets:
            node = gltf.gripper_node(t["cluster"])
            world_from_node, geom = sc.graph.get(node)
            np.testing.assert_allclose(np.linalg.inv(root) @ world_from_node, t["pose"], atol=1e-6)
            mesh = sc.geometry[geom]
            assert mesh.volume > 0 and len(mesh.faces) == 48   # four boxes, wound outward
            # Only the fingers reach past the contact (+z); their inner faces stand the target's width apart
            # along the closing (x) axis.
            tips = mesh.vertices[mesh.vertices[:, 2] > 0]
            assert len(tips) == 8 and tips[:, 2].max() == pytest.approx(FINGER_DEPTH, abs=1e-6)
            assert np.abs(tips[:, 0]).min() == pytest.approx(t["width"] / 2, abs=1e-6)
            assert mesh.vertices[:, 0].max() == pytest.approx(t["width"] / 2 + FINGER_THICKNESS, abs=1e-6)
    rc = cli_main(_query(store, field, tmp_path, "--glb", str(tmp_path / "a.gltf"), "--force"))
    assert rc == 2


# --- Rerun ----------------------------------------------------------------------------------------
def _rrd(path: Path, blueprint: bool = False) -> dict[str, dict[str, list]]:
    """Entity path -> column -> values of a recording (or its blueprint), decoded by rerun's own RrdReader."""
    from rerun.chunk import RrdReader

    reader = RrdReader(path)
    store = reader.blueprints()[0] if blueprint else None
    out: dict[str, dict[str, list]] = {}
    for chunk in reader.stream(store=store):
        rb = chunk.to_record_batch()
        cols = out.setdefault(str(chunk.entity_path), {})
        for name in rb.schema.names:
            cols.setdefault(name, []).extend(rb.column(name).to_pylist())
    return out


def _start_viewer(port: int, save: Path) -> subprocess.Popen:
    """Rerun's own server saving what an SDK streams to it, in its own process group: `python -m rerun` runs
    the viewer binary as a child, which a signal to the wrapper alone would leave running."""
    return subprocess.Popen([sys.executable, "-m", "rerun", "--port", str(port), "--save", str(save)],
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True)


def _stop_viewer(server: subprocess.Popen, saving: Path | None = None) -> None:
    """Ctrl-C to the server's whole group (it finishes its file and exits), then a kill if it does not.
    `saving`: the file the server writes; first wait until it stops growing, since the SDK's flush returns once
    the data is sent, and a busy server may still be writing what it received (a stop then loses the tail)."""
    if saving is not None and server.poll() is None:
        size, still, deadline = -1, 0.0, time.monotonic() + 30
        while still < 1.0 and time.monotonic() < deadline:
            now = saving.stat().st_size if saving.exists() else -1
            still = still + 0.1 if now == size else 0.0
            size = now
            time.sleep(0.1)
    try:
        os.killpg(server.pid, signal.SIGINT)
        server.wait(timeout=30)
    except subprocess.TimeoutExpired:
        os.killpg(server.pid, signal.SIGKILL)
        server.wait(timeout=30)
    except ProcessLookupError:
        pass
    with contextlib.suppress(ProcessLookupError):
        os.killpg(server.pid, signal.SIGKILL)  # the viewer child, should it outlive the wrapper


def _free_port() -> int:
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _wait_listening(port: int, proc, timeout: float = 30.0) -> None:
    import socket
    import time

    end = time.monotonic() + timeout
    while time.monotonic() < end:
        assert proc.poll() is None, "rerun server exited"
        with socket.socket() as s:
            if s.connect_ex(("127.0.0.1", port)) == 0:
                return
        time.sleep(0.2)
    raise AssertionError("rerun server did not start listening")


@pytest.mark.filterwarnings("ignore:RRD file has no footer")  # the server, stopped, leaves no footer
def test_rerun_recording_one_tree_blueprint_and_live_viewer_stream(tmp_path, oracle):
    pytest.importorskip("rerun")

    from ovaf_app import rerun_tree as tree

    store, field = oracle
    port = _free_port()
    received = tmp_path / "viewer.rrd"
    # Rerun's own server, saving what an SDK streams to it (a headless stand-in for the viewer).
    server = _start_viewer(port, received)
    try:
        _wait_listening(port, server)
        rrd = tmp_path / "q.rrd"
        argv = _query(store, field, tmp_path, "--threshold", "0.3", "--rerun", str(rrd),
                      "--rerun-connect", f"127.0.0.1:{port}")
        assert cli_main(argv) == 0
    finally:
        _stop_viewer(server, saving=received)
    doc = json.loads((tmp_path / "targets.json").read_text())
    n = len(store.cloud())
    for path in (rrd, received):
        got = _rrd(path)
        assert len(got[f"/{tree.CLOUD}"]["Points3D:positions"][0]) == n
        for i, text in enumerate(TEXTS):
            slug = tree.query_slug(text, i)
            scores = got[f"/{tree.query_entity(slug, tree.SCORES)}"]
            assert len(scores["Points3D:colors"][0]) == n and len(scores["score"][0]) == n
            entity = f"/{tree.panel_entity(slug, tree.HISTOGRAM)}"
            assert entity in got, (path.name, sorted(got))  # which recording lacks it, and what it holds
            hist = got[entity]["BarChart:values"][0][0]["buffer"]
            assert sum(hist) == n   # every (finite) score in one bin
            legend = got[f"/{tree.panel_entity(slug, tree.LEGEND)}"]["TextDocument:text"][0][0]
            assert text in legend and "threshold: 0.3000" in legend
            targets = doc["queries"][i]["targets"]
            assert len(got[f"/{tree.query_entity(slug, tree.TARGETS)}"]["Arrows3D:vectors"][0]) == len(targets)
            for t in targets:
                g = got[f"/{tree.query_entity(slug, tree.GRIPPERS)}/{t['cluster']}"]
                np.testing.assert_allclose(g["Transform3D:translation"][0][0], t["position"], atol=1e-6)
                np.testing.assert_allclose(np.array(g["Transform3D:mat3x3"][0][0]).reshape(3, 3, order="F"),
                                           np.array(t["pose"])[:3, :3], atol=1e-6)
                assert len(g["Mesh3D:vertex_positions"][0]) == 32   # four boxes
                pts = got[f"/{tree.query_entity(slug, tree.REGIONS)}/{t['cluster']}/points"]["Points3D:class_ids"][0]
                assert set(pts) == {t["cluster"] + 1}
        # Only the one tree: nothing outside world/ and queries/ (and rerun's own properties).
        assert {e.split("/")[1] for e in got} <= {"world", "queries", "__properties"}
    assert set(_rrd(rrd)) == set(_rrd(received))
    # The default blueprint: the scene in 3D, and per query a 3D view of its answer, its histogram and legend.
    views = [(v["ViewBlueprint:class_identifier"][0][0], v["ViewBlueprint:space_origin"][0][0],
              v["ViewBlueprint:display_name"][0][0]) for v in _rrd(rrd, blueprint=True).values()
             if "ViewBlueprint:class_identifier" in v]
    assert ("3D", "world", "scene") in views
    for i, text in enumerate(TEXTS):
        slug = tree.query_slug(text, i)
        assert ("BarChart", tree.panel_entity(slug, tree.HISTOGRAM), "score histogram") in views
        assert ("TextDocument", tree.panel_entity(slug, tree.LEGEND), "regions") in views
        assert ("3D", "world", f"{i + 1}: {text}") in views
    assert len(views) == 1 + 3 * len(TEXTS)


def test_rerun_connect_bad_address_is_one_line_exit_2(tmp_path, oracle, capsys):
    store, field = oracle
    rc = cli_main(_query(store, field, tmp_path, "--rerun-connect", "not an address"))
    err = capsys.readouterr().err
    assert rc == 2 and "--rerun-connect" in err and len(err.strip().splitlines()) == 1
    assert not (tmp_path / "targets.json").exists()

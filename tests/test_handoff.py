"""Hand-off exports of `ovaf query`: the ROS 2 bag, the glTF scene and the Rerun recording, read back with each
format's own library."""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from ovaf_app.cli import main as cli_main
from ovaf_app.eval.oracle import make_scene, oracle_cache
from ovaf_app.field.features import features_path_for
from ovaf_app.field.io import save_header_only_field
from ovaf_app.query import export
from ovaf_app.query.engine import load_text_encoder
from ovaf_app.scene.ply import read_ply
from ovaf_app.scene.store import SceneStore

TEXTS = ["pull the handle of the refrigerator", "give me the knife"]


@pytest.fixture(scope="module")
def oracle(tmp_path_factory):
    """A tiny labelled scene and a field file with its oracle feature cache beside it (as in test_query)."""
    d = tmp_path_factory.mktemp("oracle")
    store = SceneStore(make_scene(d / "scene"))
    cache = oracle_cache(store, load_text_encoder(None), noise=0.03)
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

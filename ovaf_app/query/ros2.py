"""ROS 2 hand-off: query answers as a rosbag2 folder (MCAP storage), written with the pure-Python `rosbags`.

Per query, in order (bag timestamps strictly increasing, so replay keeps this order):
  /ovaf/query         std_msgs/msg/String          the instruction
  /ovaf/grasp_targets geometry_msgs/msg/PoseArray  every grasp target of the query, best first
  /ovaf/region        sensor_msgs/msg/PointCloud2  the selected points, float32 fields x y z score (16-byte points)
Every header has frame_id = `frame_id` (default "world": the scene's cloud.ply frame). Units follow REP-103
(metres, right-handed, quaternions); each pose is a target's `pose` (query/grasp.py AXIS_CONVENTION: z = approach,
x = closing direction, origin = contact point). Scores that are NaN are written as -1 (as in the region PLY).
The bag is written into a temp folder beside `path` and renamed into place when complete.
"""
from __future__ import annotations

import shutil
import time
from pathlib import Path

import numpy as np

from ..errors import InputError, OvafError
from ..io_checks import check_name
from ..scene.store import SceneStore
from .result import QueryResult

TOPIC_QUERY = "/ovaf/query"
TOPIC_TARGETS = "/ovaf/grasp_targets"
TOPIC_REGION = "/ovaf/region"
TYPE_QUERY = "std_msgs/msg/String"
TYPE_TARGETS = "geometry_msgs/msg/PoseArray"
TYPE_REGION = "sensor_msgs/msg/PointCloud2"
DEFAULT_FRAME = "world"
BAG_VERSION = 8                # rosbag2 metadata version (rosbags writes 8 or 9)
POINT_FIELDS = ("x", "y", "z", "score")
FLOAT32 = 7                    # sensor_msgs/msg/PointField.FLOAT32
STEP_NS = 1000                 # bag time between consecutive messages


def _rosbags():
    try:
        from rosbags.rosbag2 import StoragePlugin, Writer
        from rosbags.typesys import Stores, get_typestore
    except ImportError:
        raise OvafError("--ros2-bag needs rosbags (pip install 'ovaf[ros]')") from None
    return Writer, StoragePlugin, get_typestore(Stores.ROS2_HUMBLE)


def check_bag_path(path: str | Path, force: bool) -> Path:
    """Refuse an existing path unless `force` and it is a rosbag2 folder (never replaces other folders or files)."""
    p = Path(path)
    if p.exists() or p.is_symlink():
        if not force:
            raise OvafError(f"{p}: already exists (use --force to overwrite)")
        if not (p.is_dir() and (p / "metadata.yaml").is_file()):
            raise InputError(p, "exists and is not a rosbag2 folder (no metadata.yaml); not replacing it")
    check_name(p)
    return p


def region_cloud_data(xyz: np.ndarray, scores: np.ndarray) -> bytes:
    """(K, 3) positions + (K,) scores -> little-endian float32 x y z score rows."""
    pts = np.empty((len(xyz), 4), "<f4")
    pts[:, :3] = xyz
    pts[:, 3] = np.nan_to_num(np.asarray(scores, np.float32), nan=-1.0)
    return pts.tobytes()


def _messages(ts, store: SceneStore, results: list[QueryResult], frame_id: str, stamp_ns: int):
    """(topic, msgtype, message) per query, in topic order."""
    T = ts.types
    Header, Time = T["std_msgs/msg/Header"], T["builtin_interfaces/msg/Time"]
    Pose, Point, Quat = T["geometry_msgs/msg/Pose"], T["geometry_msgs/msg/Point"], T["geometry_msgs/msg/Quaternion"]
    PointField = T["sensor_msgs/msg/PointField"]
    fields = [PointField(name=n, offset=4 * i, datatype=FLOAT32, count=1) for i, n in enumerate(POINT_FIELDS)]
    xyz = store.cloud().xyz
    for i, res in enumerate(results):
        t = stamp_ns + 3 * i * STEP_NS
        header = Header(stamp=Time(sec=t // 10**9, nanosec=t % 10**9), frame_id=frame_id)
        yield TOPIC_QUERY, TYPE_QUERY, T[TYPE_QUERY](data=res.query)
        poses = []
        for g in res.targets:
            p, q = np.asarray(g.position, np.float64), np.asarray(g.quaternion_xyzw, np.float64)
            poses.append(Pose(position=Point(x=p[0], y=p[1], z=p[2]), orientation=Quat(x=q[0], y=q[1], z=q[2], w=q[3])))
        yield TOPIC_TARGETS, TYPE_TARGETS, T[TYPE_TARGETS](header=header, poses=poses)
        idx = np.asarray(res.selected, np.int64)
        data = np.frombuffer(region_cloud_data(xyz[idx], np.asarray(res.scores)[idx]), np.uint8)
        yield TOPIC_REGION, TYPE_REGION, T[TYPE_REGION](
            header=header, height=1, width=len(idx), fields=fields, is_bigendian=False, point_step=16,
            row_step=16 * len(idx), data=data, is_dense=True)


def write_ros2_bag(path: str | Path, store: SceneStore, results: list[QueryResult], frame_id: str = DEFAULT_FRAME,
                   force: bool = False, stamp_ns: int | None = None) -> Path:
    """Write the rosbag2 folder `path` (see the module docstring); `stamp_ns` defaults to now."""
    Writer, StoragePlugin, ts = _rosbags()
    check_frame_id(frame_id)
    target = check_bag_path(path, force)
    target.parent.mkdir(parents=True, exist_ok=True)
    tmp = target.with_name(f".{target.name}.tmp-bag")
    shutil.rmtree(tmp, ignore_errors=True)
    stamp = time.time_ns() if stamp_ns is None else int(stamp_ns)
    try:
        writer = Writer(tmp, version=BAG_VERSION, storage_plugin=StoragePlugin.MCAP)
        writer.open()
        try:
            conns = {topic: writer.add_connection(topic, msgtype, typestore=ts)
                     for topic, msgtype in ((TOPIC_QUERY, TYPE_QUERY), (TOPIC_TARGETS, TYPE_TARGETS),
                                            (TOPIC_REGION, TYPE_REGION))}
            for k, (topic, msgtype, msg) in enumerate(_messages(ts, store, results, frame_id, stamp)):
                writer.write(conns[topic], stamp + k * STEP_NS, ts.serialize_cdr(msg, msgtype))
        finally:
            writer.close()
        move_into_place(tmp, target)
    except OSError as exc:
        raise OvafError(f"{target}: cannot write ({exc.strerror or exc})") from None
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    return target


def check_frame_id(frame_id: str) -> str:
    if not frame_id or frame_id.strip() != frame_id or not frame_id.isprintable():
        raise OvafError(f"--frame-id must be a non-empty printable name without surrounding spaces, got {frame_id!r}")
    return frame_id


def move_into_place(tmp: Path, target: Path) -> None:
    """Rename the finished folder `tmp` onto `target`, replacing an existing one (old one removed afterwards)."""
    old = target.with_name(f".{target.name}.old-bag")
    shutil.rmtree(old, ignore_errors=True)
    if target.exists():
        target.rename(old)
    try:
        tmp.rename(target)
    except OSError:
        if old.exists() and not target.exists():
            old.rename(target)
        raise
    shutil.rmtree(old, ignore_errors=True)


def read_ros2_bag(path: str | Path) -> list[tuple[str, str, object]]:
    """(topic, msgtype, message) of every message in bag order (for tests and inspection)."""
    from rosbags.rosbag2 import Reader

    _, _, ts = _rosbags()
    out = []
    with Reader(path) as reader:
        for conn, _, raw in reader.messages():
            out.append((conn.topic, conn.msgtype, ts.deserialize_cdr(raw, conn.msgtype)))
    return out

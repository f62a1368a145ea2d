"""One schema check per scene-folder file: every malformed file is an InputError(path, problem).

scene.json (`check_scene_meta`), labels.json (`check_parts`), part_ids.npy (`check_part_ids_header`,
`check_part_ids`) and queries.json (`check_queries`). Numbers must be finite and in range; ids are bounded by
what they index (part ids by the 16-bit part masks and by labels.json, query targets by labels.json); nothing
is allocated from a size a file claims without comparing it to the data.
"""
from __future__ import annotations

import math
from pathlib import Path, PurePosixPath
from typing import Any

import numpy as np

from ..errors import InputError

MAX_PART_ID = 65534        # gt/NNNNNN.part.png stores part id + 1 as uint16
MAX_FRAME_ID = 2**31 - 1
MAX_IMAGE_SIDE = 65535


def _int(v: Any) -> bool:
    return isinstance(v, int) and not isinstance(v, bool)


def _num(v: Any) -> bool:
    return (isinstance(v, (int, float)) and not isinstance(v, bool)) and math.isfinite(v)


def _relative(v: Any) -> bool:
    """A file name inside the scene folder (relative, no '..')."""
    if not isinstance(v, str) or not v or "\x00" in v:
        return False
    p = PurePosixPath(v)
    return not p.is_absolute() and ".." not in p.parts and not v.startswith("\\")


def _intrinsics(d: Any) -> str | None:
    if not isinstance(d, dict):
        return "is not an object"
    for k in ("width", "height"):
        if not _int(d.get(k)) or not 0 < d[k] <= MAX_IMAGE_SIDE:
            return f"{k} must be an integer in 1..{MAX_IMAGE_SIDE}"
    for k in ("fx", "fy"):
        if not _num(d.get(k)) or not d[k] > 0:
            return f"{k} must be a finite number > 0"
    for k in ("cx", "cy"):
        if not _num(d.get(k)):
            return f"{k} must be a finite number"
    return None


def check_scene_meta(path: Path, meta: Any, fmt: str, version: int) -> dict[str, Any]:
    """scene.json: format, version, fingerprint, cloud {file, points, voxel}, frames [...], depth_scale."""
    if not isinstance(meta, dict):
        raise InputError(path, f"expected a JSON object, got {type(meta).__name__}")
    if meta.get("format") != fmt or not _int(meta.get("version")) or not 1 <= meta["version"] <= version:
        raise InputError(path, f"unsupported scene format {meta.get('format')!r} v{meta.get('version')} "
                               f"(reads {fmt} v1..v{version})")
    if not isinstance(meta.get("fingerprint"), str) or not meta["fingerprint"]:
        raise InputError(path, "missing 'fingerprint' (a string); re-run `ovaf ingest`")
    if "name" in meta and not isinstance(meta["name"], str):
        raise InputError(path, "'name' must be a string")
    cloud = meta.get("cloud")
    if not isinstance(cloud, dict):
        raise InputError(path, "missing 'cloud' (an object with file, points, voxel)")
    if not _relative(cloud.get("file")):
        raise InputError(path, "cloud.file must name a file inside the scene folder")
    if "points" in cloud and (not _int(cloud["points"]) or cloud["points"] < 0):
        raise InputError(path, "cloud.points must be an integer >= 0")
    voxel = cloud.get("voxel")
    if voxel is not None and (not _num(voxel) or voxel < 0 or voxel > 10):
        raise InputError(path, "cloud.voxel must be a finite number in 0..10 metres")
    scale = meta.get("depth_scale")
    if scale is not None and (not _num(scale) or not scale > 0):
        raise InputError(path, "depth_scale must be a finite number > 0")
    for key in ("transforms", "source"):
        if key in meta and not isinstance(meta[key], dict):
            raise InputError(path, f"'{key}' must be an object")
    frames = meta.get("frames")
    if not isinstance(frames, list):
        raise InputError(path, "missing 'frames' (a list)")
    for i, rec in enumerate(frames):
        problem = _frame_problem(rec)
        if problem:
            raise InputError(path, f"frames[{i}]: {problem}")
    return meta


def _frame_problem(rec: Any) -> str | None:
    if not isinstance(rec, dict):
        return "is not an object"
    if not _int(rec.get("id")) or not 0 <= rec["id"] <= MAX_FRAME_ID:
        return f"id must be an integer in 0..{MAX_FRAME_ID}"
    for key in ("color", "depth"):
        if not _relative(rec.get(key)):
            return f"{key} must name a file inside the scene folder"
    if rec.get("confidence") is not None and not _relative(rec["confidence"]):
        return "confidence must be null or name a file inside the scene folder"
    pose = rec.get("pose")
    if not isinstance(pose, list) or len(pose) != 16 or not all(_num(v) for v in pose):
        return "pose must be 16 finite numbers (a row-major 4x4 camera-to-world matrix)"
    for key in ("color_intrinsics", "depth_intrinsics"):
        problem = _intrinsics(rec.get(key))
        if problem:
            return f"{key} {problem}"
    if "name" in rec and not isinstance(rec["name"], (str, int)):
        return "name must be a string"
    return None


def check_parts(path: Path, data: Any) -> list[dict[str, Any]]:
    """labels.json: {"parts": [{"id", "object", "part", ...}]} with unique integer ids in 0..MAX_PART_ID."""
    if not isinstance(data, dict) or not isinstance(data.get("parts"), list):
        raise InputError(path, "expected an object with a 'parts' list")
    seen: set[int] = set()
    for i, p in enumerate(data["parts"]):
        if not isinstance(p, dict):
            raise InputError(path, f"parts[{i}] is not an object")
        pid = p.get("id")
        if not _int(pid) or not 0 <= pid <= MAX_PART_ID:
            raise InputError(path, f"parts[{i}]: 'id' must be an integer in 0..{MAX_PART_ID}, got {pid!r}")
        if pid in seen:
            raise InputError(path, f"parts[{i}]: id {pid} appears twice")
        seen.add(pid)
        for key in ("object", "part"):
            if not isinstance(p.get(key), str) or not p[key].strip():
                raise InputError(path, f"parts[{i}] (id {pid}): '{key}' must be a non-empty string")
        for key in ("affordance", "description"):
            if p.get(key) is not None and not isinstance(p[key], str):
                raise InputError(path, f"parts[{i}] (id {pid}): '{key}' must be a string")
        if "instance" in p and (not _int(p["instance"]) or not 0 <= p["instance"] <= MAX_FRAME_ID):
            raise InputError(path, f"parts[{i}] (id {pid}): 'instance' must be an integer >= 0")
    return data["parts"]


def check_part_ids_header(path: Path, n_points: int) -> None:
    """part_ids.npy's header, before its data is read: a 1-D integer array of one id per cloud point."""
    try:
        with open(path, "rb") as fh:
            major, _ = np.lib.format.read_magic(fh)
            read = np.lib.format.read_array_header_1_0 if major == 1 else np.lib.format.read_array_header_2_0
            shape, _, dtype = read(fh)
    except (OSError, ValueError, SyntaxError, TypeError) as exc:
        raise InputError(path, f"not a .npy array ({exc})") from None
    if dtype.kind not in "iu" or dtype.hasobject:
        raise InputError(path, f"must hold integers, holds {dtype}")
    if tuple(shape) != (n_points,):
        raise InputError(path, f"has shape {tuple(shape)}, the cloud has {n_points} points (one id per point)")


def check_part_ids(path: Path, ids: np.ndarray, part_ids: set[int]) -> np.ndarray:
    """Values: -1 (no part) or an id of labels.json."""
    if len(ids) and int(ids.min()) < -1:
        raise InputError(path, f"holds id {int(ids.min())} (ids are -1 for none or a labels.json part id)")
    present = np.unique(ids[ids >= 0])
    unknown = present[~np.isin(present, np.fromiter(part_ids, np.int64, len(part_ids)))]
    if len(unknown):
        raise InputError(path, f"holds part id {int(unknown[0])}, which labels.json does not list"
                               + (f" ({len(unknown)} unknown ids)" if len(unknown) > 1 else ""))
    return ids.astype(np.int32)


def check_queries(path: Path, data: Any, part_ids: set[int] | None) -> list[dict[str, Any]]:
    """queries.json: [{"text": non-empty str, "targets": [part ids of labels.json]}, ...]."""
    if not isinstance(data, list):
        raise InputError(path, "expected a list of {\"text\": str, \"targets\": [part ids]}")
    for i, q in enumerate(data):
        if not isinstance(q, dict) or not isinstance(q.get("text"), str) or not isinstance(q.get("targets"), list):
            raise InputError(path, f"entry {i}: expected {{\"text\": str, \"targets\": [part ids]}}")
        if not q["text"].split():
            raise InputError(path, f"entry {i}: text is empty")
        for t in q["targets"]:
            if not _int(t):
                raise InputError(path, f"entry {i} ({q['text'][:40]!r}): target {t!r} is not an integer part id")
            if part_ids is not None and t not in part_ids:
                raise InputError(path, f"entry {i} ({q['text'][:40]!r}): target {t} is not a part id of labels.json")
    return data


def read_point_mask(path: Path, n_points: int, what: str = "cloud has") -> np.ndarray:
    """(n_points,) bool from an .npy file of one entry per point (a crop mask, excluded points); any other file
    is one InputError naming it."""
    try:
        mask = np.load(path, allow_pickle=False)
    except (OSError, ValueError) as exc:
        raise InputError(path, f"cannot read ({exc})") from None
    if mask.shape != (n_points,):
        raise InputError(path, f"has {mask.shape} entries, {what} {n_points} points")
    return mask.astype(bool)


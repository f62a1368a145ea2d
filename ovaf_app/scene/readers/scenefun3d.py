"""SceneFun3D visits, in the SceneFun3D toolkit's asset layout (utils/data_parser_paths.py):

  <visit_id>/<visit_id>_laser_scan.ply            Faro laser scan: the reference cloud (normals estimated)
  <visit_id>/<visit_id>_crop_mask.npy             optional (N,) bool: scan points to keep (the rest is clutter
                                                  outside the room); cloud.ply holds the kept points only
  <visit_id>/<visit_id>_annotations.json          {"annotations": [{"annot_id", "indices": [...], "label"}]}
  <visit_id>/<visit_id>_descriptions.json         optional {"descriptions": [{"desc_id", "annot_id": [...], "description"}]}
  <visit_id>/<video_id>/<video_id>_transform.npy  4x4: laser-scan coordinates -> the video's ARKit coordinates
  <visit_id>/<video_id>/hires_wide/<video_id>_<ts>.jpg, hires_depth/<video_id>_<ts>.png (uint16 mm),
      hires_wide_intrinsics/<video_id>_<ts>.pincam ("w h fx fy cx cy"), hires_poses.traj (COLMAP, laser frame)
  <visit_id>/<video_id>/lowres_wide/<video_id>_<ts>.png, lowres_depth/<video_id>_<ts>.png, confidence/<ts>.png
      (ARKit 0/1/2), lowres_wide_intrinsics/<video_id>_<ts>.pincam, lowres_poses.traj (ARKit frame)
  .traj lines "ts ax ay az tx ty tz": axis-angle + translation, world-to-camera; the pose is its inverse.

Frames come from one stream ("hires" or "lowres"; "auto": hires where a video has it). Poses in the laser frame
(hires_poses.traj) are used as they are; ARKit poses (lowres_poses.traj, also hires frames' fallback) are brought
into the laser frame with inv(<video_id>_transform.npy) (a video whose transform is missing is skipped), so
frames, cloud and annotations share the laser scan's frame. Each video's transform is kept in scene.json
transforms ("<video_id>_laser_to_arkit").

Ground truth goes to Scene.extra_files: labels.json (one part per annotation, label "exclude" dropped),
part_ids.npy aligned with cloud.ply, excluded.npy (the "exclude" points that are in no other annotation; the
benchmark leaves them out of scoring) and queries.json (one entry per task description, with its desc_id; a
description of no annotated part has no targets). With a crop mask, laser_scan_index.npy maps each cloud point to
its laser-scan index and scene.json source.laser_scan_points holds the scan's size (benchmark files index the
whole scan).
"""
from __future__ import annotations

import json
import re
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from ...errors import InputError
from ..model import Frame, FrameSkipped, Intrinsics, PointCloud, Scene
from ..ply import read_cloud_ply
from ..schema import read_point_mask
from ._common import SkipLog, log, pose_problem, read_depth_png, read_rgb, select

AFFORDANCES = ("rotate", "key_press", "tip_push", "hook_pull", "pinch_pull", "hook_turn", "foot_push",
               "plug_in", "unplug")
# Object words looked for in task descriptions (the first one mentioned names the part's object).
_OBJECTS = ("refrigerator", "fridge", "microwave", "oven", "dishwasher", "stove", "cooktop", "sink", "faucet", "tap",
            "toilet", "shower", "bathtub", "radiator", "thermostat", "heater", "window", "door", "cabinet",
            "cupboard", "drawer", "wardrobe", "closet", "nightstand", "dresser", "shelf", "desk", "table", "lamp",
            "light switch", "switch", "socket", "outlet", "power strip", "plug", "remote", "television", "tv",
            "fan", "kettle", "washing machine", "dryer", "trash can", "bin", "curtain", "blinds", "ceiling light",
            "light", "telephone", "phone", "keyboard", "laptop", "computer", "printer", "speaker", "clock")
_POSE_TOLERANCE_S = 0.05  # a frame without a trajectory pose this close in time is skipped


def _scan(path: Path) -> Path | None:
    hits = sorted(Path(path).glob("*_laser_scan.ply"))
    return hits[0] if hits else None


def detect(path: Path) -> bool:
    path = Path(path)
    return path.is_dir() and _scan(path) is not None


def _load_json(path: Path, key: str) -> list:
    try:
        data = json.loads(path.read_text())
    except (OSError, ValueError, UnicodeDecodeError) as exc:
        raise InputError(path, f"cannot read JSON ({exc})") from None
    if not isinstance(data, dict) or not isinstance(data.get(key), list):
        raise InputError(path, f"expected an object with a {key!r} list")
    return data[key]


def _object_of(text: str) -> str | None:
    t = text.lower()
    best = None
    for name in _OBJECTS:
        m = re.search(rf"\b{re.escape(name)}s?\b", t)
        if m and (best is None or m.start() < best[0]):
            best = (m.start(), name)
    if best is None:
        return None
    return {"fridge": "refrigerator", "tv": "television", "tap": "faucet", "cupboard": "cabinet"}.get(best[1], best[1])


def ground_truth(annotations: list, descriptions: list, n_points: int, where: Path
                 ) -> tuple[dict, np.ndarray, np.ndarray, list]:
    """labels.json dict, part_ids (n_points,) int32, excluded (n_points,) bool and queries from SceneFun3D
    annotations/descriptions (indices over the whole laser scan)."""
    desc_of: dict[str, str] = {}
    for d in descriptions:
        for aid in d.get("annot_id", []) or []:
            desc_of.setdefault(str(aid), str(d.get("description", "")))
    parts, part_of_annot = [], {}
    part_ids = np.full(n_points, -1, np.int32)
    excluded = np.zeros(n_points, bool)
    instances: dict[str, int] = {}
    for a in annotations:
        if not isinstance(a, dict) or "indices" not in a or "label" not in a:
            raise InputError(where, "each annotation needs 'indices' and 'label'")
        label = str(a["label"])
        idx = np.asarray(a["indices"], np.int64)
        if idx.size and (idx.min() < 0 or idx.max() >= n_points):
            raise InputError(where, f"annotation {a.get('annot_id')} has point indices outside the laser scan "
                                    f"({n_points} points)")
        if label == "exclude":
            excluded[idx] = True
            continue
        if label not in AFFORDANCES:
            log.warning("%s: unknown affordance label %r kept as is", where, label)
        desc = desc_of.get(str(a.get("annot_id")), "")
        obj = _object_of(desc) or "unknown"
        pid = len(parts)
        part_of_annot[str(a.get("annot_id"))] = pid
        parts.append({"id": pid, "object": obj, "instance": instances.get(obj, 0), "part": label,
                      "affordance": label, "description": desc, "annot_id": str(a.get("annot_id"))})
        instances[obj] = instances.get(obj, 0) + 1
        part_ids[idx] = pid
    excluded &= part_ids < 0  # one excluded set for every description (the benchmark's evaluator assumes it)
    return {"parts": parts}, part_ids, excluded, _queries(descriptions, part_of_annot)


def _queries(descriptions: list, part_of_annot: dict[str, int]) -> list[dict]:
    queries = []
    for d in descriptions:
        if not isinstance(d, dict) or not d.get("description"):
            continue
        targets = sorted({part_of_annot[str(a)] for a in d.get("annot_id", []) or [] if str(a) in part_of_annot})
        q = {"text": str(d["description"]), "targets": targets}
        if d.get("desc_id") is not None:
            q["desc_id"] = str(d["desc_id"])
        queries.append(q)
    return queries


def _parse_traj(path: Path) -> tuple[np.ndarray, np.ndarray]:
    """Timestamps (T,) and camera-to-world poses (T, 4, 4) from a .traj file (invalid lines skipped)."""
    ts, poses = [], []
    try:
        lines = path.read_text().splitlines()
    except (OSError, UnicodeDecodeError) as exc:
        raise InputError(path, f"cannot read trajectory ({exc})") from None
    for n, line in enumerate(lines, 1):
        tok = line.split()
        if not tok:
            continue
        try:
            vals = [float(t) for t in tok]
        except ValueError:
            vals = []
        if len(vals) != 7 or not np.all(np.isfinite(vals)):
            log.warning("%s:%d: skipping malformed trajectory line", path, n)
            continue
        R, _ = cv2.Rodrigues(np.asarray(vals[1:4], np.float64))
        w2c = np.eye(4)
        w2c[:3, :3] = R
        w2c[:3, 3] = vals[4:7]
        ts.append(vals[0])
        poses.append(np.linalg.inv(w2c))
    if not ts:
        raise InputError(path, "no valid trajectory lines")
    order = np.argsort(ts)
    return np.asarray(ts)[order], np.asarray(poses)[order]


def _pincam(path: Path) -> Intrinsics:
    try:
        w, h, fx, fy, cx, cy = (float(v) for v in path.read_text().split())
    except (OSError, ValueError, UnicodeDecodeError) as exc:
        raise FrameSkipped(f"{path}: bad .pincam ({exc})") from None
    if min(w, h, fx, fy) <= 0:
        raise FrameSkipped(f"{path}: bad .pincam values")
    return Intrinsics(int(w), int(h), fx, fy, cx, cy)


@dataclass(frozen=True)
class _Stream:
    rgb: str          # folder of colour frames
    ext: str          # their extension
    depth: str
    intrinsics: str
    confidence: str | None
    poses: tuple[tuple[str, bool], ...]  # (trajectory file, in ARKit coordinates?) in order of preference


STREAMS = {
    "hires": _Stream("hires_wide", ".jpg", "hires_depth", "hires_wide_intrinsics", None,
                     (("hires_poses.traj", False), ("lowres_poses.traj", True))),
    "lowres": _Stream("lowres_wide", ".png", "lowres_depth", "lowres_wide_intrinsics", "confidence",
                      (("lowres_poses.traj", True),)),
}


def _transform(video: Path) -> np.ndarray | None:
    """The video's laser-scan -> ARKit 4x4, or None when the file is absent."""
    p = video / f"{video.name}_transform.npy"
    if not p.is_file():
        return None
    try:
        T = np.load(p, allow_pickle=False).astype(np.float64)
    except (OSError, ValueError) as exc:
        raise InputError(p, f"cannot read ({exc})") from None
    if T.shape != (4, 4) or pose_problem(T) or not np.allclose(T[3], [0, 0, 0, 1]):
        raise InputError(p, "expected a rigid 4x4 transform")
    return T


def _stream_of(video: Path, stream: str) -> str | None:
    names = ("hires", "lowres") if stream == "auto" else (stream,)
    for name in names:
        if any((video / STREAMS[name].rgb).glob(f"*{STREAMS[name].ext}")):
            return name
    return None


def _video_frames(video: Path, stream: str, skips: SkipLog) -> list[tuple]:
    """(ts, colour, depth, pincam, confidence or None, laser-frame pose) per frame of one video with a pose near
    its time."""
    st = STREAMS[stream]
    traj = next(((video / f, arkit) for f, arkit in st.poses if (video / f).is_file()), None)
    if traj is None:
        log.warning("%s: no %s; video skipped", video, " or ".join(f for f, _ in st.poses))
        return []
    to_laser = np.eye(4)
    if traj[1]:
        T = _transform(video)
        if T is None:
            log.warning("%s: %s is in ARKit coordinates and %s_transform.npy is missing; video skipped",
                        video, traj[0].name, video.name)
            return []
        to_laser = np.linalg.inv(T)
    tts, tposes = _parse_traj(traj[0])
    out = []
    for img in sorted((video / st.rgb).glob(f"*{st.ext}")):
        stem = img.stem
        try:
            ts = float(stem.split("_")[-1])
        except ValueError:
            skips.add(img, "no timestamp in the name")
            continue
        j = int(np.clip(np.searchsorted(tts, ts), 1, len(tts) - 1)) if len(tts) > 1 else 0
        if len(tts) > 1 and abs(tts[j - 1] - ts) < abs(tts[j] - ts):
            j -= 1
        if abs(tts[j] - ts) > _POSE_TOLERANCE_S:
            skips.add(img, f"no pose within {_POSE_TOLERANCE_S:.2f} s")
            continue
        conf = video / st.confidence / f"{stem}.png" if st.confidence else None
        out.append((ts, img, video / st.depth / f"{stem}.png", video / st.intrinsics / f"{stem}.pincam",
                    conf if conf is not None and conf.is_file() else None, to_laser @ tposes[j]))
    return out


def _crop(path: Path, visit: str, n: int) -> np.ndarray | None:
    """Indices of the laser-scan points the crop mask keeps (None without a crop mask)."""
    p = path / f"{visit}_crop_mask.npy"
    if not p.is_file():
        return None
    keep = np.flatnonzero(read_point_mask(p, n, "the laser scan has"))
    if not len(keep):
        raise InputError(p, "keeps no laser-scan point")
    return keep


def read(path: Path, stride: int = 1, max_frames: int | None = None, stream: str = "auto") -> Scene:
    """A SceneFun3D visit; `stream` "hires", "lowres" or "auto" (per video: hires when it has hires frames)."""
    if stream not in ("auto", *STREAMS):
        raise InputError(stream, "unknown SceneFun3D frame stream (expected auto, hires or lowres)")
    path = Path(path)
    scan = _scan(path) if path.is_dir() else None
    if scan is None:
        raise InputError(path, "not a SceneFun3D visit folder (no <visit_id>_laser_scan.ply)")
    visit = scan.name[: -len("_laser_scan.ply")]
    xyz, rgb, normals = read_cloud_ply(scan)
    if len(xyz) == 0:
        raise InputError(scan, "laser scan has no points")
    n_scan = len(xyz)
    keep = _crop(path, visit, n_scan)
    ann_path = path / f"{visit}_annotations.json"
    desc_path = path / f"{visit}_descriptions.json"
    descriptions = _load_json(desc_path, "descriptions") if desc_path.is_file() else []
    extra: dict = {}
    if ann_path.is_file():
        annotations = _load_json(ann_path, "annotations")
        labels, part_ids, excluded, queries = ground_truth(annotations, descriptions, n_scan, ann_path)
        if keep is not None:
            part_ids, excluded = part_ids[keep], excluded[keep]
        extra = {"labels.json": labels, "part_ids.npy": part_ids, "excluded.npy": excluded}
    else:
        log.warning("%s: no annotations; the scene has no ground truth", ann_path)
        queries = _queries(descriptions, {})
    if queries:
        extra["queries.json"] = queries
    source = {"format": "scenefun3d", "path": str(path.resolve()), "visit_id": visit, "stride": stride}
    if keep is not None:
        xyz, rgb, normals = xyz[keep], rgb[keep], normals[keep]
        extra["laser_scan_index.npy"] = keep.astype(np.int64)
        source["laser_scan_points"] = n_scan

    frames, skips, transforms, streams = [], SkipLog(), {}, {}
    for video in sorted(p for p in path.iterdir() if p.is_dir()):
        st = _stream_of(video, stream)
        if st is None:
            continue
        T = _transform(video)
        if T is not None:
            transforms[f"{video.name}_laser_to_arkit"] = T.tolist()
        streams[video.name] = st
        frames += [(video.name, *f) for f in _video_frames(video, st, skips)]
    for f in [f for f in frames if pose_problem(f[6])]:
        skips.add(f[2], pose_problem(f[6]))
    frames = [f for f in frames if not pose_problem(f[6])]
    if not frames:
        raise skips.error(path, f"no iPad video folder with posed {stream if stream != 'auto' else 'hires or lowres'}"
                                " frames")
    skips.report()
    frames = select(frames, stride, max_frames)
    if not normals.any():
        centres = np.array([f[6][:3, 3] for f in frames])
        normals = _scan_normals(xyz, centres)
    loaders = [_loader(i, *f[1:]) for i, f in enumerate(frames)]
    used = sorted({f[0] for f in frames})
    source.update({"videos": used, "streams": {v: streams[v] for v in used}})
    return Scene(visit, loaders, cloud=PointCloud(xyz, rgb, normals), source=source, transforms=transforms,
                 extra_files=extra)


def _scan_normals(xyz: np.ndarray, centres: np.ndarray) -> np.ndarray:
    """PCA normals of the laser scan, flipped to face the nearest camera centre of the videos."""
    from scipy.spatial import cKDTree

    from ..normals import estimate_normals

    spacing = _spacing(xyz)
    n = estimate_normals(xyz, None, spacing)
    _, j = cKDTree(centres).query(xyz, k=1)
    flip = np.sum(n * (centres[j] - xyz), axis=1) < 0
    n[flip] *= -1
    return n.astype(np.float32)


def _spacing(xyz: np.ndarray) -> float:
    from scipy.spatial import cKDTree

    sample = xyz[:: max(1, len(xyz) // 2000)]
    d, _ = cKDTree(xyz).query(sample, k=2)
    return float(max(np.median(d[:, 1]), 1e-3)) * 1.5


def _loader(i: int, ts: float, img: Path, dpath: Path, pincam: Path, cpath: Path | None, pose: np.ndarray):
    def load() -> Frame:
        rgb = read_rgb(img)
        if not dpath.is_file():
            raise FrameSkipped(f"{dpath}: missing depth")
        depth, clean = read_depth_png(dpath, 1000.0)
        ci = _pincam(pincam) if pincam.is_file() else None
        if ci is None:
            raise FrameSkipped(f"{pincam}: missing intrinsics")
        H, W = rgb.shape[:2]
        if (W, H) != (ci.width, ci.height):
            ci = ci.scaled(W, H)
        di = ci.scaled(depth.shape[1], depth.shape[0])
        conf = None
        if cpath is not None:
            raw = cv2.imread(str(cpath), cv2.IMREAD_UNCHANGED)
            if raw is not None and raw.shape == depth.shape:
                conf = raw.astype(np.uint8)
        files = {"color": str(img), **({"depth": str(dpath)} if clean else {})}
        return Frame(i, rgb, depth, pose, ci, di, conf, img.stem, files)

    return load

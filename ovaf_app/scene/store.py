"""The on-disk scene folder: `scene.json`, `cloud.ply`, `frames/`, and ground truth when present.

Layout (format version 1):
  scene.json        {"format": "ovaf-scene", "version": 1, "name", "source", "frames": [...], "depth_scale",
                     "transforms", "cloud": {"file", "points", "voxel"}, "fingerprint"}
  cloud.ply         binary PLY: float x,y,z; uchar red,green,blue; float nx,ny,nz
  frames/NNNNNN.color.{jpg,png}, NNNNNN.depth.png (uint16, depth_scale units per metre), NNNNNN.conf.png
                    (a capture's JPEG/PNG colour and uint16-mm depth PNGs are copied byte for byte)
  labels.json, part_ids.npy, queries.json       ground truth (synthetic scenes, or added by hand)
  gt/NNNNNN.part.png                            optional per-frame part masks (uint16, part id + 1, 0 = none)
"""
from __future__ import annotations

import hashlib
import json
import logging
import os
import shutil
from collections import deque
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Any, Iterator

import cv2
import numpy as np

from ..errors import InputError, OvafError
from ..io_utils import atomic_dir
from ..io_checks import check_input_file
from ..io_read import read_json
from . import schema
from .fusion import FusionConfig, VoxelAccumulator, finish, reduce_frame
from .model import Frame, FrameSkipped, Intrinsics, PointCloud, Scene
from .ply import read_cloud_ply, write_cloud_ply

FORMAT = "ovaf-scene"
VERSION = 1
DEPTH_SCALE = 1000.0  # uint16 depth PNG units per metre
log = logging.getLogger("ovaf.scene")


def cloud_fingerprint(xyz: np.ndarray) -> str:
    """A short content hash of the cloud, used to tie fields and caches to their scene."""
    h = hashlib.sha256()
    h.update(np.int64(len(xyz)).tobytes())
    h.update(np.ascontiguousarray(xyz, np.float32).tobytes())
    return h.hexdigest()[:16]


def _imwrite(path: Path, img: np.ndarray) -> None:
    if img.ndim == 3:
        img = cv2.cvtColor(img, cv2.COLOR_RGB2BGR)
    params = [cv2.IMWRITE_JPEG_QUALITY, 95] if path.suffix == ".jpg" else [cv2.IMWRITE_PNG_COMPRESSION, 1]
    if not cv2.imwrite(str(path), img, params):
        raise OvafError(f"{path}: could not write image")


def _imread(path: Path, flags: int = cv2.IMREAD_UNCHANGED) -> np.ndarray:
    check_input_file(path, "image")  # a FIFO would block the decoder
    img = cv2.imread(str(path), flags)
    if img is None:
        raise InputError(path, "unreadable or missing image")
    if img.ndim == 3:
        img = cv2.cvtColor(img, cv2.COLOR_BGR2RGB)
    return img


def write_scene(scene: Scene, out: str | Path, fusion: FusionConfig | None = None, color_ext: str = ".jpg",
                extra_files: dict[str, Any] | None = None, on_frame=None, overwrite: bool = True,
                workers: int | None = None) -> Path:
    """Store frames, fuse them (streaming, one pass) and write the scene folder atomically.

    `extra_files` maps a relative name to bytes, a numpy array (.npy) or a JSON-able object (.json).
    `on_frame(i)` is called after each frame (progress bars). Frames are loaded, stored and reduced to
    voxels in a small thread pool (decoders and numpy release the GIL), merged in order; a frame whose
    loader raises FrameSkipped is left out with a warning. Source files already in the stored format
    (Frame.files) are copied byte for byte instead of re-encoded.
    """
    fusion = fusion or FusionConfig()
    out = Path(out)
    where = scene.source.get("path", scene.name)
    with atomic_dir(out, overwrite=overwrite) as tmp:
        (tmp / "frames").mkdir()
        acc = VoxelAccumulator(fusion.voxel)
        fuse = scene.cloud is None
        records = []

        skipped: list[str] = []

        def work(item):
            try:
                fr = item if isinstance(item, Frame) else item()
            except FrameSkipped as exc:
                skipped.append(str(exc))
                return None
            rec = _store_frame(tmp, fr, color_ext)
            red = reduce_frame(acc, fr, fusion) if fuse else None
            return fr.index, rec, red

        for res in _ordered_map(work, scene.frames, workers):
            if res is None:
                continue
            index, rec, red = res
            records.append(rec)
            if red is not None:
                acc.add_reduced(*red)
            if on_frame:
                on_frame(index)
        if not records:
            more = f" ({len(skipped)} skipped, e.g. {skipped[0]})" if skipped else ""
            raise InputError(where, "no usable frames" + more)
        for msg in skipped:  # a corrupt frame is left out, never fused
            log.warning("skipped frame: %s", msg)
        if not fuse:
            cloud = scene.cloud
        else:
            cloud = finish(acc, fusion)
            if len(cloud) == 0:
                raise InputError(where, "no valid depth in any frame")
        del acc
        write_cloud_ply(tmp / "cloud.ply", cloud.xyz, cloud.rgb, cloud.normals)
        for name, obj in {**scene.extra_files, **(extra_files or {})}.items():
            _write_extra(tmp / name, obj)
        meta = {
            "format": FORMAT, "version": VERSION, "name": scene.name, "source": scene.source,
            "depth_scale": DEPTH_SCALE, "frames": records, "transforms": scene.transforms,
            "cloud": {"file": "cloud.ply", "points": len(cloud), "voxel": fusion.voxel},
            "fusion": vars(fusion), "fingerprint": cloud_fingerprint(cloud.xyz),
        }
        (tmp / "scene.json").write_text(json.dumps(meta, indent=1))
    return out


def _ordered_map(fn, items, workers: int | None):
    """fn over items in a thread pool, results in order, at most ~2 x workers in flight (flat memory)."""
    workers = workers or min(4, os.cpu_count() or 1)
    if workers <= 1:
        for it in items:
            yield fn(it)
        return
    with ThreadPoolExecutor(workers) as ex:
        pending: deque = deque()
        for it in items:
            pending.append(ex.submit(fn, it))
            if len(pending) >= 2 * workers:
                yield pending.popleft().result()
        while pending:
            yield pending.popleft().result()


def _write_extra(path: Path, obj: Any) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    if isinstance(obj, bytes):
        path.write_bytes(obj)
    elif isinstance(obj, np.ndarray) and path.suffix == ".npy":
        np.save(path, obj)
    elif isinstance(obj, np.ndarray):
        _imwrite(path, obj)
    else:
        path.write_text(json.dumps(obj, indent=1))


def _store_frame(root: Path, fr: Frame, color_ext: str) -> dict[str, Any]:
    stem = f"frames/{fr.index:06d}"
    files = fr.files or {}
    src_color = files.get("color")
    ext = Path(src_color).suffix.lower() if src_color else ""
    if ext in (".jpg", ".jpeg", ".png"):  # already a decodable 8-bit RGB file: keep the original bytes
        color = f"{stem}.color{'.jpg' if ext == '.jpeg' else ext}"
        shutil.copyfile(src_color, root / color)
    else:
        color = f"{stem}.color{color_ext}"
        _imwrite(root / color, fr.rgb)
    if files.get("depth"):  # uint16 millimetre PNG with 0 = invalid, as stored
        shutil.copyfile(files["depth"], root / f"{stem}.depth.png")
    else:
        d = np.nan_to_num(fr.depth, nan=0.0, posinf=0.0, neginf=0.0)
        _imwrite(root / f"{stem}.depth.png", np.clip(np.rint(d * DEPTH_SCALE), 0, 65535).astype(np.uint16))
    rec = {"id": int(fr.index), "name": fr.name or str(fr.index), "color": color,
           "depth": f"{stem}.depth.png", "confidence": None, "pose": fr.pose.reshape(-1).tolist(),
           "color_intrinsics": fr.color_intrinsics.to_dict(), "depth_intrinsics": fr.depth_intrinsics.to_dict()}
    if fr.confidence is not None:
        _imwrite(root / f"{stem}.conf.png", fr.confidence.astype(np.uint8))
        rec["confidence"] = f"{stem}.conf.png"
    return rec


class SceneStore:
    """Read access to a scene folder written by `write_scene`."""

    def __init__(self, path: str | Path):
        self.path = Path(path)
        meta_path = self.path / "scene.json"
        if not os.path.lexists(meta_path):
            raise InputError(self.path, "not a scene folder (no scene.json); run `ovaf ingest` first")
        self.meta: dict[str, Any] = schema.check_scene_meta(meta_path, read_json(meta_path), FORMAT, VERSION)
        self._cloud: PointCloud | None = None
        self._parts: list[dict[str, Any]] | None = None

    # --- identity -----------------------------------------------------------------------------
    @property
    def name(self) -> str:
        return str(self.meta.get("name", self.path.name))

    @property
    def fingerprint(self) -> str:
        return str(self.meta["fingerprint"])

    @property
    def voxel(self) -> float:
        """The cloud's voxel size in metres (scene.json cloud.voxel; 0.01 when absent or zero)."""
        return float(self.meta.get("cloud", {}).get("voxel", 0.01) or 0.01)

    # --- cloud --------------------------------------------------------------------------------
    def cloud(self) -> PointCloud:
        if self._cloud is None:
            ply = check_input_file(self.path / self.meta["cloud"]["file"], "cloud file")
            cloud = PointCloud(*read_cloud_ply(ply))
            want = self.meta["cloud"].get("points")
            if want is not None and len(cloud) != want:
                raise InputError(ply, f"has {len(cloud)} points, scene.json says {want}")
            self._cloud = cloud
        return self._cloud

    # --- frames -------------------------------------------------------------------------------
    @property
    def frame_records(self) -> list[dict[str, Any]]:
        return self.meta["frames"]

    def __len__(self) -> int:
        return len(self.frame_records)

    def load_frame(self, i: int) -> Frame:
        """Frame by position in the frame list (not by id)."""
        rec = self.frame_records[i]
        scale = float(self.meta.get("depth_scale", DEPTH_SCALE))
        rgb = _imread(self.path / rec["color"], cv2.IMREAD_COLOR)
        depth = _imread(self.path / rec["depth"]).astype(np.float32) / scale
        conf = _imread(self.path / rec["confidence"]) if rec.get("confidence") else None
        K_color, K_depth = Intrinsics.from_dict(rec["color_intrinsics"]), Intrinsics.from_dict(rec["depth_intrinsics"])
        for name, img, K in (("color", rgb, K_color), ("depth", depth, K_depth), ("confidence", conf, K_depth)):
            if img is not None and img.shape[:2] != (K.height, K.width):
                raise InputError(self.path / rec[name], f"is {img.shape[1]}x{img.shape[0]}, scene.json frame "
                                                        f"{rec['id']} says {K.width}x{K.height}")
        if depth.ndim != 2:
            raise InputError(self.path / rec["depth"], "depth image must have one channel")
        files = {"color": str(self.path / rec["color"])}
        if scale == DEPTH_SCALE:  # already in the stored format: a re-write copies the files
            files["depth"] = str(self.path / rec["depth"])
        return Frame(int(rec["id"]), rgb, depth, np.array(rec["pose"], np.float64).reshape(4, 4), K_color, K_depth,
                     conf, str(rec.get("name", "")), files)

    def iter_frames(self, stride: int = 1, max_frames: int | None = None) -> Iterator[Frame]:
        idx = list(range(0, len(self), max(1, stride)))[: max_frames or None]
        for i in idx:
            yield self.load_frame(i)

    def to_scene(self) -> Scene:
        loaders = [lambda i=i: self.load_frame(i) for i in range(len(self))]
        return Scene(self.name, loaders, self.cloud(), self.meta.get("source", {}), self.meta.get("transforms", {}))

    # --- ground truth -------------------------------------------------------------------------
    @property
    def has_ground_truth(self) -> bool:
        return (self.path / "labels.json").is_file() and (self.path / "part_ids.npy").is_file()

    def gt_parts(self) -> list[dict[str, Any]]:
        """labels.json "parts": [{"id", "object", "instance", "part", "affordance", "description"}, ...]."""
        if self._parts is None:
            p = self.path / "labels.json"
            self._parts = schema.check_parts(p, read_json(p))
        return self._parts

    def part_id_set(self) -> set[int]:
        return {int(p["id"]) for p in self.gt_parts()}

    def gt_part_ids(self) -> np.ndarray:
        """(N,) int32 part id per cloud point (-1 none), each an id of labels.json."""
        p = check_input_file(self.path / "part_ids.npy", "part id array")
        schema.check_part_ids_header(p, len(self.cloud()))  # before allocating what the header claims
        try:
            ids = np.load(p, allow_pickle=False)
        except (OSError, ValueError, EOFError) as exc:
            raise InputError(p, f"cannot read ({exc})") from None
        return schema.check_part_ids(p, ids, self.part_id_set())

    def gt_part_mask(self, frame_id: int) -> np.ndarray | None:
        """Per-frame part-id image (int32, -1 = none) when the scene ships 2D masks."""
        p = self.path / "gt" / f"{frame_id:06d}.part.png"
        if not p.is_file():
            return None
        return _imread(p).astype(np.int32) - 1

    def queries(self, path: str | Path | None = None) -> list[dict[str, Any]]:
        """[{"text": str, "targets": [part ids]}, ...] from the scene's queries.json or another file."""
        p = Path(path) if path else self.path / "queries.json"
        known = self.part_id_set() if (self.path / "labels.json").is_file() else None
        return schema.check_queries(p, read_json(p), known)


"""AnnotationLabeler: simulated detector + affordance model driven by a scene's ground truth.

Ground truth per frame comes from 2D part masks (`gt/NNNNNN.part.png`) or from 3D part ids on the
reference cloud (`part_ids.npy`, as SceneFun3D ships them). 3D labels are projected with depth-tested
visibility: every depth pixel (on a grid of about 40k samples) is back-projected and takes the part id
of its nearest cloud point, if that point lies within `max(3 voxels, 3 cm)`; a part hidden behind
another surface is therefore never seen. The ground truth then goes through a seeded imitation of real
perception, so the field never sees clean 3D labels:

  detector   misses (more for small objects), spurious boxes, box jitter, confusable wrong labels
             (knowledge "confusable"), masks at Mask R-CNN resolution (28x28 per box) with ragged edges;
  affordance per detected object, one heatmap per knowledge part, made like a class-activation map:
             the part's mask in the box pooled to 14x14 cells, shifted, blurred, noised, bilinearly
             upsampled and normalised to a peak of ~0.8-1.0; parts not visible in the crop (and parts
             of wrongly named objects) give weak blobs (peak ~0.3) that mostly stay below tau = 0.5.

DEFAULT_NOISE is the realistic level (`noise=1`); `noise` scales every rate and magnitude (0 = clean:
exact masks and heatmaps equal to the part masks; 2 = harsh), and the CAM resolution is `14 / noise`.
Output is deterministic per (seed, frame index), whatever frames are labelled or in which order.

Visual embedding per detection: a CLIP crop embedding when config "clip" names a CLIP model (through
ovaf_app.perception.models), else - the documented substitute - the text embedding of the detected
object's phrase ("a refrigerator"), with visual_encoder "text:<text model>".
"""
from __future__ import annotations

import hashlib
import math
from dataclasses import asdict, dataclass
from typing import Any, Iterable, Iterator, Mapping

import cv2
import numpy as np

from ..errors import InputError
from ..scene.model import Frame
from ..scene.store import SceneStore
from .annotations_config import AnnotationLabelerConfig, PerceptionNoise
from .base import AffordanceMap, Detection, FrameLabels
from .knowledge import Knowledge
from .text import TextEncoder



@dataclass
class _Instance:
    object: str
    instance: int
    parts: dict[str, list[int]]   # part name -> gt part ids


class AnnotationLabeler:
    """perception.base.Labeler from ground truth with simulated, seeded perception noise.

    Settings: perception/annotations_config.py (AnnotationLabelerConfig).
    """

    name = "annotations"

    needs_ground_truth = True

    def __init__(self, store: SceneStore, config: Mapping[str, Any] | AnnotationLabelerConfig | None = None,
                 noise: float | None = None, knowledge: Knowledge | None = None,
                 text_encoder: TextEncoder | None = None):
        cfg = self.cfg = (config if isinstance(config, AnnotationLabelerConfig)
                          else AnnotationLabelerConfig.from_mapping(config, noise))
        if not store.has_ground_truth:
            raise InputError(store.path, "has no ground truth (labels.json + part_ids.npy) for the annotations "
                                         "labeller; use --labeler models")
        self.store = store
        self.seed = cfg.seed
        self.noise_scale = cfg.noise
        self.noise = cfg.perception_noise()
        self.gt_source = cfg.gt_source
        # Parts the knowledge lacks are described by what the annotation says of them.
        self.knowledge = (knowledge or Knowledge.load(cfg.knowledge)).with_annotations(store.gt_parts())
        self.text = text_encoder or TextEncoder.load(cfg.text_encoder)
        self.clip_name = cfg.clip
        self._clip = None
        if self.clip_name:
            self._clip = _load_clip(str(self.clip_name), cfg.device)
            self.visual_encoder, self.visual_dim = f"clip:{self.clip_name}", int(self._clip.dim)
        else:
            self.visual_encoder, self.visual_dim = f"text:{self.text.name}", self.text.dim
            self.text.encode([self.knowledge.phrase(o) for o in self.knowledge.objects])  # one batch, then cached
        self._read_ground_truth()
        self._tree = None

    # --- Labeler interface ----------------------------------------------------------------------
    @classmethod
    def create(cls, store: SceneStore, config: dict[str, Any], noise: float | None,
               text: TextEncoder | None) -> "AnnotationLabeler":
        return cls(store, config, noise=noise, text_encoder=text)

    @staticmethod
    def cache_key(store: SceneStore, config: dict[str, Any], noise: float | None) -> dict[str, Any]:
        """Besides the config: the noise scale (--noise wins over the config's) and the ground truth's digest."""
        return {"noise": float(config.get("noise", 1.0) if noise is None else noise),
                "ground_truth": ground_truth_digest(store)}

    def config(self) -> dict[str, Any]:
        return {"labeler": self.name, "seed": self.seed, "noise_scale": self.noise_scale,
                "noise": asdict(self.noise), "gt_source": self.gt_source, "visual_encoder": self.visual_encoder,
                "knowledge": self.knowledge.digest, "gt_digest": self._gt_digest}

    def label_frames(self, frames: Iterable[Frame]) -> Iterator[FrameLabels]:
        for fr in frames:
            yield self.label_frame(fr)

    # --- ground truth ---------------------------------------------------------------------------
    def _read_ground_truth(self) -> None:
        parts = self.store.gt_parts()
        self.num_parts = 1 + max([int(p["id"]) for p in parts], default=-1)
        self.part_name = {}
        inst: dict[tuple[str, int], _Instance] = {}
        for p in parts:
            try:
                pid, obj, part = int(p["id"]), str(p["object"]), str(p["part"])
                key = (obj, int(p.get("instance", 0)))
            except (KeyError, TypeError, ValueError):
                raise InputError(self.store.path / "labels.json", f"part entry {p!r} needs id, object, part") from None
            inst.setdefault(key, _Instance(obj, key[1], {})).parts.setdefault(part, []).append(pid)
            self.part_name[pid] = part
        self.instances = list(inst.values())
        self.inst_of_part = np.full(self.num_parts + 1, -1, np.int32)  # last slot: index of "-1"
        for k, ins in enumerate(self.instances):
            for ids in ins.parts.values():
                self.inst_of_part[ids] = k
        self._gt_digest = hashlib.sha256(repr(sorted((p["id"], p["object"], p.get("instance", 0), p["part"])
                                                     for p in parts)).encode()).hexdigest()[:12]

    def _part_image(self, frame: Frame) -> np.ndarray:
        """(H, W) int32 gt part id per colour pixel (-1 none)."""
        H, W = frame.rgb.shape[:2]
        mask = None
        if self.gt_source in ("auto", "2d"):
            mask = self.store.gt_part_mask(frame.index)
            if mask is None and self.gt_source == "2d":
                raise InputError(self.store.path / "gt", f"no 2D part mask for frame {frame.index}")
        if mask is None:
            mask = self._project_3d(frame)
        if mask.shape != (H, W):
            mask = cv2.resize(mask.astype(np.float32), (W, H), interpolation=cv2.INTER_NEAREST).astype(np.int32)
        mask = mask.astype(np.int32)
        mask[(mask >= self.num_parts) | (mask < -1)] = -1
        return mask

    def _project_3d(self, frame: Frame) -> np.ndarray:
        """3D part ids -> depth-tested part image at the depth grid (nearest surface point per pixel)."""
        from scipy.spatial import cKDTree

        if self._tree is None:
            cloud = self.store.cloud()
            self._tree = cKDTree(cloud.xyz)
            self._cloud_ids = self.store.gt_part_ids()
            self._max_dist = max(3 * self.store.voxel, 0.03)
        depth = frame.depth
        h, w = depth.shape
        step = max(1, int(round(math.sqrt(h * w / 40_000))))
        d = depth[::step, ::step]
        K = frame.depth_intrinsics
        vv, uu = np.mgrid[0:d.shape[0], 0:d.shape[1]]
        valid = np.isfinite(d) & (d > 0)
        z = d[valid]
        x = (uu[valid] * step - K.cx) / K.fx * z
        y = (vv[valid] * step - K.cy) / K.fy * z
        world = np.stack([x, y, z], 1) @ frame.pose[:3, :3].T + frame.pose[:3, 3]
        out = np.full(d.shape, -1, np.int32)
        if len(z):
            dist, nn = self._tree.query(world, distance_upper_bound=self._max_dist, workers=-1)
            ids = np.full(len(z), -1, np.int32)
            ok = np.isfinite(dist)
            ids[ok] = self._cloud_ids[nn[ok]]
            out[valid] = ids
        H, W = frame.rgb.shape[:2]
        return cv2.resize(out.astype(np.float32), (W, H), interpolation=cv2.INTER_NEAREST).astype(np.int32)

    # --- simulated perception -------------------------------------------------------------------
    def label_frame(self, frame: Frame) -> FrameLabels:
        rng = np.random.default_rng([self.seed, int(frame.index) & 0x7FFFFFFF])
        nz = self.noise
        parts_img = self._part_image(frame)
        H, W = parts_img.shape
        inst_img = self.inst_of_part[parts_img]  # -1 maps through the last slot
        counts = np.bincount(inst_img[inst_img >= 0].ravel(), minlength=len(self.instances))
        dets: list[Detection] = []
        crops: list[np.ndarray] = []
        for k in np.nonzero(counts >= max(1, nz.min_pixels))[0]:
            area = int(counts[k])
            p_miss = min(0.95, nz.miss_rate + nz.small_miss * math.exp(-math.sqrt(area) / 30.0))
            if rng.random() < p_miss:
                continue
            ins = self.instances[k]
            det = self._true_detection(ins, inst_img == k, parts_img, area, rng)
            if det is not None:
                dets.append(det)
        for _ in range(rng.poisson(nz.spurious_per_frame)):
            dets.append(self._spurious_detection(H, W, rng))
        for det in dets:
            x0, y0, x1, y1 = (int(v) for v in det.box)
            crops.append(frame.rgb[y0:y1, x0:x1])
        self._embed(dets, crops)
        return FrameLabels(int(frame.index), dets)

    def _true_detection(self, ins: _Instance, mask: np.ndarray, parts_img: np.ndarray, area: int,
                        rng: np.random.Generator) -> Detection | None:
        nz = self.noise
        H, W = mask.shape
        ys, xs = np.nonzero(mask)
        box = np.array([xs.min(), ys.min(), xs.max() + 1, ys.max() + 1], np.float64)
        if nz.box_jitter > 0:
            side = np.array([box[2] - box[0], box[3] - box[1]] * 2)
            box = box + rng.normal(0, nz.box_jitter, 4) * side
        x0, y0, x1, y1 = _clip_box(box, W, H)
        if x1 - x0 < 2 or y1 - y0 < 2:
            return None
        name = ins.object
        wrong = False
        conf = self.knowledge.confusable(name)
        if conf and rng.random() < nz.wrong_label_rate:
            name, wrong = str(rng.choice(conf)), True
        det_mask = np.zeros((H, W), bool)
        det_mask[y0:y1, x0:x1] = _degrade_mask(mask[y0:y1, x0:x1], nz, rng)
        if not det_mask.any():
            return None
        score = float(np.clip(rng.normal(0.88 - 0.25 * math.exp(-math.sqrt(area) / 40.0), nz.score_std)
                              - (0.15 if wrong else 0.0), 0.3, 0.99))
        maps = []
        for part in self._parts_of(name, ins, wrong):
            ids = ins.parts.get(part, [])  # a wrong name's part of the same name lands on the true part
            pm = np.isin(parts_img[y0:y1, x0:x1], ids) if ids else None
            visible = pm is not None and pm.sum() >= 3
            if visible:
                heat = _cam_heat(pm.astype(np.float32), nz, rng, peak=rng.uniform(nz.peak_low, 1.0))
            else:
                heat = _blob_heat((y1 - y0, x1 - x0), det_mask[y0:y1, x0:x1], nz, rng,
                                  peak=nz.absent_peak * rng.uniform(0.5, 1.6) * (1.6 if wrong else 1.0))
            maps.append(self._map(name, part, heat, (x0, y0, x1, y1), (H, W)))
        return Detection(name, (float(x0), float(y0), float(x1), float(y1)), score, det_mask, maps)

    def _parts_of(self, name: str, ins: _Instance, wrong: bool) -> list[str]:
        """Parts the affordance model is asked for: the knowledge's for the detected name, plus (for a right
        name) annotated parts the knowledge lacks, which get template descriptions."""
        parts = self.knowledge.parts(name)
        return parts if wrong else list(dict.fromkeys(parts + list(ins.parts)))

    def _spurious_detection(self, H: int, W: int, rng: np.random.Generator) -> Detection:
        bw, bh = rng.uniform(0.06, 0.3) * W, rng.uniform(0.06, 0.3) * H
        cx, cy = rng.uniform(bw / 2, W - bw / 2), rng.uniform(bh / 2, H - bh / 2)
        x0, y0, x1, y1 = _clip_box(np.array([cx - bw / 2, cy - bh / 2, cx + bw / 2, cy + bh / 2]), W, H)
        name = str(rng.choice(self.knowledge.objects))
        yy, xx = np.mgrid[y0:y1, x0:x1]
        ell = ((xx + 0.5 - cx) / (bw / 2)) ** 2 + ((yy + 0.5 - cy) / (bh / 2)) ** 2 <= 1.0
        mask = np.zeros((H, W), bool)
        mask[y0:y1, x0:x1] = ell
        maps = [self._map(name, part, _blob_heat((y1 - y0, x1 - x0), ell, self.noise, rng,
                                                 peak=rng.uniform(0.3, 0.9)), (x0, y0, x1, y1), (H, W))
                for part in self.knowledge.parts(name)]
        return Detection(name, (float(x0), float(y0), float(x1), float(y1)), float(rng.uniform(0.3, 0.55)), mask, maps)

    def _map(self, name: str, part: str, heat_crop: np.ndarray, box: tuple[int, int, int, int],
             shape: tuple[int, int]) -> AffordanceMap:
        x0, y0, x1, y1 = box
        full = np.zeros(shape, np.float32)
        full[y0:y1, x0:x1] = heat_crop
        aff, desc = self.knowledge.describe(name, part)
        return AffordanceMap(part, aff, desc, full)

    def _embed(self, dets: list[Detection], crops: list[np.ndarray]) -> None:
        if not dets:
            return
        if self._clip is not None:
            emb = self._clip.embed_images([np.ascontiguousarray(c) for c in crops], 32)
        else:
            emb = self.text.encode([self.knowledge.phrase(d.object_name) for d in dets])
        for d, e in zip(dets, emb):
            d.visual_embedding = np.asarray(e, np.float32)


# --- helpers ----------------------------------------------------------------------------------------
def ground_truth_digest(store: SceneStore) -> str:
    """Content hash of labels.json + part_ids.npy and the names/sizes of the 2D masks."""
    h = hashlib.sha256()
    for name in ("labels.json", "part_ids.npy"):
        p = store.path / name
        h.update(p.read_bytes() if p.is_file() else b"-")
    gt = store.path / "gt"
    if gt.is_dir():
        for p in sorted(gt.iterdir()):
            h.update(f"{p.name}:{p.stat().st_size};".encode())
    return h.hexdigest()[:16]


def _load_clip(name: str, device: str):
    from ..device import resolve_device
    from .model_nets import ClipModel

    return ClipModel(name, resolve_device(str(device)), "float32")


def _clip_box(box: np.ndarray, W: int, H: int) -> tuple[int, int, int, int]:
    x0 = int(np.clip(np.floor(box[0]), 0, W - 1))
    y0 = int(np.clip(np.floor(box[1]), 0, H - 1))
    x1 = int(np.clip(np.ceil(box[2]), x0 + 1, W))
    y1 = int(np.clip(np.ceil(box[3]), y0 + 1, H))
    return x0, y0, x1, y1


def _degrade_mask(crop: np.ndarray, nz: PerceptionNoise, rng: np.random.Generator) -> np.ndarray:
    """An instance mask as a mask head predicts it: low resolution across the box, ragged edges."""
    h, w = crop.shape
    m = crop.astype(np.float32)
    if nz.mask_res and max(h, w) > nz.mask_res:
        small = cv2.resize(m, (min(w, nz.mask_res), min(h, nz.mask_res)), interpolation=cv2.INTER_AREA)
        m = cv2.resize(small, (w, h), interpolation=cv2.INTER_LINEAR)
    out = m > 0.5
    r = int(round(rng.uniform(-nz.mask_jitter_px, nz.mask_jitter_px)))
    if r:
        kernel = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * abs(r) + 1, 2 * abs(r) + 1))
        op = cv2.dilate if r > 0 else cv2.erode
        out = op(out.astype(np.uint8), kernel).astype(bool)
    return out


def _cam_heat(part: np.ndarray, nz: PerceptionNoise, rng: np.random.Generator, peak: float) -> np.ndarray:
    """A part mask (crop) -> a class-activation-like heatmap in [0, peak]."""
    h, w = part.shape
    if nz.cam_res == 0:
        return part * peak
    r = nz.cam_res
    cam = cv2.resize(part, (min(r, w), min(r, h)), interpolation=cv2.INTER_AREA)
    ch, cw = cam.shape
    dx, dy = rng.normal(0, nz.heat_offset, 2)
    if dx or dy:
        M = np.float32([[1, 0, dx], [0, 1, dy]])
        cam = cv2.warpAffine(cam, M, (cw, ch), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT)
    if nz.heat_blur > 0:
        cam = cv2.GaussianBlur(cam, (0, 0), nz.heat_blur)
    top = float(cam.max())
    if top <= 1e-6:
        return np.zeros((h, w), np.float32)
    cam = cam / top
    if nz.heat_noise > 0:
        cam = cam + rng.normal(0, nz.heat_noise, cam.shape).astype(np.float32)
    up = cv2.resize(np.clip(cam, 0, None), (w, h), interpolation=cv2.INTER_LINEAR)
    return (np.clip(up / max(float(up.max()), 1e-6), 0, 1) * peak).astype(np.float32)


def _blob_heat(shape: tuple[int, int], where: np.ndarray, nz: PerceptionNoise, rng: np.random.Generator,
               peak: float) -> np.ndarray:
    """A weak, misplaced response: a Gaussian blob at a random point of the detection mask."""
    h, w = shape
    if peak <= 0 or not where.any():
        return np.zeros((h, w), np.float32)
    ys, xs = np.nonzero(where)
    i = int(rng.integers(len(ys)))
    sig = max(1.0, 0.12 * max(h, w))
    yy, xx = np.mgrid[0:h, 0:w]
    g = np.exp(-((yy - ys[i]) ** 2 + (xx - xs[i]) ** 2) / (2 * sig * sig)).astype(np.float32)
    return np.clip(g * min(peak, 1.0), 0, 1).astype(np.float32)


__all__ = ["AnnotationLabeler"]

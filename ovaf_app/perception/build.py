"""FrameLabels across frames -> one compact LabelSet (the field's training set).

Per detection and affordance map (heatmaps H in [0, 1]):
  region      R = (H > tau) & detection mask. tau = 0.5 by default ("absolute"): our heatmaps are blurred
              part indicators normalised to a peak of ~0.8-1, so 0.5 sits at the part's edge, and a map
              that never reaches 0.5 (a part the model is unsure of) gives no region. tau_mode
              "percentile" reproduces the reference: tau = the 95th percentile of H inside the mask.
  description the map's text (knowledge sentence); its Sentence-BERT embedding is stored once per text.
  weight      w = sigmoid((H - t) / s) with t = 0.4, s = 0.1: the reference's t = 38.4, s = 8.372 on raw
              CAM values (peaks ~100) rescaled to [0, 1] heatmaps. w(0.5) = 0.73, w(0.9) = 0.99.
  composite   eq. 2 per detection: v_i = 1/m sum_j v_j * mean_{R_j}(w_j) (zero when no region), in
              LabelSet.det_aff_emb (not normalised: its length is the detection's affordance confidence).
Points: depth pixels are back-projected to world xyz (the frame's depth, depth intrinsics and pose,
colour looked up through the colour intrinsics, as in scene.fusion.backproject). A pixel takes the
smallest detection mask covering it (det id) and, inside that mask, the affordance of the smallest
region covering it (the more specific part: a handle's region inside a door's); other pixels get the
explicit background id 0 (inside a detection, or det id -1 outside all), with weight background_weight.
Per frame, a budget of target_points / frames points is drawn (target_points grown with clouds of more than
reference_cloud points: BuildConfig.for_cloud): 60 % from regions, 15 % from detection
background, 25 % from outside detections (unused quota moves to the other
groups); region pixels are drawn with probability ~ 1/sqrt(region size), so small parts (handles,
knobs, buttons) get enough points.
"""
from __future__ import annotations

import math
from dataclasses import asdict, dataclass, fields, replace
from typing import Any, Callable, Iterable, Iterator, Mapping

import numpy as np

from ..errors import OvafError
from ..scene.model import Frame
from .base import Detection, FrameLabels, Labeler
from .labelset import BACKGROUND_ID, BACKGROUND_TEXT, LabelSet
from .text import TextEncoder

TAU_MODES = ("absolute", "percentile")


@dataclass(frozen=True)
class BuildConfig:
    tau: float = 0.5                 # region threshold on [0, 1] heatmaps (tau_mode "absolute")
    tau_mode: str = "absolute"       # or "percentile": tau = tau_percentile-th percentile inside the mask
    tau_percentile: float = 95.0
    t: float = 0.4                   # dynamic weight centre
    s: float = 0.1                   # dynamic weight scale
    background_weight: float = 0.3   # loss weight of background points (id 0)
    target_points: int = 200_000     # total points over a scene whose cloud has up to reference_cloud points
    reference_cloud: int = 800_000   # a bigger cloud (a floor of rooms) gets target_points x its points / this,
    #                                  a room's density of labels (0: never scaled)
    region_share: float = 0.6
    detection_share: float = 0.15    # background inside detections; the rest (0.25) is outside detections
    min_depth: float = 0.1
    max_depth: float = 5.0
    seed: int = 0
    halo_share: float = 0.5          # perception/refine.py: a label owns a segment at this vote share; 0 = off
    halo_min_owned: int = 20         # samples on owned segments that make a label's other samples halo
    halo_link_voxels: float = 3.0    # halo = samples chained to the label's owned ones at most this many voxels
    #                                  apart (another instance lies apart and stays); 0: all off-segment samples
    confirm_voxels: float = 3.0      # perception/refine.py: region samples no other frame's sample in the 27 cells
    #                                  of this many voxels around names the same object leave; 0 = off
    confirm_min_others: int = 5      # ... when at least this many samples of other frames are there

    def for_cloud(self, n_cloud: int) -> "BuildConfig":
        """These settings for a scene cloud of `n_cloud` points: target_points scaled by n_cloud /
        reference_cloud beyond reference_cloud points."""
        if self.reference_cloud <= 0 or n_cloud <= self.reference_cloud:
            return self
        return replace(self, target_points=math.ceil(self.target_points * n_cloud / self.reference_cloud))

    @staticmethod
    def from_dict(d: Mapping[str, Any] | None) -> "BuildConfig":
        if d is not None and not isinstance(d, Mapping):
            raise OvafError(f"build config must be a table of settings, got {d!r}")
        d = dict(d or {})
        known = {f.name for f in fields(BuildConfig)}
        if set(d) - known:
            raise OvafError(f"build config: unknown keys {sorted(set(d) - known)} (known: {sorted(known)})")
        for f in fields(BuildConfig):
            v = d.get(f.name)
            if f.name in d and isinstance(f.default, (int, float)) and (isinstance(v, bool) or
                                                                          not isinstance(v, (int, float))):
                raise OvafError(f"build config: {f.name} must be a number, got {v!r}")
        cfg = BuildConfig(**d)
        if cfg.tau_mode not in TAU_MODES:
            raise OvafError(f"build config: tau_mode must be one of {TAU_MODES}")
        if cfg.s <= 0 or cfg.target_points < 1:
            raise OvafError("build config: s must be > 0 and target_points >= 1")
        if cfg.reference_cloud < 0:
            raise OvafError(f"build config: reference_cloud must be >= 0, got {cfg.reference_cloud}")
        if not 0.0 <= cfg.halo_share <= 1.0 or cfg.halo_min_owned < 1:
            raise OvafError("build config: halo_share must be in 0..1 and halo_min_owned >= 1")
        if not (math.isfinite(cfg.halo_link_voxels) and cfg.halo_link_voxels >= 0):
            raise OvafError(f"build config: halo_link_voxels must be a finite number >= 0, got "
                            f"{cfg.halo_link_voxels}")
        if not (math.isfinite(cfg.confirm_voxels) and cfg.confirm_voxels >= 0):
            raise OvafError(f"build config: confirm_voxels must be a finite number >= 0, got {cfg.confirm_voxels}")
        if cfg.confirm_min_others < 1:
            raise OvafError(f"build config: confirm_min_others must be >= 1, got {cfg.confirm_min_others}")
        return cfg


def dynamic_weight(h: np.ndarray, t: float, s: float) -> np.ndarray:
    """w = sigmoid((H - t) / s)."""
    return (1.0 / (1.0 + np.exp(-(np.asarray(h, np.float32) - t) / s))).astype(np.float32)


def region_threshold(heat: np.ndarray, mask: np.ndarray, cfg: BuildConfig) -> float:
    if cfg.tau_mode == "percentile":
        vals = heat[mask]
        return float(np.percentile(vals, cfg.tau_percentile)) if vals.size else math.inf
    return cfg.tau


class _Builder:
    """Accumulates sampled points and detection records frame by frame (memory ~ the output size)."""

    def __init__(self, cfg: BuildConfig, num_frames: int):
        self.cfg = cfg
        self.per_frame = max(1, int(math.ceil(cfg.target_points / max(1, num_frames))))
        self.texts: dict[str, int] = {BACKGROUND_TEXT: BACKGROUND_ID}
        self.text_info: list[dict[str, Any]] = [{"object": None, "part": None, "affordance": None}]
        self.cols: dict[str, list[np.ndarray]] = {k: [] for k in ("xyz", "rgb", "aff_id", "heat", "weight", "det_id",
                                                                  "frame")}
        self.detections: list[dict[str, Any]] = []
        self.det_emb: list[np.ndarray | None] = []
        self.det_maps: list[list[tuple[int, float]]] = []  # per detection: (aff id, mean region weight)

    def text_id(self, det: Detection, m) -> int:
        if m.description not in self.texts:
            self.texts[m.description] = len(self.texts)
            self.text_info.append({"object": det.object_name, "part": m.part, "affordance": m.affordance})
        return self.texts[m.description]

    def add(self, frame: Frame, labels: FrameLabels) -> dict[str, Any]:
        cfg = self.cfg
        H, W = frame.rgb.shape[:2]
        det_img = np.full((H, W), -1, np.int32)
        aff_img = np.zeros((H, W), np.int32)
        heat_img = np.zeros((H, W), np.float32)
        area_img = np.full((H, W), np.inf, np.float32)
        regions = []
        for det in labels.detections:
            gid = len(self.detections)
            mask = np.asarray(det.mask, bool)
            if mask.shape != (H, W):
                raise OvafError(f"labeller gave a {mask.shape} mask for a {H}x{W} frame {labels.frame_index}")
            ys, xs = np.nonzero(mask)
            maps_out = []
            if len(ys):
                y0, y1, x0, x1 = ys.min(), ys.max() + 1, xs.min(), xs.max() + 1
                m = mask[y0:y1, x0:x1]
                take = m & (area_img[y0:y1, x0:x1] > len(ys))  # the smallest covering mask wins
                det_img[y0:y1, x0:x1][take] = gid
                area_img[y0:y1, x0:x1][take] = len(ys)
                best_id = np.zeros(m.shape, np.int32)
                best = np.zeros(m.shape, np.float32)
                hmax = np.zeros(m.shape, np.float32)
                found = []
                for am in det.affordances:
                    aid = self.text_id(det, am)
                    h = np.asarray(am.heat, np.float32)[y0:y1, x0:x1]
                    hmax = np.maximum(hmax, h)
                    reg = (h > region_threshold(h, m, cfg)) & m
                    n_reg = int(reg.sum())
                    maps_out.append((aid, float(dynamic_weight(h[reg], cfg.t, cfg.s).mean()) if n_reg else 0.0))
                    if n_reg:
                        found.append((n_reg, aid, reg, h))
                for _, aid, reg, h in sorted(found, key=lambda f: -f[0]):  # overlaps: the smaller region wins
                    best_id[reg] = aid
                    best[reg] = h[reg]
                aff_img[y0:y1, x0:x1][take] = best_id[take]
                heat_img[y0:y1, x0:x1][take] = np.where(best_id[take] > 0, best[take], hmax[take])
                regions.append(int((best_id > 0).sum()))
            else:
                maps_out = [(self.text_id(det, am), 0.0) for am in det.affordances]
            self.detections.append({"frame": int(labels.frame_index), "object": det.object_name,
                                    "box": [float(v) for v in det.box], "score": float(det.score),
                                    "parts": [am.part for am in det.affordances],
                                    "aff_ids": [a for a, _ in maps_out],
                                    "weights": [round(w, 4) for _, w in maps_out]})
            self.det_emb.append(None if det.visual_embedding is None else np.asarray(det.visual_embedding, np.float32))
            self.det_maps.append(maps_out)
        n = self._sample(frame, det_img, aff_img, heat_img, labels.frame_index)
        return {"frame": int(labels.frame_index), "points": n, "detections": len(labels.detections)}

    def _sample(self, frame: Frame, det_img, aff_img, heat_img, frame_index: int) -> int:
        cfg = self.cfg
        depth = frame.depth
        K, C = frame.depth_intrinsics, frame.color_intrinsics
        valid = np.isfinite(depth) & (depth > cfg.min_depth) & (depth < cfg.max_depth)
        v, u = np.nonzero(valid)
        if not len(v):
            return 0
        z = depth[v, u].astype(np.float32)
        x = (u.astype(np.float32) - K.cx) / K.fx * z
        y = (v.astype(np.float32) - K.cy) / K.fy * z
        cu = np.clip(np.rint(x / z * C.fx + C.cx), 0, C.width - 1).astype(np.int32)
        cv = np.clip(np.rint(y / z * C.fy + C.cy), 0, C.height - 1).astype(np.int32)
        cu = np.minimum(cu, det_img.shape[1] - 1)
        cv = np.minimum(cv, det_img.shape[0] - 1)
        det = det_img[cv, cu]
        aff = aff_img[cv, cu]
        rng = np.random.default_rng([cfg.seed, int(frame_index) & 0x7FFFFFFF])
        groups = [np.nonzero(aff > 0)[0], np.nonzero((aff == 0) & (det >= 0))[0], np.nonzero(det < 0)[0]]
        shares = [cfg.region_share, cfg.detection_share, max(0.0, 1 - cfg.region_share - cfg.detection_share)]
        want = [int(round(self.per_frame * s)) for s in shares]
        for _ in range(2):  # hand quota a group cannot fill to the others
            spare = sum(max(0, w - len(g)) for w, g in zip(want, groups))
            want = [min(w, len(g)) for w, g in zip(want, groups)]
            room = [len(g) - w for w, g in zip(want, groups)]
            for i in range(3):
                if spare <= 0:
                    break
                add = min(room[i], spare)
                want[i] += add
                spare -= add
        reg_key = det[groups[0]].astype(np.int64) * 65536 + aff[groups[0]]
        _, inv, cnt = np.unique(reg_key, return_inverse=True, return_counts=True)
        reg_w = 1.0 / np.sqrt(cnt[inv].astype(np.float64))  # small parts (handles, knobs) get more points
        pick = np.concatenate([_weighted_pick(groups[0], want[0], reg_w, rng)]
                              + [rng.choice(g, w, replace=False) if w < len(g) else g
                                 for g, w in zip(groups[1:], want[1:])]).astype(np.int64)
        pick.sort()
        if not len(pick):
            return 0
        cam = np.stack([x[pick], y[pick], z[pick]], 1)
        world = cam @ frame.pose[:3, :3].T.astype(np.float32) + frame.pose[:3, 3].astype(np.float32)
        a = aff[pick]
        h = heat_img[cv[pick], cu[pick]]
        w = np.where(a > 0, dynamic_weight(h, cfg.t, cfg.s), np.float32(cfg.background_weight))
        self.cols["xyz"].append(world.astype(np.float32))
        self.cols["rgb"].append(frame.rgb[cv[pick], cu[pick]].astype(np.uint8))
        self.cols["aff_id"].append(a.astype(np.int32))
        self.cols["heat"].append(h.astype(np.float32))
        self.cols["weight"].append(w.astype(np.float32))
        self.cols["det_id"].append(det[pick].astype(np.int32))
        self.cols["frame"].append(np.full(len(pick), frame_index, np.int32))
        return int(len(pick))

    def finish(self, text: TextEncoder, visual_dim: int, meta: dict[str, Any]) -> LabelSet:
        aff_texts = list(self.texts)
        aff_emb = text.encode(aff_texts)
        D = len(self.detections)
        det_emb = np.zeros((D, visual_dim), np.float32)
        for i, e in enumerate(self.det_emb):
            if e is not None:
                det_emb[i] = e / max(float(np.linalg.norm(e)), 1e-12)
        comp = np.zeros((D, text.dim), np.float32)
        for i, maps in enumerate(self.det_maps):
            if maps:
                comp[i] = sum(aff_emb[a] * w for a, w in maps) / len(maps)
        cat = {k: (np.concatenate(v) if v else None) for k, v in self.cols.items()}
        empty = {"xyz": np.zeros((0, 3), np.float32), "rgb": np.zeros((0, 3), np.uint8),
                 "aff_id": np.zeros(0, np.int32), "heat": np.zeros(0, np.float32),
                 "weight": np.zeros(0, np.float32), "det_id": np.zeros(0, np.int32), "frame": np.zeros(0, np.int32)}
        cat = {k: (v if v is not None else empty[k]) for k, v in cat.items()}
        meta = {**meta, "aff_info": self.text_info, "build": asdict(self.cfg)}
        ls = LabelSet(cat["xyz"], cat["rgb"], cat["aff_id"], cat["heat"], cat["weight"], cat["det_id"],
                      aff_texts, aff_emb, det_emb, self.detections, meta, comp, cat["frame"])
        ls.validate()
        return ls


def _weighted_pick(idx: np.ndarray, k: int, w: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """k of idx without replacement, with probabilities ~ w (Efraimidis-Spirakis keys)."""
    if k >= len(idx):
        return idx
    keys = np.log(rng.random(len(idx))) / w
    return idx[np.argpartition(-keys, k - 1)[:k]]


def build_labelset(frames: Iterable[Frame], labeler: Labeler, text: TextEncoder, num_frames: int,
                   cfg: BuildConfig | None = None, meta: dict[str, Any] | None = None,
                   on_frame: Callable[[Frame, FrameLabels, dict[str, Any]], None] | None = None) -> LabelSet:
    """Run `labeler` over `frames` and turn its output into a LabelSet (streaming, one frame at a time)."""
    b = _Builder(cfg or BuildConfig(), num_frames)
    held: dict[int, Frame] = {}

    def feed() -> Iterator[Frame]:  # remember frames until their labels come back (labellers may batch)
        for fr in frames:
            held[int(fr.index)] = fr
            yield fr

    for fl in labeler.label_frames(feed()):
        fr = held.pop(int(fl.frame_index), None)
        if fr is None:
            raise OvafError(f"labeller {labeler.name} returned labels for unknown frame {fl.frame_index}")
        stats = b.add(fr, fl)
        if on_frame:
            on_frame(fr, fl, stats)
    return b.finish(text, int(labeler.visual_dim), meta or {})

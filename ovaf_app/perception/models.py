"""The ModelLabeler: real pretrained perception through `transformers`, each network loaded once, batched.

Per batch of frames: an open-vocabulary detector (OWLv2 / OWL-ViT) finds objects of the vocabulary; small crops
(shorter side < `superres_min_size`) are super-resolved; CLIPSeg turns each crop and each of its object's part
prompts into a heatmap (sigmoid of logits, in [0, 1], mapped back into the full frame, zero outside the box);
CLIP embeds every crop (L2-normalised). Every network is loaded once per process (perception/model_nets.py) and
each stage is one forward pass per batch, whatever the number of detections.

Prompts: the detector's queries are `detector_prompt` for each object and its synonyms (a patch's best query
names its object); CLIPSeg gets the referring expression `part_prompt` ("<part> of the <object>", what it was
trained on) or a part's own "prompt" from the knowledge, while the text that is embedded is the knowledge's
description. Settings: perception/models_config.py. With no weights reachable (offline, not cached) loading
raises a one-line OvafError naming the model and how to provide it.
"""
from __future__ import annotations

import collections
import math
from dataclasses import dataclass
from typing import Any, Iterable, Iterator, Mapping

import numpy as np

from ..scene.model import Frame
from .base import AffordanceMap, Detection, FrameLabels
from .knowledge import Knowledge, display_name
from .model_nets import ClipModel, Detector, Segmenter, load_model
from .models_config import ModelLabelerConfig
from .superres import CLASSICAL, ClassicalUpscaler, LearnedUpscaler


@dataclass(frozen=True)
class PartSpec:
    """One part the labeller segments for an object: what is embedded (description) and what CLIPSeg is asked."""

    part: str
    affordance: str
    description: str
    prompt: str


def _fill(template: str, **kw: str) -> str:
    try:
        return template.format_map(collections.defaultdict(str, kw)).strip()
    except (ValueError, IndexError):
        return template


def vocabulary_key(knowledge: Knowledge, name: str) -> str:
    """The knowledge key of a vocabulary word ("light switch" -> "light_switch", "television" -> "tv")."""
    objects = knowledge.data["objects"]
    for k in (name, name.replace(" ", "_"), name.lower(), name.lower().replace(" ", "_")):
        if k in objects:
            return k
    resolved = knowledge.resolve(name)
    return resolved if resolved in objects else name


def part_specs(knowledge: Knowledge, obj: str, part_prompt: str) -> list[PartSpec]:
    """The parts of `obj` with their affordance, description and CLIPSeg prompt; an object the knowledge does
    not know is one whole-object part named after it."""
    spec = knowledge.data["objects"].get(obj)
    rows = ([(p, v.get("prompt")) for p, v in spec["parts"].items()] if spec
            else [(obj, f"the {display_name(obj)}")])
    out = []
    for part, prompt in rows:
        aff, desc = knowledge.describe(obj, part)
        names = dict(object=display_name(obj), part=display_name(part), affordance=display_name(str(aff)))
        out.append(PartSpec(part, str(aff), _fill(str(desc), **names), _fill(str(prompt or part_prompt), **names)))
    return out


class ModelLabeler:
    """perception.base.Labeler over OWLv2/OWL-ViT + (super-resolution) + CLIPSeg + CLIP; see the module docstring."""

    name = "models"
    needs_ground_truth = False

    def __init__(self, config: Mapping[str, Any] | ModelLabelerConfig | None = None):
        from ..device import resolve_device

        cfg = self.cfg = config if isinstance(config, ModelLabelerConfig) else ModelLabelerConfig.from_mapping(config)
        self.device = resolve_device(str(cfg.device))
        self.knowledge = Knowledge.load(cfg.knowledge)
        words = cfg.vocabulary or sorted(self.knowledge.objects)
        self.vocabulary = list(dict.fromkeys(vocabulary_key(self.knowledge, str(v)) for v in words))
        self.queries, query_object = [], []
        for oi, obj in enumerate(self.vocabulary):
            names = [display_name(obj)] + (self.knowledge.synonyms(obj) if cfg.synonyms else [])
            for n in dict.fromkeys(names):
                self.queries.append(_fill(cfg.detector_prompt, object=n))
                query_object.append(oi)
        self.parts = {obj: part_specs(self.knowledge, obj, cfg.part_prompt) for obj in self.vocabulary}
        dt, bs = cfg.dtype, cfg.batch_sizes
        self.detector = Detector(cfg.detector, self.device, dt, self.queries, query_object)
        self.segmenter = Segmenter(cfg.segmenter, self.device, dt, bs.segmenter)
        self.clip = ClipModel(cfg.clip, self.device, dt)
        sr, min_size = str(cfg.superres), int(cfg.superres_min_size)
        if sr in CLASSICAL:
            self.upscaler = ClassicalUpscaler(sr, min_size)
        else:
            model = load_model("superres", "superres", sr, self.device, dt,
                               {"swin2sr": "Swin2SRForImageSuperResolution"}, tokenizer=False, processor=False)[0]
            self.upscaler = LearnedUpscaler(model, sr, self.device, min_size, bs.superres)
        self.visual_encoder = f"clip:{cfg.clip}"
        self.visual_dim = self.clip.dim

    @classmethod
    def create(cls, store: Any, config: Mapping[str, Any], noise: float | None, text: Any) -> "ModelLabeler":
        return cls(config)

    @staticmethod
    def cache_key(store: Any, config: Mapping[str, Any], noise: float | None) -> dict[str, Any]:
        """Nothing besides the config (the networks' names are in it)."""
        return {}

    def config(self) -> dict[str, Any]:
        """Everything that changes output (for cache hashing): models, prompts, vocabulary, thresholds, parts."""
        keep = self.cfg.hashed()
        keep["vocabulary"] = self.vocabulary
        keep["queries"] = self.queries
        keep["parts"] = {o: [[p.part, p.affordance, p.description, p.prompt] for p in ps] for o, ps in self.parts.items()}
        keep["labeler"] = self.name
        return keep

    def label_frames(self, frames: Iterable[Frame]) -> Iterator[FrameLabels]:
        batch: list[Frame] = []
        for f in frames:
            batch.append(f)
            if len(batch) >= int(self.cfg.batch_sizes.frames):
                yield from self._label_batch(batch)
                batch = []
        if batch:
            yield from self._label_batch(batch)

    def _label_batch(self, frames: list[Frame]) -> list[FrameLabels]:
        import cv2

        cfg, th = self.cfg, self.cfg.thresholds
        images = [np.ascontiguousarray(f.rgb[..., :3], dtype=np.uint8) for f in frames]
        found = self.detector.detect(images, float(th.detection), float(th.nms_iou), int(cfg.max_detections),
                                     float(th.min_box_px))
        # Every detection of the batch: (frame k, integer box, score, object); crops in the original pixels.
        dets, crops = [], []
        for k, (img, fd) in enumerate(zip(images, found)):
            H, W = img.shape[:2]
            for box, score, oi in fd:
                x0, y0 = int(math.floor(box[0])), int(math.floor(box[1]))
                x1, y1 = min(W, max(x0 + 1, int(math.ceil(box[2])))), min(H, max(y0 + 1, int(math.ceil(box[3]))))
                dets.append((k, (x0, y0, x1, y1), box, score, self.vocabulary[oi]))
                crops.append(img[y0:y1, x0:x1])
        crops_sr = self.upscaler.upscale(crops) if crops else []
        pairs: list[tuple[int, str]] = []
        for ci, (_, _, _, _, obj) in enumerate(dets):
            pairs += [(ci, p.prompt) for p in self.parts[obj]]
            if cfg.mask == "clipseg":
                pairs.append((ci, _fill(cfg.object_prompt, object=display_name(obj))))
        heats = self.segmenter.heatmaps(crops_sr, pairs) if pairs else []
        embs = self.clip.embed_images(crops_sr, int(cfg.batch_sizes.clip)) if crops_sr else []
        per_frame: list[list[Detection]] = [[] for _ in frames]
        hi = 0
        for ci, (k, (x0, y0, x1, y1), box, score, obj) in enumerate(dets):
            H, W = images[k].shape[:2]

            def to_frame(h: np.ndarray) -> np.ndarray:
                full = np.zeros((H, W), np.float32)
                full[y0:y1, x0:x1] = np.clip(cv2.resize(h, (x1 - x0, y1 - y0), interpolation=cv2.INTER_LINEAR), 0, 1)
                return full

            affs = []
            for p in self.parts[obj]:
                affs.append(AffordanceMap(p.part, p.affordance, p.description, to_frame(heats[hi])))
                hi += 1
            mask = np.zeros((H, W), bool)
            mask[y0:y1, x0:x1] = True
            if cfg.mask == "clipseg":
                obj_mask = to_frame(heats[hi]) > float(th.mask)
                hi += 1
                if obj_mask.sum() >= 0.02 * (x1 - x0) * (y1 - y0):
                    mask = obj_mask
            per_frame[k].append(Detection(obj, box, score, mask, affs, embs[ci]))
        return [FrameLabels(f.index, d) for f, d in zip(frames, per_frame)]

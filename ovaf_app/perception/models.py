"""The ModelLabeler: real pretrained perception through `transformers`, each network loaded once, batched.

Per batch of frames: an open-vocabulary detector (OWLv2 / OWL-ViT) finds objects of the vocabulary;
small crops (shorter side < 128 px) are super-resolved; CLIPSeg turns each crop and each of its
object's part prompts into a heatmap (sigmoid of logits, in [0, 1], mapped back into the full frame,
zero outside the box); CLIP embeds every crop (L2-normalised). The reference instead rebuilt its
networks for every detection and fed the detector a wrapped-around image; here every network is
loaded once per process (`LOAD_COUNTS` records loads) and each stage is one forward pass per batch,
whatever the number of detections. Text embeddings (detector queries, CLIPSeg prompts) are computed
once per text and kept.

Prompts: the detector's queries are "a photo of a <name>" for each object and its synonyms (a patch's
best query names its object); CLIPSeg gets the referring expression "<part> of the <object>" (what it
was trained on) or a part's own "prompt" from the knowledge file, while the text that is embedded is
the knowledge file's description. Detector input is prepared on the device in torch with the
processor's geometry (OWLv2: pad bottom/right to a square with grey 0.5, then an antialiased resize to
the model's input size), as the PIL processor costs ~0.4 s a frame; CLIPSeg crops are resized to its
square input exactly (no centre crop), so heatmaps map back onto the box by resizing.

Instance mask per detection ("mask"): "clipseg" (default) = CLIPSeg's object-prompt heatmap > the mask
threshold (0.5) inside the box, falling back to the whole box when that leaves fewer than 2 % of the box;
"box" = the box itself.

Config keys (all optional; models by hub name or local `save_pretrained` folder):
  detector        OWLv2/OWL-ViT model            (default "google/owlv2-base-patch16-ensemble")
  segmenter       CLIPSeg model                  (default "CIDAS/clipseg-rd64-refined")
  clip            CLIP model for crop embeddings (default "openai/clip-vit-base-patch32")
  superres        "bicubic" | "lanczos" | a Swin2SR model name/folder (default "bicubic")
  superres_min_size  crops whose shorter side is below this are upscaled (default 128)
  device          "auto" | "cpu" | "cuda[:N]"    (default "auto"; does not change output, not hashed)
  dtype           "float32" | "float16" | "bfloat16" (default "float32")
  vocabulary      list of object names (default: every object of the knowledge, i.e. the ontology's
                  indoor categories refined by the knowledge file)
  knowledge       path of a user knowledge JSON merged over ovaf_app/data/affordances.json
  synonyms        also query the knowledge file's synonyms of each object (default true)
  detector_prompt "a photo of a {object}";  part_prompt "{part} of the {object}";  object_prompt "a {object}"
  mask            "clipseg" | "box"
  max_detections  per frame, after NMS (default 20)
  thresholds      {"detection": 0.2 (OWL sigmoid score), "nms_iou": 0.5 (class-agnostic NMS),
                   "mask": 0.5, "min_box_px": 8 (smaller boxes are dropped)}
  batch_sizes     {"frames": 4, "segmenter": 32 (crops per vision pass; prompts per decoder pass x4),
                   "clip": 32, "superres": 8}  (do not change output, not hashed)
Unknown top-level keys are ignored (a config file may carry other stages' settings); unknown keys inside
"thresholds"/"batch_sizes" are errors. With no weights reachable (offline, not cached) loading raises a
one-line OvafError naming the model and how to provide it.
"""
from __future__ import annotations

import collections
import copy
import json
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Iterable, Iterator

import numpy as np

from ..errors import OvafError
from ..scene.model import Frame
from .base import AffordanceMap, Detection, FrameLabels
from .superres import CLASSICAL, ClassicalUpscaler, LearnedUpscaler

KNOWLEDGE_FILE = Path(__file__).resolve().parents[1] / "data" / "affordances.json"

DEFAULTS: dict[str, Any] = {
    "detector": "google/owlv2-base-patch16-ensemble",
    "segmenter": "CIDAS/clipseg-rd64-refined",
    "clip": "openai/clip-vit-base-patch32",
    "superres": "bicubic",
    "superres_min_size": 128,
    "device": "auto",
    "dtype": "float32",
    "vocabulary": None,
    "knowledge": None,
    "synonyms": True,
    "detector_prompt": "a photo of a {object}",
    "part_prompt": "{part} of the {object}",
    "object_prompt": "a {object}",
    "mask": "clipseg",
    "max_detections": 20,
    "thresholds": {"detection": 0.2, "nms_iou": 0.5, "mask": 0.5, "min_box_px": 8},
    "batch_sizes": {"frames": 4, "segmenter": 32, "clip": 32, "superres": 8},
}
# Used when no knowledge file is readable: object -> [(part, affordance)].
BUILTIN_PARTS: dict[str, list[tuple[str, str]]] = {
    "refrigerator": [("handle", "pull"), ("door", "open")],
    "microwave": [("handle", "pull"), ("door", "open"), ("button", "press")],
    "oven": [("knob", "rotate"), ("door", "open")],
    "cabinet": [("handle", "pull"), ("door", "open")],
    "drawer": [("handle", "pull")],
    "dishwasher": [("handle", "pull")],
    "faucet": [("handle", "rotate")],
    "kettle": [("handle", "hold")],
    "mug": [("handle", "hold")],
    "door": [("handle", "turn")],
    "light switch": [("switch", "press")],
    "laptop": [("keyboard", "type")],
    "chair": [("seat", "sit")],
    "table": [("top", "place")],
}
# Loads per (role, model) in this process: every network is loaded once (tests check this).
LOAD_COUNTS: collections.Counter = collections.Counter()
_LOADED: dict[tuple, Any] = {}


@dataclass(frozen=True)
class PartSpec:
    part: str
    affordance: str
    description: str
    prompt: str


# ----------------------------------------------------------------------------------------------- knowledge
def _display(name: str) -> str:
    """Knowledge keys use underscores ("light_switch"); prompts use words."""
    return name.replace("_", " ")


def _fill(template: str, **kw: str) -> str:
    try:
        return template.format_map(collections.defaultdict(str, kw)).strip()
    except (ValueError, IndexError):
        return template


def _read_json(path: Path) -> dict:
    try:
        data = json.loads(Path(path).read_text())
    except (OSError, ValueError):
        return {}
    return data if isinstance(data, dict) else {}


def _merge(base: dict, over: dict) -> dict:
    out = copy.deepcopy(base)
    for k, v in over.items():
        out[k] = _merge(out[k], v) if isinstance(v, dict) and isinstance(out.get(k), dict) else copy.deepcopy(v)
    return out


def _part_entries(entry: Any) -> list[tuple[str, str, str | None, str | None]]:
    """(part, affordance, description, prompt) from an object entry; tolerant of several shapes."""
    rows: list[tuple[str, str, str | None, str | None]] = []
    if not isinstance(entry, dict):
        return rows
    parts = entry.get("parts")
    if isinstance(parts, dict):  # {"handle": {"affordance": "pull", "description": ...}}
        for name, p in parts.items():
            p = p if isinstance(p, dict) else {"affordance": p}
            aff = p.get("affordance") or (p.get("affordances") or [""])[0]
            rows.append((str(name), str(aff or ""), p.get("description"), p.get("prompt")))
    elif isinstance(parts, list):  # [{"name"/"part": ..., "affordance": ...}] or ["handle", ...]
        for p in parts:
            p = p if isinstance(p, dict) else {"name": p}
            rows.append((str(p.get("name") or p.get("part")), str(p.get("affordance") or ""), p.get("description"),
                         p.get("prompt")))
    affs = entry.get("affordances")  # {"open": {"parts": [...], "description": ...}}
    if isinstance(affs, dict):
        for aff, a in affs.items():
            a = a if isinstance(a, dict) else {"parts": a}
            for p in a.get("parts") or []:
                rows.append((str(p if not isinstance(p, dict) else p.get("name")), str(aff), a.get("description"), None))
    return [r for r in rows if r[0] and r[0] != "None"]


class _Knowledge:
    """Objects, synonyms and part specs, read defensively from the knowledge JSON (or the built-in table)."""

    def __init__(self, user_path: str | None, part_prompt: str):
        data = _read_json(KNOWLEDGE_FILE)
        if user_path:
            if not Path(user_path).is_file():
                raise OvafError(f"{user_path}: knowledge file not found (config key 'knowledge')")
            data = _merge(data, _read_json(Path(user_path)))
        objects = data.get("objects", {})
        if isinstance(objects, list):
            objects = {str(o.get("name")): o for o in objects if isinstance(o, dict) and o.get("name")}
        templates = {k: v.get("template") for k, v in (data.get("affordances") or {}).items() if isinstance(v, dict)}
        self.objects: dict[str, dict] = objects if isinstance(objects, dict) and objects else {
            k: {"parts": {p: {"affordance": a} for p, a in v}} for k, v in BUILTIN_PARTS.items()}
        self.templates = templates
        self.part_prompt = part_prompt
        self._describe = None
        self._resolve = None
        try:  # the shared knowledge module, when present, is the authority on descriptions
            from .knowledge import Knowledge
        except ImportError:
            Knowledge = None  # type: ignore[assignment]
        if Knowledge is not None and hasattr(Knowledge, "load"):
            full = Knowledge.load(user_path)  # bad user files raise here
            self._describe = getattr(full, "describe", None)
            # The default vocabulary is the ontology's (its categories refined by the hand-written file).
            self.objects = dict(full.data.get("objects") or self.objects)
            self._resolve = full.resolve

    def key(self, name: str) -> str:
        """The knowledge key of a vocabulary word ("light switch" -> "light_switch" when that is known)."""
        for k in (name, name.replace(" ", "_"), name.lower(), name.lower().replace(" ", "_")):
            if k in self.objects:
                return k
        resolved = self._resolve(name) if self._resolve is not None else name  # a synonym ("television")
        return resolved if resolved in self.objects else name

    def synonyms(self, obj: str) -> list[str]:
        syn = self.objects.get(obj, {}).get("synonyms") if isinstance(self.objects.get(obj), dict) else None
        return [str(s) for s in syn] if isinstance(syn, list) else []

    def parts(self, obj: str) -> list[PartSpec]:
        rows = _part_entries(self.objects.get(obj, {}))
        if not rows:  # an object the knowledge does not know: one whole-object "part"
            rows = [(obj, "use", f"use the {_display(obj)}", f"the {_display(obj)}")]
        specs, seen = [], set()
        for part, aff, desc, prompt in rows:
            if part in seen:
                continue
            seen.add(part)
            if self._describe is not None:
                try:
                    aff, desc = self._describe(obj, part)
                except Exception:
                    pass
            names = dict(object=_display(obj), part=_display(part), affordance=_display(str(aff)))
            if not desc:
                desc = _fill(self.templates.get(aff) or "{affordance} the {object} {part}", **names)
            specs.append(PartSpec(part, str(aff), _fill(str(desc), **names), _fill(str(prompt or self.part_prompt),
                                                                                  **names)))
        return specs


# ------------------------------------------------------------------------------------------------- loading
def _missing(role: str, key: str, name: str, exc: Exception) -> OvafError:
    first = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
    if Path(name).exists():
        return OvafError(f"{role} model folder {name} cannot be loaded ({first}); it must hold a transformers "
                         f"save_pretrained() model (config.json, weights, tokenizer/preprocessor files)")
    return OvafError(f"{role} model '{name}' is not available offline ({first[:120]}): download it once on a machine "
                     f"with internet (`hf download {name}`, or run with HF_HUB_OFFLINE=0), or set "
                     f"\"{key}\" in the labeller config (--config FILE) to a local folder holding it")


def _load(role: str, key: str, name: str, device: str, dtype: str, kinds: dict[str, str],
          tokenizer: bool = True, processor: bool = True) -> tuple[Any, Any, Any]:
    """(model, tokenizer, image processor) for `name`, loaded once per process and device."""
    cache_key = (role, name, device, dtype)
    if cache_key in _LOADED:
        return _LOADED[cache_key]
    import torch
    import transformers

    try:
        cfg = transformers.AutoConfig.from_pretrained(name)
        if cfg.model_type not in kinds:
            raise OvafError(f"{role} model '{name}' is a {cfg.model_type!r} model; expected one of "
                            f"{', '.join(sorted(kinds))} (config key \"{key}\")")
        model = getattr(transformers, kinds[cfg.model_type]).from_pretrained(name)
        tok = transformers.AutoTokenizer.from_pretrained(name) if tokenizer else None
        proc = transformers.AutoImageProcessor.from_pretrained(name) if processor else None
    except OvafError:
        raise
    except (OSError, ValueError, KeyError, ImportError) as exc:
        raise _missing(role, key, name, exc) from None
    model = model.to(device=device, dtype=getattr(torch, dtype)).eval()
    LOAD_COUNTS[(role, name)] += 1
    _LOADED[cache_key] = (model, tok, proc)
    return _LOADED[cache_key]


def _pooled(out: Any) -> Any:
    """get_*_features returns a tensor (transformers 4) or an output with pooler_output (5)."""
    return out if hasattr(out, "ndim") else out.pooler_output


def _normalise(x: Any) -> Any:
    import torch

    return x / torch.linalg.norm(x, dim=-1, keepdim=True).clamp_min(1e-12)


def _tokens(tokenizer: Any, texts: list[str], max_length: int, device: str, pad_to_max: bool = False) -> dict:
    """Token ids truncated to the text tower's length; padded to it (as OWL's processor does) or to the longest."""
    enc = tokenizer(texts, return_tensors="pt", padding="max_length" if pad_to_max else True, truncation=True,
                    max_length=max_length)
    return {"input_ids": enc["input_ids"].to(device), "attention_mask": enc["attention_mask"].to(device)}


# ----------------------------------------------------------------------------------------------- detector
def nms(boxes: np.ndarray, scores: np.ndarray, iou: float) -> list[int]:
    """Greedy class-agnostic non-maximum suppression; ties broken by index (deterministic)."""
    order = sorted(range(len(scores)), key=lambda i: (-scores[i], i))
    keep: list[int] = []
    area = (boxes[:, 2] - boxes[:, 0]) * (boxes[:, 3] - boxes[:, 1])
    for i in order:
        if keep:
            k = np.asarray(keep)
            x0 = np.maximum(boxes[i, 0], boxes[k, 0]); y0 = np.maximum(boxes[i, 1], boxes[k, 1])
            x1 = np.minimum(boxes[i, 2], boxes[k, 2]); y1 = np.minimum(boxes[i, 3], boxes[k, 3])
            inter = np.clip(x1 - x0, 0, None) * np.clip(y1 - y0, 0, None)
            if np.any(inter / np.maximum(area[i] + area[k] - inter, 1e-9) > iou):
                continue
        keep.append(i)
    return keep


class _Detector:
    """OWLv2 / OWL-ViT with the vocabulary's text queries embedded once."""

    KINDS = {"owlv2": "Owlv2ForObjectDetection", "owlvit": "OwlViTForObjectDetection"}

    def __init__(self, name: str, device: str, dtype: str, queries: list[str], query_object: list[int]):
        self.model, self.tokenizer, self.processor = _load("detector", "detector", name, device, dtype, self.KINDS)
        self.name, self.device = name, device
        self.padded_square = self.model.config.model_type == "owlv2"  # OWLv2 pads to a square before resizing
        self.queries, self.query_object = queries, np.asarray(query_object)
        self._query_embeds = None

    def query_embeds(self) -> Any:
        if self._query_embeds is None:
            import torch

            base = self.model.base_model
            n_pos = self.model.config.text_config.max_position_embeddings
            with torch.inference_mode():
                self._query_embeds = _normalise(_pooled(base.get_text_features(
                    **_tokens(self.tokenizer, self.queries, n_pos, self.device, pad_to_max=True))))
        return self._query_embeds

    def pixels(self, images: list[np.ndarray]) -> Any:
        """The processor's geometry, done on the device in torch (the PIL processor costs ~0.4 s a frame):
        OWLv2 pads bottom/right to a square with grey 0.5, both resize to the model's input size, then normalise."""
        import torch
        import torch.nn.functional as F

        S = int(self.model.config.vision_config.image_size)
        mean = torch.tensor(getattr(self.processor, "image_mean", None) or [0.48145466, 0.4578275, 0.40821073])
        std = torch.tensor(getattr(self.processor, "image_std", None) or [0.26862954, 0.26130258, 0.27577711])
        out = []
        with torch.inference_mode():
            for img in images:
                x = torch.from_numpy(np.ascontiguousarray(img)).to(self.device).permute(2, 0, 1).float() / 255.0
                if self.padded_square:
                    side = max(x.shape[1:])
                    x = F.pad(x, (0, side - x.shape[2], 0, side - x.shape[1]), value=0.5)
                x = F.interpolate(x[None], size=(S, S), mode="bilinear", antialias=True, align_corners=False)[0]
                out.append((x - mean.to(x)[:, None, None]) / std.to(x)[:, None, None])
            return torch.stack(out).to(next(self.model.parameters()).dtype)

    def logits_boxes(self, images: list[np.ndarray]) -> tuple[Any, Any]:
        """(B, patches, queries) logits and (B, patches, 4) cxcywh boxes, relative."""
        import torch

        q = self.query_embeds()
        pv = self.pixels(images)
        dtype = pv.dtype
        with torch.inference_mode():
            fmap = self.model.image_embedder(pixel_values=pv)[0]
            b, h, w, d = fmap.shape
            feats = fmap.reshape(b, h * w, d)
            mask = torch.ones(b, q.shape[0], dtype=torch.bool, device=q.device)
            logits = self.model.class_predictor(feats, q[None].expand(b, -1, -1).to(dtype), mask)[0]
            boxes = self.model.box_predictor(feats, fmap)
        return logits.float(), boxes.float()

    def detect(self, images: list[np.ndarray], threshold: float, iou: float, max_det: int,
               min_box: float) -> list[list[tuple[tuple[float, float, float, float], float, int]]]:
        """Per image: [(x0, y0, x1, y1) pixels, score, object index], best first."""
        logits, boxes = self.logits_boxes(images)
        scores_all = logits.sigmoid().cpu().numpy()
        boxes_all = boxes.cpu().numpy()
        out = []
        for img, sc, bx in zip(images, scores_all, boxes_all):
            H, W = img.shape[:2]
            qi = sc.argmax(axis=1)
            s = sc[np.arange(len(qi)), qi]
            xyxy = np.concatenate([bx[:, :2] - bx[:, 2:] / 2, bx[:, :2] + bx[:, 2:] / 2], axis=1)
            xyxy *= (max(H, W),) * 4 if self.padded_square else (W, H, W, H)
            xyxy = np.clip(xyxy, 0, [W, H, W, H])
            ok = (s > threshold) & (xyxy[:, 2] - xyxy[:, 0] >= min_box) & (xyxy[:, 3] - xyxy[:, 1] >= min_box)
            idx = np.flatnonzero(ok)
            keep = [idx[k] for k in nms(xyxy[idx], s[idx], iou)][:max_det]
            out.append([(tuple(float(v) for v in xyxy[k]), float(s[k]), int(self.query_object[qi[k]])) for k in keep])
        return out


# ---------------------------------------------------------------------------------------------- segmenter
class _Segmenter:
    """CLIPSeg: the vision encoder runs once per crop, the light decoder once per (crop, prompt) pair."""

    KINDS = {"clipseg": "CLIPSegForImageSegmentation"}

    def __init__(self, name: str, device: str, dtype: str, crop_batch: int):
        self.model, self.tokenizer, proc = _load("segmenter", "segmenter", name, device, dtype, self.KINDS)
        self.name, self.device, self.crop_batch = name, device, max(1, int(crop_batch))
        self.size = int(self.model.config.vision_config.image_size)
        self.mean = np.asarray(getattr(proc, "image_mean", None) or [0.485, 0.456, 0.406], np.float32)
        self.std = np.asarray(getattr(proc, "image_std", None) or [0.229, 0.224, 0.225], np.float32)
        self._cond: dict[str, Any] = {}

    def conditionals(self, prompts: list[str]) -> Any:
        """(n, projection_dim) text conditionals; each prompt's embedding computed once and kept."""
        import torch

        new = sorted({p for p in prompts if p not in self._cond})
        if new:
            with torch.inference_mode():
                n_pos = self.model.config.text_config.max_position_embeddings
                emb = _pooled(self.model.clip.get_text_features(**_tokens(self.tokenizer, new, n_pos, self.device)))
            self._cond.update(zip(new, emb))
        return torch.stack([self._cond[p] for p in prompts])

    def _pixels(self, crops: list[np.ndarray]) -> Any:
        import cv2
        import torch

        # Resized to the square input exactly (no centre crop), so heatmaps map back onto the box by resizing.
        x = np.stack([cv2.resize(c, (self.size, self.size), interpolation=cv2.INTER_CUBIC) for c in crops])
        x = (x.astype(np.float32) / 255.0 - self.mean) / self.std
        dtype = next(self.model.parameters()).dtype
        return torch.from_numpy(x).permute(0, 3, 1, 2).to(self.device, dtype)

    def heatmaps(self, crops: list[np.ndarray], pairs: list[tuple[int, str]]) -> list[np.ndarray]:
        """Sigmoid heatmaps (size x size float32) for every (crop index, prompt) pair."""
        import torch

        out: list[np.ndarray | None] = [None] * len(pairs)
        layers = [i + 1 for i in self.model.config.extract_layers]  # hidden_states[0] is the embedding output
        for c0 in range(0, len(crops), self.crop_batch):
            sel = [k for k, (ci, _) in enumerate(pairs) if c0 <= ci < c0 + self.crop_batch]
            if not sel:
                continue
            with torch.inference_mode():
                vis = self.model.clip.vision_model(pixel_values=self._pixels(crops[c0:c0 + self.crop_batch]),
                                                   output_hidden_states=True)
                acts = [vis.hidden_states[i] for i in layers]
                step = self.crop_batch * 4
                for p0 in range(0, len(sel), step):
                    chunk = sel[p0:p0 + step]
                    rows = torch.as_tensor([pairs[k][0] - c0 for k in chunk], device=acts[0].device)
                    cond = self.conditionals([pairs[k][1] for k in chunk])
                    logits = self.model.decoder([a[rows] for a in acts], cond).logits
                    if logits.ndim == 2:  # the decoder squeezes a batch of one
                        logits = logits[None]
                    heat = logits.float().sigmoid().cpu().numpy()
                    for j, k in enumerate(chunk):
                        out[k] = heat[j]
        return out  # type: ignore[return-value]


# ----------------------------------------------------------------------------------------------------- CLIP
class ClipModel:
    """A CLIP checkpoint (hub name or local folder) with its processor: `embed_images(crops, batch)` gives
    L2-normalised image embeddings (the labellers' crop embeddings); ClipTextEncoder uses its text tower."""

    KINDS = {"clip": "CLIPModel"}

    def __init__(self, name: str, device: str, dtype: str, tokenizer: bool = False, processor: bool = True):
        self.model, self.tokenizer, self.processor = _load("clip", "clip", name, device, dtype, self.KINDS,
                                                           tokenizer=tokenizer, processor=processor)
        self.name, self.device = name, device
        self.dim = int(self.model.config.projection_dim)

    def embed_images(self, crops: list[np.ndarray], batch: int) -> np.ndarray:
        import torch

        dtype = next(self.model.parameters()).dtype
        out = []
        for s in range(0, len(crops), max(1, batch)):
            pv = self.processor(images=crops[s:s + batch], return_tensors="pt")["pixel_values"].to(self.device, dtype)
            with torch.inference_mode():
                out.append(_normalise(_pooled(self.model.get_image_features(pixel_values=pv)).float()).cpu().numpy())
        return np.concatenate(out).astype(np.float32) if out else np.zeros((0, self.dim), np.float32)


class ClipTextEncoder:
    """CLIP's text tower, for the query side of a visual head trained on CLIP crop embeddings.

    Same surface as perception.text.TextEncoder: `.name` (= "clip:<model>", the labeller's visual_encoder),
    `.dim`, `.encode(texts) -> (n, dim) float32 L2-normalised` (each text embedded once per process).
    """

    _instances: dict[tuple[str, str], "ClipTextEncoder"] = {}

    def __init__(self, clip: ClipModel, name: str):
        self._clip, self.name, self.dim = clip, f"clip:{name}", clip.dim
        self._cache: dict[str, np.ndarray] = {}

    @classmethod
    def load(cls, name_or_path: str | None = None, device: str = "auto") -> "ClipTextEncoder":
        from ..device import resolve_device

        name = name_or_path or DEFAULTS["clip"]
        name = name[5:] if name.startswith("clip:") else name
        dev = resolve_device(device)
        if (name, dev) not in cls._instances:
            cls._instances[(name, dev)] = cls(ClipModel(name, dev, "float32", tokenizer=True, processor=True), name)
        return cls._instances[(name, dev)]

    def encode(self, texts: list[str]) -> np.ndarray:
        import torch

        new = [t for t in dict.fromkeys(texts) if t not in self._cache]
        if new:
            clip = self._clip
            tok = clip.tokenizer
            if tok is None:  # the labeller loaded this model without its tokenizer
                import transformers

                tok = clip.tokenizer = transformers.AutoTokenizer.from_pretrained(clip.name)
            n_pos = clip.model.config.text_config.max_position_embeddings
            with torch.inference_mode():
                emb = _normalise(_pooled(clip.model.get_text_features(**_tokens(tok, new, n_pos, clip.device))).float())
            self._cache.update(zip(new, emb.cpu().numpy().astype(np.float32)))
        if not texts:
            return np.zeros((0, self.dim), np.float32)
        return np.stack([self._cache[t] for t in texts])


# ------------------------------------------------------------------------------------------------ labeller
def _resolve_config(config: dict | None) -> dict[str, Any]:
    cfg = copy.deepcopy(DEFAULTS)
    for k, v in (config or {}).items():
        if k in ("thresholds", "batch_sizes"):
            if not isinstance(v, dict) or set(v) - set(DEFAULTS[k]):
                bad = sorted(set(v) - set(DEFAULTS[k])) if isinstance(v, dict) else v
                raise OvafError(f"labeller config: unknown {k} entries {bad}; known: {', '.join(DEFAULTS[k])}")
            cfg[k].update(v)
        elif k in DEFAULTS and v is not None:
            cfg[k] = v
    for key in ("detector", "segmenter", "clip", "superres"):  # local folders by absolute path (query side reloads)
        if str(cfg[key]) not in CLASSICAL and Path(str(cfg[key])).is_dir():
            cfg[key] = str(Path(str(cfg[key])).resolve())
    if cfg["mask"] not in ("clipseg", "box"):
        raise OvafError(f"labeller config: mask must be 'clipseg' or 'box', not {cfg['mask']!r}")
    if cfg["dtype"] not in ("float32", "float16", "bfloat16"):
        raise OvafError(f"labeller config: dtype must be float32, float16 or bfloat16, not {cfg['dtype']!r}")
    if cfg["vocabulary"] is not None and (not isinstance(cfg["vocabulary"], list) or not cfg["vocabulary"]):
        raise OvafError("labeller config: vocabulary must be a non-empty list of object names")
    return cfg


class ModelLabeler:
    """perception.base.Labeler over OWLv2/OWL-ViT + (super-resolution) + CLIPSeg + CLIP; see the module docstring."""

    name = "models"

    def __init__(self, config: dict | None = None):
        from ..device import resolve_device

        self.cfg = _resolve_config(config)
        self.device = resolve_device(str(self.cfg["device"]))
        self.knowledge = _Knowledge(self.cfg["knowledge"], self.cfg["part_prompt"])
        words = self.cfg["vocabulary"] or sorted(self.knowledge.objects)
        self.vocabulary = list(dict.fromkeys(self.knowledge.key(str(v)) for v in words))
        self.queries, query_object = [], []
        for oi, obj in enumerate(self.vocabulary):
            names = [_display(obj)] + (self.knowledge.synonyms(obj) if self.cfg["synonyms"] else [])
            for n in dict.fromkeys(names):
                self.queries.append(_fill(self.cfg["detector_prompt"], object=n))
                query_object.append(oi)
        self.parts = {obj: self.knowledge.parts(obj) for obj in self.vocabulary}
        dt, bs = self.cfg["dtype"], self.cfg["batch_sizes"]
        self.detector = _Detector(self.cfg["detector"], self.device, dt, self.queries, query_object)
        self.segmenter = _Segmenter(self.cfg["segmenter"], self.device, dt, bs["segmenter"])
        self.clip = ClipModel(self.cfg["clip"], self.device, dt)
        sr, min_size = str(self.cfg["superres"]), int(self.cfg["superres_min_size"])
        if sr in CLASSICAL:
            self.upscaler = ClassicalUpscaler(sr, min_size)
        else:
            model = _load("superres", "superres", sr, self.device, dt, {"swin2sr": "Swin2SRForImageSuperResolution"},
                          tokenizer=False, processor=False)[0]
            self.upscaler = LearnedUpscaler(model, sr, self.device, min_size, bs["superres"])
        self.visual_encoder = f"clip:{self.cfg['clip']}"
        self.visual_dim = self.clip.dim

    def config(self) -> dict[str, Any]:
        """Everything that changes output (for cache hashing): models, prompts, vocabulary, thresholds, parts."""
        keep = {k: v for k, v in self.cfg.items() if k not in ("device", "batch_sizes", "vocabulary", "knowledge")}
        keep["vocabulary"] = self.vocabulary
        keep["queries"] = self.queries
        keep["parts"] = {o: [[p.part, p.affordance, p.description, p.prompt] for p in ps] for o, ps in self.parts.items()}
        keep["labeler"] = self.name
        return keep

    def label_frames(self, frames: Iterable[Frame]) -> Iterator[FrameLabels]:
        batch: list[Frame] = []
        for f in frames:
            batch.append(f)
            if len(batch) >= int(self.cfg["batch_sizes"]["frames"]):
                yield from self._label_batch(batch)
                batch = []
        if batch:
            yield from self._label_batch(batch)

    def _label_batch(self, frames: list[Frame]) -> list[FrameLabels]:
        import cv2

        th = self.cfg["thresholds"]
        images = [np.ascontiguousarray(f.rgb[..., :3], dtype=np.uint8) for f in frames]
        found = self.detector.detect(images, float(th["detection"]), float(th["nms_iou"]),
                                     int(self.cfg["max_detections"]), float(th["min_box_px"]))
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
            if self.cfg["mask"] == "clipseg":
                pairs.append((ci, _fill(self.cfg["object_prompt"], object=_display(obj))))
        heats = self.segmenter.heatmaps(crops_sr, pairs) if pairs else []
        embs = self.clip.embed_images(crops_sr, int(self.cfg["batch_sizes"]["clip"])) if crops_sr else []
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
            if self.cfg["mask"] == "clipseg":
                obj_mask = to_frame(heats[hi]) > float(th["mask"])
                hi += 1
                if obj_mask.sum() >= 0.02 * (x1 - x0) * (y1 - y0):
                    mask = obj_mask
            per_frame[k].append(Detection(obj, box, score, mask, affs, embs[ci]))
        return [FrameLabels(f.index, d) for f, d in zip(frames, per_frame)]

"""The real networks of the models labeller, each loaded once per process (`LOAD_COUNTS` records loads):
the OWLv2 / OWL-ViT detector, the CLIPSeg segmenter and CLIP (crop embeddings, and its text tower for queries).

Detector input is prepared on the device in torch with the processor's geometry (OWLv2: pad bottom/right to a
square with grey 0.5, then an antialiased resize to the model's input size); CLIPSeg crops are resized to its
square input exactly (no centre crop), so heatmaps map back onto the box by resizing. Text embeddings (detector
queries, CLIPSeg prompts) are computed once per text and kept.
"""
from __future__ import annotations

import collections
from pathlib import Path
from typing import Any

import numpy as np

from ..errors import OvafError

DEFAULT_CLIP = "openai/clip-vit-base-patch32"
# Loads per (role, model) in this process: every network is loaded once (tests check this).
LOAD_COUNTS: collections.Counter = collections.Counter()
_LOADED: dict[tuple, Any] = {}


# ------------------------------------------------------------------------------------------------- loading
def _missing(role: str, key: str, name: str, exc: Exception) -> OvafError:
    first = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
    if Path(name).exists():
        return OvafError(f"{role} model folder {name} cannot be loaded ({first}); it must hold a transformers "
                         f"save_pretrained() model (config.json, weights, tokenizer/preprocessor files)")
    return OvafError(f"{role} model '{name}' is not available offline ({first[:120]}): download it once on a machine "
                     f"with internet (`hf download {name}`, or run with HF_HUB_OFFLINE=0), or set "
                     f"\"{key}\" in the labeller config (--config FILE) to a local folder holding it")


def load_model(role: str, key: str, name: str, device: str, dtype: str, kinds: dict[str, str],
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


class Detector:
    """OWLv2 / OWL-ViT with the vocabulary's text queries embedded once."""

    KINDS = {"owlv2": "Owlv2ForObjectDetection", "owlvit": "OwlViTForObjectDetection"}

    def __init__(self, name: str, device: str, dtype: str, queries: list[str], query_object: list[int]):
        self.model, self.tokenizer, self.processor = load_model("detector", "detector", name, device, dtype, self.KINDS)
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
        """(B, 3, S, S) model input: the processor's geometry, done on the device in torch: OWLv2 pads
        bottom/right to a square with grey 0.5, both resize to the model's input size, then normalise."""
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
class Segmenter:
    """CLIPSeg: the vision encoder runs once per crop, the light decoder once per (crop, prompt) pair."""

    KINDS = {"clipseg": "CLIPSegForImageSegmentation"}

    def __init__(self, name: str, device: str, dtype: str, crop_batch: int):
        self.model, self.tokenizer, proc = load_model("segmenter", "segmenter", name, device, dtype, self.KINDS)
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
        self.model, self.tokenizer, self.processor = load_model("clip", "clip", name, device, dtype, self.KINDS,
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

        name = name_or_path or DEFAULT_CLIP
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

"""The models labeller's settings: a typed config read from the `--config` file's mapping (JSON, or the
`[label.models]` section of an ovaf TOML file). Models are hub names or local `save_pretrained` folders.

Unknown top-level keys are ignored (a config file may carry other stages' settings); unknown keys inside
`thresholds` / `batch_sizes` are errors. `hashed()` is everything that changes the labels (the label cache key);
`device` and `batch_sizes` change speed only.
"""
from __future__ import annotations

from dataclasses import asdict, dataclass, field, fields, replace
from pathlib import Path
from typing import Any, Mapping

from ..errors import OvafError
from .model_nets import DEFAULT_CLIP
from .superres import CLASSICAL

MASKS = ("clipseg", "box")
DTYPES = ("float32", "float16", "bfloat16")


@dataclass(frozen=True)
class Thresholds:
    detection: float = 0.2
    """OWL sigmoid score a box needs to count as a detection."""
    nms_iou: float = 0.5
    """Class-agnostic non-maximum suppression: a box overlapping a better one by more IoU is dropped."""
    mask: float = 0.5
    """CLIPSeg object-heatmap level inside the box that makes the instance mask."""
    min_box_px: float = 8
    """Boxes narrower or shorter than this (pixels) are dropped."""


@dataclass(frozen=True)
class BatchSizes:
    frames: int = 4
    """Frames per detector pass."""
    segmenter: int = 32
    """Crops per CLIPSeg vision pass (prompts per decoder pass: 4x this)."""
    clip: int = 32
    """Crops per CLIP image pass."""
    superres: int = 8
    """Crops per learned super-resolution pass."""


@dataclass(frozen=True)
class ModelLabelerConfig:
    detector: str = "google/owlv2-base-patch16-ensemble"
    """OWLv2 / OWL-ViT open-vocabulary detector."""
    segmenter: str = "CIDAS/clipseg-rd64-refined"
    """CLIPSeg model: part heatmaps and object masks inside each box."""
    clip: str = DEFAULT_CLIP
    """CLIP model whose image embedding of each crop is the visual label (and whose text tower answers queries)."""
    superres: str = "bicubic"
    """Upscaler of small crops: "bicubic", "lanczos" or a Swin2SR model name/folder."""
    superres_min_size: int = 128
    """Crops whose shorter side (pixels) is below this are upscaled."""
    device: str = "auto"
    """"auto" | "cpu" | "cuda[:N]" (speed only; not hashed)."""
    dtype: str = "float32"
    """"float32" | "float16" | "bfloat16" weights and activations."""
    vocabulary: list | None = None
    """Object names the detector looks for (default: every object of the knowledge, i.e. the ontology's indoor
    categories refined by the hand-written file)."""
    knowledge: str | None = None
    """Path of a user knowledge JSON merged over the bundled one."""
    synonyms: bool = True
    """Also query each object's synonyms from the knowledge."""
    detector_prompt: str = "a photo of a {object}"
    """Detector text query per object name."""
    part_prompt: str = "{part} of the {object}"
    """CLIPSeg referring expression of a part (a part's own "prompt" in the knowledge wins)."""
    object_prompt: str = "a {object}"
    """CLIPSeg prompt of the whole object (its instance mask)."""
    mask: str = "clipseg"
    """Instance mask per detection: "clipseg" (object heatmap > thresholds.mask inside the box, the whole box when
    that leaves under 2 % of it) or "box"."""
    max_detections: int = 20
    """Detections kept per frame after NMS."""
    thresholds: Thresholds = field(default_factory=Thresholds)
    batch_sizes: BatchSizes = field(default_factory=BatchSizes)

    @staticmethod
    def from_mapping(data: Mapping[str, Any] | None) -> "ModelLabelerConfig":
        """The config of a `--config` mapping over the defaults; OvafError (one line) on a bad value."""
        cfg = ModelLabelerConfig()
        top = {f.name for f in fields(ModelLabelerConfig)}
        over: dict[str, Any] = {}
        for k, v in (data or {}).items():
            if k in ("thresholds", "batch_sizes"):
                kind = Thresholds if k == "thresholds" else BatchSizes
                known = [f.name for f in fields(kind)]
                if not isinstance(v, Mapping) or set(v) - set(known):
                    bad = sorted(set(v) - set(known)) if isinstance(v, Mapping) else v
                    raise OvafError(f"labeller config: unknown {k} entries {bad}; known: {', '.join(known)}")
                over[k] = replace(getattr(cfg, k), **v)
            elif k in top and v is not None:
                over[k] = v
        cfg = replace(cfg, **over)
        local = {}
        for key in ("detector", "segmenter", "clip", "superres"):  # local folders by absolute path (queries reload)
            value = str(getattr(cfg, key))
            if value not in CLASSICAL and Path(value).is_dir():
                local[key] = str(Path(value).resolve())
        cfg = replace(cfg, **local)
        if cfg.mask not in MASKS:
            raise OvafError(f"labeller config: mask must be 'clipseg' or 'box', not {cfg.mask!r}")
        if cfg.dtype not in DTYPES:
            raise OvafError(f"labeller config: dtype must be float32, float16 or bfloat16, not {cfg.dtype!r}")
        if cfg.vocabulary is not None and (not isinstance(cfg.vocabulary, list) or not cfg.vocabulary):
            raise OvafError("labeller config: vocabulary must be a non-empty list of object names")
        if cfg.knowledge and not Path(cfg.knowledge).is_file():
            raise OvafError(f"{cfg.knowledge}: knowledge file not found (config key 'knowledge')")
        return cfg

    def hashed(self) -> dict[str, Any]:
        """The settings that change the labels (without device, batch sizes, vocabulary and knowledge path,
        which the labeller records resolved)."""
        d = asdict(self)
        for k in ("device", "batch_sizes", "vocabulary", "knowledge"):
            d.pop(k)
        return d

"""The annotations labeller's settings: its simulated perception noise and a typed config read from the
`--config` file's mapping (JSON, or the `[label.annotations]` section of an ovaf TOML file).

Unknown top-level keys are ignored (a config file may carry other stages' settings); unknown `noise_params`
are errors.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field, fields, replace
from typing import Any, Mapping

from ..errors import OvafError

GT_SOURCES = ("auto", "2d", "3d")


@dataclass(frozen=True)
class PerceptionNoise:
    """Simulated perception noise at the DEFAULT level (noise = 1); see `scaled`."""

    miss_rate: float = 0.08          # chance any visible object is missed
    small_miss: float = 0.30         # extra miss chance for small objects: small_miss * exp(-sqrt(px) / 30)
    min_pixels: int = 40             # objects with fewer visible pixels are never detected (not scaled)
    spurious_per_frame: float = 0.4  # Poisson rate of false-positive detections per frame
    wrong_label_rate: float = 0.06   # chance a detection is named after a confusable object
    box_jitter: float = 0.06         # std of each box edge, fraction of the box side
    mask_res: int = 28               # instance-mask resolution across the box (at noise 1)
    mask_jitter_px: float = 2.0      # max random dilation/erosion of the instance mask, pixels
    cam_res: int = 14                # heatmap (class-activation map) resolution across the box (at noise 1)
    heat_blur: float = 0.6           # Gaussian blur of the CAM, std in cells
    heat_offset: float = 0.4         # std of the CAM's shift, cells
    heat_noise: float = 0.05         # additive noise on the CAM (fraction of its peak)
    peak_low: float = 0.8            # visible parts peak uniformly in [peak_low, 1]
    absent_peak: float = 0.3         # mean peak of a blob for a part that is not visible
    score_std: float = 0.08          # std of detection scores around ~0.85

    def scaled(self, noise: float) -> "PerceptionNoise":
        """Every rate and magnitude times `noise`; resolutions divided by it (0 = perfect perception)."""
        n = max(0.0, float(noise))
        res = (lambda r: 0 if n == 0 else max(2, int(round(r / n))))
        return replace(self, miss_rate=self.miss_rate * n, small_miss=self.small_miss * n,
                       spurious_per_frame=self.spurious_per_frame * n, wrong_label_rate=self.wrong_label_rate * n,
                       box_jitter=self.box_jitter * n, mask_res=res(self.mask_res),
                       mask_jitter_px=self.mask_jitter_px * n, cam_res=res(self.cam_res),
                       heat_blur=self.heat_blur * n, heat_offset=self.heat_offset * n,
                       heat_noise=self.heat_noise * n, peak_low=1.0 - (1.0 - self.peak_low) * min(n, 2.5),
                       absent_peak=self.absent_peak * n, score_std=self.score_std * n)


DEFAULT_NOISE = PerceptionNoise()


@dataclass(frozen=True)
class AnnotationLabelerConfig:
    seed: int = 0
    """Seed of the simulated perception (output is deterministic per seed and frame index)."""
    noise: float = 1.0
    """Scale of every noise rate and magnitude (0 = clean labels, 1 = realistic, 2 = harsh)."""
    noise_params: dict = field(default_factory=dict)
    """PerceptionNoise field overrides at noise 1, e.g. {"miss_rate": 0.1}."""
    gt_source: str = "auto"
    """"2d" part masks (gt/*.part.png), "3d" part ids projected with depth-tested visibility, or "auto" (2D when the
    scene has them)."""
    clip: str | None = None
    """CLIP model for crop embeddings; unset = the text embedding of the detected object's phrase."""
    device: str = "auto"
    """Device of the CLIP model (speed only)."""
    knowledge: str | None = None
    """Path of a user knowledge JSON merged over the bundled one."""
    text_encoder: str | None = None
    """Sentence-BERT model of the descriptions (default: the bundled all-MiniLM-L6-v2)."""

    @staticmethod
    def from_mapping(data: Mapping[str, Any] | None, noise: float | None = None) -> "AnnotationLabelerConfig":
        """The config of a `--config` mapping; `noise` (the CLI's --noise) wins over its "noise"."""
        d = dict(data or {})
        cfg = AnnotationLabelerConfig(
            seed=int(d.get("seed", 0)), noise=float(d.get("noise", 1.0) if noise is None else noise),
            noise_params=d.get("noise_params") or {}, gt_source=str(d.get("gt_source", "auto")),
            clip=d.get("clip") or None, device=str(d.get("device", "auto")), knowledge=d.get("knowledge"),
            text_encoder=d.get("text_encoder"))
        if not math.isfinite(cfg.noise) or cfg.noise < 0:
            raise OvafError(f"noise must be a number >= 0 (got {cfg.noise})")
        known = {f.name for f in fields(PerceptionNoise)}
        if not isinstance(cfg.noise_params, dict) or set(cfg.noise_params) - known:
            bad = sorted(set(cfg.noise_params) - known) if isinstance(cfg.noise_params, dict) else cfg.noise_params
            raise OvafError(f"noise_params: unknown keys {bad} (known: {sorted(known)})")
        if cfg.gt_source not in GT_SOURCES:
            raise OvafError(f"gt_source must be one of {GT_SOURCES} (got {cfg.gt_source!r})")
        return cfg

    def perception_noise(self) -> PerceptionNoise:
        """The noise the labeller simulates: the defaults with `noise_params`, scaled by `noise`."""
        return replace(DEFAULT_NOISE, **self.noise_params).scaled(self.noise)

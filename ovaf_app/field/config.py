"""Field configuration: grid, neighbourhood, fusion, losses and training schedule, with presets and variants.

Presets: "default" (the sample scenes' settings), "fast" (a quick, coarser field) and "tiny" (unit tests).
Variants (`VARIANTS`) are the ablations of the evaluation. `from_file` reads a JSON or TOML object of field names (an optional "preset" key picks the base).
"""
from __future__ import annotations

from dataclasses import asdict, dataclass, fields, replace
from pathlib import Path
from typing import Any

from ..errors import InputError
from ..io_utils import read_config_file
from ..registry import Registry

# The field's variants (the paper's ablations); the rules behind each name are FieldConfig's properties and
# field/model.py's fusion.
VARIANTS: Registry = Registry("field variant")
VARIANTS.register("full", "full", "neighbourhood tokens + heat embedding fused by multi-head attention, both heads")
VARIANTS.register("visual_only", "visual_only", "visual head and loss only (alpha = 0, no heat input)")
VARIANTS.register("affordance_only", "affordance_only", "affordance head and loss only (beta = 0)")
VARIANTS.register("concat", "concat", "neighbourhood tokens and heat embedding concatenated and projected")
VARIANTS.register("no_neighbourhood", "no_neighbourhood", "the centre token alone (+ heat embedding), no attention")


@dataclass(frozen=True)
class FieldConfig:
    preset: str = "default"
    variant: str = "full"
    # Hash grid (resolutions are cells across each axis of the scene box).
    levels: int = 6
    features: int = 4
    log2_table: int = 18
    base_resolution: int = 16
    finest_resolution: int = 256  # 512 fits the label noise: kitchen mIoU 56.0 -> 57.8 at 256
    #                               (re-checked with balanced sampling + decoding, seeds 0/1, kitchen / lab:
    #                               512: 57.5 / 64.4, 256: 58.6 / 63.8)
    # Spherical neighbourhood: K fixed offsets on a sphere of `radius` metres, encoded with the coarsest
    # `neighbour_levels` levels (cells wider than ~radius/2 carry the neighbourhood context).
    radius: float = 0.1
    neighbours: int = 4
    neighbour_levels: int = 2
    # Fusion and heads.
    dim: int = 32            # token width
    heads: int = 4           # attention heads
    hidden: int = 64         # MLP width
    # Losses: L = alpha * La + beta * Lv + heat_weight * MSE(heat head).
    alpha: float = 1.0
    beta: float = 1.0
    heat_weight: float = 1.0
    # True: training feeds the *label* heat to the heat embedding (teacher forcing), while queries feed the heat
    # head's prediction; False (default): training feeds the (detached) prediction too, so the network never
    # learns to lean on an input it will not get at query time. Seeds 0-3, kitchen / lab mIoU (sample_power 0.3,
    # decoded): teacher 59.1 / 63.4 (accuracy 0.73 / 0.79), predicted 60.0 / 65.9 (0.78 / 0.81).
    teacher_heat: bool = False
    # + align_weight * (alpha * mean w (1 - cos(f_a, T)) + beta * mean (1 - cos(f_i, T))): pulls the features onto
    # their labels' text embeddings (queries are new texts); kitchen mIoU 37 -> 53 at 20 (5: 52, 60: 49).
    align_weight: float = 20.0
    symmetric: bool = True          # average point->label and label->point InfoNCE (as the reference)
    visual_points: int = 1024       # points per batch that enter the visual loss (its cost grows with detections)
    visual_merge_cos: float = 0.95  # detections with embeddings this similar count as one label (not negatives)
    init_temperature: float = 0.07
    # Query-time features = posterior mean of the training labels' embeddings under the field's own classifier
    # softmax(s cos) (model.py); False: the raw head outputs. Seeds 0/1, kitchen / lab mIoU: raw 57.7 / 56.2,
    # decoded 58.9 / 59.3 (sample_power 0).
    decode_labels: bool = True
    # Decoding divides the classifier's confidence: posterior softmax(decode_scale * s cos) with the learned s.
    # The training loss sees each batch's labels with the counts and masking of eq. 4, not the whole table
    # at once, so its scale is slightly over-confident for the full-table posterior. Kitchen / lab mIoU
    # (accuracy): 0.25: 56.5 / 65.2 (0.73 / 0.83), 0.5: 61.1 / 67.5 (0.77 / 0.86), 0.75: 61.1 / 68.2 (0.77 /
    # 0.86), 1: 61.1 / 67.1 (0.77 / 0.83), 2: 60.0 / 67.2 (0.75 / 0.83).
    decode_scale: float = 0.75
    max_logit_scale: float = 100.0
    # Training.
    batch: int = 8192
    # Batches draw point i with probability ~ count(label_i)^-sample_power (0 = uniform): a label's share of
    # the batch ~ count^(1 - sample_power), so small parts (handles, switches, blades) are not swamped by door
    # panels and table tops. Mean of seeds 0/1, kitchen / lab mIoU (with decode_labels): 0: 58.9 / 59.3,
    # 0.3: 58.6 / 63.8; 0.5 (raw features): 57.5 / 60.8 vs 0: 57.7 / 56.2; 0.7: kitchen 52.8 (seed 0).
    sample_power: float = 0.3
    max_steps: int = 300     # sample kitchen: mIoU 49.5 / 54.3 / 57.8 at steps 100 / 200 / 300; 500 steps: no gain
    #                          (again with sample_power 0.3 + decoding: 600 steps 58.4 / 63.4 vs 300: 58.6 / 63.8)
    min_steps: int = 150
    lr_grid: float = 3e-2   # 1e-2 / 2e-3 converged too slowly for 300 steps (mIoU 53 vs 56)
    lr: float = 5e-3
    weight_decay: float = 0.0
    ema_decay: float = 0.0          # > 0: the field is the moving average of the weights (train.WeightAverage);
    #                                 0.95, seeds 0-3 (teacher heat): kitchen 59.3 vs 59.1, lab 63.4 vs 63.4
    seed: int = 0
    check_every: int = 50           # steps between plateau checks
    patience: int = 4               # checks without relative improvement > plateau_tol stop training
    plateau_tol: float = 0.01
    checkpoint_every: int = 200
    eval_every: int = 100           # steps between eval_callback calls (when one is given)
    eval_batch: int = 32768         # points per no-grad batch when computing the feature cache
    feature_rank: int = 32          # FeatureCache rank per head

    def __post_init__(self) -> None:
        if self.variant not in VARIANTS:
            raise ValueError(f"unknown field variant {self.variant!r} (expected one of {', '.join(VARIANTS)})")
        if self.dim % self.heads:
            raise ValueError(f"dim {self.dim} must be divisible by heads {self.heads}")
        if not self.decode_scale > 0:
            raise ValueError(f"decode_scale must be > 0, got {self.decode_scale}")
        if not 0 < self.neighbour_levels <= self.levels:
            raise ValueError(f"neighbour_levels must be in 1..levels ({self.levels})")

    # --- derived --------------------------------------------------------------------------------
    @property
    def uses_neighbourhood(self) -> bool:
        return self.variant != "no_neighbourhood" and self.neighbours > 0

    @property
    def heads_out(self) -> tuple[str, ...]:
        if self.variant == "visual_only":
            return ("visual",)
        if self.variant == "affordance_only":
            return ("affordance",)
        return ("visual", "affordance")

    @property
    def uses_heat(self) -> bool:
        return self.variant != "visual_only"

    # --- construction ---------------------------------------------------------------------------
    @staticmethod
    def preset_names() -> tuple[str, ...]:
        return tuple(PRESETS)

    @staticmethod
    def preset(name: str = "default", **overrides: Any) -> "FieldConfig":
        if name not in PRESETS:
            raise ValueError(f"unknown field preset {name!r} (expected one of {', '.join(PRESETS)})")
        return replace(FieldConfig(), preset=name, **{**PRESETS[name], **overrides})

    def replace(self, **overrides: Any) -> "FieldConfig":
        return replace(self, **overrides)

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    @staticmethod
    def from_dict(d: dict[str, Any], where: str | Path = "field config", preset: str | None = None) -> "FieldConfig":
        """Settings over a preset (`preset` argument, else the dict's "preset" key, else "default")."""
        known = {f.name: f for f in fields(FieldConfig)}
        unknown = sorted(set(d) - set(known))
        if unknown:
            raise InputError(where, f"unknown field config keys: {', '.join(unknown)}")
        d = dict(d)
        base = d.pop("preset", "default")
        base = preset or base
        try:
            cfg = FieldConfig.preset(str(base))
            typed = {}
            for k, v in d.items():
                t = type(getattr(cfg, k))
                if t is bool and not isinstance(v, bool):
                    raise ValueError(f"{k} must be true/false")
                typed[k] = t(v) if t in (int, float) and not isinstance(v, bool) else v
            return replace(cfg, **typed)
        except (ValueError, TypeError) as exc:
            raise InputError(where, f"bad field config ({exc})") from None

    @staticmethod
    def from_file(path: str | Path, preset: str | None = None) -> "FieldConfig":
        p = Path(path)
        from ..config import is_project

        data = read_config_file(p, "field config")
        data = dict(data.get("field") or {}) if is_project(data) else data
        return FieldConfig.from_dict(data, p, preset)


PRESETS: dict[str, dict[str, Any]] = {
    "default": {},
    "fast": dict(levels=5, features=4, log2_table=16, finest_resolution=256, neighbours=4, neighbour_levels=2,
                 max_steps=300, min_steps=100),
    "tiny": dict(levels=4, features=2, log2_table=12, base_resolution=4, finest_resolution=32, neighbours=4,
                 neighbour_levels=2, dim=16, heads=2, hidden=32, batch=512, max_steps=150, min_steps=150,
                 visual_points=256, check_every=25, checkpoint_every=50, eval_every=50, feature_rank=16,
                 lr_grid=2e-2, lr=5e-3),
}

"""Field configuration: grid, neighbourhood, fusion, losses and training schedule, with presets and variants.

Presets: "default" (the sample scenes' settings), "fast" (a quick, coarser field) and "tiny" (unit tests).
Variants (`VARIANTS`) are the ablations of the evaluation. `from_file` reads a JSON or TOML object of field names (an optional "preset" key picks the base).
"""
from __future__ import annotations

import math
from dataclasses import asdict, dataclass, fields, replace
from pathlib import Path
from typing import Any

from ..errors import InputError
from ..io_read import read_config_file
from ..registry import Registry
from ..typed import typed_values

MAX_LOG2_TABLE = 22  # FieldConfig.for_scene grows the hash tables up to 2^22 rows a level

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
    """The preset these settings started from (PRESETS)."""
    variant: str = "full"
    """The ablation variant (VARIANTS)."""
    levels: int = 6
    """Hash-grid levels (resolutions are cells across each axis of the scene box)."""
    features: int = 4
    """Features per hash-grid level."""
    log2_table: int = 18
    """log2 of each level's hash-table size."""
    base_resolution: int = 16
    """Cells across the box at the coarsest level."""
    finest_resolution: int = 256
    """Cells across the box at the finest level (levels are spaced geometrically in between)."""
    scale_extent_m: float = 8.0
    """The box extent (longest axis, metres) the resolutions are for: a longer box (a floor of rooms) gets
    base_resolution and finest_resolution times extent / scale_extent_m, so its cells keep their size in metres
    (0: never scaled). Single rooms stay below it."""
    scale_points: int = 200_000
    """The labelled points log2_table and the step counts are for: more points add ceil(log2(points /
    scale_points)) to log2_table (up to MAX_LOG2_TABLE) and multiply max_steps and min_steps by points /
    scale_points, so every point is still drawn about as often (0: never scaled). Single rooms stay below it."""
    radius: float = 0.1
    """Spherical neighbourhood: K fixed offsets on a sphere of this radius (metres)."""
    neighbours: int = 4
    """K, the neighbourhood offsets (0 or the no_neighbourhood variant: the centre token alone)."""
    neighbour_levels: int = 2
    """The coarsest levels that encode the neighbourhood tokens (cells wider than ~radius/2 carry its context)."""
    dim: int = 32
    """Token width of the fusion."""
    heads: int = 4
    """Attention heads of the fusion."""
    hidden: int = 64
    """MLP width of the heads."""
    alpha: float = 1.0
    """Weight of the affordance loss La in L = alpha La + beta Lv + heat_weight MSE(heat head)."""
    beta: float = 1.0
    """Weight of the visual loss Lv."""
    heat_weight: float = 1.0
    """Weight of the heat head's MSE."""
    teacher_heat: bool = False
    """True: training feeds the label heat to the heat embedding (teacher forcing) while queries feed the heat
    head's prediction; False: training feeds the detached prediction too, so the network never leans on an input
    it will not get at query time."""
    align_weight: float = 20.0
    """Weight of align_weight * (alpha mean w (1 - cos(f_a, T)) + beta mean (1 - cos(f_i, T))), which pulls the
    features onto their labels' text embeddings (queries are new texts)."""
    symmetric: bool = True
    """Average point->label and label->point InfoNCE (as the reference)."""
    visual_points: int = 1024
    """Points per batch that enter the visual loss (its cost grows with the detections)."""
    visual_merge_cos: float = 0.95
    """Detections with embeddings at least this similar count as one label (not as negatives)."""
    init_temperature: float = 0.07
    """Initial InfoNCE temperature (the logit scale is learned)."""
    decode_labels: bool = True
    """Query-time features = posterior mean of the training labels' embeddings under the field's own classifier
    softmax(s cos) (model.py); False: the raw head outputs."""
    decode_scale: float = 0.75
    """Decoding's posterior is softmax(decode_scale * s cos) with the learned s: training sees each batch's labels
    with eq. 4's counts and masking, not the whole table, so its scale is over-confident for the full table."""
    max_logit_scale: float = 100.0
    """Upper bound of the learned logit scale s."""
    batch: int = 8192
    """Points per training step."""
    sample_power: float = 0.3
    """Batches draw point i with probability ~ count(label_i)^-sample_power (0 = uniform): a label's share of the
    batch ~ count^(1 - sample_power), so small parts are not swamped by door panels and table tops."""
    max_steps: int = 300
    """Training steps at most."""
    min_steps: int = 150
    """Steps before the plateau rule may stop training."""
    lr_grid: float = 3e-2
    """Learning rate of the hash tables (sparse-row Adam)."""
    lr: float = 5e-3
    """Learning rate of the networks."""
    weight_decay: float = 0.0
    """AdamW weight decay of the networks."""
    ema_decay: float = 0.0
    """> 0: the field is the moving average of the weights (train.WeightAverage)."""
    seed: int = 0
    """Seed of initialisation and batch sampling (training is deterministic per seed and build)."""
    check_every: int = 50
    """Steps between plateau checks."""
    patience: int = 4
    """Checks without a relative improvement > plateau_tol stop training."""
    plateau_tol: float = 0.01
    """Relative loss improvement a plateau check needs."""
    checkpoint_every: int = 200
    """Steps between resumable checkpoints."""
    eval_every: int = 100
    """Steps between eval_callback calls (when one is given)."""
    eval_batch: int = 32768
    """Points per no-grad batch when computing the feature cache."""
    feature_rank: int = 32
    """FeatureCache rank per head."""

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

    def for_scene(self, extent_m: float, n_points: int) -> "FieldConfig":
        """These settings for a scene box of longest axis `extent_m` metres and `n_points` labelled points:
        resolutions, table size and step counts scaled as scale_extent_m and scale_points say (unchanged up to
        them)."""
        out: dict[str, Any] = {}
        if self.scale_extent_m > 0 and extent_m > self.scale_extent_m:
            f = float(extent_m) / self.scale_extent_m
            out.update(base_resolution=int(round(self.base_resolution * f)),
                       finest_resolution=int(round(self.finest_resolution * f)))
        if self.scale_points > 0 and n_points > self.scale_points:
            f = float(n_points) / self.scale_points
            grown = min(self.log2_table + math.ceil(math.log2(f)), MAX_LOG2_TABLE)
            out.update(log2_table=max(self.log2_table, grown), max_steps=math.ceil(self.max_steps * f),
                       min_steps=math.ceil(self.min_steps * f))
        return replace(self, **out) if out else self

    # --- construction ---------------------------------------------------------------------------
    @staticmethod
    def preset_names() -> tuple[str, ...]:
        return tuple(PRESETS)

    @staticmethod
    def from_preset(name: str = "default", **overrides: Any) -> "FieldConfig":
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
            cfg = FieldConfig.from_preset(str(base))
            return replace(cfg, **typed_values(cfg, d))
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

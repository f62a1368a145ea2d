"""The query engine's settings: how heads are weighed, how features are blended at load time, how the
selection threshold is found and how many regions are kept. Read from the `[query]` table of an ovaf TOML
file (`[query.threshold]` for the histogram rule); the defaults are the project's tuned settings
(docs/DECISIONS.md says on what they were tuned).
"""
from __future__ import annotations

from dataclasses import asdict, dataclass, field, fields, replace
from typing import Any, Mapping

from ..errors import OvafError
from ..typed import typed_values
from .threshold import ThresholdConfig


MIN_REGION_CELL_M = 0.0075  # the regions' grid cell in metres at the least (QueryConfig.region_cell_voxels)


@dataclass(frozen=True)
class QueryConfig:
    visual_weight: float = 1.0
    """Weight of the visual head's cosine in the combined score (paper eq. 6)."""
    affordance_weight: float = 2.0
    """Weight of the affordance head's cosine (the reference's 5 : 10 against the visual head)."""
    segment_alpha: float = 0.8
    """Segment prior: f' = normalise(alpha f_segment + (1 - alpha) f) over each point's geometric segment,
    in 0..1 (0 disables it)."""
    observed_weight: float = 0.5
    """Share of the labels' own per-point embeddings in each head's score, in 0..1 (0 = the field alone); a point
    no label reached (for the visual head: none inside a detection) scores the field alone below 1."""
    max_regions: int = 10
    """Regions (each with a grasp target) kept per query, best first."""
    region_cell_voxels: float = 3.0
    """Cell of the grid that parts the selection into regions, in scene voxels (at least MIN_REGION_CELL_M):
    selected points in the same or touching cells form one region, so larger cells bridge holes in a part and
    gaps in a speckled selection (a cell below the selection's spacing breaks one part into many regions);
    region_split_voxels parts touching instances inside them."""
    region_split_voxels: float = 1.5
    """Finer cell, in scene voxels (at least MIN_REGION_CELL_M), whose grid parts a region into touching
    instances when its pieces are instances, not speckle (query/regions.py); 0 disables the parting."""
    refine_parts: bool = True
    """Cut each region of an automatic selection to its best part: of the parts its points' features decode
    to (the field's vocabulary), the one with the highest mean score (query/regions.py best_part), so "open a
    drawer" answers with the handle, not the handle and the front around it; false keeps every point above the
    threshold."""
    cut_bleed: bool = True
    """Cut from each region of an automatic answer on a fitting (a handle pulled, a knob turned, a button
    pressed: intent.FITTING_AFFORDANCES) the flat patches of a surface that runs on beyond it, the door its
    labels bled onto (query/regions.py continuing_surface, engine._unbled); false keeps them."""
    one_part: bool = True
    """An automatic answer to an action instruction (not a bare noun phrase, not a hand-over) keeps one part of
    its best region's object: that object's regions decoding to another part leave (engine._one_part, after the
    ranking); false keeps them."""
    one_object: bool = True
    """An automatic answer to a bare noun phrase ("the tap") keeps the regions of its best region's object: other
    objects' regions apart from it leave (engine._one_object, after the ranking); false keeps them."""
    named_part: bool = True
    """A bare noun phrase that does not name its best region's whole object (by name or synonym, without naming
    a part: intent.names_object, names_part) keeps that object's one part: "the tap" answers the faucet handle,
    not the sink's basin beside it; "the kettle" keeps the kettle's parts (engine._named_part, after
    one_object); false keeps them."""
    unlisted: bool = True
    """An automatic answer's points outside its listed regions (only max_regions are listed, and only those are
    parted and judged) stay where they decode, among every vocabulary entry, to a part a listed region is: the
    further instances of a floor's many handles stay, the door panels around them leave (engine._unlisted,
    last); false keeps every such point."""
    weak_region_share: float = 0.5
    """A region of an automatic selection whose mean score excess over the threshold is below this share of
    the best region's leaves the answer (query/regions.py strong_regions) unless it names the same (object,
    part) as a strong region (another instance of the answer): a door panel just above the threshold, beside
    the handle the instruction names. In 0..1 (0 keeps every region); hand-over requests keep every region
    (their grasping part may score below the part beside it)."""
    sibling_share: float = 0.8
    """Further instances of an automatic answer's part below its threshold (not for hand-over requests): the
    points scoring above background + this share of the way to the threshold (query/threshold.py
    sibling_threshold) that decode to the best region's (object, part) and are apart from the selection join
    the answer as further regions of about the best region's size, ranked after its own (engine._siblings):
    the hob's other burners. In 0..1; 1 disables it."""
    text_rank: float = 50.0
    """How strongly an automatic answer's regions are ranked by how well the description of the vocabulary
    entry each one decodes to matches the instruction's text: a region's rank weight is its score mass times
    exp(text_rank * (its text cosine - the best region's)), so a button described as starting the microwave
    outranks the microwave's larger handle for "start the microwave" (engine._reranked). >= 0; 0 ranks by
    score mass alone."""
    text_keep: float = 0.01
    """An automatic answer to an action instruction (not a bare noun phrase, not a hand-over) drops another
    object's region whose text factor, exp(text_rank * (its text cosine - the best region's)), is below this:
    the keyboard that outweighs the mouse for "click with the mouse" (engine._one_part, with one_part). In
    0..1; 0 keeps them."""
    colour_rank: float = 20.0
    """How strongly an automatic answer's regions are ranked by the colours the instruction names ("the teal
    bottle"): a region's rank weight is also multiplied by exp(colour_rank * (its colour share - the best
    region's)), the share being the fraction of its points whose capture colour is classed as a named colour
    (query/colour.py); another instance of a region's part with much less of the colour leaves the answer
    (engine._reranked). >= 0; 0 ignores colour words."""
    threshold: ThresholdConfig = field(default_factory=ThresholdConfig)
    """The automatic threshold's histogram rule (query/threshold.py)."""

    def __post_init__(self) -> None:
        for name in ("segment_alpha", "observed_weight", "weak_region_share", "sibling_share", "text_keep"):
            v = getattr(self, name)
            if not 0.0 <= float(v) <= 1.0:
                raise OvafError(f"query config: {name} must be in 0..1, got {v}")
        for name in ("text_rank", "colour_rank"):
            if not float(getattr(self, name)) >= 0:
                raise OvafError(f"query config: {name} must be >= 0, got {getattr(self, name)}")
        if self.visual_weight < 0 or self.affordance_weight < 0:
            raise OvafError("query config: head weights must be >= 0")
        if not float(self.region_cell_voxels) > 0:
            raise OvafError(f"query config: region_cell_voxels must be > 0, got {self.region_cell_voxels}")
        if not float(self.region_split_voxels) >= 0:
            raise OvafError(f"query config: region_split_voxels must be >= 0, got {self.region_split_voxels}")
        for name in ("refine_parts", "cut_bleed", "one_part", "one_object", "named_part", "unlisted"):
            if not isinstance(getattr(self, name), bool):
                raise OvafError(f"query config: {name} must be true or false, got {getattr(self, name)!r}")
        if int(self.max_regions) < 1:
            raise OvafError(f"query config: max_regions must be >= 1, got {self.max_regions}")

    @property
    def head_weights(self) -> dict[str, float]:
        return {"visual": float(self.visual_weight), "affordance": float(self.affordance_weight)}

    @staticmethod
    def from_mapping(data: Mapping[str, Any] | None) -> "QueryConfig":
        """A `[query]` table over the defaults; unknown keys are one-line errors."""
        d = dict(data or {})
        known = {f.name for f in fields(QueryConfig)}
        if set(d) - known:
            raise OvafError(f"query config: unknown keys {sorted(set(d) - known)} (known: {', '.join(sorted(known))})")
        th = d.pop("threshold", None)
        d = _typed(QueryConfig(), d, "query config")
        if th is not None:
            tk = {f.name for f in fields(ThresholdConfig)}
            if not isinstance(th, Mapping) or set(th) - tk:
                bad = sorted(set(th) - tk) if isinstance(th, Mapping) else th
                raise OvafError(f"query config: unknown threshold keys {bad} (known: {', '.join(sorted(tk))})")
            d["threshold"] = replace(ThresholdConfig(), **_typed(ThresholdConfig(), th, "query config: threshold"))
        try:
            return QueryConfig(**d)
        except (TypeError, ValueError) as exc:
            raise OvafError(f"query config: {exc}") from None

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


def _typed(defaults: Any, table: Mapping[str, Any], where: str) -> dict[str, Any]:
    """`table`'s values checked against the types of `defaults`' fields (ovaf_app/typed.py)."""
    try:
        return typed_values(defaults, table)
    except ValueError as exc:
        raise OvafError(f"{where}: {exc}") from None

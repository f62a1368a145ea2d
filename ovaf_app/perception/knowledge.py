"""Affordance knowledge as data: object -> parts -> (affordance, description), plus SceneFun3D labels.

Three layers, later ones winning: the ontology's category rules over its indoor object categories
(`ovaf_app/data/ontology.json`, perception/ontology.py), the hand-written entries of
`ovaf_app/data/affordances.json` that refine it, and an optional user file of the same shape
(`Knowledge.load(path)`, or the perception config key "knowledge"): user objects and parts override or extend
the bundled ones. Names resolve through synonyms ("television" -> the "tv" entry). An object or part in none
of them gets the description its annotation carries (`with_annotations`), else one made from its names.
Descriptions are full sentences that say what a part is for, because query instructions ("take out some
food from the refrigerator") are matched to them with Sentence-BERT.
"""
from __future__ import annotations

import copy
import hashlib
import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from ..errors import InputError
from ..io_read import read_json
from . import ontology

BUNDLED = Path(__file__).resolve().parent.parent / "data" / "affordances.json"
SCENEFUN3D_LABELS = ("rotate", "key_press", "tip_push", "hook_pull", "pinch_pull", "hook_turn", "foot_push",
                     "plug_in", "unplug")
DEFAULT_AFFORDANCE = "grasp"  # for parts the knowledge does not know


def display_name(name: str) -> str:
    """`light_switch` -> `light switch`."""
    return name.replace("_", " ")


@dataclass(frozen=True)
class PartInfo:
    object: str
    part: str
    affordance: str
    description: str
    action: str                 # short template, e.g. "pull the refrigerator handle"
    scenefun3d: str | None


class Knowledge:
    """Validated, merged affordance knowledge. Build with `Knowledge.load(path=None)`."""

    def __init__(self, data: dict[str, Any], source: str = "affordances.json",
                 annotated: dict[tuple[str, str], tuple[str, str]] | None = None):
        self.data = data
        self.source = source
        self.annotated = dict(annotated or {})  # (object, part) -> (affordance, description) from annotations
        self.validate()
        self._index: dict[str, str] = {}
        for key in self.data["objects"]:
            self._index.setdefault(ontology.norm(key), key)
        for key, spec in self.data["objects"].items():
            for syn in spec.get("synonyms", []):
                self._index.setdefault(ontology.norm(syn), key)

    # --- loading ------------------------------------------------------------------------------
    @staticmethod
    def load(path: str | Path | None = None) -> "Knowledge":
        """The bundled knowledge, merged with the user file at `path` (same JSON shape) when given."""
        data = read_json(BUNDLED)
        if isinstance(data, dict) and isinstance(data.get("objects"), dict):
            data["objects"] = ontology.combine(data["objects"], ontology.expand(ontology.load()))
        source = str(BUNDLED)
        if path:
            user = read_json(path)
            if not isinstance(user, dict):
                raise InputError(path, "knowledge file must be a JSON object with 'objects' and/or 'affordances'")
            data = merge(data, user)
            source = f"{BUNDLED}+{path}"
        try:
            return Knowledge(data, source)
        except InputError as exc:
            raise InputError(path or BUNDLED, exc.problem) from None

    @property
    def digest(self) -> str:
        """Content hash: part of every label cache key."""
        ann = sorted([list(k) + list(v) for k, v in self.annotated.items()])
        return hashlib.sha256(json.dumps([self.data, ann], sort_keys=True).encode()).hexdigest()[:16]

    def with_annotations(self, parts) -> "Knowledge":
        """This knowledge plus the affordance/description an annotation gives its own parts (labels.json
        "parts" records), used only for objects and parts the knowledge does not know."""
        return Knowledge(self.data, self.source, {**ontology.annotation_fallback(parts), **self.annotated})

    def resolve(self, name: str) -> str:
        """The object key `name` stands for (itself, its normalised form, or the entry listing it as a
        synonym); unknown names come back unchanged."""
        if name in self.data["objects"]:
            return name
        return self._index.get(ontology.norm(name), name)

    def validate(self) -> None:
        d = self.data
        where = self.source
        if not isinstance(d.get("objects"), dict) or not isinstance(d.get("affordances"), dict):
            raise InputError(where, "knowledge needs 'objects' and 'affordances' objects")
        for aff, spec in d["affordances"].items():
            if not isinstance(spec, dict) or not isinstance(spec.get("template"), str):
                raise InputError(where, f"affordance {aff!r} needs a 'template' string")
            sf = spec.get("scenefun3d")
            if sf is not None and sf not in SCENEFUN3D_LABELS:
                raise InputError(where, f"affordance {aff!r}: unknown SceneFun3D label {sf!r} "
                                        f"(known: {', '.join(SCENEFUN3D_LABELS)})")
        for obj, spec in d["objects"].items():
            if not isinstance(spec, dict) or not isinstance(spec.get("parts"), dict) or not spec["parts"]:
                raise InputError(where, f"object {obj!r} needs a non-empty 'parts' object")
            for key in ("synonyms", "attributes", "confusable"):
                if not isinstance(spec.get(key, []), list):
                    raise InputError(where, f"object {obj!r}: {key!r} must be a list")
            for c in spec.get("confusable", []):
                if c not in d["objects"]:
                    raise InputError(where, f"object {obj!r}: confusable {c!r} is not a known object")
            for part, p in spec["parts"].items():
                if not isinstance(p, dict) or p.get("affordance") not in d["affordances"]:
                    raise InputError(where, f"{obj}.{part}: 'affordance' must be one of the listed affordances")
                if not isinstance(p.get("description", ""), str):
                    raise InputError(where, f"{obj}.{part}: 'description' must be a string")
                sf = p.get("scenefun3d")
                if sf is not None and sf not in SCENEFUN3D_LABELS:
                    raise InputError(where, f"{obj}.{part}: unknown SceneFun3D label {sf!r}")

    # --- lookups ------------------------------------------------------------------------------
    @property
    def objects(self) -> list[str]:
        return list(self.data["objects"])

    def has(self, obj: str) -> bool:
        return self.resolve(obj) in self.data["objects"]

    def parts(self, obj: str) -> list[str]:
        spec = self.data["objects"].get(self.resolve(obj))
        return list(spec["parts"]) if spec else []

    def affordances(self, obj: str) -> dict[str, list[str]]:
        """object -> {affordance: [parts]}."""
        out: dict[str, list[str]] = {}
        for part in self.parts(obj):
            out.setdefault(self.part_info(obj, part).affordance, []).append(part)
        return out

    def phrase(self, obj: str) -> str:
        """Noun phrase used for the visual-embedding substitute and detector prompts: "a refrigerator"."""
        spec = self.data["objects"].get(self.resolve(obj), {})
        return spec.get("phrase") or f"a {display_name(obj)}"

    def synonyms(self, obj: str) -> list[str]:
        return list(self.data["objects"].get(self.resolve(obj), {}).get("synonyms", []))

    def attributes(self, obj: str) -> list[str]:
        return list(self.data["objects"].get(self.resolve(obj), {}).get("attributes", []))

    def confusable(self, obj: str) -> list[str]:
        """Object names a detector plausibly outputs instead of `obj` (for simulated wrong labels)."""
        return list(self.data["objects"].get(self.resolve(obj), {}).get("confusable", []))

    def size(self, obj: str) -> str:
        return str(self.data["objects"].get(self.resolve(obj), {}).get("size", "medium"))

    def scenefun3d_label(self, affordance: str) -> str:
        """SceneFun3D label of an affordance, or "exclude" when it has none (hold, sit, cut ...)."""
        spec = self.data["affordances"].get(affordance)
        return (spec or {}).get("scenefun3d") or "exclude"

    def part_info(self, obj: str, part: str) -> PartInfo:
        """Everything about (object, part); unknown objects/parts fall back to what their annotation says
        (`with_annotations`), then to templates."""
        ospec = self.data["objects"].get(self.resolve(obj), {})
        pspec = ospec.get("parts", {}).get(part, {})
        if not pspec:
            ann = (self.annotated.get((ontology.norm(obj), ontology.norm(part)))
                   or self.annotated.get(("", ontology.norm(part))))
            if ann:
                pspec = {"affordance": ann[0] if ann[0] in self.data["affordances"] else DEFAULT_AFFORDANCE,
                         "description": ann[1]}
        aff = pspec.get("affordance", DEFAULT_AFFORDANCE)
        template = self.data["affordances"].get(aff, {}).get("template", "use the {object} {part}")
        action = template.format(object=display_name(obj), part=display_name(part))
        desc = pspec.get("description") or f"{action} to use the {display_name(obj)}"
        sf = pspec.get("scenefun3d") or self.data["affordances"].get(aff, {}).get("scenefun3d")
        return PartInfo(obj, part, aff, desc, action, sf)

    def describe(self, obj: str, part: str) -> tuple[str, str]:
        """(affordance, description) of a part, e.g. ("pull", "pull the refrigerator handle to open ...")."""
        info = self.part_info(obj, part)
        return info.affordance, info.description

    def vocabulary(self) -> list[str]:
        """Detector vocabulary: object display names."""
        return [display_name(o) for o in self.objects]


def merge(base: dict[str, Any], user: dict[str, Any]) -> dict[str, Any]:
    """Merge a user knowledge dict over the bundled one (objects and their parts merged key by key)."""
    out = copy.deepcopy(base)
    for aff, spec in (user.get("affordances") or {}).items():
        out["affordances"][aff] = {**out["affordances"].get(aff, {}), **spec}
    for obj, spec in (user.get("objects") or {}).items():
        if not isinstance(spec, dict):
            out["objects"][obj] = spec  # validate() reports it
            continue
        cur = out["objects"].setdefault(obj, {"parts": {}})
        for key, val in spec.items():
            if key == "parts" and isinstance(val, dict):
                cur.setdefault("parts", {}).update(val)
            else:
                cur[key] = val
    return out

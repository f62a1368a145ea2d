"""Affordance vocabulary for naming regions: (affordance, description, SceneFun3D label) triples, and the part
each description was made for.

The feature cache's own label texts (meta "aff_texts") when it has them, each named through the affordance
knowledge (ovaf_app.perception.knowledge); otherwise every hand-written (object, part) of the knowledge.
Part names ("refrigerator handle") of a description: the labels' own record of the detected object and part
each text was made for (meta "aff_info", aligned with "aff_texts"), else the knowledge entry with that
description, else none ("").
"""
from __future__ import annotations

from typing import Any

from ..perception.knowledge import Knowledge


def _knowledge_entries(k: Knowledge) -> list[tuple[str, str, str]]:
    """(affordance, description, SceneFun3D label) of every (object, part) in the knowledge, less the
    ontology's rule-made entries (perception/ontology.py; they would add thousands of texts to embed when an
    engine loads)."""
    out = []
    specs = k.data["objects"]
    for obj in k.objects:
        if specs[obj].get("source") == "ontology":
            continue
        for part in k.parts(obj):
            info = k.part_info(obj, part)
            out.append((info.affordance, info.description, info.scenefun3d or k.scenefun3d_label(info.affordance)))
    return out


def part_name(obj: str | None, part: str | None) -> str:
    """`refrigerator`, `handle` -> "refrigerator handle"; the part alone when it already names its object."""
    o = " ".join(str(obj or "").replace("_", " ").split())
    p = " ".join(str(part or "").replace("_", " ").split())
    if not p:
        return o
    return p if not o or p.startswith(o) else f"{o} {p}"


def described_parts(meta: dict[str, Any], knowledge: Knowledge) -> dict[str, tuple[str, str]]:
    """Description -> (object, part), for every description whose (object, part) is known."""
    out: dict[str, tuple[str, str]] = {}
    for obj in knowledge.objects:
        for part in knowledge.parts(obj):
            out.setdefault(knowledge.part_info(obj, part).description, (obj, part))
    texts, info = meta.get("aff_texts"), meta.get("aff_info")
    if isinstance(texts, list) and isinstance(info, list) and len(info) == len(texts):
        for t, rec in zip(texts, info):  # the labels' own record wins over the knowledge's guess
            if isinstance(rec, dict) and rec.get("part") and isinstance(t, str):
                out[t] = (str(rec.get("object") or ""), str(rec.get("part")))
    return out


def part_names(meta: dict[str, Any], knowledge: Knowledge) -> dict[str, str]:
    """Description -> part name, for every description whose (object, part) is known."""
    return {d: part_name(o, p) for d, (o, p) in described_parts(meta, knowledge).items()}


def vocabulary(meta: dict[str, Any], knowledge: Knowledge) -> list[tuple[str, str, str]]:
    """(affordance, description, SceneFun3D label) triples to name regions with."""
    entries = _knowledge_entries(knowledge)
    texts = meta.get("aff_texts")
    if isinstance(texts, list) and len(texts) > 1:  # the field's own label texts, named via the knowledge
        known = {d: (a, sf) for a, d, sf in entries}
        out = []
        for t in (str(t) for t in texts if t and t != "background"):
            a, sf = known.get(t, (t.split()[0] if t.split() else "", ""))
            out.append((a, t, sf or knowledge.scenefun3d_label(a)))
        return out
    seen, out = set(), []
    for a, d, sf in entries:
        if d not in seen:
            seen.add(d)
            out.append((a, d, sf))
    return out

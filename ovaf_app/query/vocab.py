"""Affordance vocabulary for naming regions: (affordance, description, SceneFun3D label) triples.

The feature cache's own label texts (meta "aff_texts") when it has them, each named through the affordance
knowledge (ovaf_app.perception.knowledge); otherwise every hand-written (object, part) of the knowledge.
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

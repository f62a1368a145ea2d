"""Affordance vocabulary for naming regions, the part each entry describes, and the SceneFun3D label of an
affordance.

Sources, first found wins: the feature cache's own label texts (meta "aff_texts"), the affordance knowledge
file (ovaf_app.perception.knowledge), else a small built-in list of generic part/affordance phrases.
Part names ("refrigerator handle") of a description: the labels' own record of the detected object and part
each text was made for (meta "aff_info", aligned with "aff_texts"), else the knowledge entry with that
description, else none ("").
"""
from __future__ import annotations

import re
from typing import Any

SCENEFUN3D_LABELS = ("rotate", "key_press", "tip_push", "hook_pull", "pinch_pull", "hook_turn", "foot_push",
                     "plug_in", "unplug")

# Keyword fallback when the knowledge file is unavailable; checked in order.
_KEYWORDS = [
    (r"\bunplug", "unplug"), (r"\bplug", "plug_in"), (r"\b(foot|pedal|step)", "foot_push"),
    (r"\b(press|button|key|switch|click)", "key_press"), (r"\b(rotate|twist|knob|dial|tap|faucet|valve)", "rotate"),
    (r"\bturn\b.*\bhandle|\bhandle\b.*\bturn", "hook_turn"), (r"\bturn", "rotate"),
    (r"\b(pull|open|drawer|door|handle)", "hook_pull"), (r"\b(push|close|slide)", "tip_push"),
    (r"\b(pick|grasp|grab|hold|take|lift|pinch|cut|pour|drink|write)", "pinch_pull"),
]

GENERIC = [
    ("pull", "pull the handle"), ("open", "open the door"), ("open", "open the drawer"), ("turn", "turn the knob"),
    ("press", "press the button"), ("rotate", "rotate the tap handle"), ("grasp", "grasp the handle of the cup"),
    ("grasp", "pick up the object"), ("cut", "hold the knife by its handle"), ("pour", "pour from the bottle"),
    ("sit", "sit on the seat"), ("push", "push the switch"), ("place", "place items on the shelf"),
    ("lift", "lift the lid"), ("type", "type on the keyboard"), ("background", "background"),
]


def scenefun3d_label(affordance: str, text: str = "", knowledge: Any = None) -> str:
    """SceneFun3D label of an affordance: the knowledge file's mapping, else keywords of affordance + text."""
    if knowledge is not None:
        try:
            label = knowledge.scenefun3d_label(affordance)
            if label:
                return str(label)
        except Exception:  # unknown affordance in the knowledge file: use the keyword rule
            pass
    words = f"{affordance} {text}".lower()
    for pattern, label in _KEYWORDS:
        if re.search(pattern, words):
            return label
    return "exclude"  # the knowledge file's word for "no SceneFun3D label"


def load_knowledge() -> Any:
    """The affordance knowledge (None while ovaf_app.perception.knowledge is unavailable)."""
    try:
        from ..perception.knowledge import Knowledge
    except ImportError:
        return None
    try:
        return Knowledge.load()
    except Exception:  # a broken user knowledge file must not break queries; targets fall back to keywords
        return None


def _knowledge_entries(k: Any) -> list[tuple[str, str, str]]:
    """(affordance, description, SceneFun3D label) of every (object, part) in the knowledge, less the
    ontology's rule-made entries (perception/ontology.py: ~2,000 more texts to embed when an engine loads)."""
    out = []
    specs = getattr(k, "data", {}).get("objects", {})
    for obj in k.objects:
        if isinstance(specs.get(obj), dict) and specs[obj].get("source") == "ontology":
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


def part_names(meta: dict[str, Any], knowledge: Any = None) -> dict[str, str]:
    """Description -> part name, for every description whose (object, part) is known."""
    out: dict[str, str] = {}
    if knowledge is not None:
        for obj in knowledge.objects:
            for part in knowledge.parts(obj):
                out.setdefault(knowledge.part_info(obj, part).description, part_name(obj, part))
    texts, info = meta.get("aff_texts"), meta.get("aff_info")
    if isinstance(texts, list) and isinstance(info, list) and len(info) == len(texts):
        for t, rec in zip(texts, info):  # the labels' own record wins over the knowledge's guess
            if isinstance(rec, dict) and rec.get("part") and isinstance(t, str):
                out[t] = part_name(rec.get("object"), rec.get("part"))
    return out


def vocabulary(meta: dict[str, Any], knowledge: Any = None) -> list[tuple[str, str, str]]:
    """(affordance, description, SceneFun3D label) triples to name regions with."""
    entries = _knowledge_entries(knowledge) if knowledge is not None else []
    texts = meta.get("aff_texts")
    if isinstance(texts, list) and len(texts) > 1:  # the field's own label texts, named via the knowledge
        known = {d: (a, sf) for a, d, sf in entries}
        out = []
        for t in (str(t) for t in texts if t and t != "background"):
            a, sf = known.get(t, (t.split()[0] if t.split() else "", ""))
            out.append((a, t, sf or scenefun3d_label(a, t, knowledge)))
        return out
    seen, out = set(), []
    for a, d, sf in entries:
        if d not in seen:
            seen.add(d)
            out.append((a, d, sf))
    return out or [(a, d, scenefun3d_label(a, d)) for a, d in GENERIC if d != "background"]

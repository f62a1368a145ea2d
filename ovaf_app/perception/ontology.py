"""The object / part / affordance ontology: category rules expanded into knowledge entries.

`ovaf_app/data/ontology.json` groups indoor object categories (LVIS-style names) into rule categories
(containers, appliances, furniture, tools, fixtures, electronics, textiles, food ...). A category gives every
member the same parts, each with an affordance and a description template in which "{object}" is the member's
display name; a member is a name or [name, [synonyms]]. `expand` turns that into entries of the knowledge
schema (phrase, synonyms, attributes, confusable, size, parts, category, "source": "ontology").

`combine(hand, ontology)` lays the hand-written entries of `ovaf_app/data/affordances.json` over them: a
hand-written object replaces the ontology member of the same name, or of a name that either lists as a
synonym (the member's name and synonyms join the hand-written synonyms), so an object is never listed twice.

`annotation_fallback(parts)` reads what an annotation says about its own parts (labels.json parts and
SceneFun3D annotations carry "affordance" and "description"), for objects and parts in none of the knowledge.
"""
from __future__ import annotations

from pathlib import Path
from typing import Any, Iterable

from ..errors import InputError
from ..io_read import read_json

BUNDLED_ONTOLOGY = Path(__file__).resolve().parent.parent / "data" / "ontology.json"
NEIGHBOURS = 2  # confusable objects per member: its neighbours in the category's list


def norm(name: str) -> str:
    """Knowledge key of a name: "Light Switch" / "light-switch" -> "light_switch"."""
    return "_".join(str(name).strip().lower().replace("-", " ").replace("_", " ").split())


def _article(words: str) -> str:
    return ("an " if words[:1] in "aeiou" else "a ") + words


def load(path: str | Path | None = None) -> dict[str, Any]:
    """The ontology file (default: the bundled one), checked for shape."""
    p = Path(path) if path else BUNDLED_ONTOLOGY
    data = read_json(p)
    if not isinstance(data, dict) or not isinstance(data.get("categories"), dict):
        raise InputError(p, "ontology needs a 'categories' object")
    for name, cat in data["categories"].items():
        if not isinstance(cat, dict) or not isinstance(cat.get("parts"), dict) or not cat["parts"] \
                or not isinstance(cat.get("objects"), list):
            raise InputError(p, f"category {name!r} needs a non-empty 'parts' object and an 'objects' list")
    return data


def _members(cat: dict[str, Any]) -> list[tuple[str, list[str]]]:
    out = []
    for m in cat["objects"]:
        if isinstance(m, str):
            out.append((norm(m), []))
        elif isinstance(m, list) and m and isinstance(m[0], str):
            out.append((norm(m[0]), [str(s) for s in (m[1] if len(m) > 1 and isinstance(m[1], list) else [])]))
    return out


def expand(ontology: dict[str, Any]) -> dict[str, dict[str, Any]]:
    """Knowledge-schema object entries of every category member (first category wins a repeated name)."""
    objects: dict[str, dict[str, Any]] = {}
    for cname, cat in ontology["categories"].items():
        members = _members(cat)
        names = [n for n, _ in members]
        for i, (name, syn) in enumerate(members):
            if name in objects:
                continue
            words = name.replace("_", " ")
            parts = {part: {"affordance": str(spec.get("affordance", "grasp")),
                            "description": str(spec.get("description", "use the {object} " + part)).format(object=words)}
                     for part, spec in cat["parts"].items()}
            near = [names[j] for j in range(max(0, i - NEIGHBOURS // 2), min(len(names), i + NEIGHBOURS // 2 + 1)) if j != i]
            objects[name] = {"phrase": _article(words), "synonyms": syn, "attributes": list(cat.get("attributes", [])),
                             "confusable": near, "size": str(cat.get("size", "medium")), "parts": parts,
                             "category": cname, "source": "ontology"}
    return objects


def combine(hand: dict[str, dict[str, Any]], onto: dict[str, dict[str, Any]]) -> dict[str, dict[str, Any]]:
    """Hand-written entries first (as written), then the ontology members none of them stands for."""
    owner: dict[str, str] = {}
    for key, spec in hand.items():
        for n in [key] + [norm(s) for s in spec.get("synonyms", []) if isinstance(s, str)]:
            owner.setdefault(n, key)
    out = {k: dict(v) for k, v in hand.items()}
    alias: dict[str, str] = {}
    for name, spec in onto.items():
        names = [name] + [norm(s) for s in spec["synonyms"]]
        key = next((owner[n] for n in names if n in owner), None)
        if key is None:
            out[name] = spec
            continue
        alias[name] = key
        entry = out[key]
        extra = [s.replace("_", " ") for s in names if s != key]
        have = {norm(s) for s in entry.get("synonyms", [])}
        entry["synonyms"] = list(entry.get("synonyms", [])) + [s for s in dict.fromkeys(extra) if norm(s) not in have]
        entry.setdefault("category", spec["category"])
    for name, spec in out.items():
        if name in onto and name not in hand:
            conf = [alias.get(c, c) for c in spec["confusable"]]
            spec["confusable"] = [c for c in dict.fromkeys(conf) if c != name and c in out]
    return out


def annotation_fallback(parts: Iterable[dict[str, Any]]) -> dict[tuple[str, str], tuple[str, str]]:
    """(object key, part key) -> (affordance, description) from annotation part records that carry a description.

    Records without an "object" (SceneFun3D annotations name only the affordance) are keyed by object "".
    """
    out: dict[tuple[str, str], tuple[str, str]] = {}
    for p in parts:
        if not isinstance(p, dict):
            continue
        desc = p.get("description")
        aff = p.get("affordance")
        part = p.get("part") or aff
        if not isinstance(desc, str) or not desc.strip() or not part:
            continue
        out.setdefault((norm(p.get("object") or ""), norm(str(part))), (str(aff or ""), desc.strip()))
    return out

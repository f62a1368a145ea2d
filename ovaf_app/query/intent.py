"""What an instruction asks for beyond its embedding's similarity to the features.

A bare noun phrase ("the green bottle", "the fridge") names a thing: it is answered with all of it, so its regions
are not cut to one part (regions.best_part) but parted into a region per decoded part (the fridge's door and
handle); an instruction with an action ("open a drawer") is answered at the part to act on. A noun phrase that
names a part ("the fridge door", "the scissor blades": `names_part`) is answered with that part alone; one that
names the whole thing also gets the thing's other parts near its best region (a kettle's handle scores below
its body for "the kettle").

A request for something to act with at a named place ("I need something to write on the board") asks for the
unnamed instrument, not the place: it is scored as "I need something to write with" (`instrument_text`).

A hand-over request ("give me the knife", "hand me the scissors, please", "bring me a cup") is answered at a
part a gripper holds: where a region's points decode to several parts (regions.best_part), only the parts with
a grasping affordance (GRASP_AFFORDANCES: the knife's handle, not its blade) compete when the region has one,
and a best region on another part of an object moves to that object's grasping part within HANDOVER_REACH_M
of it (the threshold may have kept only the blade).
"""
from __future__ import annotations

import re

GRASP_AFFORDANCES = frozenset({"hold", "grasp", "carry"})
# parts worked in place on the surface they are mounted on (a handle pulled, a knob turned, a button pressed)
FITTING_AFFORDANCES = frozenset({"pull", "pinch_pull", "turn", "rotate", "press", "plug_in", "unplug"})
HANDOVER_REACH_M = 0.15  # how far around a hand-over's best region its object's grasping part is looked for
_HANDOVER = re.compile(r"^(?:please\s+|(?:can|could|would|will)\s+you\s+)?(?:give|hand|bring|pass|fetch)\s+(?:me|us)\b",
                       re.IGNORECASE)


def is_handover(text: str) -> bool:
    """Whether the instruction asks for an object to be handed over (leading request verbs, after any
    "please" / "could you")."""
    return bool(_HANDOVER.match(" ".join(str(text).split())))


_THING = re.compile(r"^(?:the|a|an|this|that|these|those|my|your|our|some)\s", re.IGNORECASE)
THING_MAX_WORDS = 6  # a determiner-led instruction longer than this is read as a sentence, not a name


def names_a_thing(text: str) -> bool:
    """Whether the instruction is a bare noun phrase: a determiner first, at most THING_MAX_WORDS words."""
    words = " ".join(str(text).split())
    return bool(_THING.match(words)) and len(words.split()) <= THING_MAX_WORDS


def _stem(word: str) -> str:
    w = word.lower()
    return w[:-2] if w.endswith(("ches", "shes", "sses", "xes")) else w[:-1] if w.endswith("s") and len(w) > 3 else w


def names_part(text: str, part: str) -> bool:
    """Whether the instruction names the part (one of its words, singular or plural: "doors" names "door",
    "faucet" names "faucet_handle")."""
    said = {_stem(w) for w in re.findall(r"[a-z]+", str(text).lower())}
    return any(_stem(w) in said for w in re.findall(r"[a-z]+", str(part).lower().replace("_", " ")))


def names_object(text: str, names: list[str]) -> bool:
    """Whether the instruction says one of an object's `names` (its name and synonyms): every word of it, each
    singular or plural ("the kitchen cabinets" says "kitchen cabinet"; "the tap" says no name of the sink)."""
    return any(words and all(names_part(text, w) for w in words)
               for words in (re.findall(r"[a-z]+", str(n).lower().replace("_", " ")) for n in names))


_INSTRUMENT = re.compile(r"\b(something|anything)\s+to\s+([a-z]+)\s+(?:on|onto|at)\s+"
                         r"(?:the|a|an|this|that|my|your|our)\s+[a-z][a-z -]*$", re.IGNORECASE)


# verbs whose unnamed thing is what is placed, not an instrument: "something to hang on the wall"
PLACING_VERBS = frozenset({"put", "place", "set", "hang", "stand", "sit", "lie", "lay", "lean", "keep", "store",
                           "leave", "rest", "stick", "pin", "mount", "step", "climb"})


def instrument_text(text: str) -> str:
    """The text to score for `text`: a closing "something / anything to VERB on / onto / at the PLACE" loses the
    place, which is where the asked-for thing is used, not the answer: "... to write with" (an instrument), or
    "... to hang" for PLACING_VERBS (the thing placed). Any other text is unchanged."""
    t = " ".join(str(text).split()).rstrip(" .!?")
    m = _INSTRUMENT.search(t)
    if m is None:
        return text
    verb = m.group(2)
    return f"{t[:m.start()]}{m.group(1)} to {verb}" + ("" if verb.lower() in PLACING_VERBS else " with")

"""What an instruction asks for beyond its embedding's similarity to the features.

A hand-over request ("give me the knife", "hand me the scissors, please", "bring me a cup") is answered at a
part a gripper holds: where a region's points decode to several parts (regions.best_part), only the parts with
a grasping affordance (GRASP_AFFORDANCES: the knife's handle, not its blade) compete when the region has one.
"""
from __future__ import annotations

import re

GRASP_AFFORDANCES = frozenset({"hold", "grasp", "carry"})
_HANDOVER = re.compile(r"^(?:please\s+|(?:can|could|would|will)\s+you\s+)?(?:give|hand|bring|pass|fetch)\s+(?:me|us)\b",
                       re.IGNORECASE)


def is_handover(text: str) -> bool:
    """Whether the instruction asks for an object to be handed over (leading request verbs, after any
    "please" / "could you")."""
    return bool(_HANDOVER.match(" ".join(str(text).split())))

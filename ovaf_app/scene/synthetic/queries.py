"""The instruction lists of the sample scenes (kitchen, lab, home) and their target parts.

A target is the exact part to act on, so an instruction about an object names the part a hand or gripper
uses. Choices, documented here because evaluation depends on them:
- "I want to cook the chicken" -> the stove burners (where the pan goes); switching the stove on
  ("turn on the stove") -> the knobs.
- "give me the sharp object" / "give me the knife" / "cut the bread" -> the knife handle (the part to grasp:
  a robot hands a knife over by its handle); only "the knife blade" targets the blade. Same for scissors.
- "I want a hot drink" (kitchen) -> the kettle handle (boil water first); in the lab, which has no kettle,
  -> the mug handle.
- Opening things (fridge, microwave, cabinets, drawers, the door) -> their handles; naming a door or drawer
  front itself ("the fridge door") -> that part.
- A bare object name or paraphrase ("the fridge", "the hob", "the tap") -> the part it stands for in use
  (fridge: door + handle; hob: burners; tap: faucet handle).
- Queries about several instances ("open a drawer") target all of them.
Each query has a "type": "plain" (names the thing), "need" (states a goal), "paraphrase" or "attribute".
"""
from __future__ import annotations

from typing import Any

# (text, type, [(object, part, attribute filter or None), ...]); {colour} and friends come from attributes.
Selector = tuple[str, str, dict[str, str] | None]

KITCHEN: list[tuple[str, str, list[Selector]]] = [
    ("take out some food from the refrigerator", "need", [("refrigerator", "handle", None)]),
    ("open the fridge", "plain", [("refrigerator", "handle", None)]),
    ("the fridge", "paraphrase", [("refrigerator", "door", None), ("refrigerator", "handle", None)]),
    ("the fridge door", "plain", [("refrigerator", "door", None)]),
    ("get a cold drink from the fridge", "need", [("refrigerator", "handle", None)]),
    ("warm up the food in the microwave", "need", [("microwave", "handle", None)]),
    ("start the microwave", "plain", [("microwave", "button", None)]),
    ("the microwave door", "plain", [("microwave", "door", None)]),
    ("I want to cook the chicken", "need", [("stove", "burner", None)]),
    ("the hob", "paraphrase", [("stove", "burner", None)]),
    ("turn on the stove", "plain", [("stove", "knob", None)]),
    ("turn up the heat under the pan", "need", [("stove", "knob", None)]),
    ("get a plate from the cupboard", "need", [("cabinet", "handle", None)]),
    ("the cupboard doors", "paraphrase", [("cabinet", "door", None)]),
    ("get a fork from the drawer", "need", [("drawer", "handle", None)]),
    ("open a drawer", "plain", [("drawer", "handle", None)]),
    ("turn on the tap", "plain", [("sink", "faucet_handle", None)]),
    ("the tap", "paraphrase", [("sink", "faucet_handle", None)]),
    ("wash the dishes", "need", [("sink", "basin", None)]),
    ("I want a hot drink", "need", [("kettle", "handle", None)]),
    ("boil some water", "need", [("kettle", "handle", None)]),
    ("the {colour} kettle", "attribute", [("kettle", "handle", None), ("kettle", "body", None)]),
    ("pick up the mug", "plain", [("mug", "handle", None)]),
    ("the {colour} cup", "attribute", [("mug", "handle", None), ("mug", "body", None)]),
    ("pour coffee into the mug", "need", [("mug", "body", None)]),
    ("give me the sharp object", "attribute", [("knife", "handle", None)]),
    ("give me the knife", "plain", [("knife", "handle", None)]),
    ("cut the bread", "need", [("knife", "handle", None)]),
    ("the knife blade", "plain", [("knife", "blade", None)]),
    ("give me the yellow fruit", "attribute", [("banana", "body", None)]),
    ("the red fruit", "attribute", [("apple", "body", {"colour": "red"})]),
    ("I am hungry, give me something to eat", "need", [("banana", "body", None), ("apple", "body", None)]),
    ("open the bottle", "plain", [("bottle", "cap", None)]),
    ("I am thirsty", "need", [("bottle", "body", None)]),
    ("the {colour} bottle", "attribute", [("bottle", "cap", None), ("bottle", "body", None)]),
    ("sit down", "plain", [("chair", "seat", None)]),
    ("I want to rest my legs", "need", [("chair", "seat", None)]),
    ("lean back against the chair", "plain", [("chair", "backrest", None)]),
    ("put the plates on the table", "need", [("table", "top", None)]),
    ("turn on the light", "plain", [("light_switch", "button", None)]),
    ("it is too dark in here", "need", [("light_switch", "button", None)]),
    ("open the door", "plain", [("door", "handle", None)]),
    ("leave the room", "need", [("door", "handle", None)]),
    ("push the door shut", "plain", [("door", "panel", None)]),
]

LAB: list[tuple[str, str, list[Selector]]] = [
    ("open the laptop", "plain", [("laptop", "lid", None)]),
    ("the laptop screen", "plain", [("laptop", "lid", None)]),
    ("type an email on the laptop", "need", [("laptop", "keyboard", None)]),
    ("look at the monitor", "plain", [("monitor", "screen", None)]),
    ("the computer display", "paraphrase", [("monitor", "screen", None)]),
    ("type on the keyboard", "plain", [("keyboard", "keys", None)]),
    ("press a key", "plain", [("keyboard", "keys", None)]),
    ("move the cursor", "need", [("mouse", "body", None)]),
    ("click with the mouse", "plain", [("mouse", "body", None)]),
    ("put my notes on the desk", "need", [("desk", "top", None)]),
    ("the work surface", "paraphrase", [("desk", "top", None)]),
    ("open the cabinet", "plain", [("cabinet", "handle", None)]),
    ("get supplies from the cupboard", "need", [("cabinet", "handle", None)]),
    ("the cupboard doors", "paraphrase", [("cabinet", "door", None)]),
    ("open a drawer", "plain", [("drawer", "handle", None)]),
    ("take a pen out of the drawer", "need", [("drawer", "handle", None)]),
    ("sit down at the desk", "need", [("chair", "seat", None)]),
    ("lean back in the chair", "plain", [("chair", "backrest", None)]),
    ("give me the scissors", "plain", [("scissors", "handle", None)]),
    ("cut this paper", "need", [("scissors", "handle", None)]),
    ("give me the sharp object", "attribute", [("scissors", "handle", None)]),
    ("the scissor blades", "plain", [("scissors", "blade", None)]),
    ("I want a hot drink", "need", [("mug", "handle", None)]),
    ("the {colour} mug", "attribute", [("mug", "handle", None), ("mug", "body", None)]),
    ("open the bottle", "plain", [("bottle", "cap", None)]),
    ("I am thirsty", "need", [("bottle", "body", None)]),
    ("the {colour} bottle", "attribute", [("bottle", "cap", None), ("bottle", "body", None)]),
    ("open the door", "plain", [("door", "handle", None)]),
    ("leave the room", "need", [("door", "handle", None)]),
    ("turn on the light", "plain", [("light_switch", "button", None)]),
    ("it is too dark in here", "need", [("light_switch", "button", None)]),
    ("write on the whiteboard", "need", [("whiteboard", "surface", None)]),
    ("the whiteboard", "plain", [("whiteboard", "surface", None)]),
    ("I need something to write on the board", "need", [("marker", "body", None)]),
    ("give me the {colour} marker", "attribute", [("marker", "body", None)]),
]

# The held-out home family: written from what people say at home, not from the knowledge descriptions.
HOME: list[tuple[str, str, list[Selector]]] = [
    ("sit on the sofa", "plain", [("sofa", "seat", None)]),
    ("lean back on the couch", "paraphrase", [("sofa", "backrest", None)]),
    ("rest my arm", "need", [("sofa", "armrest", None)]),
    ("the {colour} sofa", "attribute", [("sofa", "seat", None), ("sofa", "backrest", None), ("sofa", "armrest", None)]),
    ("watch the news", "need", [("television", "screen", None)]),
    ("the TV", "paraphrase", [("television", "screen", None)]),
    ("change the channel", "need", [("remote_control", "buttons", None)]),
    ("hand me the remote", "plain", [("remote_control", "body", None)]),
    ("put my cup on the coffee table", "need", [("coffee_table", "top", None)]),
    ("turn on the bedside lamp", "plain", [("lamp", "switch", None)]),
    ("the lampshade", "plain", [("lamp", "shade", None)]),
    ("go to sleep", "need", [("bed", "mattress", None)]),
    ("lie down on the bed", "plain", [("bed", "mattress", None)]),
    ("the pillows", "plain", [("bed", "pillow", None)]),
    ("put my glasses on the bedside table", "need", [("nightstand", "top", None)]),
    ("open the nightstand drawer", "plain", [("nightstand", "knob", None)]),
    ("get a shirt from the closet", "need", [("wardrobe", "handle", None)]),
    ("the wardrobe doors", "plain", [("wardrobe", "door", None)]),
    ("let some fresh air in", "need", [("window", "handle", None)]),
    ("open the window", "plain", [("window", "handle", None)]),
    ("look outside", "need", [("window", "pane", None)]),
    ("it is cold in here, turn up the heating", "need", [("radiator", "valve", None)]),
    ("flush the toilet", "plain", [("toilet", "flush_button", None)]),
    ("sit on the toilet", "plain", [("toilet", "seat", None)]),
    ("close the toilet lid", "plain", [("toilet", "lid", None)]),
    ("wash my hands", "need", [("washbasin", "basin", None)]),
    ("turn on the tap in the bathroom", "plain", [("washbasin", "faucet_handle", None)]),
    ("take a shower", "need", [("shower", "handle", None)]),
    ("the shower head", "plain", [("shower", "head", None)]),
    ("dry my hands", "need", [("towel", "body", None)]),
    ("the {colour} towel", "attribute", [("towel", "body", None)]),
    ("hang the towel back up", "need", [("towel_rail", "bar", None)]),
    ("charge my phone", "need", [("socket", "socket", None)]),
    ("plug in the vacuum cleaner", "need", [("socket", "socket", None)]),
    ("turn on the light", "plain", [("light_switch", "button", None)]),
    ("it is too dark in here", "need", [("light_switch", "button", None)]),
    ("open the door", "plain", [("door", "handle", None)]),
    ("leave the room", "need", [("door", "handle", None)]),
    ("push the door shut", "plain", [("door", "panel", None)]),
]

QUERIES = {"kitchen": KITCHEN, "lab": LAB, "home": HOME}


def build_queries(kind: str, parts: list[dict[str, Any]], objects: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """queries.json entries [{"text", "targets", "type"}] for a scene's part and object tables.

    A text with "{colour}" (or another attribute) is made once per instance of the object it is about,
    filled from that instance's attributes, targeting that instance's parts (instances that read the same
    are merged). Queries whose targets are absent from this layout are left out.
    """
    by_obj: dict[tuple[str, int], dict[str, Any]] = {(o["object"], o["instance"]): o for o in objects}
    out: dict[str, dict[str, Any]] = {}
    for text, qtype, sels in QUERIES[kind]:
        groups: list[tuple[str, int | None]] = [(text, None)]
        if "{" in text:
            groups = [(text.format(**o["attributes"]), o["instance"]) for o in objects if o["object"] == sels[0][0]]
        for qtext, inst in groups:
            ids = []
            for obj_name, part, flt in sels:
                for p in parts:
                    if p["object"] != obj_name or p["part"] != part or (inst is not None and p["instance"] != inst):
                        continue
                    attrs = by_obj[(p["object"], p["instance"])]["attributes"]
                    if flt and any(attrs.get(k) != v for k, v in flt.items()):
                        continue
                    ids.append(p["id"])
            if ids:
                q = out.setdefault(qtext, {"text": qtext, "targets": [], "type": qtype})
                q["targets"] = sorted(set(q["targets"]) | set(ids))
    return list(out.values())

"""Objects of the "home" family (living room, bedroom corner, bathroom), built like inventory.py's.

Same conventions: metres, z up, local origin at the centre of the footprint on the support (floor, table) or,
for wall-mounted things, on the wall surface; the front faces -y. Pieces with `part` None are structure.
The home family is a held-out test family: nothing in the method is tuned on it.
"""
from __future__ import annotations

import numpy as np

from .objects import BLACK_PLASTIC, STEEL, Piece, SceneObject, bar_handle, mat
from .parts import box, box_between, cylinder, ellipsoid, frustum, merge, rot_x, tube

# (object, part) -> (affordance, description): the labels.json entries of the home family's parts.
HOME_PART_INFO: dict[tuple[str, str], tuple[str, str]] = {
    ("sofa", "seat"): ("sit", "sit on the {colour} sofa seat cushions"),
    ("sofa", "backrest"): ("lean", "lean back against the sofa backrest"),
    ("sofa", "armrest"): ("lean", "rest your arm on the sofa armrest"),
    ("coffee_table", "top"): ("place", "put cups, books and the remote on the coffee table top"),
    ("television", "screen"): ("watch", "watch programmes on the television screen"),
    ("remote_control", "body"): ("grasp", "pick up the remote control"),
    ("remote_control", "buttons"): ("press", "press the remote control buttons to change the channel or volume"),
    ("lamp", "shade"): ("watch", "the lamp shade spreads the lamp's light"),
    ("lamp", "switch"): ("press", "press the lamp switch to turn the lamp on or off"),
    ("bed", "mattress"): ("lie", "lie down on the bed mattress to sleep"),
    ("bed", "pillow"): ("lie", "rest your head on the pillow"),
    ("nightstand", "top"): ("place", "put a book, glasses or a phone on the nightstand top"),
    ("nightstand", "drawer"): ("open", "pull out the nightstand drawer"),
    ("nightstand", "knob"): ("pull", "pull the nightstand drawer knob to open the drawer"),
    ("wardrobe", "door"): ("open", "open the wardrobe door to reach the clothes inside"),
    ("wardrobe", "handle"): ("pull", "pull the wardrobe handle to open the wardrobe"),
    ("window", "handle"): ("turn", "turn the window handle to open the window"),
    ("window", "pane"): ("watch", "look outside through the window glass"),
    ("radiator", "valve"): ("turn", "turn the radiator valve to change the heating"),
    ("radiator", "panel"): ("place", "the warm radiator panel heats the room"),
    ("toilet", "seat"): ("sit", "sit on the toilet seat"),
    ("toilet", "lid"): ("push", "lower or lift the toilet lid"),
    ("toilet", "flush_button"): ("press", "press the toilet flush button to flush"),
    ("washbasin", "basin"): ("wash", "wash your hands and face in the washbasin"),
    ("washbasin", "faucet_handle"): ("turn", "turn the washbasin tap lever to run water"),
    ("shower", "handle"): ("turn", "turn the shower mixer handle to start the water"),
    ("shower", "head"): ("wash", "the shower head sprays water to wash under"),
    ("towel_rail", "bar"): ("hold", "hang a towel on the towel rail bar"),
    ("towel", "body"): ("grasp", "dry your hands with the {colour} towel"),
    ("socket", "socket"): ("plug_in", "plug a charger or appliance into the wall socket"),
    ("light_switch", "button"): ("press", "press the light switch to turn the light on or off"),
    ("door", "handle"): ("turn", "push down the door handle to open the door"),
    ("door", "panel"): ("push", "push the door panel to open or close the door"),
}

HOME_INVENTORY: dict[str, tuple[str, ...]] = {
    "sofa": ("seat", "backrest", "armrest"), "coffee_table": ("top",), "television": ("screen",),
    "remote_control": ("body", "buttons"), "lamp": ("shade", "switch"), "bed": ("mattress", "pillow"),
    "nightstand": ("top", "drawer", "knob"), "wardrobe": ("door", "handle"), "window": ("handle", "pane"),
    "radiator": ("valve", "panel"), "toilet": ("seat", "lid", "flush_button"), "washbasin": ("basin", "faucet_handle"),
    "shower": ("handle", "head"), "towel_rail": ("bar",), "towel": ("body",), "socket": ("socket",),
    "light_switch": ("button",), "door": ("handle", "panel"),
}

CERAMIC = mat((0.94, 0.94, 0.93), "plain", 0.5)
CHROME = mat("silver", "brushed", 0.9, 0.1)


def sofa(colour: str = "grey", w: float = 2.0, d: float = 0.9) -> SceneObject:
    """Three-seater facing -y: seat at 44 cm, backrest along +y, an armrest at each end (slots 0, 1)."""
    fabric = mat(colour, "fabric", 0.02)
    arm_w = 0.18
    pieces = [
        Piece(merge([box_between((-w / 2, -d / 2 + 0.03, 0.0), (w / 2, d / 2, 0.30))] +
                    [box((0.05, 0.05, 0.06), (sx * (w / 2 - 0.08), sy * (d / 2 - 0.08), -0.0))
                     for sx in (-1, 1) for sy in (-1, 1)]), mat("dark wood", "wood", 0.1)),
        Piece(box_between((-w / 2 + arm_w, -d / 2, 0.30), (w / 2 - arm_w, d / 2 - 0.22, 0.44)), fabric, "seat"),
        Piece(box_between((-w / 2 + arm_w, d / 2 - 0.22, 0.30), (w / 2 - arm_w, d / 2, 0.88)), fabric, "backrest"),
    ]
    for slot, s in enumerate((-1, 1)):
        x0, x1 = (-w / 2, -w / 2 + arm_w) if s < 0 else (w / 2 - arm_w, w / 2)
        pieces.append(Piece(box_between((x0, -d / 2, 0.30), (x1, d / 2, 0.62)), fabric, "armrest", slot))
    return SceneObject("sofa", pieces, {"colour": colour})


def coffee_table(colour: str = "dark wood", w: float = 1.0, d: float = 0.55, h: float = 0.42) -> SceneObject:
    m = mat(colour, "wood" if "wood" in colour else "plain", 0.15)
    legs = merge([box((0.045, 0.045, h - 0.03), (sx * (w / 2 - 0.05), sy * (d / 2 - 0.05), (h - 0.03) / 2))
                  for sx in (-1, 1) for sy in (-1, 1)])
    return SceneObject("coffee_table", [Piece(legs, m), Piece(box((w, d, 0.03), (0, 0, h - 0.015)), m, "top")],
                       {"colour": colour})


def tv_stand(colour: str = "white", w: float = 1.4, d: float = 0.42, h: float = 0.48) -> SceneObject:
    m = mat(colour, "wood" if "wood" in colour else "plain", 0.15)
    return SceneObject("tv_stand", [Piece(box_between((-w / 2, -d / 2, 0.0), (w / 2, d / 2, h)), m)], labelled=False)


def television(w: float = 1.1, h: float = 0.64) -> SceneObject:
    """On a stand: foot, neck and a thin panel whose screen faces -y."""
    frame = BLACK_PLASTIC
    z0 = 0.1
    return SceneObject("television", [
        Piece(merge([box((0.36, 0.22, 0.015), (0, 0.02, 0.0075)), box((0.06, 0.04, z0 + 0.1), (0, 0.05, 0.06)),
                     box_between((-w / 2, 0.02, z0), (w / 2, 0.06, z0 + h))]), frame),
        Piece(box_between((-w / 2 + 0.012, 0.017, z0 + 0.012), (w / 2 - 0.012, 0.02, z0 + h - 0.012)),
              mat((0.08, 0.12, 0.2), "screen", 0.6, 0.1), "screen"),
    ], {"colour": "black"})


def remote_control(colour: str = "black") -> SceneObject:
    """Lying flat, long along x: a 17 x 5 x 2 cm body with a raised button pad on top."""
    body = mat(colour, "plain", 0.2)
    return SceneObject("remote_control", [
        Piece(box((0.17, 0.05, 0.02), (0, 0, 0.01)), body, "body"),
        Piece(box((0.09, 0.034, 0.004), (0.02, 0, 0.022)), mat((0.55, 0.56, 0.6), "keys", 0.2), "buttons"),
    ], {"colour": colour})


def lamp(colour: str = "cream") -> SceneObject:
    """Table lamp: round base with a push switch on its front, stem, conical fabric shade."""
    return SceneObject("lamp", [
        Piece(merge([cylinder(0.08, 0.03, 28), cylinder(0.012, 0.30, 12).moved((0, 0, 0.03))]), mat("brown", "wood", 0.2)),
        Piece(box((0.026, 0.014, 0.016), (0, -0.074, 0.03)), mat("black", "plain", 0.3), "switch"),
        Piece(frustum(0.15, 0.09, 0.2, 32).moved((0, 0, 0.3)), mat(colour, "fabric", 0.02), "shade"),
    ], {"colour": colour})


def bed(colour: str = "white", w: float = 1.4, length: float = 2.0) -> SceneObject:
    """Headboard against the wall at +y; the mattress and one pillow per sleeper (slots) on a wooden frame."""
    frame = mat("light wood", "wood", 0.1)
    sheet = mat(colour, "fabric", 0.02)
    y0, y1 = -length / 2, length / 2
    pieces = [
        Piece(merge([box_between((-w / 2, y0, 0.0), (w / 2, y1, 0.30)),
                     box_between((-w / 2, y1 - 0.05, 0.0), (w / 2, y1, 1.0))]), frame),
        Piece(box_between((-w / 2 + 0.02, y0 + 0.02, 0.30), (w / 2 - 0.02, y1 - 0.05, 0.52)), sheet, "mattress"),
    ]
    for slot, s in enumerate((-1, 1)):
        pieces.append(Piece(ellipsoid((0.3, 0.17, 0.07), 20, 10).moved((s * w / 4, y1 - 0.27, 0.57)),
                            mat("white", "fabric", 0.02), "pillow", slot))
    return SceneObject("bed", pieces, {"colour": colour})


def nightstand(colour: str = "light wood", w: float = 0.45, d: float = 0.4, h: float = 0.55) -> SceneObject:
    m = mat(colour, "wood" if "wood" in colour else "plain", 0.15)
    y0 = -d / 2
    return SceneObject("nightstand", [
        Piece(box_between((-w / 2, y0 + 0.02, 0.0), (w / 2, d / 2, h - 0.02)), m),
        Piece(box_between((-w / 2, -d / 2, h - 0.02), (w / 2, d / 2, h)), m, "top"),
        Piece(box_between((-w / 2 + 0.02, y0, h - 0.2), (w / 2 - 0.02, y0 + 0.02, h - 0.04)), m, "drawer"),
        Piece(merge([cylinder(0.006, 0.02, 10).moved(R=rot_x(np.pi / 2)).moved((0, y0, h - 0.12)),
                     cylinder(0.016, 0.012, 16).moved(R=rot_x(np.pi / 2)).moved((0, y0 - 0.02, h - 0.12))]),
              STEEL, "knob"),
    ], {"colour": colour})


def wardrobe(colour: str = "white", w: float = 1.0, d: float = 0.6, h: float = 2.0) -> SceneObject:
    """Two doors meeting in the middle (slots 0, 1), each with a vertical bar handle near the meeting edge."""
    m = mat(colour, "wood" if "wood" in colour else "plain", 0.15)
    y0 = -d / 2
    pieces = [Piece(box_between((-w / 2, y0 + 0.02, 0.0), (w / 2, d / 2, h)), mat((0.8, 0.78, 0.75)))]
    for slot, s in enumerate((-1, 1)):
        x0, x1 = (-w / 2 + 0.003, -0.002) if s < 0 else (0.002, w / 2 - 0.003)
        pieces.append(Piece(box_between((x0, y0, 0.05), (x1, y0 + 0.02, h - 0.01)), m, "door", slot))
        pieces.append(Piece(bar_handle(0.3, 0.014, 0.028, True).moved((s * 0.05, y0, 1.05)), STEEL, "handle", slot))
    return SceneObject("wardrobe", pieces, {"colour": colour})


def window(w: float = 1.0, h: float = 1.2) -> SceneObject:
    """Wall-mounted casement: origin on the wall at the sill's centre; frame, glass pane, lever handle."""
    frame_m = mat("white", "paint", 0.2)
    fr = 0.06
    frame = merge([box_between((-w / 2, -0.06, 0.0), (w / 2, 0.0, fr)), box_between((-w / 2, -0.06, h - fr), (w / 2, 0.0, h)),
                   box_between((-w / 2, -0.06, fr), (-w / 2 + fr, 0.0, h - fr)),
                   box_between((w / 2 - fr, -0.06, fr), (w / 2, 0.0, h - fr)),
                   box_between((-w / 2 - 0.03, -0.2, -0.03), (w / 2 + 0.03, 0.0, 0.0))])
    lever = merge([box((0.035, 0.02, 0.06), (w / 2 - fr - 0.04, -0.07, h / 2)),
                   box((0.022, 0.022, 0.13), (w / 2 - fr - 0.04, -0.09, h / 2 - 0.05))])
    return SceneObject("window", [
        Piece(frame, frame_m),
        Piece(box_between((-w / 2 + fr, -0.035, fr), (w / 2 - fr, -0.03, h - fr)),
              mat((0.62, 0.76, 0.88), "glass", 0.7, 0.05), "pane"),
        Piece(lever, mat("white", "plain", 0.3), "handle"),
    ], {"colour": "white"})


def radiator(w: float = 0.9, h: float = 0.55) -> SceneObject:
    """Wall-mounted panel radiator 15 cm above the floor (origin on the wall below its centre), valve at one end."""
    z0 = 0.15
    ribs = merge([box_between((-w / 2 + i * w / 12, -0.09, z0), (-w / 2 + i * w / 12 + 0.03, -0.03, z0 + h))
                  for i in range(12)])
    valve = merge([cylinder(0.01, 0.06, 12).moved((w / 2 + 0.04, -0.06, z0 - 0.08)),
                   cylinder(0.025, 0.06, 20).moved((w / 2 + 0.04, -0.06, z0 - 0.02))])
    return SceneObject("radiator", [
        Piece(box_between((-w / 2, -0.03, z0), (w / 2, -0.005, z0 + h)), mat("white", "paint", 0.3)),
        Piece(ribs, mat("white", "paint", 0.3), "panel"),
        Piece(valve, mat((0.92, 0.92, 0.9), "plain", 0.3), "valve"),
    ], {"colour": "white"})


def toilet() -> SceneObject:
    """Back to the wall (+y): bowl, open seat ring, raised lid against the cistern, push flush on the cistern top."""
    bowl = merge([frustum(0.15, 0.19, 0.38, 28).moved((0, -0.05, 0.0)),
                  box_between((-0.19, -0.05, 0.0), (0.19, 0.1, 0.38))])
    cistern = box_between((-0.19, 0.1, 0.38), (0.19, 0.28, 0.8))
    ring = merge([box_between((-0.19, -0.27, 0.38), (0.19, -0.19, 0.405)), box_between((-0.19, -0.19, 0.38), (-0.12, 0.08, 0.405)),
                  box_between((0.12, -0.19, 0.38), (0.19, 0.08, 0.405)), box_between((-0.12, 0.02, 0.38), (0.12, 0.08, 0.405))])
    lid = box_between((-0.185, 0.07, 0.41), (0.185, 0.095, 0.78))
    return SceneObject("toilet", [
        Piece(merge([bowl, cistern]), CERAMIC),
        Piece(ring, mat("white", "plain", 0.3), "seat"),
        Piece(lid, mat("white", "plain", 0.3), "lid"),
        Piece(cylinder(0.028, 0.012, 24).moved((0, 0.19, 0.8)), CHROME, "flush_button"),
    ], {"colour": "white"})


def washbasin(w: float = 0.6, d: float = 0.45, top: float = 0.85) -> SceneObject:
    """Wall-hung basin (origin on the wall at floor level), bowl open at the top, lever tap behind the bowl."""
    y0 = -d
    t = 0.015
    walls = merge([box_between((-w / 2, y0, top - 0.16), (w / 2, 0.0, top - 0.16 + t)),
                   box_between((-w / 2, y0, top - 0.16), (-w / 2 + t, 0.0, top)),
                   box_between((w / 2 - t, y0, top - 0.16), (w / 2, 0.0, top)),
                   box_between((-w / 2, y0, top - 0.16), (w / 2, y0 + t, top)),
                   box_between((-w / 2, -0.1, top - 0.16), (w / 2, 0.0, top))])
    pedestal = box_between((-0.09, -0.25, 0.0), (0.09, -0.05, top - 0.16))
    tap_body = merge([cylinder(0.02, 0.08, 20).moved((0, -0.05, top)),
                      tube(np.array([[0, -0.05, top + 0.07], [0, -0.11, top + 0.08], [0, -0.15, top + 0.05]]), 0.01, 12)])
    lever = box((0.012, 0.08, 0.012), (0, -0.03, top + 0.086))
    return SceneObject("washbasin", [
        Piece(pedestal, CERAMIC),
        Piece(walls, CERAMIC, "basin"),
        Piece(tap_body, CHROME),
        Piece(lever, CHROME, "faucet_handle"),
    ], {"colour": "white"})


def shower(w: float = 0.9) -> SceneObject:
    """Tray on the floor (structure) and, on the wall (origin on the wall at floor level), mixer and head."""
    rail = box_between((-0.012, -0.05, 1.1), (0.012, -0.03, 2.0))
    head = merge([cylinder(0.06, 0.025, 28).moved(R=rot_x(-np.pi / 3)).moved((0, -0.12, 1.95)),
                  tube(np.array([[0, -0.02, 2.0], [0, -0.12, 2.02]]), 0.01, 10)])
    mixer = merge([cylinder(0.035, 0.03, 24).moved(R=rot_x(np.pi / 2)).moved((0, 0.0, 1.05)),
                   box((0.1, 0.02, 0.02), (0.03, -0.045, 1.05))])
    return SceneObject("shower", [
        Piece(merge([box_between((-w / 2, -w, 0.0), (w / 2, 0.0, 0.06)), rail]), mat("white", "plain", 0.3)),
        Piece(mixer, CHROME, "handle"),
        Piece(head, CHROME, "head"),
    ], {"colour": "silver"})


def towel_rail(w: float = 0.6) -> SceneObject:
    """Wall-mounted bar on two brackets at 1.1 m (origin on the wall at floor level)."""
    brackets = merge([box((0.03, 0.08, 0.03), (s * (w / 2 - 0.02), -0.04, 1.1)) for s in (-1, 1)])
    bar = cylinder(0.012, w, 14).moved(R=np.array([[0, 0, 1], [0, 1, 0], [-1, 0, 0]], float)).moved((-w / 2, -0.07, 1.1))
    return SceneObject("towel_rail", [Piece(brackets, CHROME), Piece(bar, CHROME, "bar")], {"colour": "silver"})


def towel(colour: str = "blue", w: float = 0.4) -> SceneObject:
    """Hanging over a rail 7 cm from the wall at 1.1 m: two flat folds down from the bar (origin as the rail's)."""
    m = mat(colour, "fabric", 0.02)
    front = box_between((-w / 2, -0.1, 0.62), (w / 2, -0.088, 1.11))
    back = box_between((-w / 2, -0.052, 0.78), (w / 2, -0.04, 1.11))
    top = box_between((-w / 2, -0.1, 1.11), (w / 2, -0.04, 1.125))
    return SceneObject("towel", [Piece(merge([front, back, top]), m, "body")], {"colour": colour})


def socket() -> SceneObject:
    """Wall-mounted double socket: origin on the wall at the plate centre."""
    holes = merge([cylinder(0.0035, 0.004, 8).moved(R=rot_x(np.pi / 2)).moved((x, -0.012, 0.0))
                   for x in (-0.05, -0.03, 0.03, 0.05)])
    return SceneObject("socket", [
        Piece(box_between((-0.08, -0.008, -0.042), (0.08, 0.0, 0.042)), mat("white", "plain", 0.2)),
        Piece(merge([box_between((-0.066, -0.012, -0.028), (-0.014, -0.008, 0.028)),
                     box_between((0.014, -0.012, -0.028), (0.066, -0.008, 0.028)), holes]),
              mat((0.95, 0.95, 0.93), "plain", 0.2), "socket"),
    ], {"colour": "white"})

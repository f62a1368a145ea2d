"""Objects built from named parts, at life size, with plausible materials.

Each builder returns a `SceneObject` in its local frame: metres, z up, origin at the centre of the object's
footprint on its support (floor, counter, desk) or, for wall-mounted things, on the wall surface; the
front faces -y. `SceneObject.placed` moves it into the room. Pieces whose `part` is None are structure
(carcasses, legs, frames): they are rendered but carry no part label.
"""
from __future__ import annotations


import numpy as np

from .objects import BLACK_PLASTIC, BLADE, COLOURS, DARK_GLASS, STEEL, Material, Piece, SceneObject, bar_handle, mat
from .parts import (box, box_between, cylinder, ellipsoid, frustum, merge, prism, rot_x, rot_z, torus,
                    tube)


# (object, part) -> (affordance, description). Descriptions may use {colour} from the object's attributes.
PART_INFO: dict[tuple[str, str], tuple[str, str]] = {
    ("refrigerator", "door"): ("open", "open the refrigerator door to reach the food inside the fridge"),
    ("refrigerator", "handle"): ("pull", "pull the refrigerator handle to open the fridge"),
    ("microwave", "door"): ("open", "open the microwave door to put food inside"),
    ("microwave", "handle"): ("pull", "pull the microwave handle to open its door"),
    ("microwave", "button"): ("press", "press the microwave button to start heating the food"),
    ("stove", "knob"): ("turn", "turn the stove knob to switch a burner on or off"),
    ("stove", "burner"): ("heat", "put a pan on the stove burner to cook food"),
    ("cabinet", "door"): ("open", "open the cabinet door to take out plates, cups or supplies"),
    ("cabinet", "handle"): ("pull", "pull the cabinet handle to open the cupboard"),
    ("drawer", "front"): ("open", "pull the drawer front to slide the drawer out"),
    ("drawer", "handle"): ("pull", "pull the drawer handle to open the drawer"),
    ("sink", "faucet_handle"): ("turn", "turn the faucet handle to run water from the tap"),
    ("sink", "basin"): ("wash", "wash dishes or hands in the sink basin"),
    ("mug", "handle"): ("grasp", "hold the {colour} mug by its handle to drink from it"),
    ("mug", "body"): ("pour", "pour coffee or tea into the {colour} mug"),
    ("knife", "handle"): ("grasp", "grasp the knife handle to pick up the knife safely"),
    ("knife", "blade"): ("cut", "the sharp knife blade cuts bread and vegetables"),
    ("banana", "body"): ("eat", "eat the yellow banana"),
    ("apple", "body"): ("eat", "eat the {colour} apple"),
    ("bottle", "cap"): ("turn", "twist the bottle cap to open the {colour} bottle"),
    ("bottle", "body"): ("grasp", "hold the {colour} bottle to pour a drink"),
    ("kettle", "handle"): ("grasp", "lift the {colour} kettle by its handle to pour hot water"),
    ("kettle", "body"): ("pour", "fill the {colour} kettle with water and boil it"),
    ("chair", "seat"): ("sit", "sit down on the chair seat"),
    ("chair", "backrest"): ("lean", "lean back against the chair backrest"),
    ("table", "top"): ("place", "put plates and food on the table top"),
    ("light_switch", "button"): ("press", "press the light switch to turn the light on or off"),
    ("door", "handle"): ("turn", "push down the door handle to open the door"),
    ("door", "panel"): ("push", "push the door panel to open or close the door"),
    ("laptop", "lid"): ("open", "lift the laptop lid to open the laptop"),
    ("laptop", "keyboard"): ("type", "type on the laptop keyboard"),
    ("monitor", "screen"): ("look", "look at the monitor screen to read the display"),
    ("keyboard", "keys"): ("press", "press the keys to type on the keyboard"),
    ("mouse", "body"): ("grasp", "hold the computer mouse and click"),
    ("desk", "top"): ("place", "put things on the desk top and work there"),
    ("scissors", "handle"): ("grasp", "hold the scissors by their handle to cut paper"),
    ("scissors", "blade"): ("cut", "the sharp scissors blades cut paper"),
    ("whiteboard", "surface"): ("write", "write on the whiteboard surface with a marker"),
    ("marker", "body"): ("grasp", "pick up the {colour} marker to write on the whiteboard"),
}

INVENTORY: dict[str, dict[str, tuple[str, ...]]] = {
    "kitchen": {"refrigerator": ("door", "handle"), "microwave": ("door", "handle", "button"),
                "stove": ("knob", "burner"), "cabinet": ("door", "handle"), "drawer": ("front", "handle"),
                "sink": ("faucet_handle", "basin"), "mug": ("handle", "body"), "knife": ("handle", "blade"),
                "banana": ("body",), "apple": ("body",), "bottle": ("cap", "body"), "kettle": ("handle", "body"),
                "chair": ("seat", "backrest"), "table": ("top",), "light_switch": ("button",),
                "door": ("handle", "panel")},
    "lab": {"laptop": ("lid", "keyboard"), "monitor": ("screen",), "keyboard": ("keys",), "mouse": ("body",),
            "desk": ("top",), "cabinet": ("door", "handle"), "drawer": ("front", "handle"),
            "chair": ("seat", "backrest"), "scissors": ("handle", "blade"), "mug": ("handle", "body"),
            "bottle": ("cap", "body"), "door": ("handle", "panel"), "light_switch": ("button",),
            "whiteboard": ("surface",), "marker": ("body",)},
}


# ---------------------------------------------------------------------------------------------- kitchen
def refrigerator(colour: str = "white", hinge_left: bool = True, w: float = 0.72, d: float = 0.68,
                 h: float = 1.80) -> SceneObject:
    body = mat(colour, "brushed" if colour == "silver" else "plain", 0.4 if colour == "silver" else 0.15)
    door_t = 0.05
    y0 = -d / 2
    side = 1 if hinge_left else -1  # the handle sits on the side away from the hinge
    pieces = [
        Piece(box_between((-w / 2, y0 + door_t, 0.0), (w / 2, d / 2, h)), body),
        Piece(box_between((-w / 2 + 0.02, y0 + 0.03, 0.0), (w / 2 - 0.02, y0 + door_t, 0.05)), BLACK_PLASTIC),
        Piece(box_between((-w / 2 + 0.004, y0, 0.055), (w / 2 - 0.004, y0 + door_t, h - 0.01)), body, "door"),
        Piece(bar_handle(0.32, 0.025, 0.02, True).moved((side * (w / 2 - 0.06), y0, 1.16)),
              mat("grey", "brushed", 0.5, 0.05), "handle"),
    ]
    return SceneObject("refrigerator", pieces, {"colour": colour})


def microwave(colour: str = "silver", w: float = 0.50, d: float = 0.38, h: float = 0.30) -> SceneObject:
    y0 = -d / 2
    casing = mat(colour, "brushed" if colour == "silver" else "plain", 0.3)
    door_x1 = w / 2 - 0.13
    pieces = [
        Piece(box_between((-w / 2, y0 + 0.02, 0.0), (w / 2, d / 2, h)), casing),
        Piece(box_between((-w / 2, y0 + 0.015, 0.0), (w / 2, y0 + 0.02, 0.01)), BLACK_PLASTIC),
        # Control panel and display (structure); the buttons are labelled.
        Piece(box_between((door_x1 + 0.005, y0 + 0.012, 0.01), (w / 2, y0 + 0.02, h - 0.01)), BLACK_PLASTIC),
        Piece(box_between((door_x1 + 0.02, y0 + 0.009, 0.2), (w / 2 - 0.015, y0 + 0.012, 0.24)),
              mat((0.1, 0.35, 0.3), "plain", 0.4)),
        Piece(box_between((-w / 2 + 0.005, y0, 0.01), (door_x1, y0 + 0.02, h - 0.01)), casing, "door"),
        Piece(box_between((-w / 2 + 0.05, y0 - 0.002, 0.06), (door_x1 - 0.06, y0, h - 0.06)), DARK_GLASS, "door"),
        Piece(bar_handle(0.17, 0.02, 0.015, True).moved((door_x1 - 0.025, y0, h / 2)), mat("grey", "plain", 0.3),
              "handle"),
    ]
    bx = (door_x1 + w / 2) / 2
    for slot, z in enumerate((0.07, 0.13)):
        pieces.append(Piece(box_between((bx - 0.035, y0 + 0.004, z - 0.014), (bx + 0.035, y0 + 0.012, z + 0.014)),
                            mat("white" if slot == 0 else "grey", "plain", 0.2), "button", slot))
    return SceneObject("microwave", pieces, {"colour": colour})


def stove(colour: str = "white", w: float = 0.60, d: float = 0.60, h: float = 0.90) -> SceneObject:
    y0 = -d / 2
    body = mat(colour, "brushed" if colour == "silver" else "plain", 0.3)
    pieces = [
        Piece(box_between((-w / 2, y0, 0.0), (w / 2, d / 2, h + 0.02)), body),
        Piece(box_between((-w / 2 + 0.01, y0 + 0.02, h + 0.02), (w / 2 - 0.01, d / 2 - 0.01, h + 0.025)),
              mat((0.1, 0.1, 0.11), "glass", 0.5)),
        # Oven door window and its bar handle (structure: the oven is not a labelled part here).
        Piece(box_between((-w / 2 + 0.08, y0 - 0.004, 0.22), (w / 2 - 0.08, y0, 0.55)), DARK_GLASS),
        Piece(bar_handle(0.45, 0.018, 0.03, False).moved((0, y0 - 0.004, 0.64)), STEEL),
        Piece(box_between((-w / 2 + 0.02, y0 - 0.006, 0.76), (w / 2 - 0.02, y0, 0.88)), mat("black", "plain", 0.3)),
    ]
    top = h + 0.025
    for slot, (x, y, r) in enumerate([(-0.14, -0.10, 0.085), (0.14, -0.10, 0.065), (-0.14, 0.15, 0.065), (0.14, 0.15, 0.085)]):
        pieces.append(Piece(merge([cylinder(r, 0.012).moved((x, y, top)),
                                   cylinder(r * 0.45, 0.018).moved((x, y, top))]),
                            mat((0.16, 0.16, 0.17), "speckle", 0.25), "burner", slot))
    for slot, x in enumerate((-0.21, -0.07, 0.07, 0.21)):
        knob = merge([cylinder(0.02, 0.022).moved(R=rot_x(np.pi / 2)).moved((x, y0 - 0.006, 0.82)),
                      box((0.006, 0.006, 0.03), (x, y0 - 0.029, 0.82))])
        pieces.append(Piece(knob, mat("silver", "brushed", 0.5), "knob", slot))
    return SceneObject("stove", pieces, {"colour": colour})


def base_unit(front: Material, handle: Material, w: float = 0.60, d: float = 0.60, h: float = 0.89,
              drawer: bool = True, hinge_left: bool = True) -> list[SceneObject]:
    """A floor cabinet under the counter: carcass + door (a `cabinet`) and, above it, a `drawer`."""
    y0 = -d / 2
    carcass = Piece(merge([box_between((-w / 2, y0 + 0.02, 0.10), (w / 2, d / 2, h)),
                           box_between((-w / 2, y0 + 0.06, 0.0), (w / 2, d / 2, 0.10))]), mat((0.25, 0.24, 0.23)))
    door_top = h - 0.19 if drawer else h - 0.01
    side = 1 if hinge_left else -1
    cab = SceneObject("cabinet", [
        carcass,
        Piece(box_between((-w / 2 + 0.003, y0, 0.11), (w / 2 - 0.003, y0 + 0.02, door_top)), front, "door"),
        Piece(bar_handle(0.14, 0.012, 0.025, True).moved((side * (w / 2 - 0.05), y0, door_top - 0.1)), handle,
              "handle"),
    ], {"colour": front_name(front)})
    if not drawer:
        return [cab]
    dr = SceneObject("drawer", [
        Piece(box_between((-w / 2 + 0.003, y0, door_top + 0.006), (w / 2 - 0.003, y0 + 0.02, h - 0.004)), front, "front"),
        Piece(bar_handle(0.18, 0.012, 0.025, False).moved((0, y0, (door_top + h) / 2)), handle, "handle"),
    ], {"colour": front_name(front)})
    return [cab, dr]


def wall_unit(front: Material, handle: Material, w: float = 0.60, d: float = 0.35, h: float = 0.70,
              hinge_left: bool = True) -> SceneObject:
    """An upper cabinet; local origin on its back (the wall) at its bottom centre, front at y=-d."""
    side = 1 if hinge_left else -1
    return SceneObject("cabinet", [
        Piece(box_between((-w / 2, -d + 0.02, 0.0), (w / 2, 0.0, h)), mat((0.82, 0.8, 0.77))),
        Piece(box_between((-w / 2 + 0.003, -d, 0.003), (w / 2 - 0.003, -d + 0.02, h - 0.003)), front, "door"),
        Piece(bar_handle(0.14, 0.012, 0.025, True).moved((side * (w / 2 - 0.05), -d, 0.12)), handle, "handle"),
    ], {"colour": front_name(front)})


def front_name(m: Material) -> str:
    for name, rgb in COLOURS.items():
        if np.allclose(rgb, m.colour, atol=1e-6):
            return name
    return "wood"


def sink(w: float = 0.80, d: float = 0.60, counter_z: float = 0.92) -> SceneObject:
    """Basin inset in the counter (whose hole the layout leaves) and a single-lever mixer tap."""
    bw, bd, depth, t = 0.56, 0.40, 0.18, 0.008
    z0 = counter_z - depth
    walls = merge([
        box_between((-bw / 2, -bd / 2, z0 - t), (bw / 2, bd / 2, z0)),
        box_between((-bw / 2 - t, -bd / 2, z0), (-bw / 2, bd / 2, counter_z)),
        box_between((bw / 2, -bd / 2, z0), (bw / 2 + t, bd / 2, counter_z)),
        box_between((-bw / 2 - t, -bd / 2 - t, z0), (bw / 2 + t, -bd / 2, counter_z)),
        box_between((-bw / 2 - t, bd / 2, z0), (bw / 2 + t, bd / 2 + t, counter_z)),
        box_between((-bw / 2 - 0.02, -bd / 2 - 0.02, counter_z), (bw / 2 + 0.02, bd / 2 + 0.02, counter_z + 0.003)),
    ])
    basin = walls  # with a thin rim lying on the counter round the hole the layout leaves
    ty = bd / 2 + 0.06
    spout = tube(np.array([[0, ty, counter_z + 0.08], [0, ty, counter_z + 0.25], [0, ty - 0.05, counter_z + 0.30],
                           [0, ty - 0.12, counter_z + 0.28], [0, ty - 0.16, counter_z + 0.22]]), 0.012, 14)
    tap_body = merge([cylinder(0.026, 0.09, 24).moved((0, ty, counter_z)), spout])
    lever = merge([box((0.014, 0.11, 0.012), (0, -0.055, 0)).moved(R=rot_x(np.deg2rad(-18))),
                   cylinder(0.018, 0.02, 20)]).moved((0, ty, counter_z + 0.09))
    return SceneObject("sink", [
        Piece(basin, STEEL, "basin"),
        Piece(tap_body, mat("silver", "brushed", 0.9, 0.1)),
        Piece(lever, mat("silver", "brushed", 0.9, 0.1), "faucet_handle"),
    ], {"colour": "silver"})


def mug(colour: str = "red") -> SceneObject:
    r, h = 0.041, 0.095
    m = mat(colour, "plain", 0.35)
    handle = torus(0.028, 0.0065, np.deg2rad(220), 24, 10).moved(R=rot_z(np.deg2rad(-110))).moved(R=rot_x(np.pi / 2))
    return SceneObject("mug", [
        Piece(cylinder(r, h, 32), m, "body"),
        Piece(cylinder(r - 0.004, 0.001, 32).moved((0, 0, h)), mat((0.25, 0.14, 0.08), "plain", 0.5), "body"),
        Piece(handle.moved((r + 0.008, 0, h * 0.52)), m, "handle"),
    ], {"colour": colour})


def knife(handle_colour: str = "black") -> SceneObject:
    """Hanging blade-down on a magnetic strip: local origin on the wall, knife 1 cm in front of it."""
    blade_len, blade_w, t = 0.20, 0.036, 0.003
    y = -0.012
    profile = np.array([[-blade_w / 2, 0.0], [blade_w / 2, 0.0], [blade_w / 2, -blade_len * 0.75],
                        [-blade_w / 2 + 0.004, -blade_len], [-blade_w / 2, -blade_len * 0.9]])
    blade = prism(profile, t).moved((0, y - t / 2, 0))
    handle = box((0.024, 0.02, 0.115), (0, y - 0.01, 0.0575 + 0.004))
    return SceneObject("knife", [
        Piece(blade, BLADE, "blade"),
        Piece(box((0.03, 0.022, 0.004), (0, y - 0.011, 0.002)), STEEL, "handle"),
        Piece(handle, mat(handle_colour, "wood" if "wood" in handle_colour else "plain", 0.2), "handle"),
    ], {"colour": handle_colour})


def banana() -> SceneObject:
    """Lying on its side: a curved, tapered tube ~19 cm long, ~3.6 cm thick."""
    k = 22
    a = np.linspace(-0.75, 0.75, k)
    rc = 0.13
    path = np.stack([rc * np.sin(a), rc * (1 - np.cos(a)) - rc * (1 - np.cos(0.75)) / 2, np.zeros(k)], 1)
    s = np.linspace(0, 1, k)
    radii = 0.018 * np.sqrt(np.clip(np.sin(np.pi * (0.04 + 0.92 * s)), 0.05, 1))
    body = tube(path, radii, 14)
    r_end = radii[-1]
    stem = tube(np.array([path[-1], path[-1] + [0.018, 0.006, 0.002]]), 0.005, 8)
    z = 0.018
    return SceneObject("banana", [
        Piece(body.moved((0, 0, z)), mat("yellow", "skin", 0.15), "body"),
        Piece(stem.moved((0, 0, z)), mat((0.35, 0.3, 0.12)), "body"),
        Piece(ellipsoid((r_end, r_end, r_end), 8, 6).moved(path[0] + [0, 0, z]), mat((0.25, 0.18, 0.08)), "body"),
    ], {"colour": "yellow"})


def apple(colour: str = "red") -> SceneObject:
    r = 0.04
    rgb = {"red": (0.72, 0.08, 0.07), "green": (0.45, 0.72, 0.2)}[colour]
    return SceneObject("apple", [
        Piece(ellipsoid((r, r, r * 0.9), 24, 16).moved((0, 0, r * 0.9)), mat(rgb, "skin", 0.35), "body"),
        Piece(tube(np.array([[0, 0, 2 * r * 0.9 - 0.005], [0.003, 0, 2 * r * 0.9 + 0.013]]), 0.0025, 6),
              mat((0.3, 0.2, 0.1)), "body"),
    ], {"colour": colour})


def bottle(colour: str = "blue", cap_colour: str = "white") -> SceneObject:
    r = 0.034
    body = merge([cylinder(r, 0.17, 28), frustum(r, 0.014, 0.05, 28).moved((0, 0, 0.17)),
                  cylinder(0.014, 0.012, 20).moved((0, 0, 0.22))])
    return SceneObject("bottle", [
        Piece(body, mat(colour, "plain", 0.6, 0.05), "body"),
        Piece(cylinder(0.0155, 0.022, 20).moved((0, 0, 0.232)), mat(cap_colour, "plain", 0.2), "cap"),
    ], {"colour": colour, "cap_colour": cap_colour})


def kettle(colour: str = "silver") -> SceneObject:
    m = mat(colour, "brushed" if colour == "silver" else "plain", 0.5)
    body = merge([cylinder(0.095, 0.02, 32), frustum(0.085, 0.068, 0.19, 32).moved((0, 0, 0.02)),
                  cylinder(0.02, 0.015, 16).moved((0, 0, 0.21)),
                  tube(np.array([[0.07, 0, 0.13], [0.11, 0, 0.17], [0.125, 0, 0.19]]), [0.016, 0.011, 0.009], 12)])
    handle = tube(np.array([[-0.075, 0, 0.19], [-0.12, 0, 0.185], [-0.135, 0, 0.14], [-0.13, 0, 0.08],
                            [-0.085, 0, 0.05]]), 0.013, 12)
    return SceneObject("kettle", [
        Piece(body, m, "body"),
        Piece(handle, mat("black", "plain", 0.2), "handle"),
    ], {"colour": colour})


def chair(colour: str = "light wood", seat_colour: str | None = None, office: bool = False) -> SceneObject:
    """Seat at 45 cm, backrest at the back (+y); front faces -y."""
    frame = mat(colour, "wood" if "wood" in colour else "plain", 0.1)
    cushion = mat(seat_colour, "fabric", 0.02) if seat_colour else frame
    sw, sd = 0.44, 0.42
    if office:
        structure = merge([cylinder(0.025, 0.38, 16).moved((0, 0, 0.05))] +
                          [box((0.3, 0.04, 0.03), (0.15, 0, 0.03)).moved(yaw=a) for a in np.linspace(0, 2 * np.pi, 5, endpoint=False)] +
                          [box((0.04, 0.03, 0.25), (0, sd / 2 + 0.02, 0.55))])
        structure_m = BLACK_PLASTIC
        seat = box((sw + 0.04, sd + 0.04, 0.07), (0, 0, 0.465))
        back = box((sw, 0.05, 0.42), (0, sd / 2 + 0.05, 0.88))
    else:
        legs = [box((0.035, 0.035, 0.43), (sx * (sw / 2 - 0.03), sy * (sd / 2 - 0.03), 0.215))
                for sx in (-1, 1) for sy in (-1, 1)]
        posts = [box((0.035, 0.035, 0.40), (sx * (sw / 2 - 0.03), sd / 2 - 0.03, 0.70)) for sx in (-1, 1)]
        structure = merge(legs + posts)
        structure_m = frame
        seat = box((sw, sd, 0.04), (0, 0, 0.45))
        back = box((sw - 0.07, 0.025, 0.28), (0, sd / 2 - 0.03, 0.74))
    return SceneObject("chair", [
        Piece(structure, structure_m),
        Piece(seat, cushion, "seat"),
        Piece(back, cushion if office else frame, "backrest"),
    ], {"colour": seat_colour or colour})


def table(colour: str = "light wood", w: float = 1.2, d: float = 0.8, h: float = 0.75, name: str = "table",
          part: str = "top") -> SceneObject:
    m = mat(colour, "wood" if "wood" in colour else "plain", 0.15)
    legs = merge([box((0.05, 0.05, h - 0.03), (sx * (w / 2 - 0.06), sy * (d / 2 - 0.06), (h - 0.03) / 2))
                  for sx in (-1, 1) for sy in (-1, 1)])
    return SceneObject(name, [
        Piece(legs, mat("grey", "plain", 0.3) if name == "desk" else m),
        Piece(box((w, d, 0.03), (0, 0, h - 0.015)), m, part),
    ], {"colour": colour})


def light_switch() -> SceneObject:
    """Wall-mounted: origin on the wall at the plate centre."""
    return SceneObject("light_switch", [
        Piece(box_between((-0.042, -0.01, -0.042), (0.042, 0.0, 0.042)), mat("white", "plain", 0.2)),
        Piece(box_between((-0.017, -0.016, -0.028), (0.017, -0.01, 0.028)), mat((0.95, 0.95, 0.93), "plain", 0.2),
              "button"),
    ], {"colour": "white"})


def door(colour: str = "white", hinge_left: bool = True, w: float = 0.86, h: float = 2.02) -> SceneObject:
    """Wall-mounted: origin on the wall at the bottom centre of the opening."""
    m = mat(colour, "wood" if "wood" in colour else "paint", 0.1)
    frame_m = mat("white", "paint", 0.1)
    fw = 0.07
    frame = merge([box_between((-w / 2 - fw, -0.02, 0.0), (-w / 2, 0.01, h + fw)),
                   box_between((w / 2, -0.02, 0.0), (w / 2 + fw, 0.01, h + fw)),
                   box_between((-w / 2, -0.02, h), (w / 2, 0.01, h + fw))])
    side = 1 if hinge_left else -1
    hx = side * (w / 2 - 0.07)
    lever_dir = -side
    handle = merge([cylinder(0.026, 0.012, 24).moved(R=rot_x(np.pi / 2)).moved((hx, -0.012, 1.02)),
                    cylinder(0.009, 0.055, 16).moved(R=rot_x(np.pi / 2)).moved((hx, -0.012, 1.02)),
                    box((0.13, 0.02, 0.018), (hx + lever_dir * 0.055, -0.075, 1.02)),
                    cylinder(0.018, 0.01, 16).moved(R=rot_x(np.pi / 2)).moved((hx, -0.012, 0.88))])
    return SceneObject("door", [
        Piece(frame, frame_m),
        Piece(box_between((-w / 2, -0.012, 0.005), (w / 2, 0.02, h - 0.003)), m, "panel"),
        Piece(handle, STEEL, "handle"),
    ], {"colour": colour})

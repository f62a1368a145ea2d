"""The lab family's objects (laptop, monitor, keyboard, mouse, scissors, whiteboard, marker, storage), built like
the kitchen's (inventory.py: local frame in metres, z up, front facing -y)."""
from __future__ import annotations

import numpy as np

from .inventory import front_name
from .objects import BLADE, Material, Piece, SceneObject, bar_handle, mat
from .parts import box, box_between, cylinder, ellipsoid, merge, prism, rot_x, rot_y, torus


def laptop(colour: str = "grey", open_deg: float = 110.0) -> SceneObject:
    w, d = 0.33, 0.23
    m = mat(colour, "brushed" if colour in ("silver", "grey") else "plain", 0.4)
    base = box((w, d, 0.017), (0, 0, 0.0085))
    keys = box((w - 0.03, d * 0.45, 0.001), (0, -0.01, 0.0175))
    touch = box((0.1, 0.06, 0.0008), (0, -d / 2 + 0.04, 0.0174))
    a = np.deg2rad(open_deg - 90.0)
    R = rot_x(-a)  # lid tilted back about the hinge line
    lid_body = box((w, 0.007, d), (0, 0.0035, d / 2)).moved(R=R).moved((0, d / 2, 0.017))
    screen = box((w - 0.03, 0.001, d - 0.04), (0, -0.0005, d / 2 + 0.005)).moved(R=R).moved((0, d / 2, 0.017))
    return SceneObject("laptop", [
        Piece(base, m, "keyboard"),
        Piece(keys, mat((0.12, 0.12, 0.13), "keys", 0.1), "keyboard"),
        Piece(touch, mat((0.35, 0.35, 0.37), "plain", 0.3), "keyboard"),
        Piece(lid_body, m, "lid"),
        Piece(screen, mat((0.2, 0.35, 0.6), "screen", 0.6, 0.1), "lid"),
    ], {"colour": colour})


def monitor(colour: str = "black") -> SceneObject:
    m = mat(colour, "plain", 0.3)
    return SceneObject("monitor", [
        Piece(merge([box((0.24, 0.18, 0.012), (0, 0.04, 0.006)), box((0.05, 0.03, 0.30), (0, 0.08, 0.16)),
                     box((0.58, 0.035, 0.36), (0, 0.045, 0.32))]), m),
        Piece(box((0.555, 0.003, 0.325), (0, 0.026, 0.325)), mat((0.25, 0.45, 0.75), "screen", 0.5, 0.08), "screen"),
    ], {"colour": colour})


def keyboard(colour: str = "black") -> SceneObject:
    return SceneObject("keyboard", [
        Piece(box((0.44, 0.14, 0.02), (0, 0, 0.01)), mat(colour, "keys", 0.1), "keys"),
    ], {"colour": colour})


def mouse(colour: str = "grey") -> SceneObject:
    return SceneObject("mouse", [
        Piece(ellipsoid((0.031, 0.056, 0.02), 20, 12).moved((0, 0, 0.014)), mat(colour, "plain", 0.35), "body"),
    ], {"colour": colour})


def scissors(colour: str = "orange") -> SceneObject:
    """Lying flat, blades pointing +x; rings ~9 mm thick, blades 3 mm."""
    m = mat(colour, "plain", 0.2)
    rings = merge([torus(0.02, 0.0045, segments=24, tube_segments=8).moved((-0.05, s * 0.022, 0.0045))
                   for s in (-1, 1)] +
                  [box((0.05, 0.012, 0.008), (-0.022, s * 0.012, 0.0045)).moved(yaw=-s * 0.35) for s in (-1, 1)])
    blades = []
    for s, z in ((-1, 0.0015), (1, 0.0045)):
        prof = np.array([[0.0, -0.007], [0.11, -0.001], [0.11, 0.001], [0.0, 0.007]])
        blades.append(prism(prof, 0.003).moved(R=rot_x(np.pi / 2)).moved((0, 0, z)).moved(yaw=s * 0.06))
    return SceneObject("scissors", [
        Piece(rings, m, "handle"),
        Piece(merge(blades + [cylinder(0.005, 0.008)]), BLADE, "blade"),
    ], {"colour": colour})


def whiteboard(w: float = 1.5, h: float = 1.0) -> SceneObject:
    """Wall-mounted: origin on the wall at the board's bottom centre; tray below."""
    fr = 0.025
    frame = merge([box_between((-w / 2, -0.02, 0.0), (w / 2, 0.0, fr)),
                   box_between((-w / 2, -0.02, h - fr), (w / 2, 0.0, h)),
                   box_between((-w / 2, -0.02, fr), (-w / 2 + fr, 0.0, h - fr)),
                   box_between((w / 2 - fr, -0.02, fr), (w / 2, 0.0, h - fr))])
    tray = merge([box_between((-w * 0.35, -0.07, -0.02), (w * 0.35, 0.0, -0.012)),
                  box_between((-w * 0.35, -0.072, -0.02), (w * 0.35, -0.066, 0.0))])
    return SceneObject("whiteboard", [
        Piece(merge([frame, tray]), mat("silver", "brushed", 0.5)),
        Piece(box_between((-w / 2 + fr, -0.012, fr), (w / 2 - fr, 0.0, h - fr)), mat((0.96, 0.96, 0.95), "plain", 0.45),
              "surface"),
    ], {"colour": "white"})


def marker(colour: str = "red") -> SceneObject:
    """Lying along x."""
    r = 0.009
    shaft = cylinder(r, 0.10, 16).moved(R=rot_y(np.pi / 2)).moved((-0.06, 0, r))
    cap = cylinder(r + 0.0008, 0.035, 16).moved(R=rot_y(np.pi / 2)).moved((0.035, 0, r))
    return SceneObject("marker", [
        Piece(shaft, mat("white", "plain", 0.3), "body"),
        Piece(cap, mat(colour, "plain", 0.3), "body"),
    ], {"colour": colour})


def tall_cabinet(front: Material, handle: Material, w: float = 0.80, d: float = 0.45, h: float = 1.90) -> SceneObject:
    """A double-door storage cabinet (two door and two handle parts, slots 0 and 1)."""
    y0 = -d / 2
    pieces = [Piece(box_between((-w / 2, y0 + 0.02, 0.0), (w / 2, d / 2, h)), mat((0.7, 0.7, 0.72), "plain", 0.2))]
    for slot, s in enumerate((-1, 1)):
        x0, x1 = (-w / 2 + 0.003, -0.002) if s < 0 else (0.002, w / 2 - 0.003)
        pieces.append(Piece(box_between((x0, y0, 0.06), (x1, y0 + 0.02, h - 0.01)), front, "door", slot))
        pieces.append(Piece(bar_handle(0.18, 0.012, 0.025, True).moved((s * 0.04, y0, 1.05)), handle, "handle", slot))
    return SceneObject("cabinet", pieces, {"colour": front_name(front)})


def drawer_pedestal(front: Material, handle: Material, n: int = 3, w: float = 0.42, d: float = 0.55,
                    h: float = 0.62) -> list[SceneObject]:
    """An under-desk pedestal: carcass (structure) and `n` drawers, top to bottom."""
    y0 = -d / 2
    objs = [SceneObject("pedestal", [Piece(box_between((-w / 2, y0 + 0.02, 0.0), (w / 2, d / 2, h)),
                                           mat((0.6, 0.6, 0.62)))], labelled=False)]
    hh = (h - 0.03) / n
    for i in range(n):
        z1 = h - 0.01 - i * hh
        z0 = z1 - hh + 0.006
        objs.append(SceneObject("drawer", [
            Piece(box_between((-w / 2 + 0.003, y0, z0), (w / 2 - 0.003, y0 + 0.02, z1)), front, "front"),
            Piece(bar_handle(0.14, 0.012, 0.025, False).moved((0, y0, z1 - 0.04)), handle, "handle"),
        ], {"colour": front_name(front)}))
    return objs

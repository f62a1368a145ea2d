"""Seeded room layouts ("kitchen", "lab"; "home" lives in home.py): where every object stands, and where the camera should look.

World: metres, z up, the room spans [0, W] x [0, D] x [0, H]. The seed picks the order of the kitchen
counter modules, the side the door is on, positions of the small objects, several colours and the camera
path; seed 0 is the bundled sample. Walls, floor, ceiling, counters and other fittings are unlabelled.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from . import inventory as inv
from . import lab_inventory as labinv
from .objects import STEEL, Material, Piece, SceneObject, mat
from .parts import box_between, merge

KINDS = ("kitchen", "lab", "home")


@dataclass
class View:
    """A camera waypoint: where the camera is and what it looks at."""

    position: np.ndarray
    target: np.ndarray


@dataclass
class Layout:
    kind: str
    seed: int
    size: tuple[float, float, float]      # room W, D, H
    objects: list[SceneObject]
    views: list[View]
    light: np.ndarray                     # the main (ceiling) light position

    def labelled_objects(self) -> list[SceneObject]:
        return [o for o in self.objects if o.labelled]


# ------------------------------------------------------------------------------------------- helpers
_YAW = {"back": 0.0, "left": 90.0, "right": -90.0, "front": 180.0}


def _inward(wall: str) -> np.ndarray:
    return {"back": np.array([0, -1.0, 0]), "front": np.array([0, 1.0, 0]), "left": np.array([1.0, 0, 0]),
            "right": np.array([-1.0, 0, 0])}[wall]


def _on_wall(obj: SceneObject, wall: str, along: float, z: float, size, depth: float = 0.0) -> SceneObject:
    """Place an object with its back to `wall`: `along` runs along the wall, `depth` is its half depth offset."""
    W, D, _ = size
    base = {"back": (along, D, z), "front": (along, 0.0, z), "left": (0.0, along, z), "right": (W, along, z)}[wall]
    return obj.placed(np.asarray(base) + _inward(wall) * depth, _YAW[wall])


def _room(size, floor: Material, walls: Material, name: str = "room") -> SceneObject:
    W, D, H = size
    t = 0.1
    ceiling = mat((0.93, 0.93, 0.92), "paint", 0.02)
    return SceneObject(name, [
        Piece(box_between((-t, -t, -t), (W + t, D + t, 0.0)), floor),
        Piece(box_between((-t, -t, H), (W + t, D + t, H + t)), ceiling),
        Piece(box_between((-t, -t, 0.0), (0.0, D + t, H)), walls),
        Piece(box_between((W, -t, 0.0), (W + t, D + t, H)), walls),
        Piece(box_between((0.0, -t, 0.0), (W, 0.0, H)), walls),
        Piece(box_between((0.0, D, 0.0), (W, D + t, H)), walls),
        # Skirting boards along the walls.
        Piece(merge([box_between((0.0, 0.0, 0.0), (0.015, D, 0.08)), box_between((W - 0.015, 0.0, 0.0), (W, D, 0.08)),
                     box_between((0.0, 0.0, 0.0), (W, 0.015, 0.08)), box_between((0.0, D - 0.015, 0.0), (W, D, 0.08))]),
              mat("white", "paint", 0.1)),
    ], labelled=False)


def _pick(rng: np.random.Generator, options):
    return options[int(rng.integers(len(options)))]


def _view(cam, target) -> View:
    return View(np.asarray(cam, np.float64), np.asarray(target, np.float64))


# ------------------------------------------------------------------------------------------- kitchen
def kitchen(seed: int) -> Layout:
    rng = np.random.default_rng([seed, 1])
    W, D, H = 3.9, 3.5, 2.6
    size = (W, D, H)
    floor = _pick(rng, [mat("beige", "tiles", 0.1), mat((0.62, 0.6, 0.58), "tiles", 0.1), mat("light wood", "wood", 0.1)])
    walls = mat(_pick(rng, [(0.86, 0.84, 0.78), (0.78, 0.84, 0.86), (0.88, 0.82, 0.74), (0.8, 0.86, 0.78)]), "paint", 0.02)
    front_name = _pick(rng, ["white", "light wood", "navy", "green", "grey"])
    front = mat(front_name, "wood" if "wood" in front_name else "plain", 0.15)
    handle = _pick(rng, [STEEL, mat("black", "plain", 0.3)])
    worktop = mat(_pick(rng, [(0.2, 0.2, 0.21), (0.55, 0.53, 0.5), (0.82, 0.8, 0.76)]), "speckle", 0.3)
    objs: list[SceneObject] = [_room(size, floor, walls)]

    # Counter run along the back wall: fridge at one end, shuffled modules, a drawer unit at the other end.
    fridge_left = bool(rng.integers(2))
    modules = ["fridge"] + list(rng.permutation(["stove", "sink", "unit"])) + ["unit_end"]
    if not fridge_left:
        modules = modules[::-1]
    widths = {"fridge": 0.76, "stove": 0.60, "sink": 0.80, "unit": 0.60, "unit_end": 0.60}
    x = 0.25
    centre: dict[str, float] = {}
    worktop_pieces = []
    counter_z, wt = 0.92, 0.03
    y_front = D - 0.62
    for m in modules:
        w = widths[m]
        xc = x + w / 2
        centre[m] = xc
        hinge = bool(rng.integers(2))
        if m == "fridge":
            objs.append(_on_wall(inv.refrigerator(_pick(rng, ["white", "silver", "black"]), hinge_left=not fridge_left),
                                 "back", xc, 0.0, size, 0.35))
        elif m == "stove":
            objs.append(_on_wall(inv.stove(_pick(rng, ["white", "silver", "black"])), "back", xc, 0.0, size, 0.30))
        elif m == "sink":
            objs.append(_on_wall(inv.sink(w), "back", xc, 0.0, size, 0.30))
            objs.extend(_on_wall(o, "back", xc, 0.0, size, 0.30)
                        for o in inv.base_unit(front, handle, w, drawer=False, hinge_left=hinge))
            hx, hy = 0.56 / 2 + 0.008, 0.40 / 2 + 0.008
            yc = D - 0.30
            worktop_pieces += [box_between((x, y_front, counter_z - wt), (xc - hx, D, counter_z)),
                               box_between((xc + hx, y_front, counter_z - wt), (x + w, D, counter_z)),
                               box_between((xc - hx, y_front, counter_z - wt), (xc + hx, yc - hy, counter_z)),
                               box_between((xc - hx, yc + hy, counter_z - wt), (xc + hx, D, counter_z))]
        else:
            objs.extend(_on_wall(o, "back", xc, 0.0, size, 0.30)
                        for o in inv.base_unit(front, handle, w, drawer=True, hinge_left=hinge))
            worktop_pieces.append(box_between((x, y_front, counter_z - wt), (x + w, D, counter_z)))
        x += w
    run_lo = 0.25 + (widths["fridge"] if fridge_left else 0.0)
    run_hi = run_lo + sum(widths[m] for m in modules if m != "fridge")
    objs.append(SceneObject("countertop", [Piece(merge(worktop_pieces), worktop)], labelled=False))
    objs.append(SceneObject("backsplash", [Piece(box_between((run_lo, D - 0.008, counter_z), (run_hi, D, 1.45)),
                                                 mat((0.9, 0.9, 0.88), "tiles", 0.4))], labelled=False))
    # Upper cabinets over the units and the sink; a hood over the stove.
    for m in ("unit", "unit_end", "sink"):
        objs.append(_on_wall(inv.wall_unit(front, handle, widths[m], hinge_left=bool(rng.integers(2))), "back",
                             centre[m], 1.45, size))
    xs = centre["stove"]
    objs.append(SceneObject("hood", [Piece(merge([box_between((xs - 0.3, D - 0.5, 1.62), (xs + 0.3, D, 1.72)),
                                                  box_between((xs - 0.13, D - 0.26, 1.72), (xs + 0.13, D, H))]),
                                           STEEL)], labelled=False))

    # On the counter: the microwave on one drawer unit; the kettle, a bottle and the knife (on a wall strip)
    # share the other.
    objs.append(_on_wall(inv.microwave(_pick(rng, ["silver", "white", "black"])), "back",
                         centre["unit"] + rng.uniform(-0.03, 0.03), counter_z, size, 0.22))
    ue = centre["unit_end"]
    side = 1 if rng.integers(2) else -1
    objs.append(inv.kettle(_pick(rng, ["silver", "red", "cream", "black"]))
                .placed((ue - side * 0.16, D - 0.3 + rng.uniform(-0.04, 0.04), counter_z), 180 + rng.uniform(-30, 30)))
    ks = ue + side * 0.14
    objs.append(SceneObject("knife_strip", [Piece(box_between((ks - 0.14, D - 0.012, 1.21), (ks + 0.14, D, 1.25)),
                                                  mat("black", "plain", 0.3))], labelled=False))
    objs.append(_on_wall(inv.knife(_pick(rng, ["black", "dark wood", "red"])), "back", ks + rng.uniform(-0.05, 0.05),
                         1.245, size))
    objs.append(inv.bottle(_pick(rng, ["blue", "green", "teal"]), _pick(rng, ["white", "red", "black"]))
                .placed((ks + side * rng.uniform(0.0, 0.08), D - 0.47 + rng.uniform(-0.03, 0.03), counter_z)))

    # Table with two chairs; fruit and the mug on it.
    tx, ty = W * 0.55 + rng.uniform(-0.2, 0.2), 1.3 + rng.uniform(-0.08, 0.08)
    tw, td, th = 1.2, 0.8, 0.75
    objs.append(inv.table(_pick(rng, ["light wood", "white", "dark wood"]), tw, td, th).placed((tx, ty, 0.0)))
    chair_colour = _pick(rng, ["light wood", "dark wood", "black"])
    seat_colour = _pick(rng, [None, "red", "grey", "blue"])
    objs.append(inv.chair(chair_colour, seat_colour).placed((tx + rng.uniform(-0.3, 0.1), ty - td / 2 - 0.12, 0.0), 180))
    east = 1 if rng.integers(2) else -1
    objs.append(inv.chair(chair_colour, seat_colour).placed((tx + east * (tw / 2 + 0.14), ty + rng.uniform(-0.15, 0.15),
                                                             0.0), -90 * east))
    spots = [(-0.35, 0.12), (-0.1, -0.18), (0.2, 0.15), (0.38, -0.12), (0.0, 0.2)]
    sp = [np.array([tx + spots[i][0] + rng.uniform(-0.04, 0.04), ty + spots[i][1] + rng.uniform(-0.04, 0.04)])
          for i in rng.permutation(len(spots))]
    objs.append(inv.banana().placed((sp[0][0], sp[0][1], th), rng.uniform(0, 360)))
    objs.append(inv.apple("red").placed((sp[1][0], sp[1][1], th), rng.uniform(0, 360)))
    objs.append(inv.mug(_pick(rng, ["red", "blue", "green", "white", "teal"])).placed((sp[2][0], sp[2][1], th),
                                                                                    rng.uniform(0, 360)))

    # Door and light switch on a side wall.
    door_wall = "left" if rng.integers(2) else "right"
    dy = D - 1.55 + rng.uniform(-0.15, 0.1)  # near the counter end, as kitchen doors often are
    hinge_left = bool(rng.integers(2))
    objs.append(_on_wall(inv.door(_pick(rng, ["white", "light wood", "grey"]), hinge_left), door_wall, dy, 0.0, size))
    # The switch is on the latch side: local +x of the door maps to +y on the left wall, -y on the right wall.
    latch = (1 if hinge_left else -1) * (1 if door_wall == "left" else -1)
    sy = dy + latch * 0.62
    objs.append(_on_wall(inv.light_switch(), door_wall, sy, 1.2, size))

    # Camera: along the counter towards the door's side, to the door and switch, round the table, a last
    # look back at the counter and the upper cabinets.
    door_x = 0.0 if door_wall == "left" else W
    away = 1.0 if door_wall == "left" else -1.0   # from the door wall into the room
    walk = sorted(modules, key=lambda m: -away * centre[m])
    look_z = {"fridge": 1.1, "stove": 0.9, "sink": 0.95, "unit": 1.0, "unit_end": 1.05}
    views = [_view((centre[m] + away * 0.2, D - (1.6 if m == "fridge" else 1.45), 1.45 + 0.05 * ((i % 2) * 2 - 1)),
                   (centre[m], D - 0.35, look_z[m] - 0.05)) for i, m in enumerate(walk)]
    views += [_view((door_x + away * 1.25, dy + latch * 0.1 + 0.3, 1.45), (door_x, dy + latch * 0.45, 1.1)),
              _view((door_x + away * 1.0, ty + 0.3, 1.5), (tx - away * 0.55, ty, th + 0.1)),
              _view((tx - away * 0.8, ty - 0.35, 1.5), (tx - away * 0.1, ty, th)),
              _view((tx - away * 0.1, ty - 0.8, 1.55), (tx, ty + 0.05, th)),
              _view((tx + away * 0.75, ty - 0.4, 1.5), (tx + away * 0.1, ty + 0.1, th)),
              _view((tx + away * 0.5, ty + 0.55, 1.5), (centre[walk[0]] - away * 0.3, D - 0.3, 1.15)),
              _view((tx - away * 0.1, ty + 0.6, 1.55), ((run_lo + run_hi) / 2, D - 0.3, 1.4))]
    return Layout("kitchen", seed, size, objs, views, np.array([W / 2, D * 0.55, H - 0.05]))


# ----------------------------------------------------------------------------------------------- lab
def lab(seed: int) -> Layout:
    rng = np.random.default_rng([seed, 2])
    W, D, H = 4.4, 3.8, 2.7
    size = (W, D, H)
    floor = _pick(rng, [mat((0.55, 0.56, 0.58), "speckle", 0.1), mat((0.45, 0.5, 0.55), "tiles", 0.1),
                        mat((0.6, 0.55, 0.5), "speckle", 0.1)])
    walls = mat(_pick(rng, [(0.9, 0.9, 0.88), (0.84, 0.86, 0.88), (0.88, 0.86, 0.8)]), "paint", 0.02)
    objs: list[SceneObject] = [_room(size, floor, walls)]
    desk_colour = _pick(rng, ["white", "light wood", "grey"])
    front_name = _pick(rng, ["grey", "white", "blue", "light wood"])
    front = mat(front_name, "wood" if "wood" in front_name else "plain", 0.15)
    handle = _pick(rng, [STEEL, mat("black", "plain", 0.3)])

    # Desk 0 on the back wall: monitor, keyboard, mouse, mug; a drawer pedestal under its right end.
    dw, dd, dh = 1.6, 0.75, 0.74
    d0x = 1.65 + rng.uniform(-0.15, 0.15)
    objs.append(inv.table(desk_colour, dw, dd, dh, name="desk").placed((d0x, D - dd / 2 - 0.02, 0.0)))
    objs.extend(o.placed((d0x + dw / 2 - 0.3, D - 0.3, 0.0)) for o in labinv.drawer_pedestal(front, handle))
    mx = d0x + rng.uniform(-0.25, 0.1)
    objs.append(labinv.monitor(_pick(rng, ["black", "grey", "white"])).placed((mx, D - 0.32, dh)))
    kx = mx + rng.uniform(-0.05, 0.05)
    objs.append(labinv.keyboard(_pick(rng, ["black", "white", "grey"])).placed((kx, D - 0.6 + rng.uniform(-0.02, 0.02), dh),
                                                                          rng.uniform(-5, 5)))
    objs.append(labinv.mouse(_pick(rng, ["grey", "black", "white"])).placed((kx + 0.34 + rng.uniform(0, 0.06), D - 0.58, dh),
                                                                       rng.uniform(-15, 15)))
    objs.append(inv.mug(_pick(rng, ["red", "blue", "green", "white", "black"]))
                .placed((d0x - dw / 2 + 0.18 + rng.uniform(0, 0.12), D - 0.45 + rng.uniform(-0.08, 0.08), dh),
                        rng.uniform(0, 360)))

    # Desk 1 on the right wall: laptop, bottle, scissors.
    d1y = 1.55 + rng.uniform(-0.15, 0.15)
    objs.append(inv.table(desk_colour, dw, dd, dh, name="desk").placed((W - dd / 2 - 0.02, d1y, 0.0), 90))
    objs.append(labinv.laptop(_pick(rng, ["grey", "silver", "black"]), rng.uniform(100, 120))
                .placed((W - 0.4, d1y + rng.uniform(-0.2, 0.1), dh), -90 + rng.uniform(-10, 10)))
    objs.append(inv.bottle(_pick(rng, ["blue", "green", "teal"]), _pick(rng, ["white", "red", "black"]))
                .placed((W - 0.18, d1y + 0.5 + rng.uniform(-0.05, 0.1), dh)))
    objs.append(labinv.scissors(_pick(rng, ["orange", "red", "blue", "black"]))
                .placed((W - 0.5 + rng.uniform(-0.08, 0.05), d1y - 0.5 + rng.uniform(-0.1, 0.05), dh), rng.uniform(0, 360)))

    # Office chairs at both desks.
    chair_colour = _pick(rng, ["black", "grey"])
    seat = _pick(rng, ["blue", "black", "grey", "red"])
    objs.append(inv.chair(chair_colour, seat, office=True).placed((d0x - 0.2 + rng.uniform(-0.2, 0.2), D - dd - 0.3, 0.0),
                                                                 180 + rng.uniform(-20, 20)))
    objs.append(inv.chair(chair_colour, seat, office=True).placed((W - dd - 0.3, d1y + rng.uniform(-0.2, 0.2), 0.0),
                                                                 90 + rng.uniform(-20, 20)))

    # Tall double-door cabinet in the back-right corner.
    cab_x = W - 0.45
    objs.append(_on_wall(labinv.tall_cabinet(front, handle), "back", cab_x, 0.0, size, 0.225))

    # Whiteboard with two markers on its tray, door and light switch: all on the left wall.
    wb_y, wb_z = 2.6 + rng.uniform(-0.12, 0.12), 0.95
    objs.append(_on_wall(labinv.whiteboard(), "left", wb_y, wb_z, size))
    for i, c in enumerate(rng.choice(["red", "blue", "green", "black"], size=2, replace=False)):
        m = labinv.marker(str(c)).placed((0.0, 0.0, 0.0), 90 + rng.uniform(-8, 8))
        objs.append(m.placed((0.035, wb_y - 0.25 + 0.35 * i + rng.uniform(-0.05, 0.05), wb_z - 0.012)))
    dy = 0.9 + rng.uniform(-0.05, 0.1)
    hinge_left = bool(rng.integers(2))
    objs.append(_on_wall(inv.door(_pick(rng, ["light wood", "white", "grey"]), hinge_left), "left", dy, 0.0, size))
    latch = 1 if hinge_left else -1
    sy = dy + latch * 0.62
    objs.append(_on_wall(inv.light_switch(), "left", sy, 1.2, size))

    views = [_view((W - 1.8, d1y - 0.45, 1.5), (W - 0.35, d1y - 0.1, dh + 0.05)),
             _view((W - 1.55, d1y + 0.35, 1.45), (W - 0.4, d1y + 0.2, dh)),
             _view((W - 1.5, D - 1.8, 1.55), (cab_x, D - 0.3, 1.1)),
             _view((d0x + 0.55, D - 1.7, 1.5), (d0x + 0.45, D - 0.4, dh + 0.1)),
             _view((d0x - 0.1, D - 1.5, 1.45), (d0x, D - 0.45, dh + 0.15)),
             _view((d0x - 0.55, D - 1.6, 1.5), (d0x - 0.7, D - 0.4, dh)),
             _view((1.75, wb_y - 0.5, 1.5), (0.0, wb_y, wb_z + 0.45)),
             _view((1.55, wb_y - 0.2, 1.4), (0.05, wb_y - 0.1, wb_z + 0.05)),
             _view((1.8, dy + 0.8, 1.5), (0.0, dy + latch * 0.25, 1.1)),
             _view((1.9, dy + 0.15, 1.55), (0.0, sy, 1.15)),
             _view((2.2, 1.0, 1.6), (W - 0.7, d1y, dh))]
    return Layout("lab", seed, size, objs, views, np.array([W / 2, D / 2, H - 0.05]))


def shifted(layout: Layout, origin) -> Layout:
    """The layout moved by `origin` (metres): objects, camera waypoints and the light."""
    t = np.asarray(origin, np.float64)
    if not t.any():
        return layout
    return Layout(layout.kind, layout.seed, layout.size, [o.placed(t) for o in layout.objects],
                  [_view(v.position + t, v.target + t) for v in layout.views], layout.light + t)


def build_layout(kind: str, seed: int = 0, origin=(0.0, 0.0, 0.0)) -> Layout:
    """The seeded layout of a sample scene kind, moved by `origin` (metres; rooms of one multi-room world)."""
    if kind == "kitchen":
        return shifted(kitchen(seed), origin)
    if kind == "lab":
        return shifted(lab(seed), origin)
    if kind == "home":
        from .home import home

        return home(seed, origin)
    raise ValueError(f"unknown synthetic scene kind {kind!r} (choose from {', '.join(KINDS)})")

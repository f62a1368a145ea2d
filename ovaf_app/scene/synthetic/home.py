"""The seeded "home" layout: a living room, a bedroom corner and, behind a partition with an open doorway,
a bathroom. A held-out test family (scene/synthetic DEV_SEEDS / TEST_SEEDS): nothing is tuned on it.

World: metres, z up, the room spans [0, W] x [0, D] x [0, H]; the partition stands at x in [PARTITION_X,
PARTITION_X + 0.1]. The seed moves the furniture and fixtures along their walls, picks colours, door hinges
and the remote's place. `home(seed, origin)` shifts the whole layout by `origin` (metres), so several rooms
can share one world.
"""
from __future__ import annotations

import numpy as np

from . import home_inventory as hi
from . import inventory as inv
from .objects import Piece, SceneObject, mat
from .layout import Layout, _on_wall, _pick, _room, _view, shifted
from .parts import box_between

SIZE = (7.4, 4.2, 2.6)
PARTITION_X = 5.3
DOORWAY = (1.55, 2.45, 2.1)  # the partition's opening: y from, y to, height


def _partition(walls) -> SceneObject:
    x0, x1 = PARTITION_X, PARTITION_X + 0.1
    y0, y1, top = DOORWAY
    W, D, H = SIZE
    return SceneObject("partition", [Piece(box_between((x0, 0.0, 0.0), (x1, y0, H)), walls),
                                     Piece(box_between((x0, y1, 0.0), (x1, D, H)), walls),
                                     Piece(box_between((x0, y0, top), (x1, y1, H)), walls)], labelled=False)


def home(seed: int, origin=(0.0, 0.0, 0.0)) -> Layout:
    rng = np.random.default_rng([seed, 3])
    W, D, H = SIZE
    size = SIZE
    floor = _pick(rng, [mat("light wood", "wood", 0.1), mat((0.6, 0.58, 0.55), "tiles", 0.1),
                        mat((0.5, 0.42, 0.36), "wood", 0.1)])
    walls = mat(_pick(rng, [(0.9, 0.88, 0.84), (0.84, 0.86, 0.9), (0.9, 0.85, 0.8), (0.86, 0.9, 0.85)]), "paint", 0.02)
    objs: list[SceneObject] = [_room(size, floor, walls), _partition(walls)]

    # Living room (x < ~3.1): TV on a stand against the back wall, the sofa facing it, a coffee table between.
    tvx = 1.55 + rng.uniform(-0.2, 0.2)
    objs.append(_on_wall(hi.tv_stand(_pick(rng, ["white", "dark wood", "grey"])), "back", tvx, 0.0, size, 0.23))
    objs.append(hi.television().placed((tvx, D - 0.25, 0.48)))
    objs.append(_on_wall(hi.socket(), "back", tvx + 0.95 + rng.uniform(-0.05, 0.1), 0.3, size))
    sx, sy = tvx + rng.uniform(-0.15, 0.15), 1.0 + rng.uniform(-0.05, 0.1)
    objs.append(hi.sofa(_pick(rng, ["grey", "blue", "green", "beige", "brown"])).placed((sx, sy, 0.0), 180))
    ctx, cty = tvx + rng.uniform(-0.15, 0.15), 2.4 + rng.uniform(-0.08, 0.08)
    objs.append(hi.coffee_table(_pick(rng, ["dark wood", "light wood", "white"])).placed((ctx, cty, 0.0)))
    rx, ry = ctx + rng.uniform(-0.3, 0.3), cty + rng.uniform(-0.1, 0.1)
    objs.append(hi.remote_control(_pick(rng, ["black", "grey", "white"])).placed((rx, ry, 0.42), rng.uniform(0, 360)))
    # Entrance door and its light switch on the left wall; a second door in the front wall.
    dy = 2.9 + rng.uniform(-0.2, 0.2)
    hinge = bool(rng.integers(2))
    objs.append(_on_wall(inv.door(_pick(rng, ["white", "light wood", "grey"]), hinge), "left", dy, 0.0, size))
    latch = 1 if hinge else -1  # local +x of the door is +y on the left wall
    sw_y = dy + latch * 0.62
    objs.append(_on_wall(inv.light_switch(), "left", sw_y, 1.2, size))
    dx2 = 2.3 + rng.uniform(-0.08, 0.08)
    objs.append(_on_wall(inv.door(_pick(rng, ["white", "light wood"]), bool(rng.integers(2))), "front", dx2, 0.0, size))

    # Bedroom corner (x in ~[3.1, 5.3]): bed with its headboard on the back wall, nightstand and lamp beside it,
    # a window over a radiator and the wardrobe on the front wall, a socket behind the nightstand.
    bx = 4.45 + rng.uniform(-0.1, 0.08)
    objs.append(hi.bed(_pick(rng, ["white", "blue", "beige"])).placed((bx, D - 1.0, 0.0)))
    nx = bx - 0.7 - 0.28
    objs.append(hi.nightstand(_pick(rng, ["light wood", "white", "dark wood"])).placed((nx, D - 0.22, 0.0)))
    objs.append(hi.lamp(_pick(rng, ["cream", "white", "beige"])).placed((nx + rng.uniform(-0.05, 0.05), D - 0.24, 0.55)))
    objs.append(_on_wall(hi.socket(), "back", nx - 0.38, 0.3, size))
    wx = 3.75 + rng.uniform(-0.06, 0.06)
    objs.append(_on_wall(hi.window(), "front", wx, 0.9, size))
    objs.append(_on_wall(hi.radiator(), "front", wx, 0.0, size))
    objs.append(_on_wall(hi.wardrobe(_pick(rng, ["white", "light wood", "dark wood"])), "front", 4.8, 0.0, size, 0.3))

    # Bathroom (x > 5.4): toilet on the back wall, washbasin and shower on the right wall, towel rail with a
    # towel on the front wall, a light switch on the partition beside the doorway.
    tx = 6.05 + rng.uniform(-0.1, 0.1)
    objs.append(hi.toilet().placed((tx, D - 0.28, 0.0)))
    wy = 2.7 + rng.uniform(-0.12, 0.12)
    objs.append(_on_wall(hi.washbasin(), "right", wy, 0.0, size))
    objs.append(_on_wall(hi.shower(), "right", 0.5, 0.0, size))
    trx = 5.95 + rng.uniform(-0.08, 0.08)
    objs.append(_on_wall(hi.towel_rail(), "front", trx, 0.0, size))
    objs.append(_on_wall(hi.towel(_pick(rng, ["blue", "white", "pink", "green", "yellow"])), "front",
                         trx + rng.uniform(-0.08, 0.08), 0.0, size))
    px = PARTITION_X + 0.1
    bsy = DOORWAY[0] - 0.3
    objs.append(inv.light_switch().placed((px, bsy, 1.2), 90))

    views = [_view((tvx, 1.6, 1.4), (tvx, D, 0.8)),
             _view((tvx + 0.5, 2.2, 1.3), (tvx + 0.95, D, 0.35)),
             _view((ctx + 0.6, cty + 0.8, 1.45), (ctx, cty, 0.42)),
             _view((sx + 0.3, 2.9, 1.45), (sx, sy, 0.5)),
             _view((sx - 0.7, 2.6, 1.5), (sx - 0.3, sy, 0.5)),
             _view((1.4, dy, 1.5), (0.0, dy + latch * 0.3, 1.1)),
             _view((dx2, 1.9, 1.5), (dx2, 0.0, 1.0)),
             _view((wx, 1.6, 1.4), (wx, 0.0, 0.8)),
             _view((4.8, 1.9, 1.5), (4.8, 0.0, 1.0)),
             _view((bx - 0.3, 1.5, 1.6), (bx, D - 0.8, 0.5)),
             _view((nx + 0.3, D - 1.4, 1.3), (nx - 0.1, D - 0.2, 0.6)),
             _view((4.5, 2.0, 1.5), (W, 2.0, 1.2)),
             _view((6.0, 2.0, 1.5), (W, 2.2, 1.0)),
             _view((6.2, wy, 1.5), (W, wy, 0.85)),
             _view((6.1, D - 1.4, 1.5), (tx, D - 0.2, 0.55)),
             _view((6.0, 1.4, 1.6), (W, 0.5, 1.4)),
             _view((6.3, 1.5, 1.4), (trx, 0.0, 1.0)),
             _view((6.6, 1.6, 1.45), (px, bsy, 1.2))]
    layout = Layout("home", seed, size, objs, views, np.array([4.6, D / 2, H - 0.05]))
    return shifted(layout, origin)

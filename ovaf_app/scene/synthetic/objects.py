"""The pieces synthetic objects are made of: materials (named colours, textures), pieces (a mesh with its part
label), labelled objects and the bar handle several objects share. Local frames: metres, z up, front facing -y."""
from __future__ import annotations

from dataclasses import dataclass, field, replace

import numpy as np

from .parts import Mesh, box, merge


@dataclass(frozen=True)
class Material:
    """Surface appearance: base colour (sRGB 0..1), procedural texture, specular strength, depth dropout."""

    colour: tuple[float, float, float]
    texture: str = "plain"      # plain, wood, tiles, speckle, brushed, screen, keys, glass, fabric, paint, skin
    specular: float = 0.05
    dropout: float = 0.0        # extra chance a depth pixel on this surface is missing (shiny, dark)


# Named colours (the words attribute queries use).
COLOURS: dict[str, tuple[float, float, float]] = {
    "white": (0.90, 0.90, 0.88), "black": (0.07, 0.07, 0.08), "red": (0.78, 0.10, 0.10),
    "yellow": (0.96, 0.82, 0.18), "green": (0.20, 0.58, 0.24), "blue": (0.14, 0.32, 0.78),
    "grey": (0.48, 0.49, 0.51), "silver": (0.74, 0.75, 0.77), "cream": (0.93, 0.88, 0.72),
    "orange": (0.95, 0.48, 0.10), "brown": (0.45, 0.28, 0.16), "navy": (0.10, 0.14, 0.36),
    "beige": (0.84, 0.76, 0.62), "light wood": (0.78, 0.62, 0.42), "dark wood": (0.40, 0.26, 0.15),
    "teal": (0.10, 0.50, 0.52), "pink": (0.92, 0.55, 0.65), "purple": (0.45, 0.22, 0.60),
}


def mat(name_or_rgb, texture: str = "plain", specular: float = 0.05, dropout: float = 0.0) -> Material:
    rgb = COLOURS[name_or_rgb] if isinstance(name_or_rgb, str) else tuple(float(c) for c in name_or_rgb)
    return Material(rgb, texture, specular, dropout)


STEEL = mat("silver", "brushed", 0.6, 0.08)
BLADE = mat((0.62, 0.64, 0.67), "brushed", 0.8, 0.15)
BLACK_PLASTIC = mat("black", "plain", 0.2)
DARK_GLASS = mat((0.05, 0.06, 0.07), "glass", 0.7, 0.25)
RUBBER = mat((0.12, 0.12, 0.12), "plain", 0.02)


@dataclass(frozen=True)
class Piece:
    """One rendered mesh of an object; `part` names the labelled part it belongs to (None = structure).

    Several pieces with the same (part, slot) form one part; `slot` tells apart parts of the same name
    on one object instance (the four knobs of a stove).
    """

    mesh: Mesh
    material: Material
    part: str | None = None
    slot: int = 0


@dataclass
class SceneObject:
    """A named object made of pieces; `labelled` objects are in the inventory and carry part labels."""

    name: str
    pieces: list[Piece]
    attributes: dict[str, str] = field(default_factory=dict)
    labelled: bool = True

    def placed(self, t, yaw_deg: float = 0.0) -> "SceneObject":
        yaw = np.deg2rad(yaw_deg)
        return SceneObject(self.name, [replace(p, mesh=p.mesh.moved(t, yaw)) for p in self.pieces],
                           dict(self.attributes), self.labelled)

    @property
    def bounds(self) -> tuple[np.ndarray, np.ndarray]:
        lo = np.min([p.mesh.bounds[0] for p in self.pieces], axis=0)
        hi = np.max([p.mesh.bounds[1] for p in self.pieces], axis=0)
        return lo, hi

    @property
    def centre(self) -> np.ndarray:
        lo, hi = self.bounds
        return (lo + hi) / 2


def bar_handle(length: float, thick: float, standoff: float, vertical: bool) -> Mesh:
    """A bar pull on two standoffs, mounted on a surface at y=0, protruding to -y, centred at the origin."""
    bar_y = -standoff - thick / 2
    if vertical:
        bar = box((thick, thick, length), (0, bar_y, 0))
        posts = [box((thick * 0.8, standoff, thick * 0.8), (0, -standoff / 2, s * (length / 2 - thick))) for s in (-1, 1)]
    else:
        bar = box((length, thick, thick), (0, bar_y, 0))
        posts = [box((thick * 0.8, standoff, thick * 0.8), (s * (length / 2 - thick), -standoff / 2, 0)) for s in (-1, 1)]
    return merge([bar] + posts)

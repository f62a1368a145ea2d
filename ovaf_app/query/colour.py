"""Colour words of an instruction, grounded in the capture's own point colours.

The field's features carry what the labels said (objects, parts, affordances), not the colour of each instance,
so "give me the black marker" decodes both markers alike. The cloud's colours tell them apart. A colour word in
adjective position ("the teal bottle", "give me the red marker") names a prototype (COLOURS: the usual sRGB
values of the basic colour names, CSS's where it has one). Each point is classed as the nearest prototype in a
space that a room's uneven lighting moves little:
- its chromaticity: linear RGB over its sum, unchanged by how brightly a surface is lit. It counts less below
  DARK_INTENSITY, where the camera's noise decides it;
- the square root of its intensity over the scene's white reference (`white_reference`: a high quantile of
  the cloud's intensities). This term tells black, grey and white apart, and navy from blue.
A region's colour share is the fraction of its points classed as a named colour (`colour_share`): a part
coloured only in places (a marker's cap) has some, the other instances none.

A colour word counts when a word follows it that is not a function word (ADJECTIVE_BREAKS), or a further
colour word after "and" / "or". So "give me the orange" and "peel the orange and eat it" name a fruit.
"""
from __future__ import annotations

import re

import numpy as np

from ..render.colors import srgb_to_linear

# sRGB prototypes of the colour names an instruction may use (CSS's values where CSS names the colour;
# brown is CSS's "saddlebrown": CSS's "brown" is a dark red).
COLOURS: dict[str, tuple[int, int, int]] = {
    "black": (0, 0, 0), "white": (255, 255, 255), "grey": (128, 128, 128), "silver": (192, 192, 192),
    "red": (255, 0, 0), "maroon": (128, 0, 0), "orange": (255, 165, 0), "yellow": (255, 255, 0),
    "gold": (255, 215, 0), "green": (0, 128, 0), "olive": (128, 128, 0), "teal": (0, 128, 128),
    "cyan": (0, 255, 255), "blue": (0, 0, 255), "navy": (0, 0, 128), "purple": (128, 0, 128),
    "magenta": (255, 0, 255), "pink": (255, 192, 203), "brown": (139, 69, 19), "beige": (245, 245, 220),
    "cream": (255, 253, 208),
}
# a basic colour term covers its darker shades: a red mug in shade is classed maroon and is still "red"
SHADES = {"red": ("maroon",), "blue": ("navy",), "yellow": ("gold", "olive")}
SYNONYMS = {"gray": "grey", "violet": "purple", "aqua": "cyan", "turquoise": "teal"}
# words after which a colour word is a noun ("the orange and the apple"), not an adjective
ADJECTIVE_BREAKS = frozenset(
    "and or but please from on in into onto to with for of at by near off out up down is are that which "
    "there here then so too it one".split())
DARK_INTENSITY = 0.05     # relative intensity below which a point's chromaticity counts less (camera noise)
CHROMA_SCALE = 0.08       # chromaticity distance that weighs as much as INTENSITY_SCALE
INTENSITY_SCALE = 0.2     # distance in sqrt(relative intensity)
WHITE_QUANTILE = 0.98     # the scene's white reference: this quantile of its points' intensities
WHITE_SAMPLE = 200_000    # points the white reference is estimated from (a stride through the cloud)
COLOUR_MIN_SHARE = 0.05   # an answer's colour share counts when one of its regions reaches this
COLOUR_KEEP_SHARE = 0.5   # an instance keeps its place beside a better-coloured one from this share of its share

_NAMES = list(COLOURS)
_WORD = re.compile(r"[a-z]+")


def named_colours(text: str) -> list[str]:
    """The colour names (COLOURS keys, synonyms mapped) that `text` uses as adjectives, in order, each once:
    a colour word followed by a word other than a function word (ADJECTIVE_BREAKS), or by "and" / "or" and
    another such colour word ("the red and white mug")."""
    names = [SYNONYMS.get(w, w) for w in _WORD.findall(str(text).lower())]
    out: list[str] = []
    adjective = False  # whether the word after the current one begins an adjective run
    for i in range(len(names) - 1, -1, -1):  # from the end: a colour word's standing depends on what follows
        name, nxt = names[i], names[i + 1] if i + 1 < len(names) else None
        if name in COLOURS:
            adjective = nxt is not None and (nxt not in ADJECTIVE_BREAKS or nxt in ("and", "or") and adjective)
            if adjective and name not in out:
                out.insert(0, name)
        elif name not in ("and", "or"):
            adjective = False
    return out


_LINEAR = srgb_to_linear(np.arange(256, dtype=np.uint8)).astype(np.float64)  # sRGB byte -> linear, a table


def _linear(rgb: np.ndarray) -> np.ndarray:
    """(M, 3) uint8 sRGB -> (M, 3) float64 linear RGB."""
    return _LINEAR[np.asarray(rgb, np.uint8)]


def _chroma_intensity(lin: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    total = lin.sum(axis=1)
    chroma = lin / np.maximum(total, 1e-9)[:, None]
    chroma[total <= 1e-9] = 1.0 / 3.0
    return chroma, total / 3.0


_P_CHROMA, _P_INTENSITY = _chroma_intensity(_linear(np.array([COLOURS[n] for n in _NAMES])))


def white_reference(rgb: np.ndarray) -> float:
    """The scene's white reference intensity (linear, 0..1): WHITE_QUANTILE of the intensities of at most
    WHITE_SAMPLE points taken at a stride through `rgb` (N, 3) uint8."""
    step = max(1, len(rgb) // WHITE_SAMPLE)
    lin = _linear(rgb[::step])
    if not len(lin):
        return 1.0
    return max(float(np.quantile(lin.sum(axis=1) / 3.0, WHITE_QUANTILE)), 1e-3)


def colour_classes(rgb: np.ndarray, white: float) -> np.ndarray:
    """(M,) index into COLOURS' names of the prototype nearest each point (`rgb` (M, 3) uint8 sRGB; `white`:
    the scene's white_reference)."""
    chroma, intensity = _chroma_intensity(_linear(rgb))
    intensity = intensity / white
    w = np.clip(intensity / DARK_INTENSITY, 0.0, 1.0)[:, None]
    d = w * ((chroma[:, None, :] - _P_CHROMA[None]) ** 2).sum(-1) / CHROMA_SCALE ** 2 \
        + (np.sqrt(intensity)[:, None] - np.sqrt(_P_INTENSITY)[None]) ** 2 / INTENSITY_SCALE ** 2
    return d.argmin(axis=1)


def colour_share(rgb: np.ndarray, names: list[str], white: float) -> float:
    """Fraction of the points (`rgb` (M, 3) uint8 sRGB) classed as one of `names` or their SHADES
    (colour_classes)."""
    if not len(rgb) or not names:
        return 0.0
    classes = {_NAMES.index(m) for n in names for m in (n, *SHADES.get(n, ()))}
    wanted = np.isin(colour_classes(rgb, white), sorted(classes))
    return float(wanted.mean())

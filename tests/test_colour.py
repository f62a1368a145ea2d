"""Colour words of an instruction, grounded in the cloud's colours (query/colour.py, QueryEngine._reranked)."""
from __future__ import annotations

import numpy as np
import pytest

from ovaf_app.errors import OvafError
from ovaf_app.query.colour import COLOURS, SHADES, colour_classes, colour_share, named_colours, white_reference
from ovaf_app.query.config import QueryConfig
from ovaf_app.query.engine import QueryEngine

from test_query import _designed_cosines, _scored_alike

NAMES = list(COLOURS)


@pytest.mark.parametrize("text, want", [
    ("the teal bottle", ["teal"]), ("give me the red marker please", ["red"]), ("the gray cup", ["grey"]),
    ("the red and white mug", ["red", "white"]), ("a red or blue pen", ["red", "blue"]),
    ("the red, white and blue flag", ["red", "white", "blue"]),
    ("give me the orange", []), ("peel the orange and eat it", []), ("is it red", []), ("the whiteboard", []),
])
def test_named_colours_are_adjectives(text, want):
    assert named_colours(text) == want


def _srgb(lin: np.ndarray) -> np.ndarray:
    lin = np.clip(lin, 0, 1)
    return np.round(255 * np.where(lin <= 0.0031308, 12.92 * lin, 1.055 * lin ** (1 / 2.4) - 0.055)).astype(np.uint8)


def _lin(rgb) -> np.ndarray:
    c = np.asarray(rgb, np.float64) / 255
    return np.where(c <= 0.04045, c / 12.92, ((c + 0.055) / 1.055) ** 2.4)


@pytest.mark.parametrize("name", ["red", "green", "blue", "yellow", "teal", "purple", "pink"])
def test_a_colour_keeps_its_name_in_shade(name):
    """A surface lit at half to full strength, in a scene whose white is lit fully, is in its colour (a red one
    in shade is maroon, which "red" covers) and in no other: the chromaticity does not change with the light
    (dimmed further, orange turns brown and white grey, as they are)."""
    lit = _srgb(_lin(COLOURS[name])[None] * np.linspace(0.5, 1.0, 6)[:, None])
    assert colour_share(lit, [name], 1.0) == 1.0
    assert colour_share(lit, [n for n in NAMES if n != name and n not in SHADES.get(name, ())], 1.0) == 0.0


def test_lightness_is_read_against_the_scenes_white():
    """The same grey pixels are white in a dim capture whose brightest surfaces are that grey, grey where the
    scene has a brighter white; black stays black."""
    dim = np.full((100, 3), 150, np.uint8)
    assert white_reference(dim) == pytest.approx(_lin(150), rel=1e-6)
    assert {NAMES[i] for i in colour_classes(dim, white_reference(dim))} == {"white"}
    scene = np.concatenate([dim, np.full((100, 3), 255, np.uint8)])
    assert {NAMES[i] for i in colour_classes(dim, white_reference(scene))} == {"grey"}
    assert {NAMES[i] for i in colour_classes(np.full((5, 3), 8, np.uint8), 1.0)} == {"black"}


def test_colour_share_counts_the_named_colours_points():
    rgb = np.array([COLOURS["white"]] * 3 + [COLOURS["red"]], np.uint8)
    assert colour_share(rgb, ["red"], 1.0) == 0.25 and colour_share(rgb, ["red", "white"], 1.0) == 1.0
    assert colour_share(rgb, ["blue"], 1.0) == 0.0 and colour_share(rgb[:0], ["red"], 1.0) == 0.0


def test_the_named_colour_picks_the_instance_and_drops_the_others(tabletop):
    """The tabletop's white mug body and green bottle body both decode as the bottle's body and score alike:
    two instances of one part, the bottle (more points) first by score mass. "The white bottle" answers the
    mug alone and "the green bottle" the bottle alone; with colour_rank 0 both stay, by mass, for both."""
    store = tabletop
    pid = store.gt_part_ids()
    cos = _scored_alike(store, [0, 4], 7)
    desc = [p["description"] for p in store.gt_parts()]
    desc[0] = desc[4]
    for text, part in (("the white bottle", 0), ("the green bottle", 4)):
        cache = _designed_cosines(store, text, cos, desc, parts=True)
        got = {k: QueryEngine.from_cache(store, cache, QueryConfig(segment_alpha=0, colour_rank=k)).run([text])[0]
               for k in (0.0, 20.0)}
        assert all(r.mode == "auto" for r in got.values())
        assert [set(np.unique(pid[r.point_indices])) for r in got[0.0].regions] == [{4}, {0}], text
        assert set(np.unique(pid[got[0.0].selected])) == {0, 4}
        assert [set(np.unique(pid[r.point_indices])) for r in got[20.0].regions] == [{part}], text
        np.testing.assert_array_equal(got[20.0].selected, np.flatnonzero(pid == part))
    with pytest.raises(OvafError, match="colour_rank"):
        QueryConfig(colour_rank=-1.0)


def test_another_object_in_another_colour_leaves_but_the_things_own_parts_stay(tabletop):
    """The white mug body, the green bottle body and its blue cap score alike, each decoding to its own part.
    "The green bottle" keeps the bottle's body and its cap (a part of the green thing, whatever its colour)
    and drops the mug, another object with none of the colour; with colour_rank 0 (and one_object off, which
    would drop the mug as well) all three stay."""
    store = tabletop
    pid = store.gt_part_ids()
    cos = _scored_alike(store, [0, 4, 5], 8)
    text = "the green bottle"
    cache = _designed_cosines(store, text, cos, parts=True)
    got = {k: QueryEngine.from_cache(store, cache, QueryConfig(segment_alpha=0, colour_rank=k, one_object=False)
                                     ).run([text])[0] for k in (0.0, 20.0)}
    assert all(r.mode == "auto" for r in got.values())
    assert set(np.unique(pid[got[0.0].selected])) == {0, 4, 5}
    assert {int(pid[r.point_indices[0]]) for r in got[0.0].regions} == {0, 4, 5}
    assert set(np.unique(pid[got[20.0].selected])) == {4, 5}
    assert sorted(int(pid[r.point_indices[0]]) for r in got[20.0].regions) == [4, 5]
    assert int(pid[got[20.0].regions[0].point_indices[0]]) == 4


"""The object/part/affordance ontology: category rules, hand-written refinement, synonyms, annotation fallback."""
from __future__ import annotations

import json
import re

import pytest

from ovaf_app.errors import InputError
from ovaf_app.perception import ontology
from ovaf_app.perception.knowledge import BUNDLED, Knowledge


@pytest.fixture(scope="module")
def kn() -> Knowledge:
    return Knowledge.load()


def test_ontology_expands_category_rules_into_300_plus_lvis_style_objects(kn):
    onto = ontology.load()
    objects = ontology.expand(onto)
    assert len(onto["categories"]) >= 30 and len(objects) >= 300
    assert all(re.fullmatch(r"[a-z0-9_]+", name) for name in objects)
    affordances = json.loads(BUNDLED.read_text())["affordances"]
    for name, spec in objects.items():
        cat = onto["categories"][spec["category"]]
        assert set(spec["parts"]) == set(cat["parts"]), name
        for part, p in spec["parts"].items():
            assert p["affordance"] in affordances, (name, part)
            assert name.replace("_", " ") in p["description"] and "{" not in p["description"]
    food = objects["plastic_food_container"]
    assert food["category"] == "containers" and "food container" in food["synonyms"] and food["source"] == "ontology"
    assert food["parts"]["lid"]["affordance"] == "open" and food["confusable"]
    # The merged knowledge holds at least 300 object categories, every one valid (Knowledge validates).
    assert len(kn.objects) >= 300 and len(set(kn.objects)) == len(kn.objects)


def test_hand_written_entries_refine_the_ontology_and_synonyms_resolve(kn):
    hand = json.loads(BUNDLED.read_text())["objects"]
    for obj in ("refrigerator", "mug", "tv", "sink"):
        assert kn.data["objects"][obj]["parts"] == hand[obj]["parts"]
    # The ontology's "television_set" is the hand-written "tv": one entry, its names become synonyms.
    assert "television_set" not in kn.objects and "television set" in kn.synonyms("tv")
    for name, key in (("television", "tv"), ("television_set", "tv"), ("Remote Control", "remote"),
                      ("coffee_mug", "mug"), ("socket", "power_outlet"), ("kitchen cabinet", "cabinet")):
        assert kn.resolve(name) == key, name
    assert kn.describe("television", "screen") == kn.describe("tv", "screen")
    assert kn.resolve("theremin") == "theremin" and not kn.has("theremin")
    # An ontology-only object: its category's parts and a sentence naming it.
    aff, desc = kn.describe("plastic_food_container", "body")
    assert aff == "grasp" and "plastic food container" in desc
    assert kn.describe("counter", "top")[0] == "place"
    # Every confusable of every object is itself an object (validated on load).
    assert all(c in kn.data["objects"] for o in kn.objects for c in kn.confusable(o))


def test_unknown_objects_and_parts_take_the_annotations_own_description(kn):
    parts = [{"id": 0, "object": "zither", "part": "tuning_peg", "affordance": "rotate",
              "description": "turn a tuning peg to tune the zither string"},
             {"id": 1, "object": "refrigerator", "part": "handle", "affordance": "grasp", "description": "gt text"},
             {"id": 2, "object": "bench_vise", "part": "jaw", "affordance": "levitate", "description": "a vise jaw"}]
    k2 = kn.with_annotations(parts)
    assert k2.describe("zither", "tuning_peg") == ("rotate", "turn a tuning peg to tune the zither string")
    assert k2.describe("refrigerator", "handle") == kn.describe("refrigerator", "handle")  # known: knowledge wins
    assert k2.describe("bench_vise", "jaw") == ("grasp", "a vise jaw")  # unknown affordance -> the default
    assert k2.digest != kn.digest
    # Without an annotation, a description made from the names.
    aff, desc = kn.describe("zither", "tuning_peg")
    assert aff == "grasp" and "zither" in desc and "tuning peg" in desc
    # SceneFun3D-style records name no object: keyed by their affordance.
    k3 = kn.with_annotations([{"affordance": "hook_pull", "description": "pull the oven door open"}])
    assert k3.describe("thing", "hook_pull")[1] == "pull the oven door open"


def test_bad_ontology_is_a_one_line_input_error(tmp_path):
    bad = tmp_path / "onto.json"
    bad.write_text(json.dumps({"categories": {"boxes": {"parts": {}, "objects": ["box"]}}}))
    with pytest.raises(InputError, match="boxes"):
        ontology.load(bad)


def test_model_labeller_default_vocabulary_is_the_ontology():
    from ovaf_app.perception.models import part_specs, vocabulary_key

    k = Knowledge.load()
    assert len(k.objects) >= 300 and "plastic_food_container" in k.objects and "refrigerator" in k.objects
    assert vocabulary_key(k, "television") == "tv" and vocabulary_key(k, "light switch") == "light_switch"
    assert {s.part for s in part_specs(k, "plastic_food_container", "{part} of the {object}")} == {"body", "lid"}


def test_region_naming_vocabulary_leaves_out_rule_made_entries(kn):
    from ovaf_app.query.vocab import _knowledge_entries

    texts = {d for _, d, _ in _knowledge_entries(kn)}
    assert kn.describe("refrigerator", "handle")[1] in texts and kn.describe("wardrobe", "door")[1] in texts
    assert kn.describe("plastic_food_container", "body")[1] not in texts
    assert len(texts) < 400

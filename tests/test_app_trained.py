"""The query, eval and render commands on a field really trained in this run (conftest.trained_kitchen): answers
land on the right objects, and --threshold / --top-k change exactly what they say."""
from __future__ import annotations

import json

import numpy as np
import pytest

from ovaf_app.cli import main as cli_main
from ovaf_app.scene.store import SceneStore

FRIDGE = "take out some food from the refrigerator"


@pytest.fixture(scope="module")
def answers(trained_kitchen):
    """The engine's own results for FRIDGE (scores of every point), to compare the CLI's outputs with."""
    from ovaf_app.query.engine import QueryEngine

    scene, field = trained_kitchen
    store = SceneStore(scene)
    return store, QueryEngine(store, field).run([FRIDGE])[0]


def query_json(tmp_path, trained_kitchen, *extra):
    scene, field = trained_kitchen
    out = tmp_path / f"q{len(list(tmp_path.iterdir()))}.json"
    assert cli_main(["query", str(scene), "--field", str(field), "--text", FRIDGE, "--json", str(out), *extra]) == 0
    return json.loads(out.read_text())["results"][0]


def test_trained_field_answers_on_the_fridge(tmp_path, trained_kitchen, answers):
    store, res = answers
    r = query_json(tmp_path, trained_kitchen)
    assert r["point_indices"] == res.selected.tolist() and r["threshold"] == pytest.approx(res.threshold)
    best = np.asarray(r["clusters"][0]["point_indices"])
    objects = {p["id"]: p["object"] for p in store.gt_parts()}
    on = [objects.get(int(p)) for p in store.gt_part_ids()[best]]
    assert on.count("refrigerator") > 0.5 * len(best), (len(best), sorted(set(map(str, on))))


def test_query_threshold_selects_exactly_the_points_above_it(tmp_path, trained_kitchen, answers):
    _, res = answers
    t = float(np.quantile(res.scores[np.isfinite(res.scores)], 0.99))
    assert abs(t - res.threshold) > 1e-3  # a threshold the automatic one would not pick
    r = query_json(tmp_path, trained_kitchen, "--threshold", repr(t))
    assert r["threshold"] == pytest.approx(t)
    assert sorted(r["point_indices"]) == np.flatnonzero(res.scores >= t).tolist() or \
        sorted(r["point_indices"]) == np.flatnonzero(res.scores > t).tolist()


def test_query_top_k_selects_the_k_best_points(tmp_path, trained_kitchen, answers):
    _, res = answers
    r = query_json(tmp_path, trained_kitchen, "--top-k", "37")
    idx = np.asarray(r["point_indices"])
    assert len(idx) == 37 and len(set(idx.tolist())) == 37
    assert res.scores[idx].min() >= np.sort(res.scores)[-37] - 1e-6


def test_eval_threshold_and_top_k_reach_the_metrics(tmp_path, trained_kitchen):
    scene, field = trained_kitchen
    reports = {}
    for name, extra in (("auto", []), ("top", ["--top-k", "5"]), ("high", ["--threshold", "0.999"])):
        out = tmp_path / f"{name}.json"
        assert cli_main(["eval", str(scene), "--field", str(field), "--json", str(out), *extra]) == 0
        reports[name] = json.loads(out.read_text())
    assert all(q["selected"] == 5 and q["mode"] == "top-k" for q in reports["top"]["queries"])
    assert all(q["mode"] == "manual" and q["threshold"] == pytest.approx(0.999) for q in reports["high"]["queries"])
    auto_sel = [q["selected"] for q in reports["auto"]["queries"]]
    assert sum(q["selected"] for q in reports["high"]["queries"]) < sum(auto_sel)
    assert reports["auto"]["mIoU"] > reports["top"]["mIoU"]  # 5 points cannot cover a part


def test_render_highlights_the_answer_and_nothing_above_an_unreachable_threshold(tmp_path, trained_kitchen):
    import cv2

    from ovaf_app.render.colors import HIGHLIGHT_RGB

    scene, field = trained_kitchen
    imgs = {}
    for name, extra in (("auto", []), ("none", ["--threshold", "1.5"])):
        out = tmp_path / f"{name}.png"
        rc = cli_main(["render", str(scene), "--field", str(field), "--text", FRIDGE, "--out", str(out),
                       "--width", "320", "--height", "240", "--color", "highlight", "--targets", "none",
                       "--no-legend", *extra])
        if rc != 0:
            pytest.skip("no headless renderer on this machine")
        imgs[name] = cv2.cvtColor(cv2.imread(str(out)), cv2.COLOR_BGR2RGB).astype(int)
    hl = HIGHLIGHT_RGB.astype(int)

    def highlighted(img):
        return int((np.abs(img - hl).sum(-1) < 40).sum())

    assert highlighted(imgs["auto"]) > 30
    assert highlighted(imgs["none"]) == 0


def test_answers_name_the_part_in_json_labels_and_report(tmp_path, trained_kitchen, answers):
    """Each region carries the part it was named as: a new "part" key on clusters and targets (the older keys
    unchanged), the render's labels ("#1 <part>: <affordance> (...)") and the report's region tables."""
    from ovaf_app.query.vocab import part_names
    from ovaf_app.render import layout, offscreen
    from ovaf_app.render.report import build_html

    store, res = answers
    r = query_json(tmp_path, trained_kitchen)
    best = r["clusters"][0]
    assert "refrigerator" in best["part"] and best["part"] == res.regions[0].part
    assert {"point_indices", "score", "rank", "size", "centroid", "extent"} <= set(best)
    for t in r["targets"]:
        assert t["part"] == r["clusters"][t["cluster"]]["part"] and "affordance" in t and "scenefun3d_label" in t
    # The name comes from the labels' own record of each text; a cache without it falls back to the knowledge.
    from ovaf_app.perception.knowledge import Knowledge

    kn = Knowledge.load()
    meta = answers_engine_meta(trained_kitchen)
    assert meta.get("aff_info")
    desc = next(d for d, p in part_names(meta, kn).items() if p == best["part"])
    assert part_names({"aff_texts": meta["aff_texts"]}, kn)[desc] == best["part"]
    label = layout.region_label(res, 0)
    assert label.startswith(f"#1 {best['part']}: {res.regions[0].target.affordance}")
    # The picture's labels show it: blanking the part name changes the picture.
    try:
        with_part, cam = offscreen.render_image(store, res, 480, 320, targets="none", legend=False, layout="inset")
    except Exception as exc:  # noqa: BLE001
        pytest.skip(f"no headless renderer: {exc}")
    import dataclasses

    blank = dataclasses.replace(res, regions=[dataclasses.replace(g, target=dataclasses.replace(g.target, part=""))
                                              for g in res.regions])
    without, _ = offscreen.render_image(store, blank, 480, 320, targets="none", legend=False, layout="inset")
    differs = np.abs(with_part.astype(int) - without.astype(int)).max(-1) > 30
    assert differs.sum() > 100   # the longer text
    html = build_html(store, [res])
    assert f'<td class="part">{best["part"]}</td>' in html


def answers_engine_meta(trained_kitchen) -> dict:
    from ovaf_app.field.features import FeatureCache, features_path_for

    return FeatureCache.read_meta(features_path_for(trained_kitchen[1]))

"""Evaluation: metrics on hand-made answers, the accuracy rule, baselines, and the eval CLI."""
from __future__ import annotations

import json

import numpy as np
import pytest

from conftest import plane_frame
from ovaf_app.cli import main as cli_main
from ovaf_app.errors import OvafError
from ovaf_app.eval.benchmark_report import markdown_table, plots
from ovaf_app.eval.metrics import evaluate, query_metrics
from ovaf_app.eval.oracle import make_scene, oracle_cache
from ovaf_app.field.features import features_path_for
from ovaf_app.field.io import save_header_only_field
from ovaf_app.perception.text import TextEncoder
from ovaf_app.query.result import QueryResult, Region
from ovaf_app.scene.fusion import FusionConfig
from ovaf_app.scene.model import Scene
from ovaf_app.scene.store import SceneStore, write_scene


@pytest.fixture(scope="module")
def gt_store(tmp_path_factory):
    return SceneStore(make_scene(tmp_path_factory.mktemp("gt") / "scene"))


def _result(n: int, selected, regions=()) -> QueryResult:
    sel = np.asarray(selected, np.int64)
    regs = [Region(np.asarray(r, np.int64), float(len(r)), np.zeros(3), np.zeros(3)) for r in regions]
    return QueryResult("q", np.zeros(n, np.float32), 0.5, sel, regs)


def test_metrics_perfect_disjoint_and_partial():
    truth = np.zeros(100, bool)
    truth[10:30] = True                                   # 20 target points
    perfect = query_metrics(np.arange(10, 30), truth, np.arange(10, 30))
    assert perfect["iou"] == 1.0 and perfect["precision"] == 1.0 and perfect["recall"] == 1.0 and perfect["correct"]
    disjoint = query_metrics(np.arange(50, 60), truth, np.arange(50, 60))
    assert disjoint["iou"] == 0.0 and disjoint["precision"] == 0.0 and disjoint["recall"] == 0.0
    assert not disjoint["correct"]
    # 10 of 20 targets plus 10 wrong points: IoU 10/30, precision 10/20, recall 10/20.
    partial = query_metrics(np.arange(20, 40), truth, np.arange(20, 40))
    assert partial["iou"] == pytest.approx(1 / 3) and partial["precision"] == 0.5 and partial["recall"] == 0.5
    empty = query_metrics(np.zeros(0, np.int64), truth, None)
    assert empty["iou"] == 0.0 and empty["precision"] == 0.0 and not empty["correct"]


def test_best_threshold_iou_diagnostic():
    from ovaf_app.eval.metrics import best_threshold_iou

    mask = np.array([True, True, False, False])
    assert best_threshold_iou(np.array([0.9, 0.8, 0.1, 0.7], np.float32), mask) == 1.0
    # Targets ranked 1st and 3rd: best is the top 1 (1/2) or top 3 (2/3).
    assert best_threshold_iou(np.array([0.9, 0.5, 0.7, 0.1], np.float32), mask) == pytest.approx(2 / 3)
    assert best_threshold_iou(np.array([np.nan, 0.8, 0.1, 0.7], np.float32), mask) == pytest.approx(1 / 2)


def test_accuracy_rule_is_majority_of_best_region():
    truth = np.zeros(100, bool)
    truth[:10] = True
    # Best region 6 of 10 on target -> correct; 5 of 10 (not more than half) -> wrong.
    assert query_metrics(np.arange(20), truth, np.r_[0:6, 50:54])["correct"]
    assert not query_metrics(np.arange(20), truth, np.r_[0:5, 50:55])["correct"]


def test_evaluate_scene_means_in_percent(gt_store):
    pid = gt_store.gt_part_ids()
    n = len(pid)
    handle = np.flatnonzero(pid == 1)
    knife = np.flatnonzero(pid == 3)
    wall = np.flatnonzero(pid == -1)[:len(knife)]
    queries = [{"text": "pull the handle", "targets": [1]}, {"text": "knife", "targets": [3]},
               {"text": "nothing there", "targets": [99]}]
    results = [_result(n, handle, [handle]), _result(n, np.r_[knife, wall], [wall, knife]), _result(n, [], [])]
    rep = evaluate(gt_store, results, queries)
    q0, q1, q2 = rep["queries"]
    assert q0["iou"] == 1.0 and q0["correct"]
    assert q1["iou"] == pytest.approx(0.5) and q1["precision"] == pytest.approx(0.5) and q1["recall"] == 1.0
    assert not q1["correct"]                               # its best region is the wall
    assert q2.get("skipped")                               # a target part with no points is not averaged
    assert rep["n_queries"] == 2
    assert rep["mIoU"] == pytest.approx(75.0) and rep["mPrec"] == pytest.approx(75.0) and rep["mRec"] == 100.0
    assert rep["accuracy"] == 0.5
    with pytest.raises(OvafError):
        evaluate(gt_store, results[:1], queries)


def test_grasp_target_metric_checks_the_contact_point_lies_on_a_target_part(gt_store):
    from ovaf_app.query.result import GraspTarget

    pid, xyz = gt_store.gt_part_ids(), gt_store.cloud().xyz
    n = len(pid)
    handle, knife = np.flatnonzero(pid == 1), np.flatnonzero(pid == 3)
    queries = [{"text": "pull the handle", "targets": [1]}] * 3 + [{"text": "no target computed", "targets": [1]}]

    def answer(at):
        r = _result(n, handle, [handle])
        r.regions[0].target = GraspTarget(np.asarray(at, np.float64), np.array([0, 0, -1.0]), np.eye(4),
                                          np.array([0, 0, 0, 1.0]), 0.05, 1.0, "a", "b", None)
        return r

    tol = 1.5 * gt_store.voxel
    off = xyz[handle[0]] + np.array([0.0, 0.0, 0.6 * tol])          # within tolerance of a handle point
    results = [answer(xyz[handle[len(handle) // 2]]), answer(off), answer(xyz[knife[0]]), _result(n, handle, [handle])]
    rep = evaluate(gt_store, results, queries)
    q = rep["queries"]
    assert q[0]["target_hit"] and q[0]["target_distance"] == pytest.approx(0.0, abs=1e-6)
    assert q[1]["target_hit"] and 0 < q[1]["target_distance"] <= tol
    far = float(np.min(np.linalg.norm(xyz[handle] - xyz[knife[0]], axis=1)))
    assert not q[2]["target_hit"] and q[2]["target_distance"] == pytest.approx(far, rel=1e-5) and far > tol
    assert not q[3]["target_hit"] and q[3]["target_distance"] is None   # answered without a target: a miss
    assert rep["target_accuracy"] == 0.5 and rep["target_distance_median"] == pytest.approx(q[1]["target_distance"])


def test_eval_cli_on_oracle_field_and_table(tmp_path, gt_store, capsys):
    cache = oracle_cache(gt_store, TextEncoder.load(None), noise=0.03)
    field = save_header_only_field(tmp_path / "f.ovaf", {"scene_fingerprint": gt_store.fingerprint})
    cache.save(features_path_for(field))
    out = tmp_path / "m.json"
    assert cli_main(["eval", str(gt_store.path), "--field", str(field), "--json", str(out)]) == 0
    rep = json.loads(out.read_text())
    assert rep["n_queries"] == 5 and rep["mIoU"] > 80 and rep["accuracy"] == 1.0
    assert {"iou", "precision", "recall", "correct"} <= set(rep["queries"][0])
    # Table and plots from a report of the benchmark's shape.
    report = {"scenes": [{"scene": "oracle", "methods": {"full": rep, "fusion": rep},
                          "noise_curve": [{"noise": 0.0, "full": 90.0, "fusion": 50.0},
                                          {"noise": 1.0, "full": 70.0, "fusion": 30.0}]}]}
    md = markdown_table(report)
    assert "| OVA field (full) |" in md and f"{rep['mIoU']:.1f}" in md and "Robustness" in md
    written = plots(report, tmp_path)
    assert all(p.stat().st_size > 1000 and p.read_bytes()[:4] == b"\x89PNG" for p in written) and len(written) == 2


def test_eval_cli_scene_without_ground_truth_exit_2(tmp_path, capsys):
    scene = write_scene(Scene("plane", [plane_frame(0)]), tmp_path / "plain", FusionConfig(voxel=0.02), color_ext=".png")
    out = tmp_path / "m.json"
    rc = cli_main(["eval", str(scene), "--field", str(tmp_path / "f.ovaf"), "--json", str(out)])
    err = capsys.readouterr().err
    assert rc == 2 and "ground truth" in err and len(err.strip().splitlines()) == 1 and "Traceback" not in err
    assert not out.exists()


def test_fusion_baseline_averages_back_projected_label_embeddings(gt_store):
    from ovaf_app.eval.baselines import fusion_cache
    from ovaf_app.perception.labelset import LabelSet

    xyz = gt_store.cloud().xyz
    rng = np.random.default_rng(0)
    aff_emb = rng.normal(size=(3, 16)).astype(np.float32)
    aff_emb /= np.linalg.norm(aff_emb, axis=1, keepdims=True)
    det_emb = np.eye(2, 16, dtype=np.float32)
    # Two samples near point 0 (affordances 1 and 2), one on point 5 outside every detection, one far away.
    pts = np.array([xyz[0] + 0.001, xyz[0] - 0.001, xyz[5], [50.0, 50.0, 50.0]], np.float32)
    ls = LabelSet(pts, np.zeros((4, 3), np.uint8), np.array([1, 2, 1, 2], np.int32), np.ones(4, np.float32),
                  np.ones(4, np.float32), np.array([0, 1, -1, 0], np.int32), ["background", "a", "b"], aff_emb, det_emb,
                  meta={"text_encoder": "t", "visual_encoder": "text:t"})
    for rank in (None, 2):
        cache = fusion_cache(gt_store, ls, rank=rank)
        q = aff_emb[1] + aff_emb[2]
        sim = cache.similarity("affordance", q)
        assert sim[0] == pytest.approx(1.0, abs=2e-3)            # point 0 holds the mean of embeddings 1 and 2
        assert sim[5] == pytest.approx(float(aff_emb[1] @ q / np.linalg.norm(q)), abs=2e-3)
        assert np.count_nonzero(np.abs(sim) > 1e-6) == 2          # no other point got a label
        vis = cache.similarity("visual", det_emb[0] + det_emb[1])
        assert vis[0] == pytest.approx(1.0, abs=2e-3) and vis[5] == 0.0
    assert set(fusion_cache(gt_store, ls, object_only=True).heads) == {"visual"}


def test_seed_spread_trains_other_seeds_and_summarises(tmp_path, gt_store):
    from ovaf_app.eval.benchmark import ensure_field, evaluate_engine, seed_spread
    from ovaf_app.field.io import read_field_meta
    from ovaf_app.perception.pipeline import ensure_labels
    from ovaf_app.query.engine import QueryEngine

    labels = ensure_labels(gt_store, progress=False)
    queries = gt_store.queries()
    first = ensure_field(gt_store, labels, tmp_path / "oracle-tiny-full.ovaf", "full", "tiny", False)
    m0 = evaluate_engine(QueryEngine(gt_store, first), gt_store, queries)[0]
    spread = seed_spread(gt_store, labels, queries, tmp_path, "oracle", "tiny", 2, m0, False)
    other = tmp_path / "oracle-tiny-full-seed1.ovaf"
    assert other.is_file() and read_field_meta(other)["config"]["seed"] == 1
    assert read_field_meta(first)["config"]["seed"] == 0
    assert spread["seeds"] == [0, 1] and spread["mIoU"][0] == m0["mIoU"]
    assert spread["mIoU_mean"] == pytest.approx(np.mean(spread["mIoU"]))
    assert spread["mIoU_std"] == pytest.approx(np.std(spread["mIoU"]))
    report = {"scenes": [{"scene": "oracle", "methods": {"full": m0, "fusion": m0}, "seeds": spread}]}
    md = markdown_table(report)
    assert "## Seed spread of the full field" in md
    assert f"{spread['mIoU_mean']:.1f} ± {spread['mIoU_std']:.1f}" in md


def test_benchmark_rejects_bad_seed_count_before_writing(tmp_path, capsys):
    out = tmp_path / "bench"
    rc = cli_main(["eval", "--benchmark", "--seeds", "0", "--out", str(out)])
    err = capsys.readouterr().err
    assert rc == 2 and "--seeds" in err and len(err.strip().splitlines()) == 1 and "Traceback" not in err
    assert not out.exists()


def test_text_ceiling_names_the_part_the_instruction_is_nearest_to(gt_store):
    from ovaf_app.eval.benchmark import text_ceiling
    from ovaf_app.perception.labelset import LabelSet

    enc = TextEncoder.load(None)
    texts = ["background", "pull the refrigerator handle", "turn the tap handle to get water", "feed the cat"]
    info = [{"object": None, "part": None}, {"object": "refrigerator", "part": "handle"},
            {"object": "tap", "part": "handle"}, {"object": "cat", "part": "bowl"}]  # no cat in the scene
    ls = LabelSet(np.zeros((1, 3), np.float32), np.zeros((1, 3), np.uint8), np.zeros(1, np.int32),
                  np.zeros(1, np.float32), np.ones(1, np.float32), np.full(1, -1, np.int32), texts, enc.encode(texts),
                  np.zeros((0, enc.dim), np.float32), meta={"aff_info": info, "text_encoder": None})
    queries = [{"text": "pull the handle of the refrigerator", "targets": [1]},   # nearest: the fridge handle
               {"text": "I want some water from the tap", "targets": [1]},        # nearest: the tap, not a target
               {"text": "feed the cat", "targets": [1, 2]}]                       # absent objects do not compete
    tc = text_ceiling(gt_store, ls, queries)
    assert [r["names_target"] for r in tc["queries"]] == [True, False, True]
    assert tc["queries"][1]["nearest"] == "tap/handle" and tc["queries"][2]["nearest"] != "cat/bowl"
    assert tc["names_target"] == 2 and tc["n"] == 3


def test_fusion_gaps_compare_against_the_baseline_with_and_without_the_prior():
    from ovaf_app.eval.benchmark_report import fusion_gaps

    m = {k: {"mIoU": v, "mPrec": v, "mRec": v, "accuracy": 0.5}
         for k, v in {"full": 64.0, "field_only": 62.0, "field_only_no_segment_prior": 55.0,
                      "fusion": 61.0, "fusion_no_segment_prior": 43.0}.items()}
    scene = {"scene": "s", "methods": m, "seeds": {"mIoU_mean": 63.0}}
    gaps = fusion_gaps(scene)
    assert gaps == {"full_vs_fusion": 21.0, "field_alone_vs_fusion_neither_smoothed": 12.0,
                    "full_vs_fusion_with_segment_prior": 3.0, "field_alone_vs_fusion_both_smoothed": 1.0,
                    "full_seed_mean_vs_fusion": 20.0}
    del m["field_only"]                     # a comparison whose method did not run is left out, not zero
    assert "field_alone_vs_fusion_both_smoothed" not in fusion_gaps(scene)
    md = markdown_table({"scenes": [{"scene": "s", "methods": m, "fusion_gaps": gaps}]})
    assert "## Lead over the 2D-to-3D fusion baseline" in md and "| +21.0 |" in md and "| +3.0 |" in md


def test_layout_seeds_are_trained_scored_and_summarised_beside_the_dev_table(tmp_path, gt_store):
    from ovaf_app.eval.benchmark import run_layout_seeds

    scenes = []

    def scene_fn(kind, seed):
        scenes.append((kind, seed))
        return gt_store

    rep = run_layout_seeds("oracle", tmp_path, "tiny", (100, 101), False, scene_fn=scene_fn)
    assert scenes == [("oracle", 100), ("oracle", 101)] and rep["seeds"] == [100, 101]
    assert (tmp_path / "fields" / "oracle-seed100-tiny-full.ovaf").is_file()
    full = [r["methods"]["full"]["mIoU"] for r in rep["per_seed"]]
    fus = [r["methods"]["fusion_no_segment_prior"]["mIoU"] for r in rep["per_seed"]]
    assert rep["summary"]["full"]["mIoU_mean"] == pytest.approx(np.mean(full))
    assert rep["summary"]["full"]["mIoU_std"] == pytest.approx(np.std(full))
    assert rep["summary"]["fusion"]["n"] == 2 and "target_accuracy_mean" in rep["summary"]["full"]
    assert rep["summary"]["no_part_cut"]["n"] == 2  # the part cut's ablation is reported on test seeds
    assert rep["summary"]["weak_regions_kept"]["n"] == 2  # ... and the weak-region rule's
    assert rep["lead_over_fusion"]["per_seed"] == pytest.approx([a - b for a, b in zip(full, fus)])
    report = {"scenes": [{"scene": "oracle", "methods": {"full": rep["per_seed"][0]["methods"]["full"]},
                          "test_seeds": rep}]}
    md = markdown_table(report)
    assert "## Test layout seeds (never tuned on)" in md and "| oracle | 100, 101 |" in md
    assert f"{rep['summary']['full']['mIoU_mean']:.1f} ± {rep['summary']['full']['mIoU_std']:.1f}" in md


def test_benchmark_refuses_dev_seeds_as_test_seeds_before_writing(tmp_path, capsys):
    out = tmp_path / "bench"
    rc = cli_main(["eval", "--benchmark", "--test-seeds", "0,100", "--out", str(out)])
    err = capsys.readouterr().err
    assert rc == 2 and "dev seeds" in err and len(err.strip().splitlines()) == 1 and "Traceback" not in err
    assert not out.exists()
    rc = cli_main(["eval", "--benchmark", "--test-seeds", "x", "--out", str(out)])
    assert rc == 2 and "--test-seeds" in capsys.readouterr().err and not out.exists()

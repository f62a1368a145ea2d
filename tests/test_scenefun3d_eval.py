"""SceneFun3D submission and ground-truth files (eval/scenefun3d.py) through `ovaf eval`, read back by hand."""
from __future__ import annotations

import json

import numpy as np
import pytest

from ovaf_app.cli import main as cli_main
from ovaf_app.eval.ap import Description, average_precision
from ovaf_app.eval.oracle import QUERIES, make_scene, oracle_cache
from ovaf_app.eval.scenefun3d import rle_decode, rle_encode
from ovaf_app.field.features import features_path_for
from ovaf_app.field.io import save_header_only_field
from ovaf_app.perception.text import TextEncoder
from ovaf_app.scene.store import SceneStore


def _decode_by_hand(text: str, n: int) -> np.ndarray:
    """Independent reading of the benchmark's RLE: pairs of (1-based start, run length)."""
    vals = [int(v) for v in text.split()]
    m = np.zeros(n, bool)
    for start, length in zip(vals[0::2], vals[1::2]):
        m[start - 1:start - 1 + length] = True
    return m


def test_rle_matches_the_benchmark_format():
    m = np.array([0, 1, 1, 0, 1, 0, 0, 1], bool)
    assert rle_encode(m) == "2 2 5 1 8 1"
    assert rle_encode(np.zeros(5, bool)) == "" and rle_encode(np.ones(3, bool)) == "1 3"
    rng = np.random.default_rng(0)
    for _ in range(20):
        m = rng.random(int(rng.integers(1, 200))) < rng.random()
        assert np.array_equal(rle_decode(rle_encode(m), len(m)), m)
        assert np.array_equal(_decode_by_hand(rle_encode(m), len(m)), m)
    with pytest.raises(ValueError):
        rle_decode("3 5", 6)


@pytest.fixture(scope="module")
def oracle(tmp_path_factory):
    root = tmp_path_factory.mktemp("sf3d")
    store = SceneStore(make_scene(root / "scene"))
    cache = oracle_cache(store, TextEncoder.load(None), noise=0.03)
    field = save_header_only_field(root / "f.ovaf", {"scene_fingerprint": store.fingerprint})
    cache.save(features_path_for(field))
    queries = [dict(q) for q in QUERIES]
    queries[1]["desc_id"] = "9b1f-desc"  # SceneFun3D descriptions carry ids; the others fall back to their index
    qfile = root / "queries.json"
    qfile.write_text(json.dumps(queries))
    return store, field, qfile, queries


def test_submission_and_ground_truth_files_rescore_to_the_reported_ap(tmp_path, oracle, capsys):
    store, field, qfile, queries = oracle
    sub, gt_dir, rep = tmp_path / "sub", tmp_path / "gt", tmp_path / "rep.json"
    rc = cli_main(["eval", str(store.path), "--field", str(field), "--queries", str(qfile), "--json", str(rep),
                   "--scenefun3d-submission", str(sub), "--scenefun3d-gt", str(gt_dir), "--visit-id", "420673"])
    assert rc == 0
    report = json.loads(rep.read_text())
    assert {"AP", "AP50", "AP25"} <= set(report) and "AP50" in capsys.readouterr().out
    n = len(store.cloud())
    pid = store.gt_part_ids()
    ids = ["0", "9b1f-desc", "2", "3", "4"]
    assert sorted(p.name for p in sub.glob("*.txt")) == sorted(f"420673_{d}.txt" for d in ids)
    assert sorted(p.name for p in gt_dir.iterdir()) == sorted(f"420673_{d}.txt" for d in ids)
    descs = []
    for q, d in zip(queries, ids):
        gt = np.loadtxt(gt_dir / f"420673_{d}.txt", dtype=np.int64)
        assert gt.shape == (n,)
        for k, t in enumerate(q["targets"]):             # instance k + 1 is the k-th target part, 0 elsewhere
            assert np.all(gt[pid == t] == k + 1)
        assert np.all(gt[~np.isin(pid, q["targets"])] == 0)
        lines = (sub / f"420673_{d}.txt").read_text().splitlines()
        assert lines
        masks, conf = [], []
        for k, line in enumerate(lines):
            path, c = line.split(" ")
            assert path == f"predicted_masks/420673_{d}_{k}.txt"
            masks.append(_decode_by_hand((sub / path).read_text(), n))
            conf.append(float(c))
        assert all(m.any() for m in masks) and conf == [round(1 / (k + 1), 6) for k in range(len(conf))]
        descs.append(Description(gt, masks, conf))
    again = average_precision(descs)
    for key in ("AP", "AP50", "AP25"):
        assert again[key] == pytest.approx(report[key], abs=1e-9)
    assert report["AP50"] > 50  # the oracle field finds most target parts as regions

    # A second write of the same visit is refused (exit 2, nothing changed) unless --force.
    before = {p.name: p.read_bytes() for p in sub.rglob("*.txt")}
    rc = cli_main(["eval", str(store.path), "--field", str(field), "--queries", str(qfile),
                   "--scenefun3d-submission", str(sub), "--visit-id", "420673"])
    err = capsys.readouterr().err
    assert rc == 2 and "--force" in err and len(err.strip().splitlines()) == 1
    assert {p.name: p.read_bytes() for p in sub.rglob("*.txt")} == before
    assert not [p for p in sub.iterdir() if p.name.startswith(".")]  # no staging folder left behind


def test_visit_id_must_be_usable_by_the_evaluator(tmp_path, oracle, capsys):
    store, field, qfile, _ = oracle
    for bad in ("a_b", "x y"):
        rc = cli_main(["eval", str(store.path), "--field", str(field), "--scenefun3d-submission", str(tmp_path / "s"),
                       "--visit-id", bad])
        err = capsys.readouterr().err
        assert rc == 2 and "--visit-id" in err and "Traceback" not in err
    rc = cli_main(["eval", str(store.path), "--scenefun3d-gt", str(tmp_path / "g")])  # not a SceneFun3D visit
    assert rc == 2 and "--visit-id" in capsys.readouterr().err
    assert not (tmp_path / "s").exists() or not any((tmp_path / "s").iterdir())


def test_benchmark_table_shows_ap_beside_miou():
    from ovaf_app.eval.benchmark_report import markdown_table

    row = {"mIoU": 61.25, "mPrec": 70.0, "mRec": 65.0, "accuracy": 0.8, "AP": 21.04, "AP50": 44.44, "AP25": 66.66}
    md = markdown_table({"scenes": [{"scene": "kitchen", "methods": {"full": row, "fusion": {**row, "AP50": 12.0}}}]})
    assert "| kitchen mIoU | kitchen AP | kitchen AP50 | kitchen AP25 |" in md
    assert "| OVA field (full) | 61.2 | 21.0 | 44.4 | 66.7 |" in md and "| 12.0 |" in md


def test_unusable_output_folder_fails_before_any_work(tmp_path, oracle, capsys):
    store, field, qfile, _ = oracle
    blocker = tmp_path / "sub"
    blocker.write_text("not a folder")
    rc = cli_main(["eval", str(store.path), "--field", str(tmp_path / "missing.ovaf"),
                   "--scenefun3d-submission", str(blocker), "--visit-id", "7"])
    err = capsys.readouterr().err
    assert rc == 2 and "not a folder" in err and len(err.strip().splitlines()) == 1  # the field is never opened
    assert blocker.read_text() == "not a folder"

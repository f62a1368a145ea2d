"""The project configuration (ovaf_app/config.py): one TOML file with a table per stage, the configuration
saved beside each field, and later stages reading it from there."""
from __future__ import annotations

import json
import math
import tomllib

import pytest

from ovaf_app.cli import main
from ovaf_app.config import ProjectConfig, saved_config_path, to_toml
from ovaf_app.errors import InputError, OvafError
from ovaf_app.perception import pipeline
from ovaf_app.query.config import QueryConfig
from ovaf_app.scene.store import SceneStore
from test_perception import build_gt_scene

PROJECT = """
[fusion]
voxel = 0.01

[label]
labeler = "annotations"
noise = 0.4
build = { target_points = 3000 }

[label.annotations]
seed = 2

[label.models]
detector = "a-model-that-is-never-loaded"

[field]
preset = "tiny"
max_steps = 4
min_steps = 4

[query]
segment_alpha = 0.5
max_regions = 2

[query.threshold]
bins = 64
"""


def test_toml_writer_round_trips_through_tomllib():
    tables = {"label": {"labeler": "annotations", "noise": 0.25, "skip": None,
                        "annotations": {"seed": 3, "noise_params": {"miss_rate": 0.1}}},
              "field": {"preset": "tiny", "symmetric": True, "lr": 5e-3, "big": 1e300, "levels": 6},
              "query": {"name": 'a "quoted" \\ tab\tand é', "list": [1, 2.5, "x"], "inf": math.inf,
                        "threshold": {"bins": 64}}}
    back = tomllib.loads(to_toml(tables, header="two\nlines"))
    want = json.loads(json.dumps(tables, default=str))
    del want["label"]["skip"]  # TOML has no null: None is left out
    want["query"]["inf"] = math.inf
    assert back == want


def test_project_file_labels_trains_and_is_saved_beside_the_field(tmp_path, monkeypatch):
    """`label --config P` and `train --config P` read their own tables of one file; train reuses the labels, writes
    FIELD.config.toml, and queries of the field answer with its [query] table."""
    scene = build_gt_scene(tmp_path / "s", n_frames=3, masks_2d=False)
    project = tmp_path / "ovaf.toml"
    project.write_text(PROJECT)
    assert main(["label", str(scene), "--config", str(project), "--quiet"]) == 0
    cached = set((scene / "cache").glob("labels-*.npz"))
    request = json.loads(pipeline.settings_path(SceneStore(scene)).read_text())
    # [label] gives the request, [label.annotations] (not [label.models]) the labeller's own settings.
    assert request == {"labeler": "annotations", "noise": 0.4, "keyframes": None,
                       "config": {"build": {"target_points": 3000}, "seed": 2}}

    def no_build(*a, **k):
        raise AssertionError("train relabelled the scene although `label` had cached its labels")

    field = tmp_path / "f.ovaf"
    with monkeypatch.context() as m:
        m.setattr(pipeline, "build_labelset", no_build)
        assert main(["train", str(scene), "--out", str(field), "--config", str(project), "--quiet"]) == 0
        saved = saved_config_path(field)
        assert saved.name == "f.config.toml" and saved.is_file()
        back = ProjectConfig.load(saved)
        assert back.field().max_steps == 4 and back.field().levels == 4  # the tiny preset under the file's steps
        assert back.query() == QueryConfig.from_mapping({"segment_alpha": 0.5, "max_regions": 2,
                                                         "threshold": {"bins": 64}})
        # The saved file reproduces the field's labels: training from it finds the same cache entry.
        assert main(["train", str(scene), "--out", str(tmp_path / "g.ovaf"), "--config", str(saved), "--quiet"]) == 0
    assert set((scene / "cache").glob("labels-*.npz")) == cached
    assert tomllib.loads(saved.read_text())["query"] == tomllib.loads((tmp_path / "g.config.toml").read_text())["query"]

    from ovaf_app.query.engine import QueryEngine

    store = SceneStore(scene)
    eng = QueryEngine(store, field)
    assert eng.config == back.query() and eng.smoothing == 0.5 and eng.max_regions == 2
    assert eng.threshold_config.bins == 64
    assert QueryEngine(store, field, QueryConfig()).max_regions == QueryConfig().max_regions  # an explicit config wins
    out = tmp_path / "q.json"
    assert main(["query", str(scene), "--field", str(field), "--text", "open the drawer", "--json", str(out)]) == 0
    assert len(json.loads(out.read_text())["results"][0].get("regions", [])) <= 2


def test_ingest_reads_fusion_and_ingest_tables_and_flags_win(tmp_path):
    from ovaf_app.config import ProjectConfig as PC

    p = PC.from_mapping({"fusion": {"voxel": 0.02, "max_depth": 4.0}, "ingest": {"stride": 2}})
    assert p.fusion().voxel == 0.02 and p.fusion().max_depth == 4.0 and p.reader().stride == 2
    assert p.fusion().min_confidence == 2  # defaults for what the file does not say
    with pytest.raises(InputError, match=r"\[fusion\]: unknown keys \['voxle'\]"):
        PC.from_mapping({"fusion": {"voxle": 0.02}}).fusion()
    with pytest.raises(InputError, match="normals"):
        PC.from_mapping({"fusion": {"normals": "magic"}}).fusion()
    with pytest.raises(InputError, match="unknown capture format"):
        PC.from_mapping({"ingest": {"format": "nope"}}).reader()


@pytest.mark.parametrize("text, needle", [
    ("[quer]\nbins = 3\n", "unknown tables ['quer']"),
    ("[query]\nmax_region = 3\n", "unknown keys ['max_region']"),
    ("[query]\nobserved_weight = 2.0\n", "observed_weight must be in 0..1"),
    ("[query.threshold]\nbinz = 3\n", "unknown threshold keys ['binz']"),
    ("[query]\ntext_rank = \"x\"\n", "text_rank must be a number, got 'x'"),
    ("[query]\nrefine_parts = 1\n", "refine_parts must be true or false"),
    ("[query.threshold]\nbins = 12.5\n", "bins must be a whole number"),
    ("[query]\nmax_regions = [", "not valid TOML"),
    ("[label.build]\nconfirm_voxels = -1.0\n", "[label.build]: build config: confirm_voxels must be a finite"),
    ("[label.build]\nconfirm_voxels = \"x\"\n", "confirm_voxels must be a number, got 'x'"),
    ("[label.build]\nhalo_sare = 0.5\n", "unknown keys ['halo_sare']"),
    ("[label]\nbuild = 3\n", "[label.build]: build config must be a table of settings, got 3"),
    ("query = 3\n", "not an ovaf project file"),
])
def test_bad_project_files_are_one_line_errors_naming_the_file(tmp_path, capsys, text, needle):
    bad = tmp_path / "bad.toml"
    bad.write_text(text)
    with pytest.raises(OvafError) as exc:
        ProjectConfig.load(bad).query()
    assert needle in str(exc.value) and "bad.toml" in str(exc.value)
    # A command gives it as one line naming the file and exits 2 before any work, whatever table is wrong.
    out = tmp_path / "scene"
    assert main(["ingest", "--synthetic", "kitchen", "--out", str(out), "--config", str(bad)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "bad.toml" in err[0] and needle in err[0] and not out.exists()


@pytest.mark.parametrize("text, needle", [
    ("[field]\nlevels = 2.5\n", "levels must be a whole number, got 2.5"),
    ("[field]\nlevels = \"6\"\n", "levels must be a number, got '6'"),
    ("[field]\nsymmetric = 1\n", "symmetric must be true or false, got 1"),
    ("[field]\nema_decay = true\n", "ema_decay must be a number, got True"),
])
def test_field_tables_are_read_by_the_query_tables_rule(tmp_path, capsys, text, needle):
    """A [field] value of the wrong type is an error, as in [query]: never truncated (2.5 levels) or parsed
    from a string."""
    from ovaf_app.field.config import FieldConfig

    bad = tmp_path / "bad.toml"
    bad.write_text(text)
    with pytest.raises(InputError) as exc:
        FieldConfig.from_file(bad)
    assert needle in str(exc.value) and "bad.toml" in str(exc.value)
    out = tmp_path / "scene"
    assert main(["ingest", "--synthetic", "kitchen", "--out", str(out), "--config", str(bad)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "bad.toml" in err[0] and needle in err[0] and not out.exists()
    good = tmp_path / "good.toml"
    good.write_text("[field]\nlevels = 5.0\nlr = 1\n")
    cfg = FieldConfig.from_file(good)
    assert cfg.levels == 5 and type(cfg.levels) is int and cfg.lr == 1.0 and type(cfg.lr) is float

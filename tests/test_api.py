"""The Python API (ovaf_app.api): the README's example runs as written, and the API answers exactly as the CLI."""
from __future__ import annotations

import json
import os
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from ovaf_app import api
from ovaf_app.cli import main as cli_main
from ovaf_app.config import ProjectConfig
from ovaf_app.errors import OvafError

ROOT = Path(__file__).resolve().parents[1]
FRIDGE = "take out some food from the refrigerator"


def readme_block(lang: str, after: str) -> str:
    """The first ```lang block after the heading `after` in the README."""
    text = (ROOT / "README.md").read_text()
    start = text.index(after)
    m = re.search(rf"```{lang}\n(.*?)```", text[start:], re.S)
    assert m, f"no {lang} block after {after!r}"
    return m.group(1)


@pytest.mark.slow
def test_readme_python_example_runs_and_writes_what_it_says(tmp_path):
    code = readme_block("python", "## Python API")
    (tmp_path / "example.py").write_text(code)
    env = {**os.environ, "OVAF_SYNTHETIC_FRAMES": "16", "OVAF_SYNTHETIC_WIDTH": "192",
           "PYTHONPATH": os.pathsep.join([str(ROOT), os.environ.get("PYTHONPATH", "")])}
    p = subprocess.run([sys.executable, "example.py"], cwd=tmp_path, env=env, capture_output=True, text=True,
                       timeout=300)
    assert p.returncode == 0, p.stderr[-2000:]
    lines = [ln for ln in p.stdout.splitlines() if "->" in ln]
    assert [ln.split(" ->")[0] for ln in lines] == [FRIDGE, "give me the sharp object"]
    targets = json.loads((tmp_path / "out" / "targets.json").read_text())
    assert [q["query"] for q in targets["queries"]] == [FRIDGE, "give me the sharp object"]
    assert all(q["targets"] for q in targets["queries"]) and targets["units"] == "metres"
    for a in ("fields/kitchen.ovaf", "fields/kitchen.features.safetensors", "fields/kitchen.config.toml",
              "out/results.json"):
        assert (tmp_path / a).is_file(), a
    assert len(list((tmp_path / "out").glob("answer-0[12]-*.region.ply"))) == 2


def test_readme_project_file_is_valid():
    project = ProjectConfig.from_mapping(__import__("tomllib").loads(readme_block("toml", "## Configuration")))
    project.validate()
    assert project.reader().stride == 2 and project.query().max_regions == 5
    assert project.label_request()["labeler"] == "models"
    assert project.labeler_settings("models")["detector"].endswith("owlv2-base-patch16-ensemble")


def test_api_answers_as_the_cli_does(tmp_path, trained_kitchen):
    scene_dir, field_path = trained_kitchen
    scene = api.open_scene(scene_dir)
    field = api.load_field(scene, field_path)
    res = field.ask(FRIDGE, "open the drawer")
    out = tmp_path / "q.json"
    assert cli_main(["query", str(scene_dir), "--field", str(field_path), "--text", FRIDGE, "--text",
                     "open the drawer", "--json", str(out)]) == 0
    cli = json.loads(out.read_text())["results"]
    for r, c in zip(res, cli, strict=True):
        assert r.query == c["query"] and r.selected.tolist() == c["point_indices"]
        assert r.threshold == pytest.approx(c["threshold"])
    top = field.ask([FRIDGE], top_k=25)[0]
    assert len(top.selected) == 25 and top.mode == "top-k"
    best = res[0].targets[0]
    assert np.allclose(best.pose[:3, :3] @ best.pose[:3, :3].T, np.eye(3), atol=1e-5)
    written = api.export(field, res[:1], tmp_path / "exp", targets=True, ply=True, glb=True)
    names = sorted(p.name for p in written)
    assert names == ["answer.glb", "answer.ply", "answer.region.ply", "results.json", "targets.json"]
    assert json.loads((tmp_path / "exp" / "results.json").read_text())["results"][0]["point_indices"] == \
        cli[0]["point_indices"]
    with pytest.raises(OvafError, match="already exists"):  # nothing is replaced without force=True
        api.export(field, res[:1], tmp_path / "exp", targets=False)
    assert api.export(field, res[1:], tmp_path / "exp", targets=False, force=True)[0].name == "results.json"

"""`ovaf batch`: many sources, per-source folders, summary, skip on rerun, failures isolated, Ray == local."""
from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from ovaf_app.batch import parse_source, plan_sources
from ovaf_app.errors import OvafError

ROOT = Path(__file__).resolve().parents[1]
TINY = {"OVAF_SYNTHETIC_FRAMES": "5", "OVAF_SYNTHETIC_WIDTH": "128"}


def batch(*args, tmp_path: Path, timeout: int = 900) -> subprocess.CompletedProcess:
    env = {**os.environ, **TINY, "OVAF_CACHE": str(tmp_path / "cache")}
    return subprocess.run([sys.executable, str(ROOT / "app.py"), "batch", *map(str, args), "--preset", "tiny",
                           "--max-steps", "30"], capture_output=True, text=True, env=env, timeout=timeout, cwd=ROOT)


def test_sources_are_parsed_and_named_uniquely(tmp_path):
    specs = plan_sources(["synthetic:kitchen:3", "synthetic:kitchen:3", "synthetic:floor:1:4",
                          str(tmp_path / "my capture.r3d")])
    assert [s["name"] for s in specs] == ["kitchen-3", "kitchen-3-2", "floor-1-4rooms", "my_capture"]
    assert specs[0]["family"] == "kitchen" and specs[0]["seed"] == 3 and specs[2]["rooms"] == 4
    assert specs[3]["kind"] == "capture"
    for bad in ("synthetic:kitchen", "synthetic:kitchen:x", "synthetic:kitchen:1:2", "synthetic::1"):
        with pytest.raises(OvafError):
            parse_source(bad)


@pytest.mark.slow
@pytest.mark.timeout(1800)  # a dozen child processes: minutes on a busy 2-core machine
def test_batch_local_then_rerun_then_ray(tmp_path):
    out = tmp_path / "local"
    proc = batch("synthetic:kitchen:0", "synthetic:lab:1", tmp_path / "missing.r3d", "--out", out, tmp_path=tmp_path)
    assert proc.returncode == 1, proc.stderr[-2000:]  # one source failed, the others still ran
    summary = json.loads((out / "summary.json").read_text())["sources"]
    by_name = {s["name"]: s for s in summary}
    assert [s["source"] for s in summary] == ["synthetic:kitchen:0", "synthetic:lab:1", str(tmp_path / "missing.r3d")]
    assert by_name["missing"]["status"] == "failed" and "ingest" in by_name["missing"]["error"]
    for name in ("kitchen-0", "lab-1"):
        s = by_name[name]
        assert s["status"] == "ok" and s["error"] is None, s
        assert s["stages"] == {"ingest": "done", "train": "done", "eval": "done"}
        assert s["points"] > 1000 and 0 <= s["mIoU"] <= 100 and s["n_queries"] > 0
        d = out / name
        for f in ("scene/scene.json", "field.ovaf", "eval.json", "log.txt"):
            assert (d / f).is_file(), f
        assert json.loads((d / "eval.json").read_text())["mIoU"] == s["mIoU"]
    md = (out / "summary.md").read_text()
    assert all(n in md for n in ("kitchen-0", "lab-1", "missing", "failed"))

    # A rerun skips every stage already done and changes no output.
    before = {n: (out / n / "field.ovaf").stat().st_mtime_ns for n in ("kitchen-0", "lab-1")}
    proc = batch("synthetic:kitchen:0", "synthetic:lab:1", "--out", out, tmp_path=tmp_path)
    assert proc.returncode == 0, proc.stderr[-2000:]
    again = json.loads((out / "summary.json").read_text())["sources"]
    assert all(s["stages"] == {"ingest": "skipped", "train": "skipped", "eval": "skipped"} for s in again)
    for s in again:  # the figures of the run that did the stages are kept
        assert s["seconds"] == by_name[s["name"]]["seconds"] and s["peak_rss_mb"] == by_name[s["name"]]["peak_rss_mb"]
    assert before == {n: (out / n / "field.ovaf").stat().st_mtime_ns for n in ("kitchen-0", "lab-1")}

    try:
        import ray  # noqa: F401
    except ImportError:
        pytest.skip("ray is not installed: the Ray half is skipped")
    rout = tmp_path / "ray"
    proc = batch("synthetic:kitchen:0", "synthetic:lab:1", "--out", rout, "--ray", "local", tmp_path=tmp_path)
    assert proc.returncode == 0, proc.stderr[-2000:]
    for name in ("kitchen-0", "lab-1"):
        assert (rout / name / "eval.json").read_bytes() == (out / name / "eval.json").read_bytes()


def test_bad_synthetic_source_is_refused(tmp_path):
    proc = subprocess.run([sys.executable, str(ROOT / "app.py"), "batch", "synthetic:kitchen", "--out",
                           str(tmp_path / "o")], capture_output=True, text=True, timeout=60, cwd=ROOT)
    assert proc.returncode == 2 and len(proc.stderr.strip().splitlines()) == 1 and "synthetic:FAMILY:SEED" in proc.stderr

"""The scale bench sections run end to end on small sizes and report their keys."""
from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]


def test_streamed_cache_is_a_valid_mapped_cache(tmp_path, one_torch_thread):
    from ovaf_app.field.features import FeatureCache, features_path_for
    from ovaf_app.query.bench_10m import build
    from ovaf_app.query.engine import QueryEngine
    from ovaf_app.scene.store import SceneStore

    scene, field = build(20_000, tmp_path)
    cache = FeatureCache.load(features_path_for(field), mmap=True)
    assert cache.num_points == 20_000 and len(cache.heads) == 4
    c = cache.heads["affordance"].coef.float()
    assert np.allclose(c.norm(dim=1).numpy(), 1.0, atol=2e-3)  # unit rows, as FeatureCache writes them
    res = QueryEngine(SceneStore(scene), field, mmap=True).run(["open the refrigerator door"])[0]
    assert len(res.selected) > 0 and np.isfinite(res.scores).all()


@pytest.mark.slow
def test_scale10m_section_reports_its_keys(tmp_path):
    env = {**os.environ, "OVAF_BENCH_10M_POINTS": "30000", "OVAF_BENCH_OUT": str(tmp_path)}
    proc = subprocess.run([sys.executable, "-m", "ovaf_app.benchmarks", "scale10m", "--quick"], capture_output=True,
                          text=True, env=env, timeout=900, cwd=ROOT)
    assert proc.returncode == 0, proc.stderr[-2000:]
    line = next(l for l in proc.stdout.splitlines() if l.startswith("OVAF_BENCH_JSON "))
    r = json.loads(line.split(" ", 1)[1])
    assert r["points_10m"] == 30000
    for k in ("query_ms_p50_10m", "query_floor_ms_10m", "engine_load_s_10m", "query_peak_rss_mb_10m"):
        assert r[k] > 0, k
    assert "gui_open_s_10m" in r or "gui_open_s_10m_skipped" in r, r

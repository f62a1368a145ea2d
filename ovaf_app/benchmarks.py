"""Benchmark sections: each stage registers a `run(quick: bool) -> dict` measured in its own process.

A fresh process per section makes each section's peak RSS its own (ru_maxrss only grows).
Run one section: `python -m ovaf_app.benchmarks SECTION [--quick]` prints its JSON.
"""
from __future__ import annotations

import importlib
import json
import resource
import sys

SECTIONS = {
    "ingest": "ovaf_app.scene.bench",
    "label": "ovaf_app.perception.bench",
    "field": "ovaf_app.field.bench",
    "query": "ovaf_app.query.bench",
    "render": "ovaf_app.render.bench",
    "gui": "ovaf_app.gui.bench",
    "label_models": "ovaf_app.perception.models_bench",
    "scale10m": "ovaf_app.query.bench_10m",
    "floor": "ovaf_app.scene.floor_bench",
}
# Sections `bench` runs only when asked (`--scale`, or by name with `--only`): at full size they take tens of
# minutes on a small machine (real-size labelling networks, a 10 M-point scene, floors of up to 8 rooms).
SCALE_SECTIONS = ("label_models", "scale10m", "floor")


def peak_rss_mb() -> float:
    """Peak resident set size of this process, MB."""
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def run_section(name: str, quick: bool = False) -> dict:
    mod = importlib.import_module(SECTIONS[name])
    return mod.run(quick=quick)


if __name__ == "__main__":
    section = sys.argv[1]
    result = run_section(section, quick="--quick" in sys.argv)
    print("OVAF_BENCH_JSON " + json.dumps(result))

"""`ovaf eval --benchmark`: the paper-style comparison on the sample scenes.

Per scene (generated into the cache folder when missing, labelled with the default simulated-perception
noise): the full field, the field variants (visual_only, affordance_only, concat, no_neighbourhood), the
training-free 2D-to-3D fusion baseline and the object-level baseline (eval/baselines.py), all through the
same QueryEngine and metrics (each field method's scores average the field with its stored observations,
query/engine.py).

The query engine's parts are ablated too: the full field without the observations ("field_only": the
trained field alone), and the full field, the field alone and the fusion baseline without the segment prior
("no_segment_prior", "field_only_no_segment_prior", "fusion_no_segment_prior"; fusion without it, and without
the engine's cut of regions to their best decoded part and its weak-region rule, is the baseline exactly as
ConceptFusion/OpenScene-style methods publish it), the full field without that cut ("no_part_cut",
query/regions.py best_part) and with every region kept ("weak_regions_kept", regions.strong_regions). The
lead over the fusion baseline is
reported four ways (FUSION_GAPS): against the baseline as published, and against it given our segment prior.

With `seeds` > 1 the full field is also trained with seeds 1..seeds-1 and the spread is reported (one
field's score moves by a few mIoU points from seed to seed on these 37-44 queries). Text ceiling
(`text_ceiling`): for how many instructions the nearest label description (Sentence-BERT cosine over the
scene's label texts) names a target part; for the others the affordance head prefers another part before any
field or baseline is involved (the visual head's object names rescue a few: "the teal bottle"). Robustness:
the full field and the fusion baseline (with and without the segment prior) against the perception noise
level.

Protocol (scene/synthetic: DEV_SEEDS, TEST_SEEDS): the tables per method are on dev layout seed 0, the
sample scene; every family is also generated, labelled, trained and scored on its test layout seeds
(run_layout_seeds: the full field, without the part cut and with weak regions kept, and the fusion
baseline with and without the segment prior), and each
scene's report gets "test_seeds" with per-seed figures, their mean and spread and the lead over the
baseline as published. Those seeds are never tuned on; `test_seeds` refuses dev seeds.

Writes benchmark.json, benchmark.md (Table-1 style), and PNG plots into the output folder. Scenes are the
shared sample scenes (pipeline.ensure_sample_scene) and fields are cached in
models/benchmark/<scene>-<preset>-<method>[-noise<x>|-seed<k>].ovaf (or CACHE/scenes, CACHE/fields with
--cache), so a rerun only evaluates.
"""
from __future__ import annotations

import time
from pathlib import Path
from typing import Any, Callable

import numpy as np

from ..errors import OvafError
from ..field.config import VARIANTS
from ..io_utils import atomic_path, write_json
from ..scene.store import SceneStore
from .metrics import evaluate

BASELINES = ("fusion", "object_level")
# Query-engine ablations: method -> (the method whose features it queries, QueryEngine arguments).
ENGINE_ABLATIONS = {"field_only": ("full", {"observed_weight": 0.0}),
                    "no_segment_prior": ("full", {"segment_alpha": 0.0}),
                    "field_only_no_segment_prior": ("full", {"observed_weight": 0.0, "segment_alpha": 0.0}),
                    "no_part_cut": ("full", {"refine_parts": False}),
                    "weak_regions_kept": ("full", {"weak_region_share": 0.0}),
                    "fusion_no_segment_prior": ("fusion", {"segment_alpha": 0.0, "refine_parts": False,
                                                           "weak_region_share": 0.0, "sibling_share": 1.0,
                                                           "text_rank": 0.0, "colour_rank": 0.0,
                                                           "cut_bleed": False, "one_part": False,
                                                           "text_keep": 0.0})}
METHODS = (VARIANTS.names() + ("field_only", "no_segment_prior", "field_only_no_segment_prior", "no_part_cut",
                               "weak_regions_kept")
           + BASELINES + ("fusion_no_segment_prior",))
# The lead over the fusion baseline, four ways: (name, method, baseline). The baseline as the issue and the
# published methods define it has no segment prior; giving it our engine's prior is the stricter comparison.
FUSION_GAPS = (
    ("full_vs_fusion", "full", "fusion_no_segment_prior"),
    ("field_alone_vs_fusion_neither_smoothed", "field_only_no_segment_prior", "fusion_no_segment_prior"),
    ("full_vs_fusion_with_segment_prior", "full", "fusion"),
    ("field_alone_vs_fusion_both_smoothed", "field_only", "fusion"),
)
CURVE_METHODS = ("full", "fusion", "fusion_no_segment_prior")  # the robustness curve's columns
MAX_SEEDS = 10
# Methods evaluated on every test layout seed, and the metrics summarised over those seeds.
TEST_METHODS = ("full", "no_part_cut", "weak_regions_kept", "fusion", "fusion_no_segment_prior")
TEST_METRICS = ("mIoU", "mPrec", "mRec", "accuracy", "target_accuracy")
NOISE_LEVELS = (0.0, 0.5, 1.0, 1.5, 2.0)
QUICK_NOISE_LEVELS = (0.0, 1.0, 2.0)
METHOD_NAMES = {
    "full": "OVA field (full)", "visual_only": "Visual emb. only", "affordance_only": "Affordance emb. only",
    "concat": "Concat fusion", "no_neighbourhood": "No neighbourhood",
    "fusion": "2D-to-3D fusion + segment prior", "object_level": "Object-level (CLIP-Fields-style)",
    "field_only": "OVA field alone (no observations)", "no_segment_prior": "OVA field, no segment prior",
    "fusion_no_segment_prior": "2D-to-3D fusion (as published)",
    "field_only_no_segment_prior": "OVA field alone, no segment prior",
    "no_part_cut": "OVA field, regions not cut to parts",
    "weak_regions_kept": "OVA field, weak regions kept",
}


def _log(msg: str, progress: bool) -> None:
    if progress:
        print(f"benchmark: {msg}", flush=True)


def ensure_scene(kind: str, cache: Path | None, progress: bool, seed: int = 0) -> SceneStore:
    """The sample scene: the shared one (pipeline.ensure_sample_scene) or one generated under cache/scenes.

    Another layout `seed` is generated once into <kind>-seed<N> beside the sample scenes (or under cache/scenes).
    """
    if seed:
        from ..pipeline import ovaf_home
        from ..scene.synthetic import generate_scene

        path = (cache / "scenes" if cache is not None else ovaf_home() / "sample_scenes") / f"{kind}-seed{int(seed)}"
        if not (path / "scene.json").is_file():
            _log(f"generating {kind} layout seed {seed}", progress)
            generate_scene(kind, path, seed=int(seed), progress=progress)
        return SceneStore(path)
    if cache is None:
        from ..pipeline import ensure_sample_scene

        return SceneStore(ensure_sample_scene(kind, progress=progress))
    path = cache / "scenes" / kind
    if not (path / "scene.json").is_file():
        from ..scene.synthetic import generate_scene

        _log(f"generating sample scene {kind}", progress)
        generate_scene(kind, path, progress=progress)
    return SceneStore(path)


def fields_dir(cache: Path | None) -> Path:
    if cache is None:
        from ..pipeline import ovaf_home

        return ovaf_home() / "models" / "benchmark"
    return cache / "fields"


def ensure_field(store: SceneStore, labels, path: Path, variant: str, preset: str, progress: bool,
                 seed: int | None = None) -> Path:
    from ..field.config import FieldConfig
    from ..pipeline import field_is_current

    config = FieldConfig.from_preset(preset).replace(variant=variant)
    if seed is not None:
        config = config.replace(seed=int(seed))
    if not field_is_current(path, store, config, labels):
        from ..field.train import train_field

        _log(f"training {path.name}", progress)
        train_field(store, labels, path, config, progress=progress)
    return path


def evaluate_engine(engine, store: SceneStore, queries: list[dict]) -> tuple[dict[str, Any], list]:
    from .scenefun3d import scene_ap

    results = engine.run([q["text"] for q in queries], keep_heads=False)
    metrics = evaluate(store, results, queries)
    metrics.update(scene_ap(store, results, queries))  # AP / AP50 / AP25 as the SceneFun3D benchmark scores them
    return metrics, results


def run_scene(kind: str, cache: Path | None, preset: str, noise_levels: tuple[float, ...], progress: bool,
              methods: tuple[str, ...] = METHODS, seeds: int = 1) -> dict[str, Any]:
    from ..perception.pipeline import ensure_labels
    from ..query.config import QueryConfig
    from ..query.engine import QueryEngine
    from .baselines import fusion_cache

    store = ensure_scene(kind, cache, progress)
    queries = store.queries()
    fields = fields_dir(cache)
    _log(f"{kind}: labels (default noise)", progress)
    labels = ensure_labels(store, progress=progress)
    out: dict[str, Any] = {"scene": kind, "points": len(store.cloud()), "queries": len(queries), "methods": {}}
    hist_example = None

    fusions: dict[bool, Any] = {}  # object_only -> baseline cache (fusion and its no-prior ablation share one)

    def engine(m: str, **options):
        if m in VARIANTS:
            fp = ensure_field(store, labels, fields / f"{kind}-{preset}-{m}.ovaf", m, preset, progress)
            return QueryEngine(store, fp, QueryConfig(**options))
        if m in ENGINE_ABLATIONS:
            base, opts = ENGINE_ABLATIONS[m]
            return engine(base, **opts)
        only = m == "object_level"
        if only not in fusions:
            fusions[only] = fusion_cache(store, labels, object_only=only)
        return QueryEngine.from_cache(store, fusions[only], QueryConfig(**options))

    for m in methods:
        t0 = time.perf_counter()
        metrics, results = evaluate_engine(engine(m), store, queries)
        metrics["seconds"] = time.perf_counter() - t0
        out["methods"][m] = metrics
        if m == "full":
            hist_example = (results[0].query, results[0].scores, results[0].threshold)
        _log(f"{kind}/{m}: mIoU {metrics['mIoU']:.1f} acc {metrics['accuracy']:.2f}", progress)
    out["text_ceiling"] = text_ceiling(store, labels, queries)
    if seeds > 1 and "full" in out["methods"]:
        out["seeds"] = seed_spread(store, labels, queries, fields, kind, preset, seeds, out["methods"]["full"], progress)
    curve = []
    for level in noise_levels:
        row: dict[str, float] = {"noise": level}
        if level == 1.0 and set(CURVE_METHODS) <= set(out["methods"]):  # the default level: already measured
            row.update({m: out["methods"][m]["mIoU"] for m in CURVE_METHODS})
            curve.append(row)
            continue
        labels_n = ensure_labels(store, noise=level, progress=progress)
        if "full" in methods:
            fp = ensure_field(store, labels_n, fields / f"{kind}-{preset}-full-noise{level:g}.ovaf", "full", preset, progress)
            row["full"] = evaluate_engine(QueryEngine(store, fp), store, queries)[0]["mIoU"]
        fused = fusion_cache(store, labels_n)
        for m in ("fusion", "fusion_no_segment_prior"):
            options = ENGINE_ABLATIONS[m][1] if m in ENGINE_ABLATIONS else {}
            row[m] = evaluate_engine(QueryEngine.from_cache(store, fused, QueryConfig(**options)), store, queries)[0]["mIoU"]
        curve.append(row)
        _log(f"{kind}: noise {level:g}: " + ", ".join(f"{k} {v:.1f}" for k, v in row.items() if k != "noise"), progress)
    out["noise_curve"] = curve
    out["_hist"] = hist_example
    return out


def text_ceiling(store: SceneStore, labels, queries: list[dict]) -> dict[str, Any]:
    """Per instruction: is its nearest label description among the scene's real parts one of its targets?

    Only label texts naming an (object, part) of the ground truth compete: texts of absent objects (wrong names,
    spurious boxes) land on few, scattered points and rarely take a selection.
    """
    from ..perception.text import TextEncoder

    info = labels.meta.get("aff_info") or []
    named = [(i.get("object"), i.get("part")) for i in info]
    parts = {int(p["id"]): (str(p["object"]), str(p["part"])) for p in store.gt_parts()}
    real = set(parts.values())
    present = [i for i, n in enumerate(named) if n in real]
    rows = []
    if present and queries:
        emb = np.asarray(labels.aff_emb, np.float32)[present]
        emb = emb / np.maximum(np.linalg.norm(emb, axis=1, keepdims=True), 1e-12)
        sims = TextEncoder.load(labels.meta.get("text_encoder")).encode([q["text"] for q in queries]) @ emb.T
        for q, row in zip(queries, sims):
            best = present[int(np.argmax(row))]
            wanted = {parts[t] for t in q.get("targets", []) if t in parts}
            rows.append({"query": q["text"], "nearest": "/".join(map(str, named[best])),
                         "cosine": float(row.max()), "names_target": named[best] in wanted})
    return {"queries": rows, "names_target": sum(r["names_target"] for r in rows), "n": len(rows)}


def seed_spread(store: SceneStore, labels, queries: list[dict], fields: Path, kind: str, preset: str, seeds: int,
                seed0: dict[str, Any], progress: bool) -> dict[str, Any]:
    """The full field's mIoU / accuracy for seeds 0..seeds-1 (seed 0 = the `full` row), with mean and std."""
    from ..query.engine import QueryEngine

    miou, acc = [float(seed0["mIoU"])], [float(seed0["accuracy"])]
    for k in range(1, seeds):
        fp = ensure_field(store, labels, fields / f"{kind}-{preset}-full-seed{k}.ovaf", "full", preset, progress, seed=k)
        m = evaluate_engine(QueryEngine(store, fp), store, queries)[0]
        miou.append(float(m["mIoU"]))
        acc.append(float(m["accuracy"]))
        _log(f"{kind}/full seed {k}: mIoU {m['mIoU']:.1f} acc {m['accuracy']:.2f}", progress)
    return {"seeds": list(range(seeds)), "mIoU": miou, "accuracy": acc,
            "mIoU_mean": float(np.mean(miou)), "mIoU_std": float(np.std(miou)),
            "accuracy_mean": float(np.mean(acc)), "accuracy_std": float(np.std(acc))}


def _mean_std(values: list[float]) -> dict[str, float]:
    return {"mean": float(np.mean(values)), "std": float(np.std(values))} if values else {"mean": 0.0, "std": 0.0}


def summarise_layout_seeds(rows: list[dict[str, Any]]) -> dict[str, Any]:
    """Mean and spread over layout seeds of each method's mIoU / accuracy / grasp-target accuracy.

    rows: [{"seed", "methods": {method: metrics}}] (metrics as eval.metrics.evaluate gives them). Returns
    {"seeds", "per_seed": rows, "summary": {method: {"mIoU_mean", "mIoU_std", "accuracy_mean", ...}},
    "lead_over_fusion": {"mean", "std", "per_seed"}} (full minus the fusion baseline as published, per seed).
    """
    summary: dict[str, dict[str, float]] = {}
    methods = list(dict.fromkeys(m for r in rows for m in r["methods"]))
    for m in methods:
        got = [r["methods"][m] for r in rows if m in r["methods"]]
        entry: dict[str, float] = {"n": len(got)}
        for key in TEST_METRICS:
            vals = [float(g[key]) for g in got if key in g]
            if vals:
                ms = _mean_std(vals)
                entry[f"{key}_mean"], entry[f"{key}_std"] = ms["mean"], ms["std"]
        summary[m] = entry
    lead = [r["methods"]["full"]["mIoU"] - r["methods"]["fusion_no_segment_prior"]["mIoU"] for r in rows
            if {"full", "fusion_no_segment_prior"} <= set(r["methods"])]
    return {"seeds": [int(r["seed"]) for r in rows], "per_seed": rows, "summary": summary,
            "lead_over_fusion": {**_mean_std(lead), "per_seed": lead}}


def run_layout_seeds(kind: str, cache: Path | None, preset: str, seeds: tuple[int, ...], progress: bool,
                     methods: tuple[str, ...] = TEST_METHODS,
                     scene_fn: Callable[[str, int], SceneStore] | None = None) -> dict[str, Any]:
    """Generate, label, train and evaluate layout `seeds` of a family (TEST_METHODS), then summarise them.

    scene_fn(kind, seed) -> SceneStore overrides where the scenes come from (default: ensure_scene).
    Fields are cached as <kind>-seed<N>-<preset>-full.ovaf in the benchmark's field folder.
    """
    from ..perception.pipeline import ensure_labels
    from ..query.config import QueryConfig
    from ..query.engine import QueryEngine
    from .baselines import fusion_cache

    fields = fields_dir(cache)
    rows = []
    for seed in seeds:
        store = scene_fn(kind, seed) if scene_fn else ensure_scene(kind, cache, progress, seed=seed)
        queries = store.queries()
        labels = ensure_labels(store, progress=progress)
        fused = None
        row: dict[str, Any] = {"seed": int(seed), "scene": store.name, "queries": len(queries), "methods": {}}
        for m in methods:
            base, opts = ENGINE_ABLATIONS.get(m, (m, {}))
            if base in VARIANTS:
                fp = ensure_field(store, labels, fields / f"{kind}-seed{seed}-{preset}-{base}.ovaf", base, preset,
                                  progress)
                eng = QueryEngine(store, fp, QueryConfig(**opts))
            else:
                fused = fused if fused is not None else fusion_cache(store, labels)
                eng = QueryEngine.from_cache(store, fused, QueryConfig(**opts))
            metrics = evaluate_engine(eng, store, queries)[0]
            row["methods"][m] = {k: metrics[k] for k in ("mIoU", "mPrec", "mRec", "accuracy", "target_accuracy",
                                                         "n_queries") if k in metrics}
            _log(f"{kind} seed {seed}/{m}: mIoU {metrics['mIoU']:.1f} acc {metrics['accuracy']:.2f}", progress)
        rows.append(row)
    return summarise_layout_seeds(rows)


def run_benchmark(out: str | Path, scenes: tuple[str, ...] = ("kitchen", "lab"), cache: str | Path | None = None,
                  preset: str = "default", quick: bool = False, progress: bool = True,
                  run_scene_fn: Callable[..., dict] = run_scene, seeds: int = 1,
                  test_seeds: tuple[int, ...] | None = None,
                  run_seeds_fn: Callable[..., dict] = run_layout_seeds) -> dict[str, Any]:
    """Run everything, write benchmark.json / benchmark.md / PNGs into `out`; returns the report.

    test_seeds: layout seeds reported beside the dev figures (default scene.synthetic.TEST_SEEDS; () skips
    them); each scene's report gets "test_seeds" (run_layout_seeds). Dev seeds are refused here.
    """
    from .benchmark_report import fusion_gaps, markdown_table, plots

    from ..scene.synthetic import DEV_SEEDS, TEST_SEEDS

    if not 1 <= int(seeds) <= MAX_SEEDS:
        raise OvafError(f"--seeds must be in 1..{MAX_SEEDS} (got {seeds})")
    test_seeds = tuple(TEST_SEEDS if test_seeds is None else (int(t) for t in test_seeds))
    tuned = sorted(set(test_seeds) & set(DEV_SEEDS))
    if tuned:
        raise OvafError(f"--test-seeds: {', '.join(map(str, tuned))} are dev seeds (tuned on: {DEV_SEEDS})")
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    cache = Path(cache) if cache else None
    levels = QUICK_NOISE_LEVELS if quick else NOISE_LEVELS
    report: dict[str, Any] = {"preset": preset, "quick": quick, "seeds": int(seeds), "scenes": [],
                              "dev_seeds": list(DEV_SEEDS), "test_seeds": list(test_seeds)}
    for kind in scenes:
        scene = run_scene_fn(kind, cache, preset, levels, progress, seeds=int(seeds))
        if test_seeds:
            scene["test_seeds"] = run_seeds_fn(kind, cache, preset, test_seeds, progress)
        report["scenes"].append(scene)
    written = plots(report, out)
    for s in report["scenes"]:
        s.pop("_hist", None)
        s["fusion_gaps"] = fusion_gaps(s)
    report["plots"] = [p.name for p in written]
    write_json(out / "benchmark.json", report)
    with atomic_path(out / "benchmark.md") as tmp:
        tmp.write_text(markdown_table(report))
    return report


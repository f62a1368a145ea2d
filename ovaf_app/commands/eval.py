"""`ovaf eval`: score a field against a scene's ground truth, or run the benchmark on the sample scenes.

  ovaf eval SCENE --field FIELD [--queries FILE] [--json OUT]   per-query IoU/precision/recall, mIoU etc.
  ovaf eval --benchmark [--scenes kitchen,lab] [--out DIR] [--seeds N] [--test-seeds 100,101,102]
                                                                  Table-1 style comparison, plots, JSON
  ovaf eval SCENE --field FIELD --scenefun3d-submission DIR [--visit-id ID]   SceneFun3D benchmark submission
  ovaf eval SCENE --scenefun3d-gt DIR [--visit-id ID]    its ground-truth files (eval/scenefun3d.py)
"""
from __future__ import annotations

import argparse
from pathlib import Path

from ..errors import InputError, OvafError


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("scene", nargs="?", help="scene folder with ground truth (labels.json + part_ids.npy)")
    p.add_argument("--field", help="trained field (.ovaf) of the scene")
    p.add_argument("--config", metavar="FILE.toml", help="project file whose [query] table sets the engine "
                   "(default: the one saved beside the field, FIELD.config.toml)")
    p.add_argument("--queries", metavar="FILE", help="queries JSON like the scene's queries.json (default: that file)")
    p.add_argument("--json", metavar="OUT", help="write the metrics as JSON")
    p.add_argument("--report", metavar="OUT.html", help="write a self-contained HTML page: per query its picture, "
                        "histogram, regions, IoU and hit/miss; a summary table; the scene's overview")
    g = p.add_mutually_exclusive_group()
    g.add_argument("--threshold", type=float, help="manual similarity threshold (default: histogram peak)")
    g.add_argument("--top-k", type=int, metavar="N", help="select the N best-scoring points instead")
    p.add_argument("--benchmark", action="store_true", help="run baselines and ablations on the sample scenes")
    p.add_argument("--scenes", default="kitchen,lab", help="benchmark scenes, comma-separated (default kitchen,lab)")
    p.add_argument("--out", default="out/benchmark", help="benchmark output folder (default out/benchmark)")
    p.add_argument("--cache", help="folder for generated scenes and trained fields (default: sample_scenes/ and models/benchmark/)")
    p.add_argument("--preset", help="field preset for the benchmark (default 'default'; 'fast' with --quick)")
    p.add_argument("--quick", action="store_true", help="benchmark with fewer noise levels and the fast preset")
    p.add_argument("--seeds", type=int, default=1, metavar="N",
                   help="benchmark: also train the full field with seeds 1..N-1 and report the spread (default 1)")
    p.add_argument("--test-seeds", metavar="LIST",
                   help="benchmark: layout seeds reported beside the dev figures, comma-separated, or 'none' "
                        "(default: scene.synthetic.TEST_SEEDS, never tuned on)")
    p.add_argument("--force", action="store_true", help="overwrite an existing --json file")
    p.add_argument("--scenefun3d-submission", metavar="DIR",
                   help="also write the answers as a SceneFun3D affordance-grounding submission into DIR")
    p.add_argument("--scenefun3d-gt", metavar="DIR", help="write the scene's SceneFun3D ground-truth files into DIR")
    p.add_argument("--visit-id", metavar="ID", help="visit id naming the SceneFun3D files (default: the scene's own)")


def _benchmark(args: argparse.Namespace) -> int:
    from ..eval.benchmark import run_benchmark
    from ..io_checks import check_name

    check_name(Path(args.out) / "benchmark.json")

    from ..scene.synthetic import KINDS

    scenes = tuple(s.strip() for s in args.scenes.split(",") if s.strip())
    bad = [s for s in scenes if s not in KINDS]
    if not scenes or bad:
        raise OvafError(f"--scenes: unknown sample scene(s) {', '.join(bad) or '(none)'} (known: {', '.join(KINDS)})")
    test_seeds = None
    if args.test_seeds is not None:
        raw = [t.strip() for t in args.test_seeds.split(",") if t.strip()]
        try:
            test_seeds = () if raw == ["none"] else tuple(int(t) for t in raw)
        except ValueError:
            raise OvafError(f"--test-seeds: expected comma-separated integers or 'none' (got {args.test_seeds!r})") from None
    report = run_benchmark(args.out, scenes, cache=args.cache, preset=args.preset or ("fast" if args.quick else "default"),
                           quick=args.quick, seeds=args.seeds, test_seeds=test_seeds)
    print((Path(args.out) / "benchmark.md").read_text())
    print(f"wrote {Path(args.out) / 'benchmark.json'}, benchmark.md and {len(report['plots'])} plots")
    return 0


def _scenefun3d_gt(args: argparse.Namespace, store, queries: list, visit: str) -> None:
    from ..eval.scenefun3d import write_ground_truth

    files = write_ground_truth(store, queries, args.scenefun3d_gt, visit, force=args.force)
    print(f"wrote {len(files)} SceneFun3D ground-truth files into {args.scenefun3d_gt}")


def run(args: argparse.Namespace) -> int:
    if args.benchmark:
        return _benchmark(args)
    sf3d = args.scenefun3d_submission or args.scenefun3d_gt
    if not args.scene or not (args.field or args.scenefun3d_gt):
        raise OvafError("give SCENE and --field FIELD (or --benchmark)")
    from ..field.features import features_path_for
    from ..io_utils import write_json
    from ..io_checks import check_apart, check_writable
    from ..scene.store import SceneStore

    if args.json:
        check_writable(args.json, args.force)
        check_apart([args.json], [args.scene, args.queries,
                                   *((args.field, features_path_for(args.field)) if args.field else ())])
    if args.scenefun3d_submission and args.scenefun3d_gt and \
            Path(args.scenefun3d_submission).resolve() == Path(args.scenefun3d_gt).resolve():
        raise OvafError("--scenefun3d-submission and --scenefun3d-gt must be different folders")
    if args.report:
        import os

        if Path(args.report).suffix.lower() not in (".html", ".htm"):
            raise OvafError(f"{args.report}: --report must be an .html file")
        check_writable(args.report, args.force)
        os.environ.setdefault("EGL_PLATFORM", "surfaceless")  # before open3d is imported
        from ..render import offscreen

        offscreen.start_probe()  # overlaps the EGL probe with loading and querying
    store = SceneStore(args.scene)
    if not store.has_ground_truth and not args.scenefun3d_submission:
        raise OvafError(f"{store.path}: scene has no ground truth (labels.json + part_ids.npy) to evaluate against")
    queries = store.queries(args.queries)
    if not queries:
        raise OvafError(f"{args.queries or store.path / 'queries.json'}: no queries")
    import numpy as np

    if store.has_ground_truth:
        present = np.unique(store.gt_part_ids())
        if not any(np.isin(q["targets"], present).any() for q in queries):  # an eval that would score nothing
            raise InputError(args.queries or store.path / "queries.json",
                             f"none of its {len(queries)} queries has a target part with points in "
                             f"{store.path / 'part_ids.npy'}: nothing to score")
    visit = None
    if sf3d:
        from ..eval.scenefun3d import check_out_dir, check_visit_id

        visit = check_visit_id(args.visit_id, store)
        for out in (args.scenefun3d_submission, args.scenefun3d_gt):
            if out:
                check_out_dir(out, visit, args.force)  # before any work
    if args.scenefun3d_gt:
        _scenefun3d_gt(args, store, queries, visit)
        if not args.field:
            return 0

    from ..eval.metrics import evaluate
    from ..config import query_config_for
    from ..query.engine import QueryEngine

    engine = QueryEngine(store, Path(args.field), query_config_for(args.field, args.config))
    results = engine.run([q["text"] for q in queries], threshold=args.threshold, top_k=args.top_k, keep_heads=False)
    if args.scenefun3d_submission:
        from ..eval.scenefun3d import write_submission

        files = write_submission(store, results, queries, args.scenefun3d_submission, visit, force=args.force)
        print(f"wrote a SceneFun3D submission of {len(files)} descriptions into {args.scenefun3d_submission}")
        if not store.has_ground_truth:
            return 0
    from ..eval.scenefun3d import scene_ap

    report = evaluate(store, results, queries)
    report.update(scene_ap(store, results, queries))
    for q in report["queries"]:
        grasp = "on part " if q["target_hit"] else "off part"
        print(f"{'ok ' if q['correct'] else 'bad'} IoU {100 * q['iou']:5.1f}  P {100 * q['precision']:5.1f}  "
              f"R {100 * q['recall']:5.1f}  target {grasp}  {q['query']}")
    print(f"{store.name}: mIoU {report['mIoU']:.1f}  mPrec {report['mPrec']:.1f}  mRec {report['mRec']:.1f}  "
          f"accuracy {report['accuracy']:.2f}  targets on part {report['target_accuracy']:.2f}  "
          f"AP {report['AP']:.1f}  AP50 {report['AP50']:.1f}  AP25 {report['AP25']:.1f}  "
          f"({report['n_queries']} queries)")
    if args.json:
        write_json(args.json, report, replace=args.force)
    if args.report:
        from ..render.report import write_report

        print(f"wrote {write_report(args.report, store, results, truth=report['queries'], summary=report, force=True)}")
    return 0

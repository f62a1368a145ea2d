"""`ovaf query`: answer instructions on a scene with its trained field: regions, grasp targets, exports.

Output naming with several --text: each per-query file (PLY, mask, glTF) becomes OUT-NN-<slug>.ext (NN = 1-based
query number, slug = the query in lower-case words); with one --text it is OUT itself. Every --ply OUT also
writes OUT.region.ply (the selected points alone). JSON/target/GraspNet files hold all queries.
All output paths are checked before anything is computed or written; existing files need --force.
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

from ..errors import OvafError


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("scene", help="scene folder (from `ovaf ingest`)")
    p.add_argument("--field", required=True, help="trained field (.ovaf; its feature cache lies beside it)")
    p.add_argument("--config", metavar="FILE.toml", help="project file whose [query] table sets the engine "
                   "(default: the one saved beside the field, FIELD.config.toml)")
    p.add_argument("--text", action="append", required=True, metavar="TEXT",
                   help="instruction, e.g. \"open the fridge\" (repeat for several; processed as a batch)")
    g = p.add_mutually_exclusive_group()
    g.add_argument("--threshold", type=float, help="manual similarity threshold (default: histogram peak)")
    g.add_argument("--top-k", type=int, metavar="N", help="select the N best-scoring points instead")
    p.add_argument("--json", metavar="OUT", help="write results JSON (indices into the scene's cloud.ply)")
    p.add_argument("--ply", metavar="OUT", help="write the cloud with score/highlight/region properties and OUT.region.ply (the selection "
                        "alone); with several --text one pair per query, named OUT-NN-<query words>.ply")
    p.add_argument("--targets", metavar="OUT", help="write grasp targets JSON (poses, axis convention)")
    p.add_argument("--mask", metavar="OUT", help="write SceneFun3D-style mask text (selected point indices, one per line; per query as --ply)")
    p.add_argument("--graspnet", metavar="OUT", help="write GraspNet 17-column grasp array (.npy)")
    p.add_argument("--rerun", metavar="FILE.rrd", help="log cloud, scores, regions and targets to a Rerun file")
    p.add_argument("--rerun-connect", metavar="ADDR", help="also stream them to a running Rerun viewer "
                        "(PORT, HOST:PORT or rerun+http://HOST:PORT/proxy)")
    p.add_argument("--glb", metavar="OUT.glb", help="write a glTF scene: the cloud as rendered, the selected region "
                        "and a gripper at each target (per query as --ply)")
    p.add_argument("--ros2-bag", metavar="DIR", help="write a rosbag2 folder (MCAP): per query /ovaf/query, "
                        "/ovaf/grasp_targets (PoseArray, best first), /ovaf/region (PointCloud2 x y z score)")
    p.add_argument("--frame-id", default="world", help="header.frame_id of the ROS 2 messages (default: world, the "
                        "scene's cloud frame)")
    p.add_argument("--force", action="store_true", help="overwrite existing output files")


def _outputs(args: argparse.Namespace, texts: list[str]) -> list[Path]:
    from ..query.export import per_query_path, region_only_path

    paths = [Path(x) for x in (args.json, args.targets, args.graspnet, args.rerun, args.ros2_bag) if x]
    for i, t in enumerate(texts):
        if args.ply:
            ply = per_query_path(args.ply, i, t, len(texts))
            paths += [ply, region_only_path(ply)]
        if args.mask:
            paths.append(per_query_path(args.mask, i, t, len(texts)))
        if args.glb:
            paths.append(per_query_path(args.glb, i, t, len(texts)))
    return paths


def run(args: argparse.Namespace) -> int:
    from ..field.features import features_path_for
    from ..io_utils import staged_outputs
    from ..io_checks import check_apart, check_writable
    from ..query.engine import validate_texts
    from ..scene.store import SceneStore

    texts = validate_texts(args.text)
    if args.top_k is not None and args.top_k < 1:
        raise OvafError(f"--top-k must be >= 1, got {args.top_k}")
    if args.glb and Path(args.glb).suffix.lower() != ".glb":
        raise OvafError(f"{args.glb}: --glb must be a .glb file")
    if args.rerun_connect:
        from ..rerun_tree import connect_url

        connect_url(args.rerun_connect)
    outs = _outputs(args, texts)
    if len({p.resolve() for p in outs}) != len(outs):
        raise OvafError("two outputs would write the same file; give distinct paths")
    for p in outs:
        if args.ros2_bag and p == Path(args.ros2_bag):
            from ..query.ros2 import check_bag_path, check_frame_id

            check_frame_id(args.frame_id)
            check_bag_path(p, args.force)
        else:
            check_writable(p, args.force)
    check_apart(outs, [args.scene, args.field, features_path_for(args.field)])
    store = SceneStore(args.scene)

    from ..query import export
    from ..config import query_config_for
    from ..query.engine import QueryEngine

    engine = QueryEngine(store, Path(args.field), query_config_for(args.field, args.config))
    results = engine.run(texts, threshold=args.threshold, top_k=args.top_k)
    for i, res in enumerate(results):
        best = res.targets[0] if res.targets else None
        where = (f"best target {best.affordance or '?'} ({best.scenefun3d_label}) at "
                 f"({best.position[0]:.3f}, {best.position[1]:.3f}, {best.position[2]:.3f}) width {best.width:.3f} m"
                 if best else "no region")
        print(f"[{i + 1}] {res.query!r}: threshold {res.threshold:.3f} ({res.mode}), {len(res.selected)} points, "
              f"{len(res.regions)} regions; {where}; {res.timing_ms.get('total', 0):.1f} ms")
    # Everything is computed: each output is written to its own staging file, then all are renamed into place
    # (io_utils.staged_outputs), so a failure in any writer leaves none of the requested outputs behind.
    files = [p for p in outs if not (args.ros2_bag and p == Path(args.ros2_bag))]
    with staged_outputs(files, replace=args.force) as staged_paths:
        staged = dict(zip(files, staged_paths))

        def stage(final: str | Path) -> Path:
            return staged[Path(final)]

        if args.json:
            export.write_results_json(stage(args.json), results, force=True)
        if args.targets:
            export.write_targets_json(stage(args.targets), results, store, force=True)
        if args.graspnet:
            export.write_graspnet_npy(stage(args.graspnet), results, force=True)
        for i, res in enumerate(results):
            if args.ply:
                ply = export.per_query_path(args.ply, i, res.query, len(results))
                export.write_region_ply(stage(ply), store, res, force=True)
                export.write_region_only_ply(stage(export.region_only_path(ply)), store, res, force=True)
            if args.mask:
                export.write_scenefun3d_mask(stage(export.per_query_path(args.mask, i, res.query, len(results))), res,
                                             force=True)
            if args.glb:
                from ..query.gltf import write_glb

                write_glb(stage(export.per_query_path(args.glb, i, res.query, len(results))), store, res, force=True)
        if args.rerun or args.rerun_connect:
            from ..query.rerun_log import log_results

            log_results(stage(args.rerun) if args.rerun else None, store, results, force=True,
                        connect=args.rerun_connect)
        if args.ros2_bag:  # a folder, written last and moved into place by its own writer
            from ..query.ros2 import write_ros2_bag

            write_ros2_bag(args.ros2_bag, store, results, frame_id=args.frame_id, force=args.force)
    sys.stdout.flush()
    return 0

"""`ovaf batch SRC... --out DIR [--ray auto|local|ADDRESS]`: ingest, train and evaluate many captures.

Per source DIR/NAME/ holds scene/, field.ovaf (+ its feature cache), eval.json (scenes with ground truth) and
log.txt; DIR/summary.json and DIR/summary.md list every source with its status and figures. Stages already
done are skipped on a rerun; a failing source does not stop the others (exit code 1 if any failed).
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

from ..errors import OvafError


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("sources", nargs="+", metavar="SRC",
                   help="capture path, or synthetic:FAMILY:SEED (synthetic:floor:SEED:ROOMS for a floor)")
    p.add_argument("--out", required=True, metavar="DIR", help="output folder (one subfolder per source)")
    p.add_argument("--ray", metavar="auto|local|ADDRESS", nargs="?", const="auto", default=None,
                   help="run the sources as Ray tasks: a local instance, the running cluster, or a cluster address")
    p.add_argument("--jobs", type=int, default=1, help="local runs: sources processed at once (default 1)")
    p.add_argument("--stage-threads", type=int, default=1, metavar="N",
                   help="torch threads of each stage, and CPUs a Ray task reserves (default 1)")
    p.add_argument("--memory-gb", type=float, default=None,
                   help="Ray: memory each task reserves (default: estimated from the source)")
    p.add_argument("--preset", help="field preset for train (default: train's)")
    p.add_argument("--max-steps", type=int, help="override the number of training steps")
    p.add_argument("--keyframes", choices=("auto", "all"), help="frames to label (default: label's)")
    p.add_argument("--voxel", type=float, help="ingest: fusion voxel of capture sources (metres)")
    p.add_argument("--stride", type=int, help="ingest: every N-th frame of capture sources")
    p.add_argument("--max-frames", type=int, help="ingest: at most N frames of capture sources")


def run(args: argparse.Namespace) -> int:
    from ..batch import BatchOptions, plan_sources, run_local, run_ray, write_summary
    from ..io_checks import check_name

    if args.jobs < 1 or args.stage_threads < 1:
        raise OvafError("--jobs and --stage-threads must be >= 1")
    if args.memory_gb is not None and not args.memory_gb > 0:
        raise OvafError("--memory-gb must be > 0")
    out = Path(args.out)
    if out.exists() and not out.is_dir():
        raise OvafError(f"{out}: exists and is not a folder")
    check_name(out / "summary.json")
    specs = plan_sources(args.sources)
    opts = BatchOptions(preset=args.preset, max_steps=args.max_steps, threads=args.stage_threads,
                        keyframes=args.keyframes, voxel=args.voxel, stride=args.stride, max_frames=args.max_frames,
                        memory_gb=args.memory_gb)
    out.mkdir(parents=True, exist_ok=True)

    def done(r: dict) -> None:
        tail = "" if r["status"] == "ok" else f": {r.get('error')}"
        print(f"batch: {r['name']} {r['status']}{tail}", file=sys.stderr, flush=True)

    if args.ray is not None:
        results = run_ray(specs, out, opts, args.ray, on_done=done)
    else:
        results = run_local(specs, out, opts, jobs=args.jobs, on_done=done)
    write_summary(out, results)
    ok = sum(r["status"] == "ok" for r in results)
    print(f"batch: {ok} of {len(results)} sources ok -> {out / 'summary.json'}, {out / 'summary.md'}")
    return 0 if ok == len(results) else 1

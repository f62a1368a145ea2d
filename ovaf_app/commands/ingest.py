"""`ovaf ingest`: a capture (Record3D, ScanNet, 7-Scenes, SceneFun3D) or a synthetic scene -> scene folder."""
from __future__ import annotations

import argparse
import logging
import sys
from pathlib import Path

from ..errors import OvafError
from ..scene.readers import READERS

FORMATS = ("auto", *READERS.names())


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("src", nargs="?", help="capture file or folder")
    p.add_argument("--out", required=True, help="scene folder to write")
    p.add_argument("--config", metavar="FILE.toml", help="project config: its [ingest] and [fusion] tables "
                   "(the flags below win over them)")
    p.add_argument("--format", choices=FORMATS, default=None,
                   help="capture format (default: detected; " + "; ".join(f"{n}: {READERS.help(n)}" for n in READERS) + ")")
    p.add_argument("--synthetic", choices=("kitchen", "lab", "home", "floor"),
                   help="generate a synthetic sample scene instead")
    p.add_argument("--rooms", type=int, default=2, help="rooms of a synthetic floor (default 2)")
    p.add_argument("--seed", type=int, default=0, help="layout seed of the synthetic scene")
    p.add_argument("--voxel", type=float, default=None, help="fusion voxel size in metres (default 0.01)")
    p.add_argument("--stride", type=int, default=None, help="use every N-th frame (default 1)")
    p.add_argument("--max-frames", type=int, default=None)
    p.add_argument("--max-depth", type=float, default=None, help="drop depth beyond this (metres, default 5)")
    p.add_argument("--min-confidence", type=int, default=None, choices=(0, 1, 2),
                   help="Record3D confidence to keep (default 2)")
    p.add_argument("--force", action="store_true", help="replace an existing scene folder")


def run(args: argparse.Namespace) -> int:
    # Warnings (e.g. skipped corrupt frames) print as single "ovaf: warning: ..." lines, not tracebacks.
    logging.basicConfig(level=logging.WARNING, format="ovaf: warning: %(message)s")
    out = Path(args.out)
    from ..io_checks import check_apart, check_output_folder

    # The capture read is never written; --force replaces only a scene folder.
    if args.src and not args.synthetic:
        check_apart([out], [args.src, args.config])
    check_output_folder(out, args.force, marker="scene.json")
    from ..config import ProjectConfig

    project = ProjectConfig.load(args.config) if args.config else ProjectConfig.from_mapping({})
    flags = {"voxel": args.voxel, "max_depth": args.max_depth, "min_confidence": args.min_confidence}
    project.tables["fusion"].update({k: v for k, v in flags.items() if v is not None})
    flags = {"format": args.format, "stride": args.stride, "max_frames": args.max_frames}
    project.tables["ingest"].update({k: v for k, v in flags.items() if v is not None})
    fz, rd = project.tables["fusion"], project.tables["ingest"]
    # `not x > 0` (rather than x <= 0) also refuses NaN; --max-depth inf means no limit.
    voxel, stride, max_frames = fz.get("voxel", 0.01), rd.get("stride", 1), rd.get("max_frames")
    if not (0 < voxel < float("inf")) or stride < 1 or (max_frames is not None and max_frames < 1):
        raise OvafError("--voxel must be a finite number > 0, --stride >= 1 and --max-frames >= 1")
    if not fz.get("max_depth", 5.0) > 0:
        raise OvafError(f"--max-depth must be > 0 metres, got {fz['max_depth']}")
    fusion, reader = project.fusion(), project.reader()
    if args.synthetic == "floor":
        from ..scene.synthetic.floor import generate_floor

        generate_floor(out, rooms=args.rooms, seed=args.seed, fusion=fusion)
    elif args.synthetic:
        from ..scene.synthetic import generate_scene

        generate_scene(args.synthetic, out, seed=args.seed, fusion=fusion, overwrite=args.force)
    else:
        if not args.src:
            raise OvafError("ingest needs SRC (a capture) or --synthetic kitchen|lab|home|floor")
        from ..scene.readers import ingest_capture

        ingest_capture(Path(args.src), out, fmt=reader.format, fusion=fusion, stride=reader.stride,
                       max_frames=reader.max_frames, progress=sys.stderr.isatty(), overwrite=args.force)
    from ..scene.store import SceneStore

    s = SceneStore(out)
    print(f"scene {s.name}: {len(s)} frames, {len(s.cloud())} points -> {out}")
    return 0

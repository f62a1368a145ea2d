"""`ovaf render`: render a scene, and optionally a query's answer, to PNG headlessly (Open3D over EGL)."""
from __future__ import annotations

import argparse
import os
import time
from pathlib import Path

from ..errors import OvafError
from ..render.colors import COLOR_MODES
from ..render.geometry import TARGET_STYLES


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("scene", help="scene folder (from `ovaf ingest`)")
    p.add_argument("--field", help="trained field (.ovaf); needed with --text")
    p.add_argument("--text", help="instruction whose answer is highlighted, e.g. \"open the drawer\"")
    p.add_argument("--out", required=True, metavar="OUT.png", help="PNG to write")
    p.add_argument("--width", type=int, default=1280)
    p.add_argument("--height", type=int, default=720)
    p.add_argument("--view", default="auto",
                   help="auto (frames the answer, from the side the cameras saw), front, top, or a frame name/id")
    p.add_argument("--color", choices=COLOR_MODES.names(), default=None,
                   help="point colours (default: highlight with --text, else rgb)")
    p.add_argument("--targets", choices=TARGET_STYLES.names(), default="gripper",
                   help="grasp-target glyphs (default: a two-finger gripper to scale)")
    p.add_argument("--layout", choices=("inset", "single"), default="inset",
                   help="inset (default): with --text and --view auto, the room's overview with the answer framed and "
                        "labelled, and a close-up inset; single: the view alone")
    p.add_argument("--threshold", type=float, help="manual similarity threshold (default: histogram peak)")
    p.add_argument("--config", metavar="FILE.toml", help="project file whose [query] table sets the engine "
                   "(default: the one saved beside the field, FIELD.config.toml)")
    p.add_argument("--point-size", type=float, help="point size in pixels (default: from the image height)")
    p.add_argument("--no-legend", action="store_true", help="omit the legend")
    p.add_argument("--rerun", metavar="FILE.rrd", help="also log cloud, scores, regions and targets to a Rerun file")
    p.add_argument("--rerun-connect", metavar="ADDR", help="also stream them to a running Rerun viewer "
                        "(PORT, HOST:PORT or rerun+http://HOST:PORT/proxy)")
    p.add_argument("--force", action="store_true", help="overwrite existing output files")


def run(args: argparse.Namespace) -> int:
    os.environ.setdefault("EGL_PLATFORM", "surfaceless")  # before open3d is imported
    from ..field.features import features_path_for
    from ..io_utils import staged_outputs
    from ..io_checks import check_apart, check_writable
    from ..scene.store import SceneStore

    if args.text is not None and not args.field:
        raise OvafError("--text needs --field (the trained field that answers it)")
    if args.field and args.text is None:
        raise OvafError("--field given without --text: nothing to highlight (add --text \"...\")")
    out = Path(args.out)
    if out.suffix.lower() != ".png":
        raise OvafError(f"{out}: --out must be a .png file")
    check_writable(out, args.force)
    if args.rerun:
        check_writable(args.rerun, args.force)
        if Path(args.rerun).resolve() == out.resolve():
            raise OvafError("--out and --rerun would write the same file; give distinct paths")
    outs = [out] + ([Path(args.rerun)] if args.rerun else [])
    check_apart(outs, [args.scene] + ([args.field, features_path_for(args.field)] if args.field else []))
    if args.rerun_connect:
        from ..rerun_tree import connect_url

        connect_url(args.rerun_connect)
    store = SceneStore(args.scene)
    if not (16 <= args.width <= 8192 and 16 <= args.height <= 8192):
        raise OvafError(f"image size {args.width}x{args.height}: width and height must be within 16..8192")
    if args.point_size is not None and not 0 < args.point_size <= 100:  # NaN fails too
        raise OvafError(f"--point-size must be within (0, 100] pixels, got {args.point_size}")

    from ..render import offscreen, views

    if args.view not in views.NAMED_VIEWS:
        views.frame_camera(store, args.view, args.width, args.height)  # an unknown frame fails here, in one line

    # The EGL probe (a subprocess, ~2-3 s) runs while the field answers; it is awaited before any output.
    offscreen.start_probe()
    offscreen.import_open3d()  # ~2.5 s of imports, also in parallel with the probe
    result = None
    if args.text is not None:
        from ..config import query_config_for
        from ..query.engine import QueryEngine

        engine = QueryEngine(store, Path(args.field), query_config_for(args.field, args.config))
        result = engine.run([args.text], threshold=args.threshold)[0]
    offscreen.probe_egl()  # one line, nothing written, when headless rendering is unavailable
    if result is not None:
        print(f"{result.query!r}: threshold {result.threshold:.3f} ({result.mode}), {len(result.selected)} points, "
              f"{len(result.regions)} regions; {result.timing_ms.get('total', 0):.1f} ms")
    t0 = time.perf_counter()
    timings: dict[str, float] = {}
    with staged_outputs(outs, replace=args.force) as staged:  # the PNG and the recording, both or neither
        offscreen.render_scene(store, staged[0], result, args.width, args.height, view=args.view,
                               point_size=args.point_size, mode=args.color, targets=args.targets,
                               legend=not args.no_legend, force=True, timings=timings, layout=args.layout)
        if args.rerun:
            from ..query.rerun_log import log_results

            log_results(staged[1], store, [result] if result else [], force=True)
    print(f"wrote {out} ({args.width}x{args.height}, view {args.view}) in {(time.perf_counter() - t0) * 1e3:.0f} ms "
          f"(render {timings.get('render_ms', 0):.0f} ms)")
    if args.rerun:
        print(f"wrote {args.rerun}")
    if args.rerun_connect:
        from ..query.rerun_log import log_results

        log_results(None, store, [result] if result else [], connect=args.rerun_connect)
        print(f"sent to the Rerun viewer at {args.rerun_connect}")
    return 0

"""`ovaf gui`: the Open3D app (scene, instruction box, highlighted answer, exports); scriptable for tests.

Without SCENE it opens the bundled sample kitchen, building and training it first if needed. With no X
display it says, in one line, how to work headless instead.
"""
from __future__ import annotations

import argparse
from pathlib import Path

from ..errors import OvafError
from ..gui.settings import COLOR_MODES, DISPLAY_POINTS, MIN_DISPLAY_POINTS, TARGET_STYLES

HEADLESS_HINT = ("run headless with `ovaf render SCENE --field FIELD --text \"...\" --out OUT.png`, "
                 "or start a virtual display: `xvfb-run -a ovaf gui ...`")


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("scene", nargs="?", help="scene folder (default: the bundled sample kitchen)")
    p.add_argument("--field", help="trained field (.ovaf) of the scene")
    p.add_argument("--query", help="run this instruction once the field is loaded, as if typed and Enter pressed")
    p.add_argument("--screenshot", metavar="OUT.png", help="save a screenshot of the window once the answer is drawn")
    p.add_argument("--export", metavar="DIR", help="after the query: write DIR/region.ply, DIR/targets.json, DIR/screenshot.png")
    p.add_argument("--report", metavar="FILE.json", help="write what the window showed (counts, timings) as JSON")
    p.add_argument("--quit", action="store_true", help="exit when the automated steps are done")
    p.add_argument("--threshold", type=float, help="start in manual threshold mode at this value")
    p.add_argument("--color", choices=COLOR_MODES, default="highlight", help="point colours")
    p.add_argument("--targets", choices=TARGET_STYLES, default="arrows", help="grasp-target glyphs")
    p.add_argument("--no-inset", dest="inset", action="store_false",
                   help="highlight mode: no inset with the room's overview and the answer marked (shown by default)")
    p.add_argument("--display-points", type=int, default=DISPLAY_POINTS, metavar="N",
                   help=f"draw at most N points of a bigger cloud (a level of detail; its highlight is drawn at full "
                        f"resolution, picking uses every point; default {DISPLAY_POINTS:,})")
    p.add_argument("--size", default="1280x800", metavar="WxH", help="window size")
    p.add_argument("--rerun", metavar="FILE.rrd", help="log cloud, scores, regions and targets of each answer to a Rerun file")
    p.add_argument("--rerun-connect", metavar="ADDR", help="also stream each answer to a running Rerun viewer "
                   "(PORT, HOST:PORT or rerun+http://HOST:PORT/proxy)")
    p.add_argument("--force", action="store_true", help="overwrite existing output files")
    p.add_argument("--timeout", type=float, default=600.0, help=argparse.SUPPRESS)
    p.add_argument("--repeat", type=int, default=0, help=argparse.SUPPRESS)  # bench: extra timed instructions


def _size(text: str) -> tuple[int, int]:
    try:
        w, h = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise OvafError(f"--size {text!r}: expected WIDTHxHEIGHT, e.g. 1280x800") from None
    if not (320 <= w <= 8192 and 240 <= h <= 8192):
        raise OvafError(f"--size {text!r}: out of range (320x240 .. 8192x8192)")
    return w, h


def validate(args: argparse.Namespace) -> None:
    """Everything `gui` can check before the window opens, as the headless commands check it."""
    import math

    from ..field.features import features_path_for
    from ..io_checks import check_apart, check_writable

    if args.query is not None:
        from ..query.engine import validate_texts

        args.query = validate_texts([args.query])[0]  # a blank instruction is refused as `query` refuses it
    if args.threshold is not None and not math.isfinite(args.threshold):
        raise OvafError(f"--threshold must be a finite number, got {args.threshold}")
    if args.display_points < MIN_DISPLAY_POINTS:
        raise OvafError(f"--display-points must be at least {MIN_DISPLAY_POINTS:,}, got {args.display_points}")
    if args.timeout is not None and not args.timeout > 0:
        raise OvafError(f"--timeout must be > 0 seconds, got {args.timeout}")
    if args.rerun_connect:
        from ..rerun_tree import connect_url

        connect_url(args.rerun_connect)  # a malformed address is refused before the window opens
    if args.query is not None and args.scene is not None and not args.field:
        raise OvafError("--query needs --field (the trained field that answers it)")
    outs = [Path(p) for p in (args.screenshot, args.report, args.rerun) if p]
    if args.export:
        outs += [Path(args.export) / name for name in ("region.ply", "targets.json", "screenshot.png")]
    if len({p.resolve() for p in outs}) != len(outs):
        raise OvafError("two outputs would write the same file; give distinct paths")
    for out in outs:
        check_writable(out, args.force)
    if args.scene is None:
        return
    from ..field.features import FeatureCache
    from ..field.io import check_compatible, read_field_meta
    from ..scene.store import SceneStore

    inputs = [args.scene] + ([args.field, features_path_for(args.field)] if args.field else [])
    check_apart(outs + ([Path(args.export)] if args.export else []), inputs)
    store = SceneStore(args.scene)  # a bad folder is a one-line error before any window opens
    store.cloud()
    if args.field:
        check_compatible(args.field, read_field_meta(args.field), scene_fingerprint=store.fingerprint)
        feats = features_path_for(args.field)
        fp = FeatureCache.read_meta(feats).get("scene_fingerprint")
        if fp != store.fingerprint:
            raise OvafError(f"{feats}: belongs to another scene (fingerprint {fp}, scene {store.path} has "
                            f"{store.fingerprint}); train a field for this scene")


def run(args: argparse.Namespace) -> int:
    from ..gui.app import Automation, run_gui, x_display_error
    from ..gui.settings import Settings

    size = _size(args.size)
    validate(args)  # arguments, outputs, scene and field: one line, exit 2, before any window opens
    why = x_display_error()
    if why:
        raise OvafError(f"{why}: {HEADLESS_HINT}")
    sample = None
    if args.scene is None:
        sample = "kitchen"
    automated = any(v is not None for v in (args.query, args.screenshot, args.export, args.report)) or args.quit
    automation = Automation(query=args.query, screenshot=Path(args.screenshot) if args.screenshot else None,
                            export_dir=Path(args.export) if args.export else None,
                            report=Path(args.report) if args.report else None, quit=args.quit,
                            repeat=max(0, args.repeat), force=args.force, timeout_s=args.timeout) if automated else None
    settings = Settings(color_mode=args.color, target_style=args.targets, inset=args.inset,
                        display_points=args.display_points,
                        threshold_mode="manual" if args.threshold is not None else "auto",
                        manual_threshold=args.threshold if args.threshold is not None else 0.5)
    from ..render.offscreen import ensure_runtime_dir, quiet_native

    ensure_runtime_dir()
    import signal
    import threading

    if threading.current_thread() is threading.main_thread():
        # The event loop runs in C++, where a Python handler would wait for the next callback: SIGTERM and
        # SIGHUP end the window at once, as they did before the CLI installed its handlers.
        for sig in (signal.SIGTERM, signal.SIGHUP):
            signal.signal(sig, signal.SIG_DFL)
    with quiet_native():  # the renderer's banner and notes; the app's own errors still reach stderr
        return run_gui(args.scene, args.field, settings, automation, args.rerun, size, sample, args.rerun_connect)

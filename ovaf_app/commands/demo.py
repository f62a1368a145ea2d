"""`ovaf demo`: the main job headless on a sample scene: build, label, train, query, export, evaluate, render."""
from __future__ import annotations

import argparse
import json
import os
import re
import subprocess
import sys
import time
from pathlib import Path

SHOWCASE = {
    "kitchen": ["take out some food from the refrigerator", "I want to cook the chicken", "give me the sharp object",
                "give me the yellow fruit"],
    "lab": ["open the laptop", "give me the scissors", "write on the whiteboard", "turn on the light"],
}


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--out", default="out", help="output folder (default: out/)")
    p.add_argument("--scene", default="kitchen", help="sample scene name (kitchen, lab) or a scene folder with ground truth")
    p.add_argument("--field", help="use this field instead of the sample's (trained if missing)")
    p.add_argument("--text", action="append", help="instructions to showcase (default: a few per sample scene)")
    p.add_argument("--screenshots", metavar="DIR", help="also copy the screenshots here (e.g. docs/images)")
    p.add_argument("--no-render", action="store_true", help="skip the screenshots")
    p.add_argument("--device", default="auto")


def _slug(text: str) -> str:
    return re.sub(r"[^a-z0-9]+", "-", text.lower()).strip("-")[:48] or "query"


def _app(*args: str) -> list[str]:
    return [sys.executable, str(Path(__file__).resolve().parents[2] / "app.py"), *args]


def run(args: argparse.Namespace) -> int:
    from ..eval.metrics import evaluate
    from ..io_utils import atomic_path
    from ..pipeline import ensure_field, ensure_sample_scene, sample_field_path
    from ..query.engine import QueryEngine
    from ..query.export import write_region_only_ply, write_region_ply, write_results_json, write_targets_json
    from ..scene.store import SceneStore

    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    if args.scene in SHOWCASE:
        scene_dir, kind = ensure_sample_scene(args.scene), args.scene
    else:
        scene_dir, kind = Path(args.scene), "kitchen"
    field = Path(args.field) if args.field else sample_field_path(scene_dir.name)
    ensure_field(scene_dir, field, device=args.device)
    store = SceneStore(scene_dir)
    engine = QueryEngine(store, field)
    texts = args.text or SHOWCASE.get(kind, SHOWCASE["kitchen"])

    results = engine.run(texts)
    for res in results:
        write_region_ply(out / "regions" / f"{_slug(res.query)}.ply", store, res, force=True)
        write_region_only_ply(out / "regions" / f"{_slug(res.query)}.region.ply", store, res, force=True)
    write_targets_json(out / "targets.json", results, store, force=True)
    write_results_json(out / "results.json", results, force=True)

    report: dict = {}
    if store.has_ground_truth:
        queries = store.queries()
        report = evaluate(store, engine.run([q["text"] for q in queries]), queries)
        with atomic_path(out / "eval.json") as tmp:
            tmp.write_text(json.dumps(report, indent=1, default=float))
        with atomic_path(out / "eval.md") as tmp:
            tmp.write_text(_markdown(store.name, report))
        print(_markdown(store.name, report))

    shots = []
    if not args.no_render:
        shots = _screenshots(store, scene_dir, field, results, out / "screenshots")
        if args.screenshots and shots:
            dest = Path(args.screenshots)
            dest.mkdir(parents=True, exist_ok=True)
            for png in shots:  # JPEG copies keep the repository small (docs/images is committed)
                import cv2

                ok, buf = cv2.imencode(".jpg", cv2.imread(str(png)), [cv2.IMWRITE_JPEG_QUALITY, 88])
                if ok:
                    with atomic_path(dest / (png.stem + ".jpg")) as tmp:
                        tmp.write_bytes(buf.tobytes())
    from ..render.report import write_report

    by_text = {q["query"]: q for q in report.get("queries", [])}
    page = write_report(out / "report.html", store, results, truth=[by_text.get(r.query) for r in results],
                        summary=report or None, render=not args.no_render, force=True, title=f"ovaf demo: {store.name}")
    print(f"demo: report {page}")
    print(f"demo: {len(results)} queries, {len(shots)} screenshots, outputs in {out} ({time.perf_counter() - t0:.0f} s)")
    return 0


def _screenshots(store, scene_dir: Path, field: Path, results, shots_dir: Path) -> list[Path]:
    """Headless renders of each answer (one renderer, this process), plus a GUI window shot when X is available."""
    from ..errors import OvafError
    from ..render.offscreen import render_scene

    shots_dir.mkdir(parents=True, exist_ok=True)
    shots = []
    try:
        for res in results:
            shots.append(render_scene(store, shots_dir / f"{_slug(res.query)}.png", result=res, targets="gripper",
                                      layout="inset"))
    except OvafError as exc:  # no usable EGL here: the rest of the demo still counts
        print(f"ovaf demo: screenshots skipped: {exc}", file=sys.stderr)
        return shots
    if os.environ.get("DISPLAY"):
        png = shots_dir / "gui.png"
        cmd = _app("gui", str(scene_dir), "--field", str(field), "--query", results[0].query, "--screenshot", str(png),
                   "--quit")
        try:
            if subprocess.run(cmd, capture_output=True, text=True, timeout=240).returncode == 0:
                shots.append(png)
        except subprocess.TimeoutExpired:
            print("ovaf demo: GUI screenshot timed out", file=sys.stderr)
    return shots


def _markdown(name: str, report: dict) -> str:
    s = report
    lines = ["| scene | mIoU | mPrec | mRec | accuracy | grasp targets on part |", "|---|---|---|---|---|---|",
             f"| {name} | {s.get('mIoU', float('nan')):.1f} | {s.get('mPrec', float('nan')):.1f} | "
             f"{s.get('mRec', float('nan')):.1f} | {s.get('accuracy', float('nan')):.2f} | "
             f"{s.get('target_accuracy', float('nan')):.2f} |"]
    return "\n".join(lines) + "\n"

"""The real-capture evaluation set: hand-made 3D part labels of the 7-Scenes RedKitchen.

`ovaf_app/data/redkitchen/parts.json` holds oriented boxes in the capture's world frame, picked on ovaf's own
fusion of the capture (no image or depth of it is stored: its licence is non-commercial). `build_scene`
ingests the capture (unless the scene folder exists) and writes the ground truth beside it, in the shape the
synthetic scenes use: labels.json (parts with the knowledge's affordance and description), part_ids.npy (a
point takes the smallest box holding it, -1 none) and queries.json. Then `ovaf train` / `ovaf eval` run on
it like on any scene with ground truth; the annotation labeller simulates perception on the real geometry.
"""
from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from ..errors import InputError
from ..io_utils import atomic_path, write_json
from ..io_read import read_json

LABELS = Path(__file__).resolve().parent.parent / "data" / "redkitchen" / "parts.json"


def load_labels(path: str | Path = LABELS) -> dict[str, Any]:
    data = read_json(path)
    if not isinstance(data, dict) or not isinstance(data.get("parts"), list) or not isinstance(data.get("queries"), list):
        raise InputError(path, "expected an object with 'parts' and 'queries' lists")
    for p in data["parts"]:
        if not isinstance(p, dict) or not p.get("boxes") or not {"id", "object", "part"} <= set(p):
            raise InputError(path, f"part {p!r} needs id, object, part and boxes")
    return data


def box_mask(xyz: np.ndarray, box: dict[str, Any]) -> np.ndarray:
    """Points (N,3) inside an oriented box {"centre" (3,), "axes" (3,3) rows, "half" (3,)}."""
    local = (np.asarray(xyz, np.float64) - np.asarray(box["centre"])) @ np.asarray(box["axes"], np.float64).T
    return np.all(np.abs(local) <= np.asarray(box["half"]), axis=1)


def part_ids(xyz: np.ndarray, labels: dict[str, Any]) -> np.ndarray:
    """int32 part id per point: the part of the smallest box that holds it, -1 none."""
    boxes = [(float(np.prod(b["half"])), int(p["id"]), b) for p in labels["parts"] for b in p["boxes"]]
    ids = np.full(len(xyz), -1, np.int32)
    for _vol, pid, b in sorted(boxes, key=lambda t: -t[0]):  # largest first, so smaller boxes win
        ids[box_mask(xyz, b)] = pid
    return ids


def write_ground_truth(scene: str | Path, labels_path: str | Path = LABELS) -> Path:
    """labels.json, part_ids.npy and queries.json of the labelled capture, written into `scene`."""
    from ..perception.knowledge import Knowledge
    from ..scene.store import SceneStore

    labels = load_labels(labels_path)
    store = SceneStore(scene)
    kn = Knowledge.load()
    parts = []
    for p in labels["parts"]:
        aff, desc = kn.describe(p["object"], p["part"])
        parts.append({"id": int(p["id"]), "object": p["object"], "instance": int(p.get("instance", 0)),
                      "part": p["part"], "affordance": aff, "description": desc})
    ids = part_ids(store.cloud().xyz, labels)
    write_json(store.path / "labels.json", {"parts": parts, "objects": labels.get("objects", []),
                                            "source": str(labels_path)})
    with atomic_path(store.path / "part_ids.npy") as tmp:
        with open(tmp, "wb") as fh:
            np.save(fh, ids)
    write_json(store.path / "queries.json", [{"text": q["text"], "targets": q["targets"], "type": q.get("type", "plain")}
                                            for q in labels["queries"]])
    return store.path


def build_scene(capture: str | Path, out: str | Path, stride: int = 1, progress: bool = False,
                voxel: float = 0.01) -> Path:
    """Ingest the RedKitchen capture into `out` (kept when it exists; every `stride`-th frame, `voxel` metres)
    and write its ground truth."""
    from ..scene.fusion import FusionConfig
    from ..scene.readers import ingest_capture

    out = Path(out)
    if not (out / "scene.json").is_file():
        ingest_capture(Path(capture), out, fusion=FusionConfig(voxel=voxel), stride=stride, progress=progress)
    return write_ground_truth(out)


def main(argv: list[str] | None = None) -> int:
    """python -m ovaf_app.eval.redkitchen CAPTURE_DIR SCENE_DIR: build the labelled real-kitchen scene."""
    import argparse
    import sys

    from ..errors import OvafError

    p = argparse.ArgumentParser(prog="python -m ovaf_app.eval.redkitchen", description=main.__doc__)
    p.add_argument("capture", help="the 7-Scenes RedKitchen folder (frame-NNNNNN.*, camera-intrinsics.txt)")
    p.add_argument("out", help="scene folder to write (an existing ingest of the capture is kept)")
    p.add_argument("--stride", type=int, default=1)
    args = p.parse_args(argv)
    try:
        path = build_scene(args.capture, args.out, stride=args.stride, progress=sys.stderr.isatty())
    except OvafError as exc:
        print(f"ovaf: {exc}", file=sys.stderr)
        return 2
    print(f"labelled real kitchen -> {path}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

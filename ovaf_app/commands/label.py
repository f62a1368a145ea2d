"""`ovaf label SCENE`: run perception on a scene (cached) and print a summary of the LabelSet."""
from __future__ import annotations

import argparse
from collections import Counter

from ..errors import OvafError
from ..perception.base import LABELER_CHOICES
from ..perception.keyframes import MODES as KEYFRAME_MODES


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("scene", help="scene folder (from `ovaf ingest`)")
    p.add_argument("--labeler", choices=LABELER_CHOICES, default=None,
                   help="auto: annotations when the scene has ground truth (labels.json + part_ids.npy), else models")
    p.add_argument("--config", metavar="FILE", help="labeller settings (JSON or TOML), or a project file "
                   "(its [label] table and [label.<labeller>] settings)")
    p.add_argument("--noise", type=float, default=None,
                   help="simulated-perception noise scale of the annotations labeller (0 clean, 1 default, 2 harsh)")
    p.add_argument("--keyframes", choices=KEYFRAME_MODES, default=None,
                   help="label every frame, or only those that add views (default: the config's, else all)")
    p.add_argument("--rerun", metavar="FILE.rrd", help="also write a rerun recording of frames, detections, labels")
    p.add_argument("--force", action="store_true", help="recompute even when cached; replace an existing --rerun file")
    p.add_argument("--quiet", action="store_true", help="no progress bar")


def run(args: argparse.Namespace) -> int:
    from ..perception.pipeline import cache_path, ensure_labels, label_request, save_label_settings
    from ..scene.store import SceneStore

    if args.noise is not None and not args.noise >= 0:
        raise OvafError("--noise must be >= 0")
    store = SceneStore(args.scene)
    request = label_request(store, args.config, args.labeler, args.noise, args.keyframes)
    if args.rerun:
        from ..io_checks import check_apart, check_writable

        check_writable(args.rerun, args.force)  # before any labelling
        check_apart([args.rerun], [args.scene, args.config])
    ls = ensure_labels(store, **request, progress=not args.quiet, rerun_path=args.rerun, force=args.force)
    save_label_settings(store, **request)  # `train` labels the same way
    frames = len({d["frame"] for d in ls.detections})
    objects = Counter(d["object"] for d in ls.detections)
    n_aff = len(ls.aff_texts) - 1
    share = float((ls.aff_id > 0).mean()) if len(ls) else 0.0
    print(f"labels {store.name} ({ls.meta.get('labeler')}): {ls.meta.get('frames', frames)} frames, "
          f"{len(ls.detections)} detections, {len(ls):,} points ({share:.0%} in affordance regions), "
          f"{n_aff} affordance classes")
    print("  objects: " + ", ".join(f"{o} x{n}" for o, n in objects.most_common(12))
          + (" ..." if len(objects) > 12 else ""))
    print(f"  encoders: text {ls.meta.get('text_encoder')}, visual {ls.meta.get('visual_encoder')}")
    kf = ls.meta.get("keyframes") or {}
    if kf.get("mode") == "auto":
        print(f"  keyframes: {len(kf.get('frames', []))} of {kf.get('candidates')} frames labelled")
    if "unconfirmed" in ls.meta:
        print(f"  unconfirmed: {ls.meta['unconfirmed']:,} region samples dropped (no other view near them "
              f"names their object)")
    halo = ls.meta.get("halo")
    if halo:
        print(f"  halo: {halo['dropped']:,} of {halo['region_samples']:,} region samples dropped (on segments their "
              f"label does not own)")
    print(f"  cache: {cache_path(store, ls.meta['config_hash'])}")
    if args.rerun:
        print(f"  rerun: {args.rerun}")
    return 0

"""`ovaf train SCENE --out FIELD.ovaf`: label the scene (cached) and train its affordance field."""
from __future__ import annotations

import argparse
import sys

from ..errors import OvafError
from ..perception.base import LABELER_CHOICES
from ..perception.keyframes import MODES as KEYFRAME_MODES


def add_arguments(p: argparse.ArgumentParser) -> None:
    from ..field.config import PRESETS, VARIANTS

    p.add_argument("scene", help="scene folder (from `ovaf ingest`)")
    p.add_argument("--out", required=True, metavar="FIELD.ovaf", help="field file to write (feature cache beside it)")
    p.add_argument("--config", metavar="FILE", help="field settings (JSON or TOML) over the preset, or a project "
                   "file (its [field] table; its [label] table labels the scene, its [query] table is saved "
                   "beside the field for later queries)")
    p.add_argument("--preset", choices=sorted(PRESETS), help="base settings (default: default, or the file's)")
    p.add_argument("--variant", choices=VARIANTS.names(),
                   help="ablation variant (default: full; " + "; ".join(f"{v}: {VARIANTS.help(v)}" for v in VARIANTS) + ")")
    p.add_argument("--device", default="auto", help="auto, cpu or cuda (default: auto)")
    p.add_argument("--resume", action="store_true", help="continue from FIELD.ovaf.ckpt if an earlier run stopped")
    p.add_argument("--force", action="store_true", help="replace an existing field file")
    p.add_argument("--labeler", default=None, choices=LABELER_CHOICES,
                   help="where labels come from (default: as the last `ovaf label` of the scene, with its --config "
                        "and --noise; else annotations when the scene has ground truth, models otherwise)")
    p.add_argument("--keyframes", choices=KEYFRAME_MODES, default=None,
                   help="label every frame, or only those that add views (default: as the last `ovaf label`, "
                        "else the config's, else all)")
    p.add_argument("--max-steps", type=int, help="override the number of training steps")
    p.add_argument("--quiet", action="store_true", help="no progress bars")


def build_config(args: argparse.Namespace):
    from ..field.config import FieldConfig

    try:
        cfg = (FieldConfig.from_file(args.config, args.preset) if args.config
               else FieldConfig.from_preset(args.preset or "default"))
    except ValueError as exc:
        raise OvafError(str(exc)) from None
    overrides = {}
    if args.variant:
        overrides["variant"] = args.variant
    if args.max_steps is not None:
        if args.max_steps < 1:
            raise OvafError(f"--max-steps must be >= 1, got {args.max_steps}")
        overrides["max_steps"] = args.max_steps
        overrides["min_steps"] = min(cfg.min_steps, args.max_steps)
    return cfg.replace(**overrides) if overrides else cfg


def busy_machine_hint() -> str | None:
    """A note when other work already keeps the cores busy and torch would use several threads: its
    thread barriers then wait on the other processes."""
    import os

    import torch

    try:
        load = os.getloadavg()[0]
    except OSError:
        return None
    cores, threads = os.cpu_count() or 1, torch.get_num_threads()
    if threads > 1 and load > 0.75 * cores:
        return (f"ovaf train: note: the machine is busy (load {load:.1f} on {cores} cores); if training is slow, "
                f"`ovaf --threads 1 train ...` avoids waiting on the other work")
    return None


def run(args: argparse.Namespace) -> int:
    from ..api import train_scene
    from ..device import resolve_device
    from ..field.features import features_path_for
    from ..scene.store import SceneStore

    store = SceneStore(args.scene)
    cfg = build_config(args)
    resolve_device(args.device)  # a device this machine lacks is one line before any work

    def hint() -> None:
        note = busy_machine_hint()
        if note and not args.quiet:
            print(note, file=sys.stderr)

    out = train_scene(store, args.out, cfg, args.config, args.labeler, args.keyframes, device=args.device,
                      progress=not args.quiet, force=args.force, resume=args.resume, before_training=hint)
    from ..field.io import read_field_meta

    meta = read_field_meta(out)
    print(f"field: {out} ({meta['steps']} steps, {meta['train_seconds']:.1f} s, variant {cfg.variant}); "
          f"features: {features_path_for(out)}", file=sys.stdout)
    return 0

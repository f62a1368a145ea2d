"""ensure_labels: compute or load a scene's LabelSet, cached under SCENE/cache/labels-<hash>.npz.

The cache key hashes the scene fingerprint, the labeller's own config() (everything that changes its
output: models, seed, noise, knowledge digest, ground-truth digest), the build config and the text
encoder (and, with halo refinement on, the segment config). Labels are refined against the scene's
segments before they are cached (perception/refine.py: halo samples of part labels dropped).
Config dict (from `label --config FILE`, JSON or TOML) keys used here:
  text_encoder   sentence-transformers model (local folder or hub name); default bundled all-MiniLM-L6-v2
  knowledge      user knowledge JSON merged over ovaf_app/data/affordances.json
  build          BuildConfig overrides (tau, tau_mode, t, s, background_weight, target_points, halo_share, ...)
  stride, max_frames   which frames are labelled (default every frame)
  keyframes      "all" (default) or "auto": of those, only the frames that add views (perception/keyframes.py);
                 the `keyframes` table (views, min_new, ...) overrides its parameters
  annotations labeller: seed, noise, noise_params, gt_source, clip; models labeller: see perception.models.
"""
from __future__ import annotations

import hashlib
import json
import sys
import time
from pathlib import Path
from typing import Any

from ..errors import InputError, OvafError
from ..io_utils import mark_used, prune_cache, write_json
from ..io_read import read_config_file, read_json
from ..scene.store import SceneStore
from .base import LABELER_CHOICES, LABELERS
from .build import BuildConfig, build_labelset
from .labelset import LabelSet
from .refine import refine_labels
from .knowledge import Knowledge
from .text import TextEncoder, resolve_identity

FORMAT_VERSION = 5  # bump when the labelling code changes its output (3: texts embedded one at a time; 4: halo;
#                    5: each sample's frame, unconfirmed samples dropped)
UNHASHED = ("device", "batch_sizes", "stride", "max_frames", "build", "noise", "keyframes")  # hashed elsewhere, or output-neutral


def resolve_labeler_name(store: SceneStore, labeler: str) -> str:
    """The registered labeller `labeler` names; "auto" = annotations with ground truth, else models."""
    if labeler == "auto":
        return "annotations" if store.has_ground_truth else "models"
    if labeler not in LABELERS:
        raise OvafError(f"labeler must be one of {', '.join(LABELER_CHOICES)} (got {labeler!r})")
    return labeler


def label_request(store: SceneStore, path: str | Path | None, labeler: str | None = None,
                  noise: float | None = None, keyframes: str | None = None) -> dict[str, Any]:
    """ensure_labels keyword arguments {"labeler", "config", "noise", "keyframes"} of a `--config FILE` and the
    command-line flags (which win). A project file (ovaf_app/config.py) gives its [label] request and the
    resolved labeller's settings; any other file is the labeller's settings (a "perception" table inside it
    is used when present)."""
    from ..config import ProjectConfig, is_project

    data = read_config_file(path, "perception config") if path else {}
    if is_project(data):
        project = ProjectConfig.from_mapping(data, str(path))
        project.validate()  # a mistake anywhere in the file: one line naming it, before any labelling
        req = project.label_request()
        name = resolve_labeler_name(store, labeler or req["labeler"] or "auto")
        return {"labeler": name, "config": project.labeler_settings(name),
                "noise": noise if noise is not None else req["noise"], "keyframes": keyframes or req["keyframes"]}
    config = dict(data["perception"] if isinstance(data.get("perception"), dict) else data)
    if path:
        try:
            BuildConfig.from_dict(config.get("build"))
        except OvafError as exc:
            raise InputError(path, f"build settings: {exc}") from None
    return {"labeler": labeler or "auto", "config": config, "noise": noise, "keyframes": keyframes}


def _keyframe_options(cfg: dict[str, Any], keyframes: str | None):
    """(mode, KeyframeConfig) from the argument or the config's "keyframes" (a mode, or a table of parameters)."""
    from .keyframes import MODES, KeyframeConfig

    raw = cfg.get("keyframes")
    params = dict(raw) if isinstance(raw, dict) else {}
    mode = keyframes or (params.pop("mode", "auto") if isinstance(raw, dict) else raw) or "all"
    if mode not in MODES:
        raise OvafError(f"keyframes must be one of {', '.join(MODES)} (got {mode!r})")
    try:
        return mode, KeyframeConfig(**params)
    except TypeError:
        raise OvafError(f"config: unknown keyframes parameters {sorted(params)}") from None


def config_hash(parts: dict[str, Any]) -> str:
    return hashlib.sha256(json.dumps(parts, sort_keys=True, default=str).encode()).hexdigest()[:16]


# Label caches kept per scene, most recently used first: the benchmark's five noise levels and a few configs.
LABEL_CACHE_KEEP = 8


def cache_path(store: SceneStore, h: str) -> Path:
    return store.path / "cache" / f"labels-{h}.npz"


def settings_path(store: SceneStore) -> Path:
    """Where `ovaf label` records how it labelled the scene (SCENE/cache/label-settings.json)."""
    return store.path / "cache" / "label-settings.json"


def save_label_settings(store: SceneStore, labeler: str, config: dict[str, Any], noise: float | None,
                        keyframes: str | None = None) -> Path:
    """Record the labelling request of `ovaf label` beside its cache, so later stages (`train`) label the scene
    the same way and so find the same cache entry: {"labeler", "config", "noise", "keyframes"}."""
    path = settings_path(store)
    path.parent.mkdir(parents=True, exist_ok=True)
    write_json(path, {"labeler": labeler, "config": config, "noise": noise, "keyframes": keyframes})
    return path


def training_label_request(store: SceneStore, config: str | Path | None = None, labeler: str | None = None,
                           keyframes: str | None = None) -> dict[str, Any]:
    """How `train` labels a scene (ensure_labels keyword arguments): the [label] table of a project file
    `config` (or its settings for an explicit `labeler`); else as the last `ovaf label` of the scene recorded,
    unless `labeler` names another; else "auto" with the defaults. `keyframes` wins over all of them."""
    from ..config import ProjectConfig, is_project_file

    project = ProjectConfig.load(config) if config and is_project_file(config) else None
    if project is not None and (project.tables["label"] or labeler is not None):
        return label_request(store, config, labeler, None, keyframes)
    settings = load_label_settings(store) if labeler is None else {"labeler": labeler}
    settings = {"labeler": "auto", "config": {}, "noise": None, "keyframes": None, **settings}
    if keyframes is not None:
        settings["keyframes"] = keyframes
    return settings


def load_label_settings(store: SceneStore) -> dict[str, Any]:
    """The recorded labelling request as ensure_labels keyword arguments ({} when `label` never ran)."""
    path = settings_path(store)
    if not path.is_file():
        return {}
    data = read_json(path)
    if not (isinstance(data, dict) and isinstance(data.get("labeler"), str) and isinstance(data.get("config"), dict)
            and (data.get("noise") is None or isinstance(data["noise"], (int, float)))):
        raise InputError(path, "not a label-settings file (expected {\"labeler\": str, \"config\": {...}, "
                               "\"noise\": number or null}); delete it or run `ovaf label` again")
    if data.get("keyframes") not in (None, "auto", "all"):
        raise InputError(path, f"keyframes must be \"auto\", \"all\" or null, got {data['keyframes']!r}")
    return {"labeler": data["labeler"], "config": data["config"], "noise": data["noise"],
            "keyframes": data.get("keyframes")}


def ensure_labels(store: SceneStore, labeler: str = "auto", config: dict | None = None, noise: float | None = None,
                  progress: bool = True, rerun_path: str | None = None, force: bool = False,
                  keyframes: str | None = None) -> LabelSet:
    """The scene's LabelSet: loaded from the cache when its key matches, else computed and cached.

    `keyframes` ("auto" | "all", default the config's "keyframes", else "all"): label every chosen frame, or
    only the keyframes among them (recorded in the LabelSet's meta["keyframes"] and in the cache key).

    With `rerun_path` the labels are recomputed (the recording needs frames and detections) and the
    cache is refreshed. `force` recomputes too.
    """
    cfg = dict(config or {})
    name = resolve_labeler_name(store, labeler)
    kind = LABELERS.get(name)
    if kind.needs_ground_truth and not store.has_ground_truth:
        raise InputError(store.path, f"has no ground truth (labels.json + part_ids.npy): the {name} labeller "
                                     "needs it; use --labeler models")
    build_cfg = BuildConfig.from_dict(cfg.get("build"))
    stride, max_frames = int(cfg.get("stride", 1)), cfg.get("max_frames")
    if stride < 1 or (max_frames is not None and int(max_frames) < 1):
        raise OvafError("config: stride must be >= 1 and max_frames >= 1")
    kf_mode, kf_cfg = _keyframe_options(cfg, keyframes)
    text_id = resolve_identity(cfg.get("text_encoder"))
    key = {"version": FORMAT_VERSION, "scene": store.fingerprint, "labeler": name, "build": vars(build_cfg),
           "text_encoder": list(text_id), "stride": stride, "max_frames": max_frames,
           "config": {k: v for k, v in cfg.items() if k not in UNHASHED},
           "knowledge": Knowledge.load(cfg.get("knowledge")).digest}
    if kf_mode != "all":  # "all" keeps the key (and so the caches) of labels made before keyframes existed
        key["keyframes"] = {"mode": kf_mode, **kf_cfg.to_dict()}
    if build_cfg.halo_share > 0:
        from ..scene.segments import SegmentConfig

        key["segments"] = SegmentConfig().digest()
    key.update(kind.cache_key(store, cfg, noise))
    h = config_hash(key)
    path = cache_path(store, h)
    if path.is_file() and not force and not rerun_path:
        try:
            ls = LabelSet.load(path)
            mark_used(path)
            return ls
        except InputError:
            pass  # a corrupt cache entry is rebuilt
    text = TextEncoder.load(cfg.get("text_encoder"))
    lab = kind.create(store, cfg, noise, text)
    positions = list(range(0, len(store), stride))[: int(max_frames) if max_frames else None]
    kf_record: dict[str, Any] = {"mode": kf_mode, "candidates": len(positions)}
    if kf_mode == "auto":
        from .keyframes import select_keyframes

        positions = select_keyframes(store, positions, kf_cfg)
        kf_record.update(params=kf_cfg.to_dict(), frames=[int(store.frame_records[i]["id"]) for i in positions])
    n = len(positions)
    meta = {"text_encoder": text.name, "visual_encoder": lab.visual_encoder, "labeler": name, "config_hash": h,
            "scene_fingerprint": store.fingerprint, "frames": n, "labeler_config": lab.config(),
            "keyframes": kf_record}
    rec = bar = None
    if rerun_path:
        from .rerun_log import RerunLogger

        rec = RerunLogger(rerun_path, store)
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=n, desc=f"label {store.name} ({name})", unit="frame", file=sys.stderr, disable=None)

    def on_frame(fr, fl, stats) -> None:
        if rec is not None:
            rec.log_frame(fr, fl)
        if bar is not None:
            bar.update(1)

    t0 = time.perf_counter()
    try:
        ls = build_labelset((store.load_frame(i) for i in positions), lab, text, n,
                            build_cfg.for_cloud(len(store.cloud())), meta, on_frame)
        ls = refine_labels(store, ls, build_cfg.halo_share, build_cfg.halo_min_owned, build_cfg.halo_link_voxels,
                           build_cfg.confirm_voxels, build_cfg.confirm_min_others)
        ls.meta["seconds"] = round(time.perf_counter() - t0, 3)
        if rec is not None:
            rec.log_labels(ls)
            rec.close()
            rec = None
    finally:
        if bar is not None:
            bar.close()
        if rec is not None:  # failed part-way: no half-written recording
            rec.abort()
    ls.save(path)
    prune_cache(path.parent, "labels-*.npz", LABEL_CACHE_KEEP)
    return ls

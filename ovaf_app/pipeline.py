"""The whole job in one place: sample scene -> labels -> field, cached under models/ and sample_scenes/.

Used by `python app.py` with no arguments (GUI on the sample kitchen), `demo`, and `eval --benchmark`.
"""
from __future__ import annotations

import os
import sys
from pathlib import Path

from .errors import OvafError

PACKAGE_ROOT = Path(__file__).resolve().parent.parent


def ovaf_home() -> Path:
    """Where sample scenes and trained fields live: $OVAF_HOME, else the repository checkout."""
    env = os.environ.get("OVAF_HOME")
    if env:
        return Path(env)
    if os.access(PACKAGE_ROOT, os.W_OK) and (PACKAGE_ROOT / "ovaf_app").is_dir():
        return PACKAGE_ROOT
    return Path.home() / ".local" / "share" / "ovaf"


def sample_scene_dir(kind: str) -> Path:
    return ovaf_home() / "sample_scenes" / kind


def sample_field_path(kind: str, preset: str = "default") -> Path:
    return ovaf_home() / "models" / f"{kind}-{preset}.ovaf"


def _say(msg: str, progress: bool) -> None:
    if progress:
        print(f"ovaf: {msg}", file=sys.stderr, flush=True)


def ensure_sample_scene(kind: str = "kitchen", seed: int = 0, progress: bool = True) -> Path:
    """Generate the synthetic sample scene once; later calls reuse the folder."""
    from .scene.synthetic import generate_scene

    out = sample_scene_dir(kind)
    if not (out / "scene.json").is_file():
        _say(f"building the sample {kind} scene in {out} (one-off)", progress)
        generate_scene(kind, out, seed=seed, progress=progress)
    return out


def field_is_current(path: Path, store, config=None, labels=None) -> bool:
    """True when `path` and its feature cache exist and were trained on this scene (same cloud fingerprint)
    and, when `config` (a FieldConfig) is given, with exactly that config (a changed default retrains) and,
    when `labels` (a LabelSet) is given, on exactly those labels (changed labelling code retrains)."""
    from .field.features import FeatureCache, features_path_for
    from .field.io import read_field_meta

    if not (path.is_file() and features_path_for(path).is_file()):
        return False
    try:
        cache_meta = FeatureCache.read_meta(features_path_for(path))
        if cache_meta.get("scene_fingerprint") != store.fingerprint or not cache_meta.get("observed"):
            return False  # another scene's, or written before caches held the observations
        meta = read_field_meta(path)
        if labels is not None and meta.get("labels_hash") != labels.meta.get("config_hash"):
            return False
        return config is None or meta.get("config") == config.to_dict()
    except OvafError:
        return False


def ensure_field(scene_dir: Path, field_path: Path, preset: str = "default", variant: str | None = None,
                 labeler: str = "auto", noise: float | None = None, device: str = "auto", progress: bool = True,
                 force: bool = False) -> Path:
    """Label the scene (cached) and train its field unless this scene's field with this config exists."""
    from .field.config import FieldConfig
    from .field.train import train_field
    from .perception.pipeline import ensure_labels
    from .scene.store import SceneStore

    store = SceneStore(scene_dir)
    config = FieldConfig.from_preset(preset, **({"variant": variant} if variant else {}))
    labels = ensure_labels(store, labeler=labeler, noise=noise, progress=progress)
    if not force and field_is_current(field_path, store, config, labels):
        return field_path
    _say(f"training the field of {store.name} ({preset}, {config.variant}) -> {field_path}", progress)
    return train_field(store, labels, field_path, config=config, device=device, progress=progress)


def ensure_sample_field(kind: str = "kitchen", progress: bool = True, preset: str = "default") -> tuple[Path, Path]:
    """(scene folder, field path) of a bundled sample scene, building and training them when missing."""
    scene_dir = ensure_sample_scene(kind, progress=progress)
    field = ensure_field(scene_dir, sample_field_path(kind, preset), preset=preset, progress=progress)
    return scene_dir, field

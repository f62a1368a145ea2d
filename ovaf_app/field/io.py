"""The `.ovaf` field file: one safetensors file (weights) with a JSON header (config, scene, encoders, bounds).

Loading executes no code (safetensors holds only tensors and a string map). Header "ovaf_field" (JSON):
  format "ovaf-field", version 1, config (FieldConfig.to_dict()), scene_fingerprint, scene_name,
  text_encoder, visual_encoder, dims {"visual": Dv, "affordance": Dt}, bounds [[lo xyz], [hi xyz]],
  aff_texts (the label texts it was trained on), labeler, steps, train_seconds.
"""
from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import torch

from ..errors import InputError
from ..io_utils import atomic_path
from ..io_checks import check_input_file
from .config import FieldConfig
from .model import AffordanceField

FORMAT = "ovaf-field"
VERSION = 1


def save_field(path: str | Path, model: AffordanceField, meta: dict[str, Any]) -> Path:
    from safetensors.torch import save_file

    header = {**meta, "format": FORMAT, "version": VERSION, "config": model.config.to_dict(), "dims": model.dims}
    tensors = {k: v.detach().cpu().contiguous() for k, v in model.state_dict().items()}
    with atomic_path(path) as tmp:
        save_file(tensors, str(tmp), metadata={"ovaf_field": json.dumps(header)})
    return Path(path)


def save_header_only_field(path: str | Path, meta: dict[str, Any]) -> Path:
    """A field file with a header and no weights, beside a feature cache that no training made (an oracle or
    a test scene's ground-truth features): queries read only its header; `load_field` refuses it."""
    from safetensors.torch import save_file

    header = {**meta, "format": FORMAT, "version": VERSION, "weights": False}
    with atomic_path(path) as tmp:
        save_file({"no_weights": torch.zeros(1)}, str(tmp), metadata={"ovaf_field": json.dumps(header)})
    return Path(path)


def read_field_meta(path: str | Path) -> dict[str, Any]:
    """The header of a field file, validated (InputError naming the file otherwise)."""
    from safetensors import safe_open

    p = Path(path)
    if not p.exists():
        raise InputError(p, "field file not found (train one with `ovaf train`)")
    check_input_file(p, "field file")
    try:
        with safe_open(str(p), framework="pt") as fh:
            meta = json.loads((fh.metadata() or {}).get("ovaf_field", "null"))
    except Exception as exc:  # safetensors raises several exception types on corrupt input
        raise InputError(p, f"not a valid .ovaf field file ({exc})") from None
    if not isinstance(meta, dict) or meta.get("format") != FORMAT:
        raise InputError(p, "not an .ovaf field file (no ovaf-field header)")
    if not isinstance(meta.get("version"), int) or meta["version"] > VERSION:
        raise InputError(p, f"field file version {meta.get('version')!r} is not one this ovaf reads (<= {VERSION})")
    problem = _header_problem(meta)
    if problem:
        raise InputError(p, f"field header: {problem}")
    return meta


def _header_problem(meta: dict[str, Any]) -> str | None:
    """The header's numbers and names, where present: finite, in range, of the right type."""
    import math

    def num(v) -> bool:
        return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)

    if "scene_fingerprint" in meta and not isinstance(meta["scene_fingerprint"], str):
        return "scene_fingerprint must be a string"
    if "bounds" in meta:
        b = meta["bounds"]
        if (not isinstance(b, list) or len(b) != 2 or not all(isinstance(r, list) and len(r) == 3 for r in b)
                or not all(num(v) for r in b for v in r) or not all(lo <= hi for lo, hi in zip(*b))):
            return "bounds must be [[lo x, y, z], [hi x, y, z]] of finite numbers with lo <= hi"
    if "dims" in meta:
        d = meta["dims"]
        if not isinstance(d, dict) or not all(isinstance(d.get(k), int) and 0 < d[k] <= 8192
                                              for k in ("visual", "affordance")):
            return "dims must hold visual and affordance sizes in 1..8192"
    if "steps" in meta and not (isinstance(meta["steps"], int) and meta["steps"] >= 0):
        return "steps must be an integer >= 0"
    if "train_seconds" in meta and not (num(meta["train_seconds"]) and meta["train_seconds"] >= 0):
        return "train_seconds must be a finite number >= 0"
    if "config" in meta and not isinstance(meta["config"], dict):
        return "config must be an object"
    return None


def check_compatible(path: str | Path, meta: dict[str, Any], scene_fingerprint: str | None = None,
                     text_encoder: str | None = None, visual_encoder: str | None = None) -> None:
    """Raise InputError naming the field file when it belongs to another scene or encoder."""
    if scene_fingerprint is not None and meta.get("scene_fingerprint") != scene_fingerprint:
        raise InputError(path, f"field was trained on scene {meta.get('scene_name', '?')!r} (fingerprint "
                               f"{meta.get('scene_fingerprint')}), not this scene ({scene_fingerprint}); retrain it")
    for key, want in (("text_encoder", text_encoder), ("visual_encoder", visual_encoder)):
        if want is not None and meta.get(key) != want:
            raise InputError(path, f"field uses {key.replace('_', ' ')} {meta.get(key)!r}, not {want!r}; retrain it")


def load_field(path: str | Path, store=None, text_encoder: str | None = None, visual_encoder: str | None = None,
               device: str = "cpu") -> tuple[AffordanceField, dict[str, Any]]:
    """Load a field (model in eval mode, meta). With `store`, its scene fingerprint must match."""
    from safetensors.torch import load_file

    p = Path(path)
    meta = read_field_meta(p)
    check_compatible(p, meta, store.fingerprint if store is not None else None, text_encoder, visual_encoder)
    if meta.get("weights") is False:
        raise InputError(p, "field file holds no weights (it only accompanies a feature cache)")
    try:
        cfg = FieldConfig.from_dict(meta["config"], p)
        dims = meta["dims"]
        with torch.random.fork_rng(devices=[]):  # the throw-away init must not move the caller's RNG
            model = AffordanceField(cfg, tuple(meta["bounds"]), int(dims["visual"]), int(dims["affordance"]))
        model.load_state_dict(load_file(str(p)), strict=True)
    except InputError:
        raise
    except Exception as exc:
        raise InputError(p, f"field file is corrupt or incomplete ({type(exc).__name__}: {exc})") from None
    return model.to(device).eval(), meta


def checkpoint_path(field_path: str | Path) -> Path:
    """Training checkpoint beside the field: `scene.ovaf` -> `scene.ovaf.ckpt`."""
    p = Path(field_path)
    return p.with_name(p.name + ".ckpt")


def save_checkpoint(path: Path, state: dict[str, Any]) -> None:
    with atomic_path(path) as tmp:
        torch.save(state, tmp)


def load_checkpoint(path: Path) -> dict[str, Any]:
    try:
        return torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:
        raise InputError(path, f"cannot resume: unreadable checkpoint ({type(exc).__name__}: {exc})") from None

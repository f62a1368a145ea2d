"""The query engine's load-time work (segment prior, observation columns) done once and kept in a file.

`QueryEngine` blends every head's coefficients with their segment means and appends the observations' block
(engine.py). For a large scene that is a second copy of the whole cache in memory; instead, the blended
and concatenated heads are streamed, block by block, into `<field>.prepared.safetensors` beside the feature
cache, which later opens map without reading (`FeatureCache.load(mmap=True)`). The file records the key it
was made for (feature file size and time, segment config, smoothing, whether observations are included,
`PREPARED_VERSION`) and is rebuilt when the key changes. The arithmetic per element is that of
`segments.smooth_coefficients` + `engine._with_observations` (the tests compare them bit for bit).
"""
from __future__ import annotations

import json
from pathlib import Path
from typing import Iterator

import numpy as np
import torch

from ..errors import InputError
from ..field.features import FeatureCache, HeadFeatures, map_safetensors, write_streaming
from ..field.observed import OBSERVED_PREFIX, observed_name
from ..scene.segments import SMOOTH_BLOCK, SegmentConfig

PREPARED_VERSION = 1
PREPARED_SUFFIX = ".prepared.safetensors"
MMAP_MIN_BYTES = 128 << 20  # caches at least this large are mapped (and prepared on disk) by default


def prepared_path_for(features_path: Path) -> Path:
    name = features_path.name
    stem = name[: -len(".features.safetensors")] if name.endswith(".features.safetensors") else features_path.stem
    return features_path.with_name(stem + PREPARED_SUFFIX)


def prepared_key(features_path: Path, smoothing: float, with_observed: bool) -> str:
    st = features_path.stat()
    return json.dumps({"version": PREPARED_VERSION, "features": [st.st_size, st.st_mtime_ns], "smoothing": smoothing,
                       "observed": bool(with_observed), "segments": SegmentConfig().digest() if smoothing > 0 else None},
                      sort_keys=True)


def _segment_means(coef: torch.Tensor, lab: torch.Tensor, alpha: float) -> torch.Tensor:
    """alpha * unit segment means, summed block by block in row order (the same sums as one index_add_)."""
    s = int(lab.max()) + 1
    sums = torch.zeros(s, coef.shape[1])
    for a in range(0, len(coef), SMOOTH_BLOCK):
        sums.index_add_(0, lab[a:a + SMOOTH_BLOCK], coef[a:a + SMOOTH_BLOCK].float())
    size = torch.bincount(lab, minlength=s).float()
    mean = sums / size.clamp_min(1)[:, None]
    return alpha * (mean / mean.norm(dim=1, keepdim=True).clamp_min(1e-12))


def _blend(coef: torch.Tensor, lab: torch.Tensor, mean: torch.Tensor | None, alpha: float, a: int) -> torch.Tensor:
    c = coef[a:a + SMOOTH_BLOCK]
    if mean is None:
        return c
    c = c.float()
    o = mean[lab[a:a + SMOOTH_BLOCK]].add_(c * (1 - alpha))
    return o.div_(o.norm(dim=1, keepdim=True).clamp_min_(1e-12)).to(coef.dtype)


def _plan(cache: FeatureCache, with_observed: bool) -> dict[str, tuple[HeadFeatures, HeadFeatures | None]]:
    plan = {}
    for h, hf in cache.heads.items():
        if h.startswith(OBSERVED_PREFIX):
            continue
        ob = cache.heads.get(observed_name(h)) if with_observed else None
        usable = ob is not None and ob.basis.shape[0] == hf.basis.shape[0] and ob.coef.shape[0] == hf.coef.shape[0]
        plan[h] = (hf, ob if usable else None)
    return plan


def build_prepared(cache: FeatureCache, segments: np.ndarray | None, smoothing: float, with_observed: bool,
                   out: Path, key: str) -> None:
    """Stream the blended, concatenated heads of `cache` into `out` (memory: the segment tables and one block)."""
    lab = torch.as_tensor(np.asarray(segments, np.int64)) if smoothing > 0 else None
    plan = _plan(cache, with_observed)
    specs, blocks_meta = {}, {}
    for h, (hf, ob) in plan.items():
        k = hf.basis.shape[1] + (ob.basis.shape[1] if ob is not None else 0)
        specs[f"{h}.basis"] = (np.float32, (hf.basis.shape[0], k))
        specs[f"{h}.coef"] = (np.dtype(str(hf.coef.dtype).replace("torch.", "")), (hf.coef.shape[0], k))
        blocks_meta[h] = [hf.basis.shape[1], ob.basis.shape[1] if ob is not None else 0]

    def blocks(name: str) -> Iterator[np.ndarray]:
        h, what = name.split(".")
        hf, ob = plan[h]
        if what == "basis":
            yield (torch.cat([hf.basis, ob.basis], 1) if ob is not None else hf.basis).numpy()
            return
        parts = [hf] + ([ob] if ob is not None else [])
        means = [_segment_means(p.coef, lab, smoothing) if lab is not None else None for p in parts]
        for a in range(0, hf.coef.shape[0], SMOOTH_BLOCK):
            bl = [_blend(p.coef, lab, m, smoothing, a).to(hf.coef.dtype) for p, m in zip(parts, means)]
            yield (torch.cat(bl, 1) if len(bl) > 1 else bl[0]).numpy()

    meta = {**cache.meta, "prepared": {"key": key, "blocks": blocks_meta}}
    write_streaming(out, specs, {"ovaf_meta": json.dumps(meta)}, blocks)


def open_prepared(path: Path, key: str) -> tuple[FeatureCache, dict[str, list[int]]] | None:
    """The mapped prepared cache and its heads' (field, observation) column counts, or None when `path` is
    missing, unreadable or made for another key."""
    if not path.is_file():
        return None
    try:
        meta, _ = map_safetensors(path)
        prep = json.loads(meta.get("ovaf_meta", "{}")).get("prepared") or {}
        if prep.get("key") != key:
            return None
        cache = FeatureCache.load(path, mmap=True)
    except (InputError, ValueError):
        return None
    cache.meta.pop("prepared", None)
    return cache, {h: list(v) for h, v in prep["blocks"].items()}


def column_weights(blocks: dict[str, list[int]], weight: float) -> dict[str, torch.Tensor]:
    """Per head with observations: (1 - weight) for the field's columns, weight for the observations'."""
    return {h: torch.cat([torch.full((kf,), 1.0 - weight), torch.full((ko,), weight)])
            for h, (kf, ko) in blocks.items() if ko > 0}

"""The query engine's load-time work (segment prior, observation columns) done once and kept in a file.

`QueryEngine` blends every head's coefficients with their segment means and appends the observations' block
(engine.py). For a large scene that is a second copy of the whole cache in memory; instead, the blended
and concatenated heads are streamed, block by block, into `<field>.prepared.safetensors` beside the feature
cache, which later opens map without reading (`FeatureCache.load(mmap=True)`). The file records the key it
was made for (feature file size and time, segment config, smoothing, the observations' weight,
`PREPARED_VERSION`) and is rebuilt when the key changes. The arithmetic per element is that of
`segments.smooth_coefficients` + `engine._with_observations`, in the cache's float16 (the tests compare them bit
for bit). A feature cache of at least QUANTISE_MIN_BYTES is prepared as int8 rows with a scale each
(`features.quantise_rows` of those float16 rows, tested bit for bit too): the scoring pass, bound by reading the
rows, reads one byte per coefficient with integer dot products (native/csrc/scores.cpp); smaller caches keep
the float16 values exactly (DECISIONS.md: the quantisation's effect on the metrics).
"""
from __future__ import annotations

import json
from pathlib import Path
from typing import Iterator

import numpy as np
import torch

from ..errors import InputError
from ..field.features import FeatureCache, HeadFeatures, map_safetensors, quantise_rows, write_streaming
from ..field.observed import OBSERVED_PREFIX, observed_name
from ..scene.segments import SMOOTH_BLOCK, SegmentConfig

PREPARED_VERSION = 3  # 3: unobserved points' field block filled; 2: int8 rows for large caches; 1: float16
PREPARED_SUFFIX = ".prepared.safetensors"
MMAP_MIN_BYTES = 128 << 20  # caches at least this large are mapped (and prepared on disk) by default
QUANTISE_MIN_BYTES = 512 << 20  # feature caches at least this large (~2 M points) are prepared as int8 rows


def quantised(features_path: Path) -> bool:
    """Whether the prepared file of this feature cache holds int8 rows (by the cache file's size)."""
    return features_path.stat().st_size >= QUANTISE_MIN_BYTES


def prepared_path_for(features_path: Path) -> Path:
    name = features_path.name
    stem = name[: -len(".features.safetensors")] if name.endswith(".features.safetensors") else features_path.stem
    return features_path.with_name(stem + PREPARED_SUFFIX)


def prepared_key(features_path: Path, smoothing: float, observed_weight: float) -> str:
    st = features_path.stat()
    return json.dumps({"version": PREPARED_VERSION, "features": [st.st_size, st.st_mtime_ns], "smoothing": smoothing,
                       "observed": float(observed_weight),
                       "segments": SegmentConfig().digest() if smoothing > 0 else None,
                       "int8": quantised(features_path)}, sort_keys=True)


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


def unobserved_filled(field: torch.Tensor, observed: torch.Tensor, weight: float) -> torch.Tensor:
    """(n, kf) field coefficient rows, those of points without an observation divided by (1 - weight).

    `observed`: the (n, ko) observation rows beside them, unit or zero (zero: no label sample reached the
    point, or, for the visual head, none inside a detection). Under the query's column weights such a point
    then scores the field's cosine, (1 - w) cos_f / (1 - w), not (1 - w) cos_f + w * 0: a missing
    observation is not a dissimilar one. Unchanged (the same tensor) for a weight outside (0, 1) or when every
    point is observed."""
    if not 0.0 < weight < 1.0:
        return field
    empty = observed.float().norm(dim=1) < 0.5
    if not bool(empty.any()):
        return field
    out = field.clone()
    out[empty] = (field[empty].float() / (1.0 - weight)).to(field.dtype)
    return out


def _plan(cache: FeatureCache, with_observed: bool) -> dict[str, tuple[HeadFeatures, HeadFeatures | None]]:
    plan = {}
    for h, hf in cache.heads.items():
        if h.startswith(OBSERVED_PREFIX):
            continue
        ob = cache.heads.get(observed_name(h)) if with_observed else None
        usable = ob is not None and ob.basis.shape[0] == hf.basis.shape[0] and ob.coef.shape[0] == hf.coef.shape[0]
        plan[h] = (hf, ob if usable else None)
    return plan


def build_prepared(cache: FeatureCache, segments: np.ndarray | None, smoothing: float, observed_weight: float,
                   out: Path, key: str, quantise: bool = False) -> None:
    """Stream the blended, concatenated heads of `cache` into `out`, as int8 rows with scales if `quantise`
    (memory: the segment tables, one block, and the rows' scales until they are written after the rows);
    observations are included for a weight above 0, and unobserved points' field rows filled for it
    (unobserved_filled)."""
    lab = torch.as_tensor(np.asarray(segments, np.int64)) if smoothing > 0 else None
    plan = _plan(cache, observed_weight > 0)
    specs, blocks_meta, scales = {}, {}, {}
    for h, (hf, ob) in plan.items():
        k = hf.basis.shape[1] + (ob.basis.shape[1] if ob is not None else 0)
        specs[f"{h}.basis"] = (np.float32, (hf.basis.shape[0], k))
        if quantise:
            specs[f"{h}.coef"] = (np.int8, (hf.coef.shape[0], k))
            specs[f"{h}.scale"] = (np.float32, (hf.coef.shape[0],))
            scales[h] = np.empty(hf.coef.shape[0], np.float32)
        else:
            specs[f"{h}.coef"] = (np.dtype(str(hf.coef.dtype).replace("torch.", "")), (hf.coef.shape[0], k))
        blocks_meta[h] = [hf.basis.shape[1], ob.basis.shape[1] if ob is not None else 0]

    def blocks(name: str) -> Iterator[np.ndarray]:
        h, what = name.split(".")
        hf, ob = plan[h]
        if what == "basis":
            yield (torch.cat([hf.basis, ob.basis], 1) if ob is not None else hf.basis).numpy()
            return
        if what == "scale":  # filled while the rows were written (they come first in `specs`)
            yield scales[h]
            return
        parts = [hf] + ([ob] if ob is not None else [])
        means = [_segment_means(p.coef, lab, smoothing) if lab is not None else None for p in parts]
        for a in range(0, hf.coef.shape[0], SMOOTH_BLOCK):
            bl = [_blend(p.coef, lab, m, smoothing, a).to(hf.coef.dtype) for p, m in zip(parts, means)]
            if len(bl) > 1:
                bl[0] = unobserved_filled(bl[0], bl[1], observed_weight)
            rows = torch.cat(bl, 1) if len(bl) > 1 else bl[0]
            if not quantise:
                yield rows.numpy()
                continue
            q, sc = quantise_rows(rows)
            scales[h][a:a + len(sc)] = sc.numpy()
            yield q.numpy()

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

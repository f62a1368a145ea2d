"""The query engine: instructions -> per-point scores -> selection -> regions -> grasp targets.

Scores (paper eq. 6, per head): cosine between the encoded instruction and each point's cached feature.
  affordance head: Sentence-BERT embedding of the instruction (the cache's "text_encoder");
  visual head: CLIP text embedding when the cache's "visual_encoder" is "clip:<model>", or the text
  encoder named after "text:" (the documented substitute when no CLIP model is used).
Combined score = weighted mean of the heads' cosines (QueryConfig's head weights); a cache or variant with
one head uses that head alone. All instructions of a call are encoded and scored together (one pass over the
feature matrix).

Observations (load time, once): a cache written by training also holds the labels' own per-point mean
embeddings (field/observed.py, the training-free fusion). Each head's score is then (1 - w) * the field's
cosine + w * the observations' cosine, w = QueryConfig.observed_weight (0 = the field alone); a point that no
label observed (a zero row) scores the field's cosine alone. At load the two
coefficient blocks of a head are concatenated, with the weights folded into the query vector, so a query is
still one mat-vec per head (of twice the width).

Segment prior (load time, once): the cached per-point features are blended with the mean feature of the
point's geometric segment (scene/segments.py: normal-, colour- and gap-bounded superpoints, cached per
scene), f' = normalise(alpha f_segment + (1 - alpha) f), alpha = QueryConfig.segment_alpha (0 disables it).
Label noise averages out within a surface patch while a handle, cut from its door by creases and colour,
keeps its own feature. Queries cost nothing extra.

Parts (per query): each region of an automatic selection is cut to its best part (regions.best_part), the
part being the vocabulary entry a point's feature decodes to (QueryConfig.refine_parts); then regions whose
mean score excess is well below the best region's leave the answer (regions.strong_regions). Then other
instances of the best region's part scoring a little below the threshold join as further regions
(QueryConfig.sibling_share). Last, the selection's points outside every listed region stay only where they
decode to a part a listed region is (QueryConfig.unlisted).
"""
from __future__ import annotations

import contextlib
import functools
import threading
import time
from pathlib import Path
from typing import Any, Callable, Iterator, Sequence

import numpy as np
import torch

from ..errors import InputError, OvafError
from .. import native
from ..field.features import FeatureCache, HeadFeatures, check_finite, features_path_for, release_pages
from ..field.io import check_compatible, read_field_meta
from ..field.observed import OBSERVED_PREFIX, observed_name
from ..perception.knowledge import Knowledge
from ..perception.text import TextEncoder
from ..scene.segments import ensure_segments, smooth_coefficients
from ..scene.store import SceneStore
from . import prepared, vocab
from .grasp import FrameViews, grasp_target
from .intent import (FITTING_AFFORDANCES, GRASP_AFFORDANCES, HANDOVER_REACH_M, instrument_text, is_handover,
                     names_a_thing, names_object, names_part)
from .regions import (PART_MIN_POINTS, XBlocks, apart, best_part, box_points, cell_majority, continuing_surface,
                      find_regions, in_box, strong_regions)
from ..scene.rooms import Room, read_rooms
from .rooms import room_scope
from .result import QueryResult, Region
from .colour import COLOUR_KEEP_SHARE, COLOUR_MIN_SHARE, colour_share, named_colours, white_reference
from .config import MIN_REGION_CELL_M, QueryConfig
from .threshold import select, sibling_threshold

MAX_QUERY_CHARS = 1000
F32_COPY_BYTES = 64 << 20  # float32 copies of the coefficients up to this size (see _init)
KERNEL_MAX_QUERIES = 2     # the compiled mat-vec up to this many queries; torch's GEMM beyond (DECISIONS.md)
STREAM_ROWS = 1 << 19      # rows of a mapped cache scored (and released) at a time: 32 MB at 32 columns
RUN_CHUNK = 16  # `run` scores this many instructions at a time (a float32 GEMM may round last bits otherwise)
DECODE_BLOCK = 1 << 16  # region points decoded to vocabulary entries at a time (bounded temporaries)
DECODE_CANDIDATES = 8   # a region's points decode among this many entries nearest its mean feature
RANKED_MEMO = 64  # point sets whose vocabulary cosines `_ranked` keeps (4096 indices each at most)
BLEED_REACH_M = 0.10  # how far beyond a region a surface it bled onto is followed
BLEED_MAX_REGIONS = 3  # regions on fittings, the largest by score mass, that the bleed cut looks at
BLEED_PLANE_VOXELS = 1.0  # how far off a flat patch's plane a point still lies on it, in scene voxels
BLEED_WIDTH_VOXELS = 1.0  # a flat patch's spread across its plane (std) of at least this, in voxels: a panel
ONE_OBJECT_REACH_CELLS = 2.0  # another object's region within this many region cells of the best one touches it
SIBLING_MAX_EXTENT = 2.0  # a further instance's box diagonal is at most this many times the best region's
PARALLEL_MIN_BYTES = 256 << 20  # caches this large score on all threads: the work outweighs the threads' waits


def _score_array(n: int, m: int) -> torch.Tensor:
    """An uninitialised (n, m) float32 tensor for scores, from numpy's allocator: it asks Linux for huge pages
    for large arrays and torch's does not, so a fresh large score array costs far fewer page faults
    (DECISIONS.md, fifth stop)."""
    return torch.from_numpy(np.empty((n, m), np.float32))


@contextlib.contextmanager
def _single_thread(enabled: bool) -> Iterator[None]:
    """Score a few queries of a small cache on one thread: a second OpenMP thread gains little on an idle machine
    and costs many times more as soon as another process competes for a core (docs/DECISIONS.md, query threads);
    the latency goals hold with one. Caches of PARALLEL_MIN_BYTES and more use every thread."""
    if not enabled or torch.get_num_threads() == 1:
        yield
        return
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        yield
    finally:
        torch.set_num_threads(n)


def load_visual_text_encoder(visual_encoder: str, text_encoder: TextEncoder) -> Any:
    """The encoder whose space the visual head lives in: CLIP's text tower ("clip:<model>"), or a sentence
    encoder ("text:<model>"; the affordance head's own when it names the same model)."""
    if visual_encoder.startswith("clip:"):
        from ..perception.models import ClipTextEncoder

        return ClipTextEncoder.load(visual_encoder[len("clip:"):])
    name = visual_encoder[len("text:"):] if visual_encoder.startswith("text:") else ""
    if not name or name == text_encoder.name:
        return text_encoder
    return TextEncoder.load(name)


def validate_texts(texts: Sequence[str]) -> list[str]:
    """Non-empty, bounded, valid-UTF-8 instructions (stripped), else OvafError."""
    if isinstance(texts, str):
        texts = [texts]
    if not texts:
        raise OvafError("no query text given")
    out = []
    for t in texts:
        if not isinstance(t, str):
            raise OvafError(f"query must be text, got {type(t).__name__}")
        try:
            t.encode("utf-8")
        except UnicodeEncodeError:
            raise OvafError("query text is not valid UTF-8") from None
        s = " ".join(t.split())
        if not s:
            raise OvafError("query text is empty")
        if len(s) > MAX_QUERY_CHARS:
            raise OvafError(f"query text is {len(s)} characters long (at most {MAX_QUERY_CHARS})")
        out.append(s)
    return out


class QueryEngine:
    """Answers instructions on one scene from its field's feature cache (the network is never run)."""

    def __init__(self, store: SceneStore, field_path: str | Path, config: QueryConfig | None = None,
                 mmap: bool | None = None):
        """`config`: default the [query] table saved beside the field (FIELD.config.toml), else QueryConfig().
        `mmap`: map the feature cache and keep the load-time blending in a file beside it (query/prepared.py)
        instead of reading and blending it in memory; default: for caches of at least MMAP_MIN_BYTES."""
        from ..config import query_config_for

        field_path = Path(field_path)
        config = config or query_config_for(field_path)
        # The header is read (and the file's extent checked) although queries use only the feature cache, so a
        # truncated or foreign field file is refused rather than answered from whatever cache sits beside it.
        check_compatible(field_path, read_field_meta(field_path), scene_fingerprint=store.fingerprint)
        fpath = features_path_for(field_path)
        if mmap is None:
            mmap = fpath.is_file() and fpath.stat().st_size >= prepared.MMAP_MIN_BYTES
        # A mapped cache's values are checked only if they are read: not when its prepared file is current
        # (that file was built from them after checking them, and is checked as it is mapped).
        cache = FeatureCache.load(fpath, mmap=bool(mmap), check_values=not mmap)
        self._init(store, cache, fpath, config, prepared_from=fpath if mmap else None)

    @classmethod
    def from_cache(cls, store: SceneStore, cache: FeatureCache, config: QueryConfig | None = None) -> "QueryEngine":
        """An engine on an in-memory cache (the cache itself is not modified by the segment prior)."""
        eng = cls.__new__(cls)
        eng._init(store, cache, "feature cache", config or QueryConfig())
        return eng

    def _init(self, store: SceneStore, cache: FeatureCache, where: Any, config: QueryConfig,
              prepared_from: Path | None = None) -> None:
        fp = cache.meta.get("scene_fingerprint")
        if fp != store.fingerprint:
            raise InputError(where, f"belongs to another scene (fingerprint {fp}, scene {store.path} has "
                                    f"{store.fingerprint}); train a field for this scene")
        cloud = store.cloud()
        if cache.num_points != len(cloud):
            raise InputError(where, f"has {cache.num_points} points, scene cloud has {len(cloud)}")
        self.config = config
        self._segments: np.ndarray | None = None  # the scene's geometric segments, kept once loaded
        self.smoothing = float(config.segment_alpha)
        self.observed = float(config.observed_weight)
        ready = self._prepared(store, cache, prepared_from) if prepared_from is not None else None
        if ready is not None:
            cache, self._column_weights = ready
        else:
            if self.observed <= 0:  # the field alone: the observation heads are not smoothed only to be dropped
                cache = FeatureCache({h: hf for h, hf in cache.heads.items() if not h.startswith(OBSERVED_PREFIX)},
                                     dict(cache.meta))
            if self.smoothing > 0:
                seg = self._segments = ensure_segments(store)
                cache = FeatureCache({h: HeadFeatures(hf.basis, smooth_coefficients(hf.coef, seg, self.smoothing))
                                      for h, hf in cache.heads.items()}, dict(cache.meta))
            cache, self._column_weights = _with_observations(cache, self.observed)
        self.store, self.cache = store, cache
        self.cloud = cloud
        self.threshold_config = config.threshold
        variant = str(cache.meta.get("field_variant", "full"))
        heads = [h for h in ("visual", "affordance") if h in cache.heads]
        if variant == "visual_only" and "visual" in heads:
            heads = ["visual"]
        elif variant == "affordance_only" and "affordance" in heads:
            heads = ["affordance"]
        if not heads:
            raise InputError(where, f"has no usable heads (has {sorted(cache.heads)})")
        w = config.head_weights
        self.weights = {h: float(w[h]) for h in heads if float(w.get(h, 0.0)) > 0} or {heads[0]: 1.0}
        self.text_encoder = TextEncoder.load(cache.meta.get("text_encoder"))
        self.visual_encoder = (load_visual_text_encoder(str(cache.meta.get("visual_encoder", "")), self.text_encoder)
                               if "visual" in self.weights else None)
        self.radius = max(3.0 * store.voxel, 0.015)  # a grasp target's neighbourhood
        self.region_cell = max(float(config.region_cell_voxels) * store.voxel, MIN_REGION_CELL_M)
        split = float(config.region_split_voxels) * store.voxel
        self.region_split = max(split, MIN_REGION_CELL_M) if split > 0 else None
        self.max_regions = int(config.max_regions)
        self.rooms = read_rooms(store.path)  # named boxes: "... in the kitchen" is answered inside it
        self._room_index: dict[str, np.ndarray] = {}
        self.views = FrameViews.from_records(store.frame_records)
        self.knowledge = Knowledge.load()
        self._coef_np = {h: hf.coef.numpy() for h, hf in cache.heads.items()}  # zero-copy views for gathers
        # One or two instructions go through the compiled half-precision mat-vec (native/csrc/scores.cpp), which
        # reads the coefficients at memory speed; quantised rows (a prepared cache) go through its integer
        # mat-vec for any number. Half-precision batches, and builds without the kernels' vector paths, use
        # torch; small caches keep float32 copies for that, as torch's half mat-vec is bound by conversion.
        kern = native.kernels()
        fast = kern is not None and all(
            kern.quant_matvec_vectorised(hf.coef.shape[1]) if hf.scale is not None else
            hf.coef.dtype == torch.float16 and kern.half_matvec_vectorised(hf.coef.shape[1])
            for hf in cache.heads.values())
        self._kernels = kern if fast else None
        self._coef_bytes = sum(hf.nbytes for hf in cache.heads.values())
        small = sum(hf.coef.numel() for hf in cache.heads.values()) * 4 <= F32_COPY_BYTES
        self._coef_f32 = {h: hf.rows() for h, hf in cache.heads.items()} if small else {}
        # A mapped cache is scored block by block, each block's pages dropped from the resident set once read:
        # the page cache keeps the file while memory allows, the process holds one block (DECISIONS.md).
        self._stream = cache.mapped and not small
        self._vocab: tuple[list[tuple[str, str, str]], dict[str, np.ndarray]] | None = None
        self._described = vocab.described_parts(cache.meta, self.knowledge)  # description -> (object, part)
        self._ranked_memo: dict[bytes, np.ndarray] = {}  # sampled point indices -> cosines with the vocabulary
        self._desc_emb: np.ndarray | None = None  # unit text embeddings of the vocabulary's descriptions
        self._xblocks: XBlocks | None = None  # the cloud's x-range index for box queries, on first need
        self._white: float | None = None  # the cloud's white reference (query/colour.py), on first colour word
        self._scratch_scores = threading.local()  # _scratch's kept array, one per thread answering
        self._vocabulary()  # part of loading: the first query should not pay for naming regions

    def _prepared(self, store: SceneStore, cache: FeatureCache, fpath: Path):
        """(mapped prepared cache, column weights), built first when missing or stale; None when the folder
        cannot hold it (the blending then happens in memory)."""
        path = prepared.prepared_path_for(fpath)
        key = prepared.prepared_key(fpath, self.smoothing, self.observed)
        got = prepared.open_prepared(path, key)
        if got is None:
            check_finite(fpath, cache)
            try:
                seg = self._segments = ensure_segments(store) if self.smoothing > 0 else None
                prepared.build_prepared(cache, seg, self.smoothing, self.observed, path, key,
                                        quantise=prepared.quantised(fpath))
            except OSError:
                return None
            got = prepared.open_prepared(path, key)
        if got is None:
            return None
        pcache, blocks = got
        return pcache, prepared.column_weights(blocks, self.observed)

    # --- scoring -------------------------------------------------------------------------------
    def _encode(self, texts: list[str]) -> dict[str, np.ndarray]:
        q: dict[str, np.ndarray] = {}
        if "affordance" in self.weights:
            q["affordance"] = self.text_encoder.encode(texts)
        if "visual" in self.weights:
            q["visual"] = q["affordance"] if self.visual_encoder is self.text_encoder and "affordance" in q \
                else self.visual_encoder.encode(texts)
        return q

    def _head_scores(self, head: str, q: np.ndarray, weight: float = 1.0, out: torch.Tensor | None = None
                     ) -> torch.Tensor:
        """(N, m) float32 cosines of every point with m query vectors, times `weight`, in one pass over the
        coefficients (the weight scales the projected queries, not the scores); into `out` when given."""
        hf = self.cache.heads[head]
        qt = torch.as_tensor(np.asarray(q, np.float32))
        if qt.shape[1] != hf.basis.shape[0]:
            raise InputError(self.store.path, f"{head} head has dim {hf.basis.shape[0]} but the query encoder "
                                              f"gives {qt.shape[1]}: field and encoder do not match")
        qt = qt / qt.norm(dim=1, keepdim=True).clamp_min(1e-12)
        qk = hf.basis.T @ qt.T                   # (k, m)
        if head in self._column_weights:         # field and observation blocks: (1 - w) and w
            qk = qk * self._column_weights[head][:, None]
        if weight != 1.0:
            qk = qk * weight
        kernel = self._kernels is not None and (hf.scale is not None or qk.shape[1] <= KERNEL_MAX_QUERIES)
        f32 = None if kernel else self._coef_f32.get(head)
        if out is None:
            out = _score_array(hf.coef.shape[0], qk.shape[1])
        if f32 is not None:
            return self._block_scores(f32, None, qk, out)
        rows = STREAM_ROWS if self._stream else max(1, hf.coef.shape[0])
        for start in range(0, hf.coef.shape[0], rows):  # a mapped cache: read a block, then let it go
            block = hf.coef[start:start + rows]
            scale = None if hf.scale is None else hf.scale[start:start + rows]
            self._block_scores(block, scale, qk, out[start:start + len(block)])
            if self._stream:
                release_pages(block)
                if scale is not None:
                    release_pages(scale)
        return out

    def _block_scores(self, coef: torch.Tensor, scale: torch.Tensor | None, qk: torch.Tensor,
                      out: torch.Tensor) -> torch.Tensor:
        """`out` (n, m) float32, contiguous, filled with the products of (n, k) coefficient rows (times `scale`
        where quantised) with the (k, m) projected queries."""
        if self._kernels is not None and scale is not None:
            self._kernels.quant_matvec_out(coef, scale, qk.T.contiguous(), out)
        elif self._kernels is not None and coef.dtype == torch.float16 and qk.shape[1] <= KERNEL_MAX_QUERIES:
            self._kernels.half_matvec_out(coef, qk.T.contiguous(), out)
        elif scale is not None:  # the reference of the integer kernel (float32 rows: the query is not rounded)
            torch.mm(coef.float(), qk, out=out).mul_(scale[:, None])
        elif coef.dtype == torch.float32:
            if qk.shape[1] == 1:
                torch.mv(coef, qk[:, 0], out=out[:, 0])
            else:
                torch.mm(coef, qk, out=out)
        else:
            q = qk.to(coef.dtype)
            out.copy_(torch.mv(coef, q[:, 0])[:, None] if q.shape[1] == 1 else coef @ q)
        return out

    def scores(self, texts: list[str], keep_heads: bool = True
               ) -> tuple[np.ndarray, dict[str, np.ndarray], dict[str, float]]:
        """Combined (N, m) scores, per-head (N, m) cosines (empty unless `keep_heads`) and timings (ms) for
        validated texts."""
        with _single_thread(len(texts) <= 8 and self._coef_bytes < PARALLEL_MIN_BYTES):
            return self._scores(texts, keep_heads)

    def _scores(self, texts: list[str], keep_heads: bool
                ) -> tuple[np.ndarray, dict[str, np.ndarray], dict[str, float]]:
        t0 = time.perf_counter()
        q = self._encode(texts)
        t1 = time.perf_counter()
        total_w = sum(self.weights.values())
        combined: torch.Tensor | None = None
        per_head = {}
        for head, w in self.weights.items():
            if keep_heads:
                s = self._head_scores(head, q[head])
                per_head[head] = s
                if combined is None:
                    combined = torch.mul(s, w / total_w, out=_score_array(*s.shape))
                else:
                    combined.add_(s, alpha=w / total_w)
            elif combined is None:  # the first head's weighted cosines are the combined scores' start
                combined = self._head_scores(head, q[head], w / total_w)
            else:
                combined.add_(self._head_scores(head, q[head], w / total_w, out=self._scratch(combined.shape)))
        t2 = time.perf_counter()
        out = combined.numpy()
        return out, {h: v.numpy() for h, v in per_head.items()}, {"encode": (t1 - t0) * 1e3, "similarity": (t2 - t1) * 1e3}

    def _scratch(self, shape: torch.Size) -> torch.Tensor:
        """An uninitialised float32 array of `shape` for a head's weighted cosines before they are added to the
        combined scores; one instruction's is kept for the thread's next (a fresh large array costs page
        faults), a batch's is not (it can be large)."""
        if shape[1] > 1:
            return _score_array(*shape)
        kept = getattr(self._scratch_scores, "array", None)
        if kept is None or kept.shape != shape:
            kept = self._scratch_scores.array = _score_array(*shape)
        return kept

    # --- public --------------------------------------------------------------------------------
    def run(self, texts: Sequence[str], threshold: float | None = None, top_k: int | None = None,
            targets: bool = True, keep_heads: bool = False) -> list[QueryResult]:
        """Answer each instruction: scores, selection, regions (best first) and a grasp target per region.
        Instructions are scored RUN_CHUNK at a time (the (N, m) score arrays stay bounded); `keep_heads`: each
        result also keeps its per-head cosines, for inspection (two more (N,) arrays each, and passes over the
        cloud to fill them: without them each head's weighted cosines are added into the scores directly)."""
        if threshold is not None and top_k is not None:
            raise OvafError("give either a threshold or top-k, not both")
        if top_k is not None and int(top_k) < 1:
            raise OvafError(f"top-k must be >= 1, got {top_k}")
        if threshold is not None and not np.isfinite(threshold):
            raise OvafError(f"threshold must be a finite number, got {threshold}")
        texts = validate_texts(texts)
        starts = list(range(0, len(texts), RUN_CHUNK))
        if len(starts) > 1 and len(texts) - starts[-1] <= 2:
            starts.pop()  # one or two instructions take the mat-vec path: a short tail joins the chunk before
        results: list[QueryResult] = []
        for a, b in zip(starts, starts[1:] + [len(texts)]):
            results += self._answer(texts[a:b], threshold, top_k, targets, keep_heads)
        return results

    def _answer(self, texts: list[str], threshold: float | None, top_k: int | None, targets: bool,
                keep_heads: bool) -> list[QueryResult]:
        scoped = [(instrument_text(t), room) for t, room in (room_scope(t, self.rooms) for t in texts)]
        all_scores, heads, shared_ms = self.scores([t for t, _ in scoped], keep_heads)
        xyz, normals = self.cloud.xyz, self.cloud.normals
        results = []
        for j, text in enumerate(texts):
            t0 = time.perf_counter()
            s = np.ascontiguousarray(all_scores[:, j]) if all_scores.shape[1] > 1 else all_scores[:, 0]
            room = scoped[j][1]
            if room is None:
                sel = select(s, threshold=threshold, top_k=top_k, cfg=self.threshold_config)
            else:  # the selection among the room's points, by the room's own histogram
                inside = self._room_points(room)
                sel = select(np.ascontiguousarray(s[inside]), threshold=threshold, top_k=top_k,
                             cfg=self.threshold_config)
                sel.indices = inside[sel.indices]
            t1 = time.perf_counter()
            regions = self._regions(s, sel.indices, sel.threshold)
            automatic, grasp, thing = sel.mode in ("auto", "fallback"), is_handover(text), names_a_thing(text)
            if self.config.refine_parts and automatic and not thing:
                sel.indices, regions = self._refine_parts(s, sel.indices, sel.threshold, regions, grasp=grasp)
            named = self.config.refine_parts and automatic and not grasp and thing
            if named:  # parted first: a small named part ("the tap") is not judged with its object's basin
                regions = self._parted(s, regions, sel.threshold)
            if automatic and not grasp:
                sel.indices, regions = self._strong_regions(sel.indices, regions, text if named else None)
            # the band below the threshold that other parts and further instances are taken from: one pass
            band = functools.cache(lambda: self._band(s, sel.threshold, None if room is None else inside))
            if named:
                if sel.mode == "auto":
                    sel.indices, regions = self._other_parts(text, s, sel.indices, regions, band)
            if sel.mode == "auto" and not grasp and regions:
                sel.indices, regions = self._siblings(s, sel.indices, regions, band)
            if automatic and regions and self.config.cut_bleed:
                sel.indices, regions = self._unbled(s, sel.indices, regions, sel.threshold)
            if automatic and len(regions) > 1:
                sel.indices, regions = self._reranked(scoped[j][0], sel.indices, regions)
                if self.config.one_part and not grasp and not thing:
                    sel.indices, regions = self._one_part(scoped[j][0], sel.indices, regions)
                if self.config.one_object and named:
                    sel.indices, regions = self._one_object(sel.indices, regions)
                if self.config.named_part and named:
                    sel.indices, regions = self._named_part(text, sel.indices, regions)
            if automatic and regions and self.config.unlisted:
                sel.indices = self._unlisted(sel.indices, regions)
            t2 = time.perf_counter()
            if targets:
                for r in regions:
                    aff, sf3d, part = self._name_region(r.point_indices)
                    r.target = grasp_target(r, xyz, normals, s, sel.threshold, self.views, aff, sf3d,
                                            radius=self.radius, part=part)
            t3 = time.perf_counter()
            timing = {**shared_ms, "threshold": (t1 - t0) * 1e3, "regions": (t2 - t1) * 1e3,
                      "targets": (t3 - t2) * 1e3}
            timing["total"] = sum(timing.values())
            results.append(QueryResult(query=text, scores=s, threshold=float(sel.threshold), selected=sel.indices,
                                       regions=regions, mode=sel.mode, timing_ms=timing,
                                       head_scores={h: v[:, j] for h, v in heads.items()} if keep_heads else {},
                                       room=None if room is None else room.name))
        if self._stream:  # naming the regions read the selection's rows, scattered over the file: let them go
            for hf in self.cache.heads.values():
                release_pages(hf.coef)
                if hf.scale is not None:
                    release_pages(hf.scale)
        return results

    def _regions(self, s: np.ndarray, selected: np.ndarray, threshold: float) -> list:
        return find_regions(self.cloud.xyz, s, selected, threshold, radius=self.region_cell,
                            max_regions=self.max_regions, split_radius=self.region_split)

    def _strong_regions(self, selected: np.ndarray, regions: list, named: str | None = None
                        ) -> tuple[np.ndarray, list]:
        """(selection, regions) without the weak regions (regions.strong_regions, QueryConfig.weak_region_share)
        that are another part than every strong one: a weak region naming the same (object, part) as a strong
        one is another instance of the answer (a drawer handle in the next room), and stays. So does, for a bare
        noun phrase `named` that says a strong region's object by name or synonym but not its part
        (intent.names_object: "the green bottle"), another part of that object (the body beside a strongly
        scoring cap); "the tap" names no object of the knowledge, and its faucet's weak basin leaves. Without a
        vocabulary to name them, every region stays."""
        strong = strong_regions(regions, float(self.config.weak_region_share))
        if len(strong) == len(regions) or not self._vocabulary()[1]:
            return selected, regions
        ids = {id(r) for r in strong}
        names = {self._part_of(r.point_indices) for r in strong}
        whole = [] if named is None else [n for n in names if self._names_whole(named, n)]
        weak = {i for i, r in enumerate(regions) if id(r) not in ids
                and (n := self._part_of(r.point_indices)) not in names and not any(_same_object(n, w) for w in whole)}
        return _without(selected, regions, weak)

    def _parted(self, s: np.ndarray, regions: list, threshold: float) -> list:
        """A named thing's regions, each parted by decoded (object, part): "the fridge" answers its door and its
        handle as two regions, so each part is an instance of its own. The selection is unchanged; points of
        parts with fewer than PART_MIN_POINTS points join the region's largest part."""
        if not self._vocabulary()[1]:
            return regions
        entries = self._vocabulary()[0]
        out, parted = [], False
        for r in regions:
            decoded, inverse = np.unique(self._decoded(r.point_indices, whole_object=True), return_inverse=True)
            names: dict = {}
            key = np.array([names.setdefault(self._entry_name(entries[e][1]), len(names)) for e in decoded])[inverse]
            ids, counts = np.unique(key, return_counts=True)
            big = ids[counts >= PART_MIN_POINTS]
            if len(big) < 2:
                out.append(r)
                continue
            key[~np.isin(key, big)] = ids[np.argmax(counts)]
            for k in big:
                out += self._regions(s, r.point_indices[key == k], threshold)
            parted = True
        if not parted:
            return regions
        out.sort(key=lambda r: -r.score)  # stable: equal masses keep their order
        return out[:self.max_regions]

    def _band(self, s: np.ndarray, threshold: float, inside: np.ndarray | None) -> tuple[float, np.ndarray]:
        """(low, indices): sibling_threshold of the scores of `inside` (every point when None) and the points
        of `inside` scoring in (low, threshold], ascending."""
        pool = s if inside is None else s[inside]
        low = sibling_threshold(pool, threshold, float(self.config.sibling_share))
        band = np.flatnonzero((pool > low) & (pool <= threshold))
        return low, band if inside is None else inside[band]

    def _appended(self, selected: np.ndarray, regions: list, new: list) -> tuple[np.ndarray, list]:
        """(selection, regions) with the first of `new` appended, up to `max_regions` regions in all."""
        new = new[:self.max_regions - len(regions)]
        if not new:
            return selected, regions
        return np.union1d(selected, np.concatenate([r.point_indices for r in new])), regions + new

    def _other_parts(self, text: str, s: np.ndarray, selected: np.ndarray, regions: list,
                     band: Callable[[], tuple[float, np.ndarray]]) -> tuple[np.ndarray, list]:
        """(selection, regions) with the named thing's other parts appended, unless `text` names the best
        region's part (intent.names_part: "the fridge door" asks for the door alone). They are the points of
        the `band` below the threshold (`_band`) near the best region (its box grown by HANDOVER_REACH_M) that
        decode to a part of the best region's object which no region holds yet (a kettle's handle scores below
        its body for "the kettle"), as most of their cell's such points, in regions of PART_MIN_POINTS points
        or more, up to `max_regions` regions in all."""
        if float(self.config.sibling_share) >= 1 or not regions or len(regions) >= self.max_regions \
                or not self._vocabulary()[1]:
            return selected, regions
        entries = self._vocabulary()[0]
        best = self._part_of(regions[0].point_indices)
        if not isinstance(best, tuple) or not best[0] or names_part(text, best[1]):
            return selected, regions
        held = {self._part_of(r.point_indices) for r in regions}
        other = np.array([isinstance(n := self._entry_name(d), tuple) and n[0] == best[0] and n not in held
                          for _, d, _ in entries])
        if not other.any():
            return selected, regions
        low, near = band()
        xyz = self.cloud.xyz
        p = xyz[regions[0].point_indices]
        lo, hi = p.min(axis=0) - HANDOVER_REACH_M, p.max(axis=0) + HANDOVER_REACH_M
        near = in_box(xyz, lo, hi, near)
        if near.size < PART_MIN_POINTS:
            return selected, regions
        flags = other[self._decoded(near, every_entry=True)]
        cand = near[cell_majority(xyz[near], flags, self.region_cell)]
        if cand.size < PART_MIN_POINTS:
            return selected, regions
        new = [r for r in self._regions(s, cand, low) if len(r.point_indices) >= PART_MIN_POINTS]
        return self._appended(selected, regions, new)

    def _siblings(self, s: np.ndarray, selected: np.ndarray, regions: list,
                  band: Callable[[], tuple[float, np.ndarray]]) -> tuple[np.ndarray, list]:
        """(selection, regions) with further instances of the best region's (object, part) appended
        (QueryConfig.sibling_share): the points of the `band` below the threshold (`_band`) that are apart
        from the selection (regions.apart) and decode to that part, as most of their cell's such points
        (regions.cell_majority), parted into regions of PART_MIN_POINTS points or more and at most
        SIBLING_MAX_EXTENT times the best region's box diagonal (an instance of a part is about its size: a
        fridge door decoding like its handle is no handle), up to `max_regions` regions in all."""
        if float(self.config.sibling_share) >= 1 or len(regions) >= self.max_regions or not self._vocabulary()[1]:
            return selected, regions
        low, cand = band()
        if cand.size < PART_MIN_POINTS:
            return selected, regions
        cand = cand[apart(self.cloud.xyz, selected, cand, self.region_cell)]  # first: fewer points to decode
        if cand.size < PART_MIN_POINTS:
            return selected, regions
        name = self._part_of(regions[0].point_indices)
        same = np.array([self._entry_name(d) == name for _, d, _ in self._vocabulary()[0]])
        cand = cand[cell_majority(self.cloud.xyz[cand], same[self._decoded(cand, every_entry=True)],
                                  self.region_cell)]
        if cand.size < PART_MIN_POINTS:
            return selected, regions
        reach = SIBLING_MAX_EXTENT * float(np.linalg.norm(regions[0].extent))
        new = [r for r in self._regions(s, cand, low)
               if len(r.point_indices) >= PART_MIN_POINTS and float(np.linalg.norm(r.extent)) <= reach]
        return self._appended(selected, regions, new)

    def _unbled(self, s: np.ndarray, selected: np.ndarray, regions: list, threshold: float
                ) -> tuple[np.ndarray, list]:
        """(selection, regions) without the flat patches of surfaces that run on beyond a region of a fitting
        (a part whose entry's affordance is in intent.FITTING_AFFORDANCES: a handle pulled, a knob turned, a
        button pressed; of those, the BLEED_MAX_REGIONS largest by score mass), found by
        regions.continuing_surface within BLEED_REACH_M of the region. A fridge handle's labels bleed onto the
        door around it, and score as the handle does, but the door's plane goes on past the region while the
        handle stands off it. The rest of a cut region is parted into regions again; a region with fewer than
        PART_MIN_POINTS points off such patches is a patch, and leaves the answer, unless every region is one
        (a switch plate nearly flush with its wall)."""
        xyz, normals = self.cloud.xyz, self.cloud.normals
        entries, tables = self._vocabulary()
        if normals is None or not len(normals) or not tables:
            return selected, regions
        if self._segments is None:
            self._segments = ensure_segments(self.store)
        tol = max(BLEED_PLANE_VOXELS * self.store.voxel, MIN_REGION_CELL_M)
        around = functools.partial(box_points, xyz, self._blocks())
        fittings = [r for r in regions if len(r.point_indices) >= PART_MIN_POINTS
                    and entries[self._ranked(r.point_indices, 1)[0][0]][0] in FITTING_AFFORDANCES]
        looked = {id(r) for r in sorted(fittings, key=lambda r: -r.score)[:BLEED_MAX_REGIONS]}
        out, drop, patches = [], [], []
        for r in regions:
            idx = r.point_indices
            if id(r) not in looked:
                out.append(r)
                continue
            patch = continuing_surface(xyz, normals, self._segments, idx, around, BLEED_REACH_M, self.region_cell,
                                       tol, width=BLEED_WIDTH_VOXELS * self.store.voxel)
            if not patch.any():
                out.append(r)
            elif int((~patch).sum()) < PART_MIN_POINTS:
                patches.append(r)
            else:
                drop.append(idx[patch])
                out += self._regions(s, idx[~patch], threshold)
        if not out:  # every region is a patch: a flush switch plate, say; nothing is cut
            return selected, regions
        drop += [r.point_indices for r in patches]
        if not drop:
            return selected, regions
        out.sort(key=lambda r: -r.score)  # stable: equal masses keep their order
        return np.setdiff1d(selected, np.concatenate(drop)), out[:self.max_regions]

    def _reranked(self, text: str, selected: np.ndarray, regions: list) -> tuple[np.ndarray, list]:
        """(selection, regions) ranked by score mass times exp(text_rank * (t - max t)) times
        exp(colour_rank * (c - max c)), then without the other-coloured instances.
        - t: the cosine of the instruction's text embedding with the description of the vocabulary entry the
          region's mean feature matches best (QueryConfig.text_rank; none without a vocabulary).
        - c: the share of the region's points in the colours the instruction names (query/colour.py,
          QueryConfig.colour_rank). It counts only when some region reaches COLOUR_MIN_SHARE; below that, the
          capture does not show the colour.
        A region then leaves the answer when its colour share is below COLOUR_KEEP_SHARE of that of a region
        ranked before it that names the same (object, part) or another object: the red marker for "the black
        marker", the banana for "the red fruit". Another part of that region's object stays (the blue cap of
        "the green bottle")."""
        entries, tables = self._vocabulary()
        weight = np.array([r.score for r in regions], np.float64)
        named = [self._ranked(r.point_indices, 1)[0][0] for r in regions] if tables else []
        if named and float(self.config.text_rank) > 0:
            t = self._text_match(text, named)
            weight *= np.exp(float(self.config.text_rank) * (t - t.max()))
        colours = named_colours(text) if float(self.config.colour_rank) > 0 else []
        if colours:
            if self._white is None:
                self._white = white_reference(self.cloud.rgb)
            c = np.array([colour_share(self.cloud.rgb[r.point_indices], colours, self._white) for r in regions])
            if c.max() < COLOUR_MIN_SHARE:
                colours = []
            else:
                weight *= np.exp(float(self.config.colour_rank) * (c - c.max()))
        order = np.argsort(-weight, kind="stable")
        if not colours or not named:
            return selected, [regions[i] for i in order]
        keep, best_share = [], {}
        for i in order:
            name = self._entry_name(entries[named[i]][1])
            rivals = [v for k, v in best_share.items() if k == name or not _same_object(k, name)]
            if rivals and c[i] < COLOUR_KEEP_SHARE * max(rivals):
                continue
            best_share.setdefault(name, c[i])
            keep.append(i)
        if len(keep) < len(order):
            kept = set(keep)
            gone = np.concatenate([regions[i].point_indices for i in order if i not in kept])
            selected = np.setdiff1d(selected, gone, assume_unique=True)
        return selected, [regions[i] for i in keep]

    def _text_match(self, text: str, named: list[int]) -> np.ndarray:
        """(R,) cosines of the instruction's text embedding with the descriptions of vocabulary entries `named`."""
        if self._desc_emb is None:
            e = np.asarray(self.text_encoder.encode([d for _, d, _ in self._vocabulary()[0]]), np.float64)
            self._desc_emb = e / np.maximum(np.linalg.norm(e, axis=1, keepdims=True), 1e-12)
        q = np.asarray(self.text_encoder.encode([text])[0], np.float64)
        return self._desc_emb[named] @ (q / max(float(np.linalg.norm(q)), 1e-12))

    def _one_part(self, text: str, selected: np.ndarray, regions: list) -> tuple[np.ndarray, list]:
        """(selection, regions) of an action instruction, ranked, without the regions of the best region's
        object that decode to another of its parts: one acts on one part ("start the microwave": its buttons,
        not its handle scoring alike). Further instances of the part stay, and so do other objects' regions
        unless their text factor exp(text_rank * (t - t of the best region)) is below QueryConfig.text_keep
        (the keyboard outweighing the mouse for "click with the mouse")."""
        if len(regions) < 2 or not self._vocabulary()[1]:
            return selected, regions
        named = [self._ranked(r.point_indices, 1)[0][0] for r in regions]
        names = [self._entry_name(self._vocabulary()[0][e][1]) for e in named]
        top = names[0]
        if not isinstance(top, tuple):
            return selected, regions
        gone = _other_parts(names, top)
        keep, rank = float(self.config.text_keep), float(self.config.text_rank)
        if keep > 0 and rank > 0:
            t = self._text_match(text, named)
            factor = np.exp(rank * (t - t[0]))
            gone |= {i for i, n in enumerate(names) if not _same_object(n, top) and factor[i] < keep}
        return _without(selected, regions, gone)

    def _one_object(self, selected: np.ndarray, regions: list) -> tuple[np.ndarray, list]:
        """(selection, regions) of a bare noun phrase's answer less the regions of objects other than the best
        region's that lie apart from it (`regions.apart` at twice the regions' cell): "the tap" names one thing,
        not the kettle beside it. A piece touching the best region stays whatever it decodes to (an apple's
        side read as the banana)."""
        best = self._part_of(regions[0].point_indices)
        reach = ONE_OBJECT_REACH_CELLS * self.region_cell
        gone = {i for i, r in enumerate(regions) if i and not _same_object(self._part_of(r.point_indices), best)
                and apart(self.cloud.xyz, regions[0].point_indices, r.point_indices, reach).all()}
        return _without(selected, regions, gone)

    def _named_part(self, text: str, selected: np.ndarray, regions: list) -> tuple[np.ndarray, list]:
        """(selection, regions) of a bare noun phrase's ranked answer without the regions of the best region's
        object that decode to another part, unless the phrase names that whole object (QueryConfig.named_part).
        Further instances of the part stay."""
        if len(regions) < 2:
            return selected, regions
        names = [self._part_of(r.point_indices) for r in regions]
        if not isinstance(names[0], tuple) or self._names_whole(text, names[0]):
            return selected, regions
        return _without(selected, regions, _other_parts(names, names[0]))

    def _names_whole(self, text: str, name: tuple[str, str] | str) -> bool:
        """Whether `text` says the object of vocabulary name (object, part) by name or synonym without naming
        the part (intent.names_object, names_part): "the green bottle" for the bottle's cap, not "the cap"."""
        return isinstance(name, tuple) and names_object(text, [name[0]] + self.knowledge.synonyms(name[0])) \
            and not names_part(text, name[1])

    def _part_of(self, idx: np.ndarray) -> tuple[str, str] | str:
        """(object, part) the entry best matching the mean feature at idx was written for; its description
        when the vocabulary does not say."""
        best = self._ranked(idx, 1)
        return self._entry_name(best[0][1] if best else "")

    def _entry_name(self, description: str) -> tuple[str, str] | str:
        """What a vocabulary entry names: the (object, part) its description was written for, else the
        description itself."""
        return self._described.get(description) or description

    def _refine_parts(self, s: np.ndarray, selected: np.ndarray, threshold: float, regions: list,
                      grasp: bool = False) -> tuple[np.ndarray, list]:
        """(selection, regions) with each region cut to its best decoded part (regions.best_part; `grasp`:
        a hand-over request, whose grasping parts compete first, query/intent.py). A cut region's remaining
        points are parted into regions again (a cut can leave two handles of one cabinet apart); the regions
        are ranked by score mass again and the first `max_regions` kept."""
        if not self._vocabulary()[1]:  # nothing to decode the points to: the regions stay as found
            return selected, regions
        preferred = None
        if grasp:
            entries = self._vocabulary()[0]
            preferred = np.array([i for i, (aff, _, _) in enumerate(entries) if aff in GRASP_AFFORDANCES], np.int64)
        drop, out = [], []
        for r in regions:
            keep = best_part(self._decoded(r.point_indices), s[r.point_indices], preferred=preferred)
            if keep is None:
                out.append(r)
                continue
            drop.append(r.point_indices[~keep])
            out += self._regions(s, r.point_indices[keep], threshold)
        if drop:
            selected = np.setdiff1d(selected, np.concatenate(drop), assume_unique=True)
            out.sort(key=lambda r: -r.score)  # stable: equal masses keep their order
            regions = out[:self.max_regions]
        if grasp and regions:
            selected, regions[0] = self._handover_part(s, selected, threshold, regions[0], preferred)
        return selected, regions

    def _unlisted(self, selected: np.ndarray, regions: list) -> np.ndarray:
        """The selection less its points outside every listed region that decode (among every vocabulary entry)
        to a part no listed region is. Only `max_regions` regions are listed, and the rules above part and
        judge those alone: a selection's further points are further instances of the answer (the fifteenth
        drawer handle of a floor) or the unjudged surfaces such instances sit on (door panels around further
        handles); the first stay, the second leave. Without a vocabulary the selection stays."""
        if not self._vocabulary()[1]:
            return selected
        listed = np.concatenate([r.point_indices for r in regions])
        rest = np.setdiff1d(selected, listed, assume_unique=True)
        if rest.size == 0:
            return selected
        names = {self._part_of(r.point_indices) for r in regions}
        answer = [i for i, (_, d, _) in enumerate(self._vocabulary()[0]) if self._entry_name(d) in names]
        kept = rest[np.isin(self._decoded(rest, every_entry=True), answer)]
        return np.union1d(listed, kept) if kept.size < rest.size else selected

    def _handover_part(self, s: np.ndarray, selected: np.ndarray, threshold: float, region: Region,
                       grasping: np.ndarray) -> tuple[np.ndarray, Region]:
        """A hand-over request's best region moved to its object's grasping part (intent.HANDOVER_REACH_M):
        when the region decodes mostly to a part without a grasping affordance (a knife's blade), the cloud
        points within reach of it that decode to a grasping part of the same object (the knife's handle) answer
        instead, as the largest of their regions, first whatever its score mass (its points may lie below the
        threshold). Unchanged when there is no such part."""
        entries = self._vocabulary()[0]
        labels, counts = np.unique(self._decoded(region.point_indices), return_counts=True)
        main = int(labels[np.argmax(counts)])
        obj = self._object_of(entries[main][1])
        if main in grasping or not obj:
            return selected, region
        own = np.array([i for i in grasping if self._object_of(entries[i][1]) == obj], np.int64)
        if own.size == 0:
            return selected, region
        xyz = self.cloud.xyz
        p = xyz[region.point_indices]
        lo, hi = p.min(axis=0) - HANDOVER_REACH_M, p.max(axis=0) + HANDOVER_REACH_M
        near = box_points(xyz, self._blocks(), lo, hi)
        cand = near[np.isin(self._decoded(near, every_entry=True), own)]
        if cand.size < PART_MIN_POINTS:
            return selected, region
        best = max(self._regions(s, cand, threshold), key=lambda r: len(r.point_indices))
        selected = np.union1d(np.setdiff1d(selected, region.point_indices, assume_unique=True), best.point_indices)
        return selected, best

    def _blocks(self) -> XBlocks:
        """The cloud's x-range index for box queries (regions.XBlocks), built on first need."""
        if self._xblocks is None:
            self._xblocks = XBlocks(self.cloud.xyz[:, 0])
        return self._xblocks

    def _object_of(self, description: str) -> str:
        """The object a vocabulary description was written for ("" when unknown)."""
        return self._described.get(description, ("", ""))[0]

    def _decoded(self, idx: np.ndarray, every_entry: bool = False, whole_object: bool = False) -> np.ndarray:
        """(M,) vocabulary index of the entry whose description best matches each point's feature, among the
        DECODE_CANDIDATES entries nearest the points' mean feature (among all with `every_entry`: points of
        several things; with `whole_object`, also every part of the nearest entry's object: a thin part of a
        large thing, the fridge's handle on its door, is seldom near the mean of the thing's points); argmax of
        the cosines, which a row's norm and quantisation scale, both positive, do not change. The products run
        in torch, as scoring does: numpy's BLAS keeps threads of its own spinning after a product, which take
        the cores from the next scoring pass (DECISIONS.md, tenth stop)."""
        if len(idx) == 0:
            return np.zeros(0, np.int64)
        head, table = next(iter(self._vocabulary()[1].items()))  # callers check that there is a table
        if every_entry:
            cand = np.arange(len(table))
        else:
            near = [i for i, _, _ in self._ranked(idx, DECODE_CANDIDATES)]
            obj = self._object_of(self._vocabulary()[0][near[0]][1]) if whole_object else ""
            own = [i for i, (_, d, _) in enumerate(self._vocabulary()[0]) if obj and self._object_of(d) == obj]
            cand = np.array(sorted(set(near) | set(own)) if own else near, np.int64)
        table_t = torch.from_numpy(np.ascontiguousarray(np.asarray(table, np.float32)[cand].T))
        out = np.empty(len(idx), np.int64)
        for a in range(0, len(idx), DECODE_BLOCK):
            rows = torch.from_numpy(self._coef_np[head][idx[a:a + DECODE_BLOCK]]).float()
            out[a:a + len(rows)] = cand[torch.argmax(rows @ table_t, dim=1).numpy()]
        return out

    def _room_points(self, room: Room) -> np.ndarray:
        """Indices (ascending) of the cloud points inside `room`'s box, computed once per room."""
        if room.name not in self._room_index:
            self._room_index[room.name] = np.flatnonzero(room.contains(self.cloud.xyz)).astype(np.int64)
        return self._room_index[room.name]

    def warm_up(self) -> None:
        """Pay first-call costs now: text models an embedding cache let load lazily, kernels, buffers."""
        for enc in {id(e): e for e in (self.text_encoder, self.visual_encoder) if e is not None}.values():
            getattr(enc, "ensure_loaded", lambda: None)()
        self.run(["warm up"])

    def describe_point(self, index: int, k: int = 5) -> list[tuple[str, float]]:
        """The k best-matching affordance descriptions (text, cosine) of the field's feature at a cloud point."""
        n = self.cache.num_points
        if not 0 <= int(index) < n:
            raise OvafError(f"point index {index} out of range 0..{n - 1}")
        return self._describe(np.array([int(index)]), k)

    # --- naming ----------------------------------------------------------------------------------
    def _vocabulary(self) -> tuple[list[tuple[str, str, str]], dict[str, np.ndarray]]:
        if self._vocab is None:
            entries = vocab.vocabulary(self.cache.meta, self.knowledge)
            texts = [d for _, d, _ in entries]
            emb = {}  # vocabulary embeddings projected onto the head's basis
            if "affordance" in self.cache.heads:
                emb["affordance"] = self.text_encoder.encode(texts) @ self._weighted_basis("affordance")
            elif "visual" in self.cache.heads and self.visual_encoder is not None:
                emb["visual"] = self.visual_encoder.encode(texts) @ self._weighted_basis("visual")
            self._vocab = (entries, emb)
        return self._vocab

    def _weighted_basis(self, head: str) -> np.ndarray:
        basis = self.cache.heads[head].basis.numpy()
        w = self._column_weights.get(head)
        return basis if w is None else basis * w.numpy()[None, :]

    def _describe(self, idx: np.ndarray, k: int) -> list[tuple[str, float]]:
        return [(entries_d, sim) for _, entries_d, sim in self._ranked(idx, k)]

    def _ranked(self, idx: np.ndarray, k: int) -> list[tuple[int, str, float]]:
        """(vocabulary index, description, cosine) of the k entries best matching the mean feature at idx.

        Works in the cache's coefficient space: with an orthonormal basis B, cos(B c, t) = (B^T t) . c / |c|.
        """
        entries, emb = self._vocabulary()
        if not emb:
            return []
        head, table_k = next(iter(emb.items()))
        if len(idx) > 4096:  # a region's mean feature: a spread sample is enough
            idx = idx[np.linspace(0, len(idx) - 1, 4096).astype(np.int64)]
        key = np.ascontiguousarray(idx, np.int64).tobytes()  # the points the mean is taken over
        sims = self._ranked_memo.get(key)
        if sims is None:  # the stages of one answer rank the same region several times: gather its rows once
            c = self.cache.heads[head].rows(idx).numpy().mean(0)
            c = torch.from_numpy(np.asarray(c / max(float(np.linalg.norm(c)), 1e-12), np.float32))
            sims = (torch.from_numpy(np.asarray(table_k, np.float32)) @ c).numpy()  # torch: see _decoded
            if len(self._ranked_memo) >= RANKED_MEMO:
                self._ranked_memo.clear()
            self._ranked_memo[key] = sims
        order = np.argsort(-sims)[: max(1, int(k))]
        return [(int(i), entries[i][1], float(sims[i])) for i in order]

    def _name_region(self, idx: np.ndarray) -> tuple[str, str, str]:
        """(affordance, SceneFun3D label, part name) of the vocabulary entry best matching a region's mean
        feature; the part is the one that entry's description was written for (vocab.part_names)."""
        best = self._ranked(idx, 1)
        if not best:
            return "", "exclude", ""
        aff, desc, sf3d = self._vocabulary()[0][best[0][0]]
        known = self._described.get(desc)
        return aff, sf3d, vocab.part_name(*known) if known else ""


def _without(selected: np.ndarray, regions: list, gone: set[int]) -> tuple[np.ndarray, list]:
    """(selection, regions) less the regions at indices `gone` and their points (regions hold disjoint points
    of the selection)."""
    if not gone:
        return selected, regions
    drop = np.concatenate([regions[i].point_indices for i in sorted(gone)])
    return np.setdiff1d(selected, drop, assume_unique=True), [r for i, r in enumerate(regions) if i not in gone]


def _same_object(a: tuple[str, str] | str, b: tuple[str, str] | str) -> bool:
    """Whether two vocabulary names (object, part) are parts of one object (a bare description: only itself)."""
    if isinstance(a, tuple) and isinstance(b, tuple):
        return a[0] == b[0]
    return a == b


def _other_parts(names: list, top: tuple[str, str] | str) -> set[int]:
    """Indices of `names` (each region's vocabulary name) that are another part of `top`'s object."""
    return {i for i, n in enumerate(names) if n != top and _same_object(n, top)}


def _with_observations(cache: FeatureCache, weight: float) -> tuple[FeatureCache, dict[str, torch.Tensor]]:
    """The cache with each head's observations (if stored) appended as extra columns, and the per-column weights
    (1 - weight for the field's, weight for the observations'); observation heads never stay heads of their own.
    (For the field alone, weight 0, `_init` drops the observation heads before smoothing, so none reach here.)

    With unit rows in both blocks, [(1 - w) B_f^T q, w B_o^T q] . [c_f, c_o] = (1 - w) cos_f + w cos_o; a point
    without an observation (c_o = 0) has its field block divided by (1 - w), so it scores cos_f
    (prepared.unobserved_filled)."""
    heads: dict[str, HeadFeatures] = {}
    col_w: dict[str, torch.Tensor] = {}
    for h, hf in cache.heads.items():
        if h.startswith(OBSERVED_PREFIX):
            continue
        ob = cache.heads.get(observed_name(h))
        usable = ob is not None and ob.basis.shape[0] == hf.basis.shape[0] and ob.coef.shape[0] == hf.coef.shape[0]
        if not usable:
            heads[h] = hf
            continue
        oc = ob.coef.to(hf.coef.dtype)
        heads[h] = HeadFeatures(torch.cat([hf.basis, ob.basis], 1).contiguous(),
                                torch.cat([prepared.unobserved_filled(hf.coef, oc, weight), oc], 1).contiguous())
        col_w[h] = torch.cat([torch.full((hf.basis.shape[1],), 1.0 - weight), torch.full((ob.basis.shape[1],), weight)])
    return FeatureCache(heads, dict(cache.meta)), col_w

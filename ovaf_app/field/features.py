"""Per-point feature cache of a trained field over its scene's cloud, so queries never run the network.

Each head ("visual", "affordance") is stored as an orthonormal basis B (D x k, float32) and unit-norm
coefficients C (N x k, float16) with f_hat = B c. Cosine similarity with a query q is then exactly
C @ (B^T q / |q|) for the reconstructed features: one (N x k) half-precision mat-vec per head.
The field's outputs live near the span of a few dozen label embeddings, so k = 32 loses little.
A head may instead hold quantised rows (the query engine's prepared file of a large scene): C int8 with a
float32 scale per row, row i = scale[i] * C[i] (`quantise_rows`; `HeadFeatures.rows` gives float32 rows).

Files are safetensors (a JSON header, then each tensor's raw little-endian bytes): `load(path, mmap=True)`
maps the tensors straight from the file (copy-on-write pages, read on first touch) instead of reading them,
and `write_streaming` writes a file block by block without holding its tensors in memory.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Iterable

import ctypes
import functools
import json
import mmap
import struct
import sys
import numpy as np
import torch

from ..errors import InputError
from ..io_utils import atomic_path
from ..io_checks import check_input_file

HEADS = ("visual", "affordance")
FEATURES_SUFFIX = ".features.safetensors"


def features_path_for(field_path: str | Path) -> Path:
    """`scene.ovaf` -> `scene.features.safetensors` beside it."""
    p = Path(field_path)
    return p.with_name(p.stem + FEATURES_SUFFIX)


def basis_from_gram(gram: torch.Tensor, rank: int | None) -> torch.Tensor:
    """(D, k) orthonormal basis of the top-`rank` eigenvectors of a (D, D) Gram matrix F^T F: the top right-singular
    vectors of F (the identity when rank >= D). A float64 eigh of the Gram matrix takes ~0.15 s where an SVD of
    the (n, D) features took ~1.3 s per head, and spans the same subspace (tested against the SVD)."""
    d = gram.shape[0]
    k = d if rank is None else min(int(rank), d)
    if k >= d:
        return torch.eye(d)
    _, vecs = torch.linalg.eigh(gram.double())
    return vecs[:, -k:].flip(1).float().contiguous()


QUANT_LEVELS = 127  # a quantised row's largest magnitude maps to this integer


def quantise_rows(c: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """(int8 (n, k), float32 (n,) scales) with c ~ scale[:, None] * q: each row's largest magnitude maps to
    QUANT_LEVELS, every value rounds to the nearest level (an error of at most scale / 2); zero rows get
    scale 0."""
    c = c.float()
    scale = c.abs().amax(dim=1) / QUANT_LEVELS if len(c) else torch.zeros(0)
    q = torch.round(c / scale.clamp_min(torch.finfo(torch.float32).tiny)[:, None])
    return q.clamp_(-QUANT_LEVELS, QUANT_LEVELS).to(torch.int8).contiguous(), scale.contiguous()


@dataclass
class HeadFeatures:
    basis: torch.Tensor    # (D, k) float32, orthonormal columns
    coef: torch.Tensor     # (N, k) float16, unit rows (zero rows allowed: similarity 0); int8 with `scale`
    scale: torch.Tensor | None = None  # (N,) float32 when coef is quantised: row i = scale[i] * coef[i]

    @property
    def nbytes(self) -> int:
        """Bytes of the per-point data (coefficients and scales): what a scoring pass reads."""
        extra = 0 if self.scale is None else self.scale.numel() * self.scale.element_size()
        return self.coef.numel() * self.coef.element_size() + extra

    def rows(self, idx: np.ndarray | torch.Tensor | None = None) -> torch.Tensor:
        """(n, k) float32 coefficient rows (all, or those at `idx`), dequantised where quantised."""
        at = None if idx is None else torch.as_tensor(idx, dtype=torch.int64)  # index_select: a plain gather
        c = self.coef if at is None else self.coef.index_select(0, at)
        if self.scale is None:
            return c.float()
        sc = self.scale if at is None else self.scale.index_select(0, at)
        return c.float() * sc[:, None]

    @staticmethod
    def compress(feats: np.ndarray | torch.Tensor, rank: int | None) -> "HeadFeatures":
        """PCA-free low-rank projection: top right-singular vectors of the (uncentred) features."""
        f = torch.as_tensor(np.asarray(feats, np.float32))
        f = f / f.norm(dim=1, keepdim=True).clamp_min(1e-12)
        d = f.shape[1]
        k = d if rank is None else min(rank, d)
        if k >= d:
            basis = torch.eye(d)
        else:
            sample = f[torch.randperm(len(f), generator=torch.Generator().manual_seed(0))[:200_000]]
            basis = basis_from_gram((sample.T @ sample).double(), k)
        c = f @ basis
        c = c / c.norm(dim=1, keepdim=True).clamp_min(1e-12)
        return HeadFeatures(basis, c.half().contiguous())

    def similarity(self, q: np.ndarray | torch.Tensor) -> torch.Tensor:
        q = torch.as_tensor(np.asarray(q, np.float32)).reshape(-1)
        if q.shape[0] != self.basis.shape[0]:
            raise ValueError(f"query dim {q.shape[0]} != feature dim {self.basis.shape[0]}")
        qk = self.basis.T @ (q / q.norm().clamp_min(1e-12))
        if self.scale is not None:
            return torch.mv(self.rows(), qk)
        return torch.mv(self.coef, qk.half()).float()

    def dense(self, idx: np.ndarray | None = None) -> np.ndarray:
        return (self.rows(idx) @ self.basis.T).numpy()


@dataclass
class FeatureCache:
    heads: dict[str, HeadFeatures]
    meta: dict[str, Any] = field(default_factory=dict)  # scene_fingerprint, text_encoder, visual_encoder, dims
    mapped: bool = False  # the coefficients are mapped from a file: a scan may drop its pages (release_pages)

    @property
    def num_points(self) -> int:
        return int(next(iter(self.heads.values())).coef.shape[0])

    @staticmethod
    def from_dense(feats: dict[str, np.ndarray], meta: dict[str, Any], rank: int | None = 32) -> "FeatureCache":
        return FeatureCache({h: HeadFeatures.compress(v, rank) for h, v in feats.items()}, dict(meta))

    def similarity(self, head: str, q: np.ndarray | torch.Tensor) -> np.ndarray:
        """Cosine similarity (N,) float32 of every cloud point's `head` feature with query vector q."""
        if head not in self.heads:
            raise KeyError(f"feature cache has no head {head!r} (has {sorted(self.heads)})")
        return self.heads[head].similarity(q).numpy()

    def save(self, path: str | Path) -> None:
        from safetensors.torch import save_file

        tensors = {}
        for h, hf in self.heads.items():
            tensors[f"{h}.basis"] = hf.basis.contiguous()
            tensors[f"{h}.coef"] = hf.coef.contiguous()
            if hf.scale is not None:
                tensors[f"{h}.scale"] = hf.scale.contiguous()
        with atomic_path(path) as tmp:
            save_file(tensors, str(tmp), metadata={"ovaf_meta": json.dumps(self.meta)})

    @staticmethod
    def read_meta(path: str | Path) -> dict[str, Any]:
        """The cache's metadata alone (no tensors are read): which scene, field and encoders it belongs to."""
        return FeatureCache._read(path, tensors=False).meta

    @staticmethod
    def load(path: str | Path, mmap: bool = False, check_values: bool = True) -> "FeatureCache":
        """The cache with its tensors read into memory, or with `mmap` mapped from the file (the file must not
        be replaced while the cache is in use; replacing it by rename, as every ovaf write does, is safe).
        Shapes are always checked; values (finite only) unless `check_values` is False, for a mapped cache whose
        values the caller checks only if it reads them (`check_finite`)."""
        if mmap:
            if Path(path).exists():
                check_input_file(Path(path), "feature cache")  # a FIFO or device is refused, never opened
            meta, arrays = map_safetensors(path)
            heads = {}
            for h in sorted({k.split(".")[0] for k in arrays}):
                if f"{h}.basis" not in arrays or f"{h}.coef" not in arrays:
                    raise InputError(path, f"not a valid feature cache (head {h!r} lacks basis or coef)")
                scale = arrays.get(f"{h}.scale")
                heads[h] = HeadFeatures(torch.from_numpy(np.array(arrays[f"{h}.basis"], np.float32)),
                                        torch.from_numpy(arrays[f"{h}.coef"]),
                                        None if scale is None else torch.from_numpy(scale))
            _check_heads(Path(path), heads, check_values, release=True)
            return FeatureCache(heads, json.loads(meta.get("ovaf_meta", "{}")), mapped=True)
        return FeatureCache._read(path, tensors=True)

    @staticmethod
    def _read(path: str | Path, tensors: bool) -> "FeatureCache":
        from safetensors import safe_open

        p = Path(path)
        if not p.exists():
            raise InputError(p, "feature cache not found (re-run `ovaf train`)")
        check_input_file(p, "feature cache")
        try:
            with safe_open(str(p), framework="pt") as fh:
                meta = json.loads((fh.metadata() or {}).get("ovaf_meta", "{}"))
                if not isinstance(meta, dict):
                    raise ValueError("its ovaf_meta header is not an object")
                if not tensors:
                    return FeatureCache({}, meta)
                heads = {}
                keys = set(fh.keys())
                for h in sorted({k.split(".")[0] for k in keys}):
                    scale = fh.get_tensor(f"{h}.scale").float() if f"{h}.scale" in keys else None
                    coef = fh.get_tensor(f"{h}.coef")  # quantised rows keep their integers
                    heads[h] = HeadFeatures(fh.get_tensor(f"{h}.basis").float(),
                                            coef if scale is not None else coef.half(), scale)
        except Exception as exc:  # safetensors raises several types for corrupt files
            raise InputError(p, f"not a valid feature cache ({exc})") from None
        _check_heads(p, heads)
        return FeatureCache(heads, meta)


def check_finite(p: Path, cache: "FeatureCache") -> None:
    """InputError naming `p` when any basis or coefficient of `cache` is NaN or infinite."""
    _check_heads(p, cache.heads, release=cache.mapped)


def _check_heads(p: Path, heads: dict[str, HeadFeatures], values: bool = True, release: bool = False) -> None:
    """Shapes that fit together and (`values`) finite values only (NaN scores would select nothing, silently);
    `release`: the coefficients are file-mapped and the check drops the pages it has read (release_pages)."""
    if not heads:
        raise InputError(p, "feature cache holds no heads")
    rows = {hf.coef.shape[0] if hf.coef.ndim == 2 else -1 for hf in heads.values()}
    for h, hf in heads.items():
        if hf.basis.ndim != 2 or hf.coef.ndim != 2 or hf.basis.shape[1] != hf.coef.shape[1]:
            raise InputError(p, f"feature cache head {h!r}: basis {tuple(hf.basis.shape)} and coefficients "
                                f"{tuple(hf.coef.shape)} do not fit together")
        if len(rows) != 1:
            raise InputError(p, "feature cache heads have different numbers of points")
        if hf.scale is not None and (hf.coef.dtype != torch.int8 or hf.scale.shape != (hf.coef.shape[0],)):
            raise InputError(p, f"feature cache head {h!r}: quantised coefficients {hf.coef.dtype} "
                                f"{tuple(hf.coef.shape)} do not fit their scales {tuple(hf.scale.shape)}")
        if hf.scale is None and not hf.coef.is_floating_point():
            raise InputError(p, f"feature cache head {h!r}: {hf.coef.dtype} coefficients without scales")
        if values and not all_finite(hf.basis):
            raise InputError(p, f"feature cache head {h!r}: basis has non-finite values (NaN or inf)")
        if values and hf.scale is not None and not all_finite(hf.scale, release=release):
            raise InputError(p, f"feature cache head {h!r}: scales have non-finite values (NaN or inf)")
        if values and hf.scale is None and not all_finite(hf.coef, release=release):
            raise InputError(p, f"feature cache head {h!r}: coefficients have non-finite values (NaN or inf); "
                                "retrain the field")


FINITE_CHUNK = 1 << 22  # all_finite sums this many elements at a time (a cast temporary of at most 32 MB)


def all_finite(x: torch.Tensor, release: bool = False) -> bool:
    """Whether every value is finite, in one read of `x` and no temporary of its size: the sum in a wider type
    (float32 for float16, float64 otherwise) is finite exactly when every term is, as no sum of fewer than 5e33
    finite float16 terms overflows float32 (65504 * 5e33 < 3.4e38), nor of 5e269 float32 terms float64.
    `release`: `x` is contiguous and file-mapped, and each chunk's pages are dropped once summed."""
    if x.numel() == 0:
        return True
    wide = torch.float32 if x.dtype == torch.float16 else torch.float64
    flat = x.reshape(-1)
    total = torch.zeros((), dtype=wide)
    for start in range(0, flat.numel(), FINITE_CHUNK):  # torch.sum(dtype=) casts its whole input first
        chunk = flat[start:start + FINITE_CHUNK]
        total += torch.sum(chunk, dtype=wide)
        if release:
            release_pages(chunk)
    return bool(torch.isfinite(total))


MADV_DONTNEED = 4  # Linux <sys/mman.h>


@functools.lru_cache(maxsize=1)
def _madvise() -> Callable[[int, int, int], int] | None:
    if not sys.platform.startswith("linux"):
        return None
    try:
        fn = ctypes.CDLL(None, use_errno=True).madvise
    except (OSError, AttributeError):
        return None
    fn.argtypes, fn.restype = [ctypes.c_void_p, ctypes.c_size_t, ctypes.c_int], ctypes.c_int
    return fn


def release_pages(x: torch.Tensor) -> None:
    """Drop the whole pages inside contiguous `x`'s bytes from this process's resident set (MADV_DONTNEED).

    Only for tensors mapped from a file and never written (a FeatureCache with `mapped`): the data stays in the
    file (and in the page cache while memory allows) and a later read maps it again. On anonymous memory this
    would zero the pages, so nothing else may call it. Pages that `x` shares with neighbouring data are kept; a
    no-op off Linux or where madvise is unavailable."""
    fn = _madvise()
    if fn is None or x.numel() == 0:
        return
    page = mmap.PAGESIZE
    start = x.data_ptr()
    end = start + x.numel() * x.element_size()
    lo, hi = -(-start // page) * page, end // page * page
    if hi > lo:
        fn(lo, hi - lo, MADV_DONTNEED)  # advice only: a failure leaves the pages resident, nothing else


_DTYPES = {"F16": np.float16, "F32": np.float32, "F64": np.float64, "I32": np.int32, "I64": np.int64,
           "U8": np.uint8, "I8": np.int8, "I16": np.int16}
_CODES = {np.dtype(v).str: k for k, v in _DTYPES.items()}


def map_safetensors(path: str | Path) -> tuple[dict[str, str], dict[str, np.ndarray]]:
    """(metadata, name -> array mapped copy-on-write from the file) of a safetensors file; nothing is read but
    the header. Tensors of a dtype without a numpy twin, or misaligned for theirs, are refused."""
    p = Path(path)
    if not p.is_file():
        raise InputError(p, "feature cache not found (re-run `ovaf train`)")
    size = p.stat().st_size
    try:
        with open(p, "rb") as fh:
            (n,) = struct.unpack("<Q", fh.read(8))
            if not 2 <= n <= min(size - 8, 100 << 20):
                raise ValueError(f"header length {n} does not fit the file's {size} bytes")
            header = json.loads(fh.read(n))
        base = 8 + n
        meta = header.pop("__metadata__", None) or {}
        arrays = {}
        for name, t in header.items():
            dt = np.dtype(_DTYPES[t["dtype"]])
            shape, (a, b) = tuple(int(x) for x in t["shape"]), t["data_offsets"]
            if b - a != int(np.prod(shape, dtype=np.int64)) * dt.itemsize or base + b > size or (base + a) % dt.itemsize:
                raise ValueError(f"tensor {name} has a bad extent or alignment")
            arrays[name] = (np.memmap(p, dtype=dt, mode="c", offset=base + a, shape=shape) if b > a
                            else np.zeros(shape, dt))
    except (OSError, ValueError, KeyError, TypeError, struct.error) as exc:
        raise InputError(p, f"not a valid feature cache ({exc})") from None
    return meta, arrays


def write_streaming(path: str | Path, specs: dict[str, tuple[Any, tuple[int, ...]]], metadata: dict[str, str],
                    blocks: Callable[[str], Iterable[np.ndarray]]) -> None:
    """Write a safetensors file atomically, tensor by tensor in `specs` order (name -> (numpy dtype, shape));
    `blocks(name)` yields the tensor's rows in order as arrays of that dtype (any number of rows each)."""
    header: dict[str, Any] = {"__metadata__": dict(metadata)}
    offset = 0
    for name, (dt, shape) in specs.items():
        nbytes = int(np.prod(shape, dtype=np.int64)) * np.dtype(dt).itemsize
        header[name] = {"dtype": _CODES[np.dtype(dt).str], "shape": list(shape), "data_offsets": [offset, offset + nbytes]}
        offset += nbytes
    raw = json.dumps(header, separators=(",", ":")).encode()
    raw += b" " * (-len(raw) % 8)  # data starts 8-byte aligned, as safetensors writes it
    with atomic_path(path) as tmp, open(tmp, "wb") as fh:
        fh.write(struct.pack("<Q", len(raw)) + raw)
        for name, (dt, shape) in specs.items():
            want, got = header[name]["data_offsets"][1] - header[name]["data_offsets"][0], 0
            for blk in blocks(name):
                b = np.ascontiguousarray(blk, dtype=dt)
                fh.write(memoryview(b).cast("B"))
                got += b.nbytes
            if got != want:
                raise ValueError(f"{name}: wrote {got} bytes, expected {want}")

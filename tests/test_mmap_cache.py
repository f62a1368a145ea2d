"""Memory-mapped feature caches: the prepared (segment-blended, observation-joined) cache in a file answers
exactly as the cache read and blended in memory (a large one: as its int8 rounding), and is mapped, reused and
rebuilt when stale."""
from __future__ import annotations

import os

import numpy as np
import pytest
import torch

from ovaf_app.errors import InputError
from ovaf_app.field.features import FeatureCache, features_path_for, map_safetensors, quantise_rows
from ovaf_app.field.io import save_header_only_field
from ovaf_app.field.observed import OBSERVED_PREFIX
from ovaf_app.query import prepared
from ovaf_app.query.config import QueryConfig
from ovaf_app.query.engine import QueryEngine

TEXTS = ["open the fridge", "press the light switch"]


@pytest.fixture(scope="module")
def scene_field(tmp_path_factory, one_torch_thread):
    from ovaf_app.perception.text import TextEncoder
    from ovaf_app.query.bench import _build

    tmp = tmp_path_factory.mktemp("mmap")
    store, cache = _build(30_000, tmp, TextEncoder.load(None))  # structured cache with observation heads
    x = store.cloud().xyz[:, 0]
    for h in [h for h in cache.heads if h.startswith(OBSERVED_PREFIX)]:  # a slab no label reached
        cache.heads[h].coef[x < np.quantile(x, 0.2)] = 0
    field = tmp / "bench.ovaf"
    save_header_only_field(field, cache.meta)
    cache.save(features_path_for(field))
    return store, field


def _mapped_files(t: torch.Tensor) -> set[str]:
    """Files whose mapping in this process holds the tensor's first byte."""
    addr, out = t.data_ptr(), set()
    with open("/proc/self/maps") as fh:
        for line in fh:
            f = line.split()
            lo, hi = (int(x, 16) for x in f[0].split("-"))
            if lo <= addr < hi and len(f) >= 6:
                out.add(f[5])
    return out


def _answers_close(a, b) -> None:
    """Answers of the float16 cache in memory (a) and of its quantised prepared file (b): the rows' int8
    rounding moves a cosine by a few thousandths at most, and the selection barely."""
    d = np.abs(a.scores - b.scores)
    assert d.max() < 0.01 and d.mean() < 1e-3, (d.max(), d.mean())
    sa, sb = set(a.selected.tolist()), set(b.selected.tolist())
    assert len(sa & sb) >= 0.95 * len(sa | sb), (len(sa), len(sb), len(sa & sb))


@pytest.mark.parametrize("int8", [False, True])
def test_mapped_engine_answers_as_loaded(scene_field, int8, monkeypatch):
    """A float16 prepared file answers bit for bit as the blend in memory; an int8 one (a cache of at least
    QUANTISE_MIN_BYTES) holds exactly that blend's quantised rows and answers as it does up to their rounding."""
    store, field = scene_field
    monkeypatch.setattr(prepared, "QUANTISE_MIN_BYTES", 0 if int8 else 1 << 62)
    ram = QueryEngine(store, field, mmap=False)
    mapped = QueryEngine(store, field, mmap=True)
    ppath = prepared.prepared_path_for(features_path_for(field))
    assert ppath.is_file()
    for h, hf in mapped.cache.heads.items():
        assert str(ppath) in _mapped_files(hf.coef), h  # the coefficients are the file's pages, not a copy
        want, scale = quantise_rows(ram.cache.heads[h].coef) if int8 else (ram.cache.heads[h].coef, None)
        assert torch.equal(hf.coef, want) and torch.equal(hf.basis, ram.cache.heads[h].basis)
        assert (hf.scale is None) if scale is None else torch.equal(hf.scale, scale)
    assert mapped._column_weights.keys() == ram._column_weights.keys()
    stored = FeatureCache.load(features_path_for(field))
    for h in ram._column_weights:
        kf = stored.heads[h].basis.shape[1]  # the field's columns come first
        rows = ram.cache.heads[h].coef.float()  # unobserved rows (zero observation block) were filled, and kept
        empty = rows[:, kf:].norm(dim=1) < 0.5
        assert 0 < int(empty.sum()) < len(rows) and torch.allclose(rows[empty, :kf].norm(dim=1), torch.tensor(2.0),
                                                                   atol=1e-2), h
    same = _answers_close if int8 else _answers_equal
    answers = mapped.run(TEXTS)
    for a, b in zip(ram.run(TEXTS), answers):
        same(a, b)
    if int8 and mapped._kernels is not None:  # the torch reference of the integer kernel (queries not rounded)
        from ovaf_app.query import engine as engine_mod

        monkeypatch.setattr(engine_mod, "F32_COPY_BYTES", 0)  # no float32 copies: the int8 rows themselves
        ref = QueryEngine(store, field, mmap=True)
        ref._kernels = None
        for a, b in zip(answers, ref.run(TEXTS)):
            np.testing.assert_allclose(a.scores, b.scores, rtol=0, atol=1e-4)
    # Other engine options are blended in memory or prepared for their own key, with the same answers.
    for kw in ({"segment_alpha": 0.0}, {"observed_weight": 0.0}, {"observed_weight": 0.3}):
        x = QueryEngine(store, field, QueryConfig(**kw), mmap=False).run(TEXTS[:1])
        y = QueryEngine(store, field, QueryConfig(**kw), mmap=True).run(TEXTS[:1])
        same(x[0], y[0])


def _answers_equal(a, b) -> None:
    assert np.array_equal(a.scores, b.scores) and np.array_equal(a.selected, b.selected)
    assert [r.point_indices.tolist() for r in a.regions] == [r.point_indices.tolist() for r in b.regions]


def test_prepared_file_is_reused_and_rebuilt_when_stale(scene_field):
    store, field = scene_field
    fpath = features_path_for(field)
    ppath = prepared.prepared_path_for(fpath)
    QueryEngine(store, field, mmap=True)
    t0 = ppath.stat().st_mtime_ns
    QueryEngine(store, field, mmap=True)
    assert ppath.stat().st_mtime_ns == t0  # reused
    st = fpath.stat()
    os.utime(fpath, ns=(st.st_atime_ns, st.st_mtime_ns + 10**9))  # a retrained cache: the key changes
    QueryEngine(store, field, mmap=True)
    assert ppath.stat().st_mtime_ns != t0


def test_mapped_cache_equals_loaded_and_bad_files_are_refused(scene_field, tmp_path):
    _, field = scene_field
    fpath = features_path_for(field)
    a, b = FeatureCache.load(fpath), FeatureCache.load(fpath, mmap=True)
    assert a.meta == b.meta and a.heads.keys() == b.heads.keys()
    assert all(torch.equal(a.heads[h].coef, b.heads[h].coef) for h in a.heads)
    bad = tmp_path / "bad.features.safetensors"
    bad.write_bytes(fpath.read_bytes()[: fpath.stat().st_size // 2])  # truncated
    with pytest.raises(InputError, match="bad.features.safetensors"):
        map_safetensors(bad)
    bad.write_bytes(b"\xff" * 64)
    with pytest.raises(InputError):
        FeatureCache.load(bad, mmap=True)


@pytest.mark.parametrize("chunk", [None, 1000])  # one sum; chunks of 1000 values (the check's cast temporary)
@pytest.mark.parametrize("dtype", [torch.float16, torch.bfloat16, torch.float32])
def test_all_finite_is_exact_for_every_dtype(dtype, chunk, monkeypatch):
    from ovaf_app.field import features
    from ovaf_app.field.features import all_finite

    if chunk is not None:
        monkeypatch.setattr(features, "FINITE_CHUNK", chunk)

    x = (torch.rand(2000, 32) * 100 - 50).to(dtype)
    assert all_finite(x) and all_finite(x[:0])
    big = torch.full((4096, 64), torch.finfo(dtype).max, dtype=dtype)  # the largest finite values do not overflow
    assert all_finite(big)
    for bad in (float("nan"), float("inf"), -float("inf")):
        y = x.clone()
        y[1234, 7] = bad
        assert not all_finite(y), (dtype, bad)
    y = x.clone()
    y[0, 0], y[1, 1] = float("inf"), -float("inf")  # their sum is NaN: still refused
    assert not all_finite(y)
    y = x.clone()
    y[0, 0], y[-1, -1] = float("inf"), -float("inf")  # ... in different chunks too
    assert not all_finite(y)


def test_mapped_cache_with_a_nan_is_refused_before_its_prepared_file_is_built(scene_field, tmp_path):
    store, field = scene_field
    cache = FeatureCache.load(features_path_for(field))
    head = sorted(cache.heads)[0]
    cache.heads[head].coef[17, 3] = float("nan")
    bad = tmp_path / "nan.ovaf"
    save_header_only_field(bad, cache.meta)
    cache.save(features_path_for(bad))
    with pytest.raises(InputError, match="non-finite"):
        QueryEngine(store, bad, mmap=True)
    assert not prepared.prepared_path_for(features_path_for(bad)).exists()


def _resident_kb(path) -> int:
    """Resident kB of this process's mappings of `path` (/proc/self/smaps)."""
    total, inside = 0, False
    with open("/proc/self/smaps") as fh:
        for line in fh:
            f = line.split()
            if "-" in f[0] and len(f) >= 5 and f[0].count("-") == 1 and not f[0].endswith(":"):
                inside = len(f) >= 6 and f[5] == str(path)
            elif inside and f[0] == "Rss:":
                total += int(f[1])
    return total


@pytest.mark.skipif(not os.path.exists("/proc/self/smaps"), reason="needs Linux /proc")
@pytest.mark.parametrize("int8", [False, True])
def test_streamed_scan_answers_the_same_and_leaves_the_file_unmapped(scene_field, int8, monkeypatch):
    """A mapped cache is scored block by block, each block's pages dropped once read: the same scores as one
    pass, and afterwards the process holds (almost) none of the file; without the release it holds it all."""
    from ovaf_app.query import engine as engine_mod

    store, field = scene_field
    monkeypatch.setattr(prepared, "QUANTISE_MIN_BYTES", 0 if int8 else 1 << 62)
    ppath = prepared.prepared_path_for(features_path_for(field))
    monkeypatch.setattr(engine_mod, "F32_COPY_BYTES", 0)  # no float32 copies: score the mapped pages
    texts = TEXTS + ["sit on the chair"]  # two go through the mat-vec, three through the GEMM
    monkeypatch.setattr(engine_mod, "STREAM_ROWS", 4096)
    streamed = QueryEngine(store, field, mmap=True)
    assert streamed._stream
    got = [streamed.run(texts[:2]), streamed.run(texts)]
    after = _resident_kb(ppath)
    monkeypatch.setattr(engine_mod, "STREAM_ROWS", 1 << 30)  # one block
    monkeypatch.setattr(engine_mod, "release_pages", lambda t: None)
    whole = QueryEngine(store, field, mmap=True)
    want = [whole.run(texts[:2]), whole.run(texts)]
    held = _resident_kb(ppath) - after  # this engine's mapping, read in full and kept
    for a, b in zip(sum(got, []), sum(want, [])):
        assert np.array_equal(a.scores, b.scores) and np.array_equal(a.selected, b.selected)
    size_kb = ppath.stat().st_size // 1024
    assert held > 0.8 * size_kb, (held, size_kb)
    assert after < 0.1 * size_kb, (after, size_kb)

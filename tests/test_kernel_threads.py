"""Every compiled kernel gives bit-identical results whatever the thread count (1, 2, 3 threads), on inputs large
enough to be split into several chunks. The ISA builds (portable, x86-64-v3, ...) run this module too
(test_kernel_isa.py)."""
from __future__ import annotations

import numpy as np
import pytest
import torch

from ovaf_app import native
from ovaf_app.field.attention import TokenAttention
from ovaf_app.field.hashgrid import HashGrid, SparseRowAdam
from ovaf_app.field.losses import info_nce_from_cosines

THREADS = (1, 2, 3, 1)

pytestmark = pytest.mark.skipif(native.kernels() is None, reason="compiled kernels unavailable")


def across_threads(fn):
    """fn() -> list of tensors, evaluated at each thread count of THREADS; returns the results."""
    old = torch.get_num_threads()
    out = []
    try:
        for t in THREADS:
            torch.set_num_threads(t)
            out.append([x.detach().clone() for x in fn()])
    finally:
        torch.set_num_threads(old)
    return out


def assert_bit_identical(results):
    for later in results[1:]:
        for a, b in zip(results[0], later):
            assert a.shape == b.shape and torch.equal(a, b), float((a.double() - b.double()).abs().max())


@pytest.mark.parametrize("features", [4, 3])  # a templated width and the generic loop
def test_hash_grid_forward_backward_and_adam(features):
    torch.manual_seed(0)
    g = HashGrid(levels=6, features=features, log2_table=10, base_resolution=3, finest_resolution=60)
    with torch.no_grad():
        g.table.uniform_(-1, 1)
    x = torch.rand(5000, 3, generator=torch.Generator().manual_seed(7))
    wts = torch.randn(len(x), g.out_dim, generator=torch.Generator().manual_seed(8))
    assert g._kernels(x) is not None and 0 < g.num_dense < g.levels

    def run():
        table = torch.nn.Parameter(g.table.detach().clone())
        grid = HashGrid(levels=6, features=features, log2_table=10, base_resolution=3, finest_resolution=60)
        grid.table = table
        out = grid(x)
        (out * wts).sum().backward()
        grad = table.grad.coalesce()
        SparseRowAdam([table], lr=0.01).step()
        return [out, grad.indices(), grad.values(), table]

    assert_bit_identical(across_threads(run))


@pytest.mark.parametrize("proj", [False, True])
def test_attention_forward_and_backward(proj):
    torch.manual_seed(1)
    att, lin = TokenAttention(16, 4), torch.nn.Linear(6, 16)
    g = torch.Generator().manual_seed(2)
    n, k = 3000, 4  # several fixed chunks of the backward's partial sums
    centre, pos, heat = torch.randn(n, 16, generator=g), torch.randn(k + 1, 16, generator=g), torch.randn(n, 16, generator=g)
    neigh = torch.randn(n, k, 6 if proj else 16, generator=g)
    wts = torch.randn(n, 16, generator=g)

    def run():
        leaves = [t.clone().requires_grad_(True) for t in (centre, neigh, pos, heat)]
        out = att.fuse(*leaves, proj=lin if proj else None)
        params = list(att.parameters()) + (list(lin.parameters()) if proj else [])
        grads = torch.autograd.grad((out * wts).sum(), leaves + params)
        return [out, *grads]

    assert_bit_identical(across_threads(run))


@pytest.mark.parametrize("symmetric", [True, False])
def test_info_nce(symmetric):
    g = torch.Generator().manual_seed(3)
    n, u = 5000, 9
    cos = torch.rand(n, u, generator=g) * 2 - 1
    inv = torch.randint(u, (n,), generator=g)
    w = torch.rand(n, generator=g)

    def run():
        c = cos.clone().requires_grad_(True)
        s = torch.tensor(14.0, requires_grad=True)
        loss = info_nce_from_cosines(c, inv, s, w, symmetric)
        return [loss, *torch.autograd.grad(loss, (c, s))]

    assert_bit_identical(across_threads(run))


@pytest.mark.parametrize("k", [32, 48, 20])
@pytest.mark.parametrize("m", [1, 3])
def test_half_matvec_and_histogram(k, m):
    kern = native.kernels()
    g = torch.Generator().manual_seed(k + m)
    coef = torch.nn.functional.normalize(torch.randn(600_001, k, generator=g), dim=1).half()  # ragged, 3 chunks
    q = torch.randn(m, k, generator=g)

    from ovaf_app.field.features import quantise_rows

    rows, scale = quantise_rows(coef)

    def run():
        out = kern.half_matvec(coef, q)
        counts, lo_hi = kern.score_histogram(out[:, 0].contiguous(), 128)
        quant = torch.empty(len(rows), m)
        kern.quant_matvec_out(rows, scale, q, quant)
        return [out, counts, lo_hi, quant]

    assert_bit_identical(across_threads(run))


def test_segment_components():
    from ovaf_app.scene.segments import compute_segments

    rng = np.random.default_rng(4)
    xyz = rng.uniform(0, 1, (30_000, 3))
    xyz[:, 2] = np.round(xyz[:, 2] * 4) / 4  # a few planes
    nrm = np.tile(np.array([0, 0, 1], np.float32), (len(xyz), 1))
    rgb = rng.integers(0, 256, (len(xyz), 3), dtype=np.uint8)

    def run():
        return [torch.from_numpy(compute_segments(xyz, nrm, rgb, voxel=0.02))]

    res = across_threads(run)
    assert len(np.unique(res[0][0].numpy())) > 1
    assert_bit_identical(res)


def test_packed_linear():
    kern = native.kernels()
    g = torch.Generator().manual_seed(11)
    w, b, x = torch.randn(1536, 384, generator=g), torch.randn(1536, generator=g), torch.randn(9, 384, generator=g)
    panels = kern.pack_linear_weight(w)
    assert_bit_identical(across_threads(lambda: [kern.packed_linear(x, panels, b, 1536)]))

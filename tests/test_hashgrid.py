"""The hash grid: exact values against a naive reference, compiled kernels against the tensor path, gradients,
sparse updates, bounds."""
from __future__ import annotations

import shutil

import pytest
import torch

from ovaf_app import native
from ovaf_app.field.hashgrid import HashGrid, SparseRowAdam, level_resolutions, reference_encode


pytestmark = pytest.mark.usefixtures("one_torch_thread")


def make_grid(dtype=torch.float32, **kw) -> HashGrid:
    torch.manual_seed(0)
    args = dict(levels=4, features=2, log2_table=10, base_resolution=3, finest_resolution=24,
                bounds=([-1.0, 0.0, 2.0], [1.0, 0.5, 3.0]))
    g = HashGrid(**{**args, **kw})
    with torch.no_grad():
        g.table.uniform_(-1, 1)  # large values so interpolation errors would show
    return g.to(dtype)


def points(n=60, seed=1, dtype=torch.float32):
    g = torch.Generator().manual_seed(seed)
    lo, hi = torch.tensor([-1.0, 0.0, 2.0]), torch.tensor([1.0, 0.5, 3.0])
    return (lo + (hi - lo) * torch.rand(n, 3, generator=g)).to(dtype)


def test_levels_mix_dense_and_hashed():
    g = make_grid()
    assert g.resolutions[0] == 3 and g.resolutions[-1] == 24
    assert 0 < g.num_dense < g.levels  # (3+1)^3 fits 2^10, (24+1)^3 does not
    assert g.level_sizes[0] == 4 ** 3 and g.level_sizes[-1] == 1024
    assert level_resolutions(1, 8, 8) == [8]


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_fast_encoding_equals_naive_reference(dtype):
    g = make_grid(dtype)
    x = points(dtype=dtype)
    fast = g(x)
    ref = reference_encode(g, x)
    assert fast.shape == (60, g.out_dim)
    torch.testing.assert_close(fast, ref, rtol=1e-5 if dtype == torch.float32 else 1e-12, atol=1e-6 if dtype == torch.float32 else 1e-12)
    torch.testing.assert_close(g(x, n_levels=2), ref[:, : 2 * g.features])
    # Gradients with respect to the table agree with the reference's too.
    wts = torch.randn_like(fast)
    ga, = torch.autograd.grad((g(x) * wts).sum(), g.table)
    gb, = torch.autograd.grad((reference_encode(g, x) * wts).sum(), g.table)
    torch.testing.assert_close(ga.to_dense(), gb)


def test_gradcheck_float64_table_and_positions():
    g = make_grid(torch.float64, levels=3, base_resolution=2, finest_resolution=8, log2_table=7)
    assert 0 < g.num_dense < g.levels  # both kinds of level are checked
    x = points(6, dtype=torch.float64).requires_grad_(True)
    table = g.table.detach().clone().requires_grad_(True)

    def f(tab, pts):
        with torch.no_grad():
            g.table.copy_(tab)
        # Route the table through F.embedding-equivalent gather so gradcheck sees a dense gradient.
        idx, w = g.corners(g.normalise(pts), g.levels)
        return torch.einsum("nlc,nlcf->nlf", w, tab[idx]).reshape(len(pts), -1)

    assert torch.autograd.gradcheck(f, (table, x), eps=1e-6, atol=1e-7)
    # The module's own (sparse) gradient equals the dense gradient of the same function.
    wts = torch.randn(6, g.out_dim, dtype=torch.float64)
    gm, = torch.autograd.grad((g(x) * wts).sum(), g.table)
    gd, = torch.autograd.grad((f(table, x) * wts).sum(), table)
    torch.testing.assert_close(gm.to_dense(), gd)


def test_bounds_corners_faces_and_outside_points_clamp():
    g = make_grid(torch.float64)
    lo, hi = g.lo.double(), g.hi.double()
    corners = torch.stack([torch.where(torch.tensor([(c >> a) & 1 for a in range(3)]).bool(), hi, lo) for c in range(8)])
    out = g(corners)
    torch.testing.assert_close(out, reference_encode(g, corners))
    assert torch.isfinite(out).all()
    # At a lattice corner the encoding is exactly that corner's table row (weights 1 and 0).
    idx, w = g.corners(g.normalise(corners), g.levels)
    assert torch.all((w == 0) | (w == 1)) and torch.all(w.sum(-1) == 1)
    assert int(idx.max()) < g.table.shape[0] and int(idx.min()) >= 0
    # Outside points clamp onto the box: same features as the nearest box point, zero position gradient.
    inside = points(10, dtype=torch.float64)
    outside = inside.clone()
    outside[:, 0] = 5.0
    outside[:5, 2] = -7.0
    clamped = torch.minimum(torch.maximum(outside, lo), hi)
    torch.testing.assert_close(g(outside), g(clamped))
    xo = outside.clone().requires_grad_(True)
    g(xo).sum().backward()
    assert torch.all(xo.grad[:, 0] == 0)
    # The full unit cube is used: box corners map to normalised 0 and 1 (not [0.5, 1] as in the reference).
    u = g.normalise(corners)
    assert float(u.min()) == 0.0 and float(u.max()) == 1.0


def test_degenerate_box_axis_is_finite():
    g = HashGrid(levels=2, features=2, log2_table=8, base_resolution=2, finest_resolution=4,
                 bounds=([0, 0, 1], [1, 1, 1]))  # flat in z
    x = torch.tensor([[0.5, 0.5, 1.0], [0.2, 0.9, 1.0]])
    assert torch.isfinite(g(x)).all()


@pytest.mark.parametrize("use_native", [True, False])
def test_sparse_gradient_and_optimiser_touch_only_used_rows(use_native):
    g = make_grid(levels=3, finest_resolution=12)
    g.use_native = use_native
    before = g.table.detach().clone()
    x = points(5)
    idx, _ = g.corners(g.normalise(x), g.levels)
    used = torch.zeros(g.table.shape[0], dtype=torch.bool)
    used[idx.reshape(-1)] = True
    opt = SparseRowAdam([g.table], lr=0.1)
    g(x).square().sum().backward()
    assert g.table.grad.is_sparse
    opt.step()
    changed = (g.table.detach() != before).any(1)
    assert changed[used].float().mean() > 0.95  # (a zero-weight corner may get exactly zero gradient)
    assert not changed[~used].any()
    assert used.sum() < g.table.shape[0] // 2
    # Lazy Adam matches torch.optim.SparseAdam's update rule on the touched rows.
    g2 = make_grid(levels=3, finest_resolution=12)
    g2.use_native = use_native
    ref = torch.optim.SparseAdam([g2.table], lr=0.1, betas=(0.9, 0.99), eps=1e-15)
    for _ in range(3):
        ref.zero_grad()
        g2(x).square().sum().backward()
        ref.step()
    for _ in range(2):
        opt.zero_grad()
        g(x).square().sum().backward()
        opt.step()
    torch.testing.assert_close(g.table.detach(), g2.table.detach(), rtol=1e-5, atol=1e-6)
    # Optimiser state round-trips without the scratch buffers (only the F.embedding path keeps one).
    sd = opt.state_dict()
    assert "scratch" not in next(iter(sd["state"].values()))
    assert ("scratch" in next(iter(opt.state.values()))) == (native.kernels() is None or not use_native)
    opt2 = SparseRowAdam([g2.table], lr=0.1)
    opt2.load_state_dict(sd)
    torch.testing.assert_close(next(iter(opt2.state.values()))["exp_avg"], next(iter(opt.state.values()))["exp_avg"])


def test_compiled_kernels_are_built_where_a_compiler_exists():
    if shutil.which("c++") is None and shutil.which("g++") is None:
        pytest.skip("no C++ compiler on this machine: the tensor path is used")
    if not native.enabled():
        pytest.skip("compiled kernels switched off (OVAF_NATIVE=0)")
    assert native.kernels() is not None


@pytest.mark.parametrize("kw", [dict(), dict(features=4, levels=5, finest_resolution=40),
                                dict(levels=2, finest_resolution=5, log2_table=12)])  # last: all levels dense
def test_compiled_kernels_equal_the_tensor_path(kw):
    if native.kernels() is None:
        pytest.skip("compiled kernels unavailable")
    g = make_grid(**kw)
    lo, hi = g.lo, g.hi
    x = torch.cat([points(300, seed=3), lo[None] - 0.3, hi[None] + 0.2, hi[None], lo[None],
                   torch.stack([lo[0], hi[1], (lo[2] + hi[2]) / 2])[None]])  # outside, on faces, corners
    assert g._kernels(x) is not None
    torch.testing.assert_close(g(x), g.encode_torch(x), rtol=0, atol=1e-6)
    torch.testing.assert_close(g(x, 2, table_grad=False), g.encode_torch(x, 2, False), rtol=0, atol=1e-6)
    # Table gradient: the kernels' coalesced rows equal the tensor path's summed duplicates; two calls add up.
    wts = torch.randn(len(x), g.out_dim)
    ga, = torch.autograd.grad((g(x) * wts).sum() + g(x[:50]).sum(), g.table)
    gb, = torch.autograd.grad((g.encode_torch(x) * wts).sum() + g.encode_torch(x[:50]).sum(), g.table)
    torch.testing.assert_close(ga.to_dense(), gb.to_dense(), rtol=1e-5, atol=1e-6)
    # One call's gradient lists each touched row once, ascending (what the fused lazy-Adam update needs).
    gs, = torch.autograd.grad((g(x) * wts).sum(), g.table)
    rows = gs._indices()[0]
    assert bool((rows[1:] > rows[:-1]).all()) and len(rows) == len(gb.coalesce()._indices()[0].unique())


def test_encoding_is_deterministic():
    a, b = make_grid(), make_grid()
    x = points(200)
    torch.testing.assert_close(a(x), b(x), rtol=0, atol=0)
    for grid in (a, b):
        grid(x).square().sum().backward()
        SparseRowAdam([grid.table]).step()
    assert torch.equal(a.table, b.table)


@pytest.mark.skipif(not torch.cuda.is_available(), reason="no CUDA device")
def test_cuda_encoding_equals_cpu():
    g = make_grid()
    x = points(500, seed=4)
    cpu = g(x)
    gc = make_grid().cuda()
    torch.testing.assert_close(gc(x.cuda()).cpu(), cpu, rtol=1e-5, atol=1e-6)
    wts = torch.randn_like(cpu)
    ga, = torch.autograd.grad((g(x) * wts).sum(), g.table)
    gb, = torch.autograd.grad((gc(x.cuda()) * wts.cuda()).sum(), gc.table)
    torch.testing.assert_close(gb.to_dense().cpu(), ga.to_dense(), rtol=1e-4, atol=1e-5)

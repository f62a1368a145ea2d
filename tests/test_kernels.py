"""Compiled kernels against their tensor references: the folded token attention, the grouped InfoNCE and the
query's half-precision mat-vec. (The hash-grid kernels are checked in test_hashgrid.py.)"""
from __future__ import annotations

import pytest
import torch

from ovaf_app import native
from ovaf_app.field.attention import TokenAttention
from ovaf_app.field.losses import info_nce_from_cosines, info_nce_torch

pytestmark = pytest.mark.usefixtures("one_torch_thread")


def inputs(n=37, k=4, d=16, heat=True, seed=0):
    g = torch.Generator().manual_seed(seed)
    mk = lambda *s: torch.randn(*s, generator=g).requires_grad_(True)  # noqa: E731
    return mk(n, d), mk(n, k, d), mk(k + 1, d), (mk(n, d) if heat else None)


def plain(att: TokenAttention, centre, neigh, pos, heat):
    tokens = torch.cat([centre[:, None], neigh], 1) + pos
    if heat is not None:
        tokens = tokens + heat[:, None]
    return tokens[:, 0] + att(tokens)


def grads(out, tensors, att):
    wts = torch.randn(out.shape, generator=torch.Generator().manual_seed(5))
    leaves = [t for t in tensors if t is not None] + list(att.parameters())
    return torch.autograd.grad((out * wts).sum(), leaves)


@pytest.mark.parametrize("heat", [True, False])
@pytest.mark.parametrize("use_native", [True, False])
def test_folded_attention_equals_plain_attention(heat, use_native):
    if use_native and native.kernels() is None:
        pytest.skip("compiled kernels unavailable")
    torch.manual_seed(0)
    att = TokenAttention(16, 4)
    with torch.no_grad():
        att.qkv.bias.normal_()  # non-zero biases: the folded path must handle the query and value biases
        att.out.bias.normal_()
    att.use_native = use_native
    x = inputs(heat=heat)
    ref, fast = plain(att, *x), att.fuse(*x)
    torch.testing.assert_close(fast, ref, rtol=1e-5, atol=1e-5)
    for a, b in zip(grads(fast, x, att), grads(ref, x, att)):
        torch.testing.assert_close(a, b, rtol=1e-4, atol=1e-5)


@pytest.mark.parametrize("raw_grad", [True, False])
@pytest.mark.parametrize("use_native", [True, False])
def test_attention_with_the_neighbour_projection_inside_equals_projecting_first(use_native, raw_grad):
    if use_native and native.kernels() is None:
        pytest.skip("compiled kernels unavailable")
    torch.manual_seed(2)
    att, proj = TokenAttention(16, 4), torch.nn.Linear(6, 16)
    with torch.no_grad():
        att.qkv.bias.normal_()
        proj.bias.normal_()
    att.use_native = use_native
    centre, _, pos, heat = inputs(heat=True, seed=3)
    raw = torch.randn(37, 4, 6, generator=torch.Generator().manual_seed(4)).requires_grad_(raw_grad)
    ref, fast = att.fuse(centre, proj(raw), pos, heat), att.fuse(centre, raw, pos, heat, proj=proj)
    torch.testing.assert_close(fast, ref, rtol=1e-5, atol=1e-5)
    tensors = [centre, pos, heat, *proj.parameters()] + ([raw] if raw_grad else [])
    for a, b in zip(grads(fast, tensors, att), grads(ref, tensors, att)):
        torch.testing.assert_close(a, b, rtol=1e-4, atol=1e-5)


def test_attention_weights_follow_the_scores():
    """A token aligned with the query dominates: the output moves towards that token's value."""
    torch.manual_seed(1)
    att = TokenAttention(8, 1)
    with torch.no_grad():
        att.qkv.weight.zero_()
        att.qkv.bias.zero_()
        att.qkv.weight[:8].copy_(torch.eye(8) * 4)     # q = 4 t0
        att.qkv.weight[8:16].copy_(torch.eye(8))       # k = t
        att.qkv.weight[16:].copy_(torch.eye(8))        # v = t
        att.out.weight.copy_(torch.eye(8))
        att.out.bias.zero_()
    centre = torch.zeros(1, 8)
    centre[0, 0] = 1.0
    neigh = torch.zeros(1, 2, 8)
    neigh[0, 0, 0] = 3.0   # aligned with the query: large score
    neigh[0, 1, 1] = 3.0   # orthogonal: score 0
    out = att.fuse(centre, neigh, torch.zeros(3, 8), None) - centre
    assert out[0, 0] > 2.0 and out[0, 1] < 0.1


@pytest.mark.parametrize("symmetric", [True, False])
@pytest.mark.parametrize("weighted", [True, False])
@pytest.mark.parametrize("labels", ["mixed", "one"])
def test_info_nce_kernel_equals_tensor_loss_and_gradients(symmetric, weighted, labels):
    if native.kernels() is None:
        pytest.skip("compiled kernels unavailable")
    g = torch.Generator().manual_seed(2)
    n, u = 300, (7 if labels == "mixed" else 1)
    cos = (torch.rand(n, u, generator=g) * 2 - 1).requires_grad_(True)
    inv = torch.randint(u, (n,), generator=g)
    inv[:5] = 0  # label 0 present (a one-label batch: no negatives at all, the column term is 0)
    w = torch.rand(n, generator=g) if weighted else None
    scale = torch.tensor(14.0, requires_grad=True)
    fast = info_nce_from_cosines(cos, inv, scale, w, symmetric)
    ref = info_nce_torch(cos, inv, scale, w, symmetric)
    torch.testing.assert_close(fast, ref, rtol=1e-5, atol=1e-6)
    ga = torch.autograd.grad(fast * 3.0, (cos, scale))
    gb = torch.autograd.grad(ref * 3.0, (cos, scale))
    for a, b in zip(ga, gb):
        torch.testing.assert_close(a, b, rtol=1e-4, atol=1e-6)


@pytest.mark.parametrize("k", [32, 64, 48, 20, 3])  # vector paths (k a multiple of 8 / 16) and the portable one
@pytest.mark.parametrize("m", [1, 2, 5])
def test_half_matvec_kernel_equals_float_matmul(k, m):
    kern = native.kernels()
    if kern is None:
        pytest.skip("compiled kernels unavailable")
    g = torch.Generator().manual_seed(k * 10 + m)
    coef = torch.nn.functional.normalize(torch.randn(40_003, k, generator=g), dim=1).half()  # odd n: ragged split
    q = torch.randn(m, k, generator=g)
    assert kern.half_matvec_vectorised(k) == (k in (32, 64, 48) and kern.half_matvec_vectorised(32))
    out = kern.half_matvec(coef, q)
    assert out.shape == (40_003, m) and out.dtype == torch.float32
    torch.testing.assert_close(out, coef.float() @ q.T, rtol=1e-5, atol=1e-5)
    into = torch.full((40_010, m), -7.0)                          # a row slice of a larger result, in place
    kern.half_matvec_out(coef[3:], q, into[5:5 + 40_000])
    assert torch.equal(into[5:5 + 40_000], kern.half_matvec(coef[3:].contiguous(), q))
    assert (into[:5] == -7).all() and (into[5 + 40_000:] == -7).all()  # nothing outside it is written
    with pytest.raises(RuntimeError):
        kern.half_matvec_out(coef, q, torch.empty(40_003, m + 1))    # a wrong shape is refused
    with pytest.raises(RuntimeError):
        kern.half_matvec(coef.float(), q)            # float32 coefficients are refused, not misread
    with pytest.raises(RuntimeError):
        kern.half_matvec(coef, torch.randn(m, k + 1))


@pytest.mark.parametrize("k", [64, 32, 48, 20, 3])  # vector paths (k a multiple of 16) and the portable loop
@pytest.mark.parametrize("m", [1, 2, 5])
def test_quant_matvec_kernel_is_the_exact_integer_product(k, m):
    """int8 rows times the query rounded to int16: the integer dot product exactly (any order, any CPU), scaled
    once; within the rows' rounding of the float product."""
    from ovaf_app.field.features import quantise_rows

    kern = native.kernels()
    if kern is None:
        pytest.skip("compiled kernels unavailable")
    g = torch.Generator().manual_seed(k * 10 + m)
    rows = torch.nn.functional.normalize(torch.randn(40_005, k, generator=g), dim=1)  # odd n: 8-row blocks + tail
    rows[7] = 0.0                                                                       # a zero row: scale 0
    coef, scale = quantise_rows(rows)
    assert coef.dtype == torch.int8 and scale.shape == (40_005,) and scale[7] == 0
    assert ((coef.float() * scale[:, None] - rows).abs() <= scale[:, None] / 2 + 1e-7).all()
    q = torch.randn(m, k, generator=g)
    assert kern.quant_matvec_vectorised(k) == (k % 16 == 0 and kern.quant_matvec_vectorised(16))
    out = torch.full((40_005, m), -7.0)
    kern.quant_matvec_out(coef, scale, q, out)
    qs = q.abs().amax(1) / 32767                                   # the kernel's query rounding, re-done here
    qi = torch.round(q / qs[:, None]).clamp(-32767, 32767).long()
    exact = (coef.long() @ qi.T).float() * (scale[:, None] * qs[None, :])
    assert torch.equal(out, exact)
    bound = (scale[:, None] / 2) * q.abs().sum(1)[None, :] + 1e-4  # |row error| <= scale / 2 per coefficient
    assert ((out - rows @ q.T).abs() <= bound).all()
    with pytest.raises(RuntimeError):
        kern.quant_matvec_out(coef.half(), scale, q, out)           # float coefficients are refused, not misread
    with pytest.raises(RuntimeError):
        kern.quant_matvec_out(coef, scale[1:], q, out)              # scales of another length
    with pytest.raises(RuntimeError):
        kern.quant_matvec_out(coef, scale, q, out[:, :0])           # a wrong output shape


@pytest.mark.parametrize("n,k", [(384, 384), (1536, 384), (384, 1536), (37, 19), (16, 1), (5, 64)])
@pytest.mark.parametrize("m", [1, 5, 6, 9, 13])  # row blocks of 6 and every remainder
def test_packed_linear_kernel_equals_linear(n, k, m):
    kern = native.kernels()
    if kern is None:
        pytest.skip("compiled kernels unavailable")
    g = torch.Generator().manual_seed(n + 7 * k + m)
    w, b, x = torch.randn(n, k, generator=g) / k ** 0.5, torch.randn(n, generator=g), torch.randn(m, k, generator=g)
    panels = kern.pack_linear_weight(w)
    width = kern.linear_panel_width()
    assert panels.shape == (-(-n // width), k, width)
    if n % width:
        assert (panels[-1, :, n % width:] == 0).all()             # the last panel's missing columns are zero
    ref = torch.nn.functional.linear(x.double(), w.double(), b.double()).float()
    tol = 2e-6 * k ** 0.5                                         # float32 rounding of a k-term sum of O(1) terms
    torch.testing.assert_close(kern.packed_linear(x, panels, b, n), ref, rtol=tol, atol=tol)
    torch.testing.assert_close(kern.packed_linear(x, panels, torch.empty(0), n), ref - b, rtol=tol, atol=tol)
    # A row's result does not depend on the rows beside it (block of 6 or remainder, first or last).
    alone = torch.stack([kern.packed_linear(x[i:i + 1], panels, b, n)[0] for i in range(m)])
    assert torch.equal(alone, kern.packed_linear(x, panels, b, n))
    assert torch.equal(kern.packed_linear(x[:, None].expand(m, 2, k)[:, 1], panels, b, n), alone)  # strided x
    with pytest.raises(RuntimeError):
        kern.packed_linear(torch.randn(m, k + 1), panels, b, n)   # wrong input width
    with pytest.raises(RuntimeError):
        kern.packed_linear(x, panels, torch.randn(n + 1), n)      # wrong bias length
    with pytest.raises(RuntimeError):
        kern.packed_linear(x, panels, b, n + width)               # panels of another weight
    with pytest.raises(RuntimeError):
        kern.packed_linear(x.double(), panels, b, n)              # float64 is refused, not misread


def test_packed_linear_module_uses_the_kernel_and_falls_back():
    from ovaf_app.perception import linear

    kern = native.kernels()
    if kern is None:
        pytest.skip("compiled kernels unavailable")
    torch.manual_seed(0)
    net = torch.nn.Sequential(torch.nn.Linear(24, 40), torch.nn.GELU(), torch.nn.Sequential(torch.nn.Linear(40, 7)))
    x = torch.randn(3, 5, 24)
    with torch.inference_mode():
        ref = net(x)
        assert linear.pack_linears(net) == 2 and isinstance(net[2][0], linear.PackedLinear)
        got = net(x)
        torch.testing.assert_close(got, ref, rtol=1e-5, atol=1e-6)
        lin = net[0]
        assert torch.equal(lin(x), kern.packed_linear(x.reshape(15, 24), lin._panels, lin.bias, 40).view(3, 5, 40))
        with torch.no_grad():
            lin.weight.mul_(2.0)                                 # edited in place: repacked, not stale
        torch.testing.assert_close(lin(x), torch.nn.functional.linear(x, lin.weight, lin.bias), rtol=1e-5, atol=1e-5)
    assert set(dict(net.named_parameters())) == {"0.weight", "0.bias", "2.0.weight", "2.0.bias"}  # same state dict
    y = net(x.requires_grad_(True))                              # gradients wanted: the torch path, which has them
    y.sum().backward()
    assert x.grad is not None and net[0].weight.grad is not None

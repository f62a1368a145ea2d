"""Pure-PyTorch multiresolution hash encoding (instant-NGP style) with row-sparse gradients.

Levels l = 0..L-1 have resolutions R_l = floor(base * b**l), b chosen so R_{L-1} = finest. A level whose
(R_l + 1)**3 corner lattice fits in 2**T rows is stored densely (exact, collision-free); finer levels are
hashed (x*1 ^ y*2654435761 ^ z*805459861) mod 2**T. All levels live in one (rows, F) table, so a whole
encoding is one `F.embedding(sparse=True)` gather and its gradient is one uncoalesced sparse tensor.

Bounds: world points are normalised per axis to the FULL unit cube [0, 1] of the grid (unlike the
reference, which used only [0.5, 1]). Points outside the box are clamped onto its faces: they get the
features of the nearest box point and no gradient with respect to position. A point exactly on the upper
face uses the last cell with interpolation weight 1 (no out-of-range corner).

Two implementations of one encoding: on CPU (float32 points that need no position gradient, the training
and query case) compiled kernels (ovaf_app/native, native/csrc/hashgrid.cpp) fuse corner maths, gather and
weighted sum, and their backward returns the table gradient already summed per touched row (a coalesced
sparse tensor); everywhere else (CUDA, position gradients, no compiler, OVAF_NATIVE=0) the tensor code
below runs. `encode_torch` is that tensor path by name; tests check the two against each other and
against the loop reference `reference_encode`.

`SparseRowAdam` updates only the rows a step touched (lazy Adam, like torch.optim.SparseAdam). Coalesced
gradients (the kernels') go straight to a fused per-row update; uncoalesced ones (F.embedding's) are
first summed with `index_add_` into a persistent scratch buffer instead of sorting, which is several
times faster on CPU for the ~10^6 duplicate-heavy rows of a batch.
"""
from __future__ import annotations

import math
from typing import Iterable

import torch
import torch.nn.functional as F
from torch import nn

from .. import native

PRIMES = (1, 2654435761, 805459861)


def level_resolutions(levels: int, base: int, finest: int) -> list[int]:
    """Per-level grid resolutions, geometric from `base` to `finest` (inclusive)."""
    if levels < 1 or base < 1 or finest < base:
        raise ValueError(f"bad hash-grid resolutions: levels={levels} base={base} finest={finest}")
    if levels == 1:
        return [int(base)]
    b = math.exp((math.log(finest) - math.log(base)) / (levels - 1))
    res = [int(math.floor(base * b ** l + 1e-6)) for l in range(levels)]
    res[-1] = int(finest)
    return res


class HashGrid(nn.Module):
    """Multiresolution hash encoding of 3-D points inside `bounds` -> (N, levels * features)."""

    def __init__(self, levels: int = 8, features: int = 4, log2_table: int = 17, base_resolution: int = 16,
                 finest_resolution: int = 512, bounds: tuple[Iterable[float], Iterable[float]] | None = None,
                 init_scale: float = 1e-4):
        super().__init__()
        self.levels, self.features, self.log2_table = int(levels), int(features), int(log2_table)
        self.resolutions = level_resolutions(self.levels, int(base_resolution), int(finest_resolution))
        cap = 1 << self.log2_table
        sizes, dense = [], []
        for r in self.resolutions:
            d = (r + 1) ** 3 <= cap
            dense.append(d)
            sizes.append((r + 1) ** 3 if d else cap)
        if any(not a and b for a, b in zip(dense, dense[1:])):
            raise ValueError("resolutions must grow with level")
        self.num_dense = sum(dense)
        self.level_sizes = sizes
        offsets = [0]
        for s in sizes[:-1]:
            offsets.append(offsets[-1] + s)
        self.table = nn.Parameter(torch.empty(sum(sizes), self.features).uniform_(-init_scale, init_scale))
        lo, hi = (torch.zeros(3), torch.ones(3)) if bounds is None else (torch.as_tensor(bounds[0], dtype=torch.float32),
                                                                         torch.as_tensor(bounds[1], dtype=torch.float32))
        self.register_buffer("lo", lo.reshape(3).clone().float())
        self.register_buffer("hi", hi.reshape(3).clone().float())
        self.register_buffer("res", torch.tensor(self.resolutions, dtype=torch.float32), persistent=False)
        self.register_buffer("offsets", torch.tensor(offsets, dtype=torch.int64), persistent=False)
        # Dense-level strides: corner (x, y, z) -> x + y*(R+1) + z*(R+1)^2.
        strides = torch.tensor([[1, r + 1, (r + 1) ** 2] for r in self.resolutions[: self.num_dense]], dtype=torch.int64)
        self.register_buffer("dense_strides", strides.reshape(-1, 3), persistent=False)
        self.register_buffer("primes", torch.tensor(PRIMES, dtype=torch.int64), persistent=False)
        self._level_args = ([int(r) for r in self.resolutions], [int(o) for o in offsets],
                            [bool(d) for d in dense], self.log2_table)
        self.use_native = True  # False forces the tensor path (tests, comparisons)

    @property
    def out_dim(self) -> int:
        return self.levels * self.features

    def normalise(self, xyz: torch.Tensor) -> torch.Tensor:
        """World -> [0, 1]^3 per axis over the full grid; outside points clamp onto the box."""
        lo, hi = self.lo.to(xyz.dtype), self.hi.to(xyz.dtype)
        return ((xyz - lo) / (hi - lo).clamp_min(1e-6)).clamp(0.0, 1.0)

    def corners(self, u: torch.Tensor, n_levels: int) -> tuple[torch.Tensor, torch.Tensor]:
        """Table rows (N, n_levels, 8) and trilinear weights (N, n_levels, 8) of unit-cube points u (N, 3).

        Corner c = 4*bz + 2*by + bx for the bit pattern (bx, by, bz).
        """
        n = u.shape[0]
        res = self.res[:n_levels].to(u.dtype)
        pos = u[:, None, :] * res[None, :, None]                                   # (N, l, 3)
        i0f = torch.minimum(pos.detach().floor(), (res - 1)[None, :, None])        # keep corner+1 <= R
        frac = pos - i0f                                                           # in [0, 1]
        i0 = i0f.long()
        parts = []
        nd = min(self.num_dense, n_levels)
        if nd:
            s = self.dense_strides[:nd]                                            # (nd, 3)
            a0 = i0[:, :nd] * s
            a1 = a0 + s
            parts.append(self._combine(a0, a1, torch.add))
        if n_levels > nd:
            h0 = i0[:, nd:] * self.primes
            h1 = h0 + self.primes
            parts.append(self._combine(h0, h1, torch.bitwise_xor) & ((1 << self.log2_table) - 1))
        idx = (parts[0] if len(parts) == 1 else torch.cat(parts, 1)) + self.offsets[:n_levels][None, :, None]
        w0, w1 = 1.0 - frac, frac
        w = self._combine(w0, w1, torch.mul)
        return idx, w.reshape(n, n_levels, 8)

    @staticmethod
    def _combine(v0: torch.Tensor, v1: torch.Tensor, op) -> torch.Tensor:
        """(N, l, 3) per-axis values of the low/high corner -> (N, l, 8) combined with `op` (z, y, x bit order)."""
        n, l, _ = v0.shape
        v = torch.stack([v0, v1], -1)                                              # (N, l, 3, 2)
        vx, vy, vz = v[:, :, 0], v[:, :, 1], v[:, :, 2]
        out = op(op(vz[:, :, :, None, None], vy[:, :, None, :, None]), vx[:, :, None, None, :])
        return out.reshape(n, l, 8)

    def forward(self, xyz: torch.Tensor, n_levels: int | None = None, table_grad: bool = True) -> torch.Tensor:
        """Encode world points (N, 3) with the first `n_levels` (default all) levels -> (N, n_levels * F).

        `table_grad=False` reads the table without a gradient to it (context lookups); position
        gradients still flow.
        """
        n_levels = self.levels if n_levels is None else int(n_levels)
        k = self._kernels(xyz)
        if k is None:
            return self.encode_torch(xyz, n_levels, table_grad)
        if table_grad and self.table.requires_grad and torch.is_grad_enabled():
            return _NativeEncode.apply(xyz, self.table, self, n_levels)
        return k.encode_forward(xyz, self.table.detach(), self.lo, self.hi, *self._level_args, n_levels)

    def _kernels(self, xyz: torch.Tensor):
        """The compiled kernels when they apply to this call, else None."""
        if not (self.use_native and xyz.device.type == "cpu" and xyz.dtype == torch.float32
                and self.table.dtype == torch.float32 and not xyz.requires_grad):
            return None
        return native.kernels()

    def encode_torch(self, xyz: torch.Tensor, n_levels: int | None = None, table_grad: bool = True) -> torch.Tensor:
        """The tensor implementation of `forward` (any device, position gradients)."""
        n_levels = self.levels if n_levels is None else int(n_levels)
        u = self.normalise(xyz)
        idx, w = self.corners(u, n_levels)
        table = self.table if table_grad else self.table.detach()
        feats = F.embedding(idx, table, sparse=True)                               # (N, l, 8, F)
        out = (feats * w.to(feats.dtype).unsqueeze(-1)).sum(2)                     # mul+sum beats einsum's bmm
        return out.reshape(xyz.shape[0], n_levels * self.features)


class _NativeEncode(torch.autograd.Function):
    """Kernel forward; backward gives the table a coalesced sparse gradient (unique rows, summed)."""

    @staticmethod
    def forward(ctx, xyz: torch.Tensor, table: torch.Tensor, grid: HashGrid, n_levels: int) -> torch.Tensor:
        ctx.save_for_backward(xyz)
        ctx.grid, ctx.n_levels = grid, n_levels
        return native.kernels().encode_forward(xyz, table, grid.lo, grid.hi, *grid._level_args, n_levels)

    @staticmethod
    def backward(ctx, grad_out: torch.Tensor):
        (xyz,) = ctx.saved_tensors
        grid = ctx.grid
        rows, vals = native.kernels().encode_backward(xyz, grad_out, grid.lo, grid.hi, *grid._level_args,
                                                      ctx.n_levels, grid.features)
        g = torch.sparse_coo_tensor(rows[None], vals, grid.table.shape, is_coalesced=True, check_invariants=False)
        return None, g, None, None


def reference_encode(grid: HashGrid, xyz: torch.Tensor, n_levels: int | None = None) -> torch.Tensor:
    """Naive reference of `HashGrid.forward`: explicit loops over points, levels and corners (tests only)."""
    n_levels = grid.levels if n_levels is None else n_levels
    lo, hi = grid.lo.to(xyz.dtype), grid.hi.to(xyz.dtype)
    rows = []
    for p in range(xyz.shape[0]):
        feats = []
        for l in range(n_levels):
            r = grid.resolutions[l]
            acc = torch.zeros(grid.features, dtype=grid.table.dtype)
            u = [min(max(float(v), 0.0), 1.0) for v in ((xyz[p] - lo) / (hi - lo).clamp_min(1e-6)).detach()]
            ut = ((xyz[p] - lo) / (hi - lo).clamp_min(1e-6)).clamp(0.0, 1.0)
            base = [min(math.floor(u[a] * r), r - 1) for a in range(3)]
            for c in range(8):
                bits = (c & 1, (c >> 1) & 1, (c >> 2) & 1)
                corner = [base[a] + bits[a] for a in range(3)]
                if (r + 1) ** 3 <= (1 << grid.log2_table):
                    row = corner[0] + corner[1] * (r + 1) + corner[2] * (r + 1) ** 2
                else:
                    row = (corner[0] * PRIMES[0] ^ corner[1] * PRIMES[1] ^ corner[2] * PRIMES[2]) % (1 << grid.log2_table)
                weight = 1.0
                for a in range(3):
                    f = ut[a] * r - base[a]
                    weight = weight * (f if bits[a] else 1.0 - f)
                acc = acc + weight * grid.table[int(grid.offsets[l]) + row]
            feats.append(acc)
        rows.append(torch.cat(feats))
    return torch.stack(rows)


def _unique_rows(g: torch.Tensor) -> bool:
    """Whether a sparse row gradient has each row once. The kernels' gradient is built coalesced, but
    autograd's shallow copy into `.grad` drops the flag, so strictly ascending indices count too."""
    if g.is_coalesced():
        return True
    ind = g._indices()[0]
    return bool((ind[1:] > ind[:-1]).all()) if ind.numel() > 1 else True


class SparseRowAdam(torch.optim.Optimizer):
    """Lazy Adam for parameters with sparse row gradients (from `F.embedding(sparse=True)`).

    Only rows present in the gradient change (moments of other rows are untouched, as in
    torch.optim.SparseAdam). Duplicate rows are summed into a persistent dense scratch buffer with
    `index_add_`, avoiding the sort of `coalesce()`. Dense gradients are accepted too (all rows update).
    """

    def __init__(self, params, lr: float = 1e-2, betas: tuple[float, float] = (0.9, 0.99), eps: float = 1e-15):
        super().__init__(params, dict(lr=lr, betas=betas, eps=eps))

    @torch.no_grad()
    def step(self, closure=None):
        loss = closure() if closure is not None else None
        for group in self.param_groups:
            lr, (b1, b2), eps = group["lr"], group["betas"], group["eps"]
            for p in group["params"]:
                if p.grad is None:
                    continue
                st = self.state[p]
                if not st:
                    st["step"] = torch.zeros((), dtype=torch.float64)
                    st["exp_avg"] = torch.zeros_like(p)
                    st["exp_avg_sq"] = torch.zeros_like(p)
                st["step"] += 1
                t = float(st["step"])
                g = p.grad
                k = native.kernels() if g.is_sparse and p.device.type == "cpu" else None
                if k is not None and p.dtype == torch.float32 and p.is_contiguous():
                    # The kernel checks the rows are unique (ascending; the hash-grid kernels' gradients are)
                    # and otherwise leaves everything to the general path below.
                    if k.sparse_adam_(p, st["exp_avg"], st["exp_avg_sq"], g._indices()[0], g._values(), lr, b1,
                                      b2, eps, 1 - b1 ** t, 1 - b2 ** t):
                        continue
                if g.is_sparse and _unique_rows(g):
                    rows, gr = g._indices()[0], g._values()
                elif g.is_sparse:
                    scratch = st.get("scratch")
                    if scratch is None or scratch.shape != p.shape:
                        scratch = st["scratch"] = torch.zeros_like(p)
                        st["touched"] = torch.zeros(p.shape[0], dtype=torch.bool, device=p.device)
                    touched = st["touched"]
                    ind, val = g._indices()[0], g._values()
                    scratch.index_add_(0, ind, val.to(p.dtype))
                    touched[ind] = True
                    rows = touched.nonzero().squeeze(1)
                    gr = scratch.index_select(0, rows)
                    scratch.index_fill_(0, rows, 0.0)
                    touched.index_fill_(0, rows, False)
                else:
                    rows, gr = None, g
                m = st["exp_avg"] if rows is None else st["exp_avg"].index_select(0, rows)
                v = st["exp_avg_sq"] if rows is None else st["exp_avg_sq"].index_select(0, rows)
                m.mul_(b1).add_(gr, alpha=1 - b1)
                v.mul_(b2).addcmul_(gr, gr, value=1 - b2)
                step = (m / (1 - b1 ** t)) / ((v / (1 - b2 ** t)).sqrt_().add_(eps))
                if rows is None:
                    p.sub_(step, alpha=lr)
                else:
                    st["exp_avg"].index_copy_(0, rows, m)
                    st["exp_avg_sq"].index_copy_(0, rows, v)
                    # select/copy: index_add_ with alpha takes a slow path on CPU
                    p.index_copy_(0, rows, p.index_select(0, rows).sub_(step, alpha=lr))
        return loss

    def state_dict(self):
        sd = super().state_dict()
        # The scratch buffers are always zero between steps: don't save them (copy: the dicts are shared).
        sd["state"] = {k: {n: v for n, v in s.items() if n not in ("scratch", "touched")} for k, s in sd["state"].items()}
        return sd

"""The field's neighbourhood fusion: multi-head attention of the centre token over the K + 1 tokens.

`TokenAttention.forward(tokens)` is the plain formulation (project q, k, v; softmax; project out) and the
reference. `TokenAttention.fuse(centre, neigh, pos, heat)` gives the same result for tokens assembled as
t_0 = centre + pos_0 + heat, t_j = neigh_j + pos_j + heat, plus the residual t_0, by algebra that keeps
every product with a weight matrix a dense matmul over all points:
  scores  s_hj = q_h . k_hj = t_j . R_h + const_h with R_h = scale * Wk_h^T q_h (the key bias only adds a
          per-head constant, which the softmax drops), so R = t_0 @ M + b, one (N, D) x (D, H D) matmul;
  values  sum_j a_hj v_hj = Wv_h U_h + bv_h with U_h = sum_j a_hj t_j (the weights sum to one), so the
          output projection of all heads is one (N, H D) x (H D, D) matmul with Wo and Wv folded.
What remains (tokens, scores, softmax, U) runs in a compiled kernel on CPU (ovaf_app/native,
native/csrc/attention.cpp) and as tensor code elsewhere. Tests check both against `forward`.
"""
from __future__ import annotations

import math

import torch
from torch import nn

from .. import native


class TokenAttention(nn.Module):
    """Multi-head attention of the centre token (query) over all neighbourhood tokens (keys/values)."""

    def __init__(self, dim: int, heads: int):
        super().__init__()
        self.heads, self.dh = heads, dim // heads
        self.qkv = nn.Linear(dim, 3 * dim)
        self.out = nn.Linear(dim, dim)
        self.use_native = True  # False forces the tensor path (tests, comparisons)

    def forward(self, tokens: torch.Tensor) -> torch.Tensor:
        """Attention output (N, D) of the centre token tokens[:, 0] over tokens (N, S, D) (reference)."""
        n, s, d = tokens.shape
        q, k, v = self.qkv(tokens).split(d, dim=-1)
        q = q[:, 0].reshape(n, self.heads, self.dh)
        k = k.reshape(n, s, self.heads, self.dh)
        v = v.reshape(n, s, self.heads, self.dh)
        # Broadcast products, not einsum: its tiny batched matmuls are slow on CPU.
        att = ((q[:, None] * k).sum(-1) * (1.0 / math.sqrt(self.dh))).softmax(1)   # (N, S, heads)
        return self.out((att[..., None] * v).sum(1).reshape(n, d))

    def fuse(self, centre: torch.Tensor, neigh: torch.Tensor, pos: torch.Tensor,
             heat: torch.Tensor | None, proj: nn.Linear | None = None) -> torch.Tensor:
        """t_0 + attention(tokens) for t_0 = centre + pos[0] + heat, t_j = x_j + pos[j] + heat.

        centre (N, D), pos (K + 1, D) token position embeddings, heat (N, D) or None; x_j = neigh[:, j-1] for
        neigh (N, K, D) tokens, or x_j = proj(neigh[:, j-1]) for raw neighbour features (N, K, E) and a
        Linear(E, D) `proj` (applied inside the kernel, so the (N, K, D) tokens are never stored).
        """
        t0 = centre + pos[0] if heat is None else centre + pos[0] + heat
        d, hh, dh = t0.shape[1], self.heads, self.dh
        wq, wk, wv = self.qkv.weight.split(d, 0)
        bq, _, bv = self.qkv.bias.split(d, 0)
        scale = 1.0 / math.sqrt(dh)
        m = torch.einsum("hek,hed->khd", wq.reshape(hh, dh, d), wk.reshape(hh, dh, d)).reshape(d, hh * d) * scale
        b = torch.einsum("he,hed->hd", bq.reshape(hh, dh), wk.reshape(hh, dh, d)).reshape(hh * d) * scale
        r = torch.addmm(b, t0, m).reshape(-1, hh, d)
        u = self._mix(t0, neigh, pos[1:], heat, r, proj)                                 # (N, H, D)
        wvo = torch.einsum("khe,hed->hdk", self.out.weight.reshape(d, hh, dh), wv.reshape(hh, dh, d))
        return t0 + torch.addmm(self.out.bias + self.out.weight @ bv, u.reshape(-1, hh * d), wvo.reshape(hh * d, d))

    def _mix(self, t0, neigh, pos, heat, r, proj: nn.Linear | None = None) -> torch.Tensor:
        """U_h = sum_j softmax_j(t_j . R_h) t_j -> (N, H, D)."""
        w = proj.weight if proj is not None else None
        args = (t0, neigh, pos, heat, r, w)
        if self.use_native and all(a is None or (a.device.type == "cpu" and a.dtype == torch.float32) for a in args):
            if native.kernels() is not None:
                if proj is None:
                    return _NativeMix.apply(t0, neigh, pos, heat, r, None)
                return _NativeMix.apply(t0, neigh, pos + proj.bias, heat, r, proj.weight)
        if proj is not None:
            neigh = proj(neigh)
        rest = neigh + pos if heat is None else neigh + pos + heat[:, None]
        tokens = torch.cat([t0[:, None], rest], 1)                                       # (N, S, D)
        att = (tokens[:, :, None, :] * r[:, None]).sum(-1).softmax(1)                    # (N, S, H)
        return (att[..., None] * tokens[:, :, None, :]).sum(1)


class _NativeMix(torch.autograd.Function):
    """Kernel mixing; `w` (D, E) set: `neigh` holds raw (N, K, E) features projected in the kernel (bias in pos)."""

    @staticmethod
    def forward(ctx, t0, neigh, pos, heat, r, w):
        t0, neigh, pos, r = (a.contiguous() for a in (t0, neigh, pos, r))
        he = heat.contiguous() if heat is not None else t0.new_empty(0)
        wt = w.detach().T.contiguous() if w is not None else t0.new_empty(0)
        u, att = native.kernels().attention_forward(t0, neigh, pos, he, r, wt)
        ctx.save_for_backward(t0, neigh, pos, he, r, att, wt)
        ctx.has_heat, ctx.has_w = heat is not None, w is not None
        return u

    @staticmethod
    def backward(ctx, gu):
        t0, neigh, pos, he, r, att, wt = ctx.saved_tensors
        dt0, dnb, dhe, dr, dpos, dwt = native.kernels().attention_backward(gu, t0, neigh, pos, he, r, att, wt,
                                                                           ctx.needs_input_grad[1])
        return (dt0, dnb if ctx.needs_input_grad[1] else None, dpos, (dhe if ctx.has_heat else None), dr,
                dwt.T if ctx.has_w else None)

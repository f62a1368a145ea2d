"""Training losses: weighted contrastive InfoNCE (paper eq. 4) for affordance and visual heads, and the total L.

The batch InfoNCE compares every point i with the target of every point j (S_ij = s * <P_i, T_j>); pairs
j != i with the same label are masked OUT of the negatives (-inf; the reference multiplied those logits by
0, which leaves them in the softmax as logit 0). Because T_j = E[label_j], the n x n matrix has only U
distinct columns (labels present in the batch), so this computes the exact same loss from the n x U matrix:
  row i:     -s_i,y + log(exp(s_i,y) + sum_{c != y} n_c exp(s_i,c))        (n_c = batch count of label c)
  column i:  -s_i,y + log(exp(s_i,y) + sum_{j: y_j != y} exp(s_j,y))
`reference_info_nce` is the literal n x n version (tests check they agree).
"""
from __future__ import annotations

import torch
import torch.nn.functional as F

from .. import native


def label_columns(labels: torch.Tensor, num_labels: int) -> tuple[torch.Tensor, torch.Tensor]:
    """(labels present, ascending; each point's index into them) = torch.unique(labels, return_inverse=True)
    for ids in [0, num_labels), by counting instead of sorting the batch."""
    present = torch.bincount(labels, minlength=num_labels) > 0
    return present.nonzero().squeeze(1), (present.cumsum(0) - 1).index_select(0, labels)


def info_nce(pred: torch.Tensor, labels: torch.Tensor, table: torch.Tensor, logit_scale: torch.Tensor,
             weights: torch.Tensor | None = None, symmetric: bool = True) -> torch.Tensor:
    """Weighted InfoNCE of points `pred` (n, D) against their targets table[labels] (n, D); mean over n.

    `weights` (n,) are the per-point confidence weights (w in eq. 4); the target table is indexed per
    batch (never expanded per point beyond the U labels present).
    """
    if pred.shape[0] == 0:
        return pred.sum() * 0.0
    uniq, inv = label_columns(labels, table.shape[0])
    e = F.normalize(table.index_select(0, uniq).to(pred.dtype), dim=1)
    return info_nce_from_cosines(F.normalize(pred, dim=1) @ e.T, inv, logit_scale, weights, symmetric)


def linear_head_cosines(h: torch.Tensor, weight: torch.Tensor, bias: torch.Tensor, e: torch.Tensor) -> torch.Tensor:
    """cos(W h_i + b, e_c) for unit rows e (U, D) without forming the (n, D) head output.

    <P_i, e_c> = h_i . (W^T e_c) + b . e_c and |P_i|^2 = h_i^T (W^T W) h_i + 2 (W^T b) . h_i + |b|^2: with a
    hidden width H << D this costs O(n H (H + U)) instead of O(n H D) (exact, up to rounding). The (n, H)
    work runs in `_HeadCosines` (one matmul forward, a hand-written backward that reuses h W^T W); the small
    (H, U), (H, H) factors stay in autograd. `linear_head_cosines_torch` is the plain tensor version.
    """
    a, c = weight.T @ e.T, e @ bias                                        # (H, U), (U,)
    return _HeadCosines.apply(h, a, c, weight.T @ weight, weight.T @ bias, bias @ bias)


def linear_head_cosines_torch(h: torch.Tensor, weight: torch.Tensor, bias: torch.Tensor,
                              e: torch.Tensor) -> torch.Tensor:
    """`linear_head_cosines` written with tensor ops only (the reference the tests compare with)."""
    dots = h @ (weight.T @ e.T) + (bias @ e.T)[None, :]                      # (n, U)
    sq = ((h @ (weight.T @ weight)) * h).sum(1) + 2.0 * (h @ (weight.T @ bias)) + bias @ bias
    return dots * sq.clamp_min(1e-12).rsqrt()[:, None]


class _HeadCosines(torch.autograd.Function):
    """cos_ic = (h_i . a_c + c_c) / sqrt(h_i Q h_i + 2 q . h_i + beta) for h (n, H), a (H, U), Q (H, H) symmetric.

    The backward needs h Q (saved from the forward's single matmul) for d/dh, so one (n, H) x (H, H) product
    of autograd's version disappears, with most of its elementwise passes.
    """

    @staticmethod
    def forward(ctx, h, a, c, gram, q, beta):
        u, hd = a.shape[1], h.shape[1]
        m = h @ torch.cat([a, gram, q[:, None]], 1)                          # (n, U + H + 1)
        dots = m[:, :u] + c
        hq = m[:, u:u + hd]
        sq = (hq * h).sum(1) + 2.0 * m[:, u + hd] + beta
        r = sq.clamp_min(1e-12).rsqrt()
        ctx.save_for_backward(h, a, q, dots, hq, r, sq > 1e-12)
        return dots * r[:, None]

    @staticmethod
    def backward(ctx, g):
        h, a, q, dots, hq, r, live = ctx.saved_tensors
        gd = g * r[:, None]                                                  # d/d dots
        dsq = (gd * dots).sum(1) * (-0.5 * r * r) * live                     # d/d sq
        dh = torch.addmm((hq + q) * (2.0 * dsq)[:, None], gd, a.T)
        da = h.T @ gd
        dgram = h.T @ (h * dsq[:, None])
        return dh, da, gd.sum(0), dgram, 2.0 * (h.T @ dsq), dsq.sum()


def info_nce_linear(h: torch.Tensor, head: torch.nn.Linear, labels: torch.Tensor, table: torch.Tensor,
                    logit_scale: torch.Tensor, weights: torch.Tensor | None = None,
                    symmetric: bool = True) -> torch.Tensor:
    """`info_nce(head(h), ...)` computed through `linear_head_cosines` (training fast path)."""
    return head_losses(h, head, labels, table, logit_scale, weights, symmetric)[0]


def head_losses(h: torch.Tensor, head: torch.nn.Linear, labels: torch.Tensor, table: torch.Tensor,
                logit_scale: torch.Tensor, weights: torch.Tensor | None = None,
                symmetric: bool = True) -> tuple[torch.Tensor, torch.Tensor]:
    """(InfoNCE, alignment) of `head(h)` against table[labels], from one (n, U) cosine matrix.

    alignment = weighted mean of 1 - cos(P_i, T_y): InfoNCE only ranks a point's label above the others, so
    the head may drift to a direction that separates the labels yet lies far from every text embedding;
    queries are scored by cosine with *new* texts, so the features must sit on their labels' embeddings.
    """
    if h.shape[0] == 0:
        z = h.sum() * 0.0
        return z, z
    uniq, inv = label_columns(labels, table.shape[0])
    e = F.normalize(table.index_select(0, uniq).to(h.dtype), dim=1)
    cos = linear_head_cosines(h, head.weight, head.bias, e)
    nce = info_nce_from_cosines(cos, inv, logit_scale, weights, symmetric)
    miss = 1.0 - cos.gather(1, inv[:, None]).squeeze(1)
    if weights is not None:
        miss = miss * weights.to(miss.dtype)
    return nce, miss.mean()


def info_nce_from_cosines(cos: torch.Tensor, inv: torch.Tensor, logit_scale: torch.Tensor,
                          weights: torch.Tensor | None = None, symmetric: bool = True) -> torch.Tensor:
    """The loss from point-label cosines (n, U) and each point's label column `inv` (n,).

    On CPU (float32) a compiled kernel (native/csrc/losses.cpp) computes it with its gradient in one pass;
    `info_nce_torch` is the tensor version (other devices, and the reference the tests compare with).
    """
    if (cos.device.type == "cpu" and cos.dtype == torch.float32 and cos.shape[0] > 0 and cos.shape[1] > 0
            and (weights is None or not weights.requires_grad) and native.kernels() is not None):
        scale = float(logit_scale.detach())
        if 0 < scale <= 40.0:  # the kernel's exp range (the init scale is 1/0.07 = 14.3)
            return _NativeInfoNCE.apply(cos, inv, logit_scale, scale, weights, symmetric)
    return info_nce_torch(cos, inv, logit_scale, weights, symmetric)


class _NativeInfoNCE(torch.autograd.Function):
    @staticmethod
    def forward(ctx, cos, inv, logit_scale, scale, weights, symmetric):
        w = weights.detach() if weights is not None else cos.new_empty(0)
        loss, dcos, dscale = native.kernels().info_nce_forward(cos.detach(), inv, scale, w, symmetric)
        ctx.save_for_backward(dcos, dscale)
        ctx.scale_shape = logit_scale.shape
        return loss

    @staticmethod
    def backward(ctx, g):
        dcos, dscale = ctx.saved_tensors
        return g * dcos, None, (g * dscale).reshape(ctx.scale_shape), None, None, None


def info_nce_torch(cos: torch.Tensor, inv: torch.Tensor, logit_scale: torch.Tensor,
                   weights: torch.Tensor | None = None, symmetric: bool = True) -> torch.Tensor:
    """Tensor implementation of `info_nce_from_cosines`."""
    s = logit_scale * cos
    u = s.shape[1]
    pos = s.gather(1, inv[:, None]).squeeze(1)
    own = F.one_hot(inv, u).bool()
    counts = torch.bincount(inv, minlength=u).to(s.dtype)
    bias = counts.log()[None, :].masked_fill(own, 0.0)                      # own label counts once (itself)
    loss = torch.logsumexp(s + bias, 1) - pos
    if symmetric:
        lz = torch.logsumexp(s.masked_fill(own, float("-inf")), 0)           # (U,) over points of other labels
        col = torch.logaddexp(pos, lz.index_select(0, inv)) - pos
        loss = 0.5 * (loss + col)
    if weights is not None:
        loss = loss * weights.to(loss.dtype)
    return loss.mean()


def reference_info_nce(pred: torch.Tensor, labels: torch.Tensor, table: torch.Tensor, logit_scale: torch.Tensor,
                       weights: torch.Tensor | None = None, symmetric: bool = True) -> torch.Tensor:
    """The literal n x n batch InfoNCE with same-label off-diagonal pairs set to -inf (tests only)."""
    p = F.normalize(pred, dim=1)
    t = F.normalize(table[labels].to(pred.dtype), dim=1)
    s = logit_scale * p @ t.T
    same = (labels[:, None] == labels[None, :]) & ~torch.eye(len(labels), dtype=torch.bool, device=pred.device)
    s = s.masked_fill(same, float("-inf"))
    target = torch.arange(len(labels), device=pred.device)
    loss = F.cross_entropy(s, target, reduction="none")
    if symmetric:
        loss = 0.5 * (loss + F.cross_entropy(s.T, target, reduction="none"))
    if weights is not None:
        loss = loss * weights
    return loss.mean()


def total_loss(la: torch.Tensor | None, lv: torch.Tensor | None, lh: torch.Tensor | None,
               alpha: float, beta: float, heat_weight: float,
               align: torch.Tensor | None = None, align_weight: float = 0.0) -> torch.Tensor:
    """L = alpha * La + beta * Lv (eq. 5) + heat_weight * L_heat + align_weight * L_align; absent terms = 0."""
    total = None
    for w, term in ((alpha, la), (beta, lv), (heat_weight, lh), (align_weight, align)):
        if term is not None and w:
            total = w * term if total is None else total + w * term
    if total is None:
        raise ValueError("no loss term is active (alpha, beta and heat_weight are all 0 for this variant)")
    return total

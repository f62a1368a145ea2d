"""The affordance field: point -> [f_i (visual), f_a (affordance)] embeddings (paper eq. 3).

Per point p:
  tokens    t_0 = W_c enc(p) (all grid levels) and, for K fixed offsets d_k on a sphere of radius r (0.1 m),
            t_k = W_n enc_coarse(p + d_k) (the coarsest levels, read without gradient into the table: the
            rows are trained by the points that own them), each plus a learned position embedding;
  heat      the affordance embedding Linear(1 -> dim)(h) is added to every token;
  fusion    multi-head attention with the centre token as query over all K+1 tokens (a real sequence), with
            a residual; the "concat" variant projects the concatenated tokens instead;
  MLP       -> hidden -> two linear heads: f_i (visual dim) and f_a (text dim) (= one linear layer split in two);
  temperature  a learnable log logit scale, init ln(1/0.07), clamped to <= ln 100.

The heatmap value h at any point: a small head predicts h from enc(p) (trained with MSE against the label
heat); its (detached) prediction feeds the affordance embedding, at query time and, by default, in training
too (config `teacher_heat` = True feeds the label heat in training instead), so the field is defined
everywhere, including points it never saw, and is trained on the input it is queried with.

Query-time decoding (`features`, config `decode_labels`): the contrastive training makes each head a
classifier over its training labels, p(c | p) = softmax_c(s cos(f(p), e_c)) with the learned logit scale s.
The cached feature is the posterior mean of the label embeddings, normalise(sum_c p(c | p) e_c) (with the
scale times config `decode_scale`, a calibration of the batch-trained scale for the full table), instead of
the raw output f(p): where the field is sure, the feature is its label's embedding exactly (the raw output
only approaches it, by a different amount per point), and the interpolated blends at part boundaries are
pushed to one side, so each part's scores form one tight histogram bump the automatic threshold can
isolate. The label tables (normalised affordance embeddings, visual detection-group embeddings) are
buffers of the field file; a field without them (older files) returns its raw outputs.
"""
from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import nn

from .attention import TokenAttention
from .config import FieldConfig
from .hashgrid import HashGrid


def sphere_offsets(k: int, radius: float) -> torch.Tensor:
    """K near-uniform directions (Fibonacci sphere) scaled to `radius`: the neighbourhood sample offsets."""
    i = torch.arange(k, dtype=torch.float64) + 0.5
    z = 1.0 - 2.0 * i / k
    r = torch.sqrt((1.0 - z * z).clamp_min(0.0))
    phi = i * math.pi * (3.0 - math.sqrt(5.0))
    return (torch.stack([r * torch.cos(phi), r * torch.sin(phi), z], 1) * radius).float()


class AffordanceField(nn.Module):
    """The field network. `forward(xyz, heat=None)` -> {"visual", "affordance", "heat"} per configured head."""

    def __init__(self, config: FieldConfig, bounds: tuple, dim_visual: int, dim_text: int):
        super().__init__()
        c = self.config = config
        self.dims = {"visual": int(dim_visual), "affordance": int(dim_text)}
        self.grid = HashGrid(c.levels, c.features, c.log2_table, c.base_resolution, c.finest_resolution, bounds)
        d = c.dim
        self.centre = nn.Linear(self.grid.out_dim, d)
        if c.uses_neighbourhood:
            self.register_buffer("offsets", sphere_offsets(c.neighbours, c.radius), persistent=False)
            self.neighbour = nn.Linear(c.neighbour_levels * c.features, d)
            self.token_pos = nn.Parameter(torch.randn(c.neighbours + 1, d) * 0.02)
            if c.variant == "concat":
                self.fuse = nn.Linear((c.neighbours + 1) * d, d)
            else:
                self.attn = TokenAttention(d, c.heads)
        if c.uses_heat:
            self.heat_embed = nn.Linear(1, d)
            self.heat_head = nn.Sequential(nn.Linear(self.grid.out_dim, 32), nn.ReLU(), nn.Linear(32, 1))
        self.norm = nn.LayerNorm(d)
        self.mlp = nn.Sequential(nn.Linear(d, c.hidden), nn.ReLU(), nn.Linear(c.hidden, c.hidden), nn.ReLU())
        self.out_heads = nn.ModuleDict({h: nn.Linear(c.hidden, self.dims[h]) for h in c.heads_out})
        self.log_scale = nn.Parameter(torch.tensor(math.log(1.0 / c.init_temperature)))
        for h in c.heads_out:  # set by set_label_tables; sized by the file when loading (see _load_from_state_dict)
            self.register_buffer(f"labels_{h}", torch.zeros(0, self.dims[h]))

    def set_label_tables(self, tables: dict[str, torch.Tensor]) -> None:
        """The training labels' embeddings per head (rows normalised here), used by query-time decoding."""
        for h in self.heads:
            if h in tables:
                t = F.normalize(torch.as_tensor(tables[h], dtype=torch.float32), dim=1)
                setattr(self, f"labels_{h}", t.to(self.log_scale.device))

    def _load_from_state_dict(self, state_dict, prefix, local_metadata, strict, missing_keys, unexpected_keys,
                              error_msgs):
        for h in self.out_heads:
            key = f"{prefix}labels_{h}"
            if key not in state_dict:  # a field file from before the tables were stored: raw outputs
                state_dict[key] = torch.zeros(0, self.dims[h])
            setattr(self, f"labels_{h}", torch.zeros_like(state_dict[key], device=self.log_scale.device))
        super()._load_from_state_dict(state_dict, prefix, local_metadata, strict, missing_keys, unexpected_keys,
                                      error_msgs)

    @property
    def heads(self) -> tuple[str, ...]:
        return tuple(self.out_heads.keys())

    def logit_scale(self) -> torch.Tensor:
        return self.log_scale.clamp(max=math.log(self.config.max_logit_scale)).exp()

    def trunk(self, xyz: torch.Tensor, heat: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor | None]:
        """Shared features (N, hidden) and the predicted heat (N,) (None without a heat input).

        `heat` None: the heat head's prediction is the affordance-embedding input (query time).
        """
        c = self.config
        enc = self.grid(xyz)
        centre = self.centre(enc)
        heat_pred = None
        he = None
        if c.uses_heat:
            heat_pred = torch.sigmoid(self.heat_head(enc)).squeeze(1)
            h_in = heat_pred.detach() if heat is None else heat.to(enc.dtype)
            he = self.heat_embed(h_in[:, None])
        if c.uses_neighbourhood:
            n, k = xyz.shape[0], c.neighbours
            nb = (xyz[:, None, :] + self.offsets[None].to(xyz.dtype)).reshape(n * k, 3)
            # Context lookups: no gradient into the table (its rows are trained by their own points'
            # centre lookups), which keeps the sparse backward to one scatter of the centre corners.
            raw = self.grid(nb, c.neighbour_levels, table_grad=False).reshape(n, k, -1)
            if c.variant == "concat":
                tokens = torch.cat([centre[:, None], self.neighbour(raw)], 1) + self.token_pos
                if he is not None:
                    tokens = tokens + he[:, None]
                fused = self.fuse(tokens.reshape(n, -1))
            else:  # = t_0 + attn(tokens); the neighbour projection runs inside the attention kernel
                fused = self.attn.fuse(centre, raw, self.token_pos, he, proj=self.neighbour)
        else:
            fused = centre if he is None else centre + he
        return self.mlp(self.norm(fused)), heat_pred

    def head(self, name: str, h: torch.Tensor) -> torch.Tensor:
        return self.out_heads[name](h)

    def forward(self, xyz: torch.Tensor, heat: torch.Tensor | None = None) -> dict[str, torch.Tensor]:
        h, heat_pred = self.trunk(xyz, heat)
        out = {name: self.head(name, h) for name in self.heads}
        if heat_pred is not None:
            out["heat"] = heat_pred
        return out

    def decoding_table(self, name: str) -> torch.Tensor | None:
        """The head's label table when its outputs are decoded (decode_labels and a table), else None."""
        table = getattr(self, f"labels_{name}")
        return table if self.config.decode_labels and table.shape[0] > 0 else None

    def posterior(self, cos: torch.Tensor) -> torch.Tensor:
        """The decoding posterior over the label table from the head output's cosines to it, (N, C)."""
        return torch.softmax(self.logit_scale() * self.config.decode_scale * cos, dim=1)

    def decode(self, name: str, f: torch.Tensor) -> torch.Tensor:
        """Unit posterior-mean label embeddings for unit head outputs `f` (f itself without label tables)."""
        table = self.decoding_table(name)
        if table is None:
            return f
        return F.normalize(self.posterior(f @ table.T) @ table, dim=1)

    @torch.no_grad()
    def projected_features(self, xyz: torch.Tensor, bases: dict[str, torch.Tensor],
                           batch: int = 65536) -> dict[str, torch.Tensor]:
        """Unit rows of `features(xyz)[h] @ bases[h]` (D, k) per head, without forming the (N, D) outputs.

        The posterior needs only the cosines to the label table, which come from the (N, hidden) trunk output
        (losses.linear_head_cosines); its mean embedding is linear in the table, so it is projected as
        post @ (table @ basis); the unit-normalisations before the projection are positive scalars that the
        final one cancels. `features` stays the reference.
        """
        from .losses import linear_head_cosines

        was = self.training
        self.eval()
        outs: dict[str, list[torch.Tensor]] = {h: [] for h in bases}
        dev = next(self.parameters()).device
        for s in range(0, xyz.shape[0], batch):
            h, _ = self.trunk(xyz[s:s + batch].to(dev, torch.float32))
            for name, basis in bases.items():
                lin = self.out_heads[name]
                b = basis.to(dev, h.dtype)
                table = self.decoding_table(name)
                if table is not None:
                    c = self.posterior(linear_head_cosines(h, lin.weight, lin.bias, table)) @ (table @ b)
                else:
                    c = h @ (lin.weight.T @ b) + lin.bias @ b
                outs[name].append(F.normalize(c, dim=1).cpu())
        self.train(was)
        return {k: torch.cat(v) for k, v in outs.items()}

    @torch.no_grad()
    def features(self, xyz: torch.Tensor, batch: int = 65536) -> dict[str, torch.Tensor]:
        """L2-normalised head features at arbitrary points (query time: predicted heat, `decode`d), batched."""
        was = self.training
        self.eval()
        outs: dict[str, list[torch.Tensor]] = {h: [] for h in (*self.heads, "heat") if h != "heat" or self.config.uses_heat}
        dev = next(self.parameters()).device
        for s in range(0, xyz.shape[0], batch):
            o = self(xyz[s:s + batch].to(dev, torch.float32))
            for k in outs:
                v = o[k]
                outs[k].append((self.decode(k, F.normalize(v, dim=1)) if k != "heat" else v).cpu())
        self.train(was)
        return {k: torch.cat(v) if v else torch.zeros(0) for k, v in outs.items()}

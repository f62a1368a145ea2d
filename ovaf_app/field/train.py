"""Train the affordance field of a scene from its LabelSet, then write the .ovaf file and the feature cache.

Seeded and deterministic on CPU (batches are drawn from a seeded generator). Each step draws `batch`
labelled points, point i with probability ~ count(label_i)^-sample_power (label-balanced: small parts
are not swamped by large surfaces); the affordance loss uses every point, the visual loss the first
`visual_points` of them that lie in a detection (det_id >= 0), the heat head an MSE against the label heat
(its detached prediction feeds the affordance embedding, or the label heat with `teacher_heat`); both heads
also get an alignment term (1 - cosine to their label's embedding, weight `align_weight`) so their features
sit on the text embeddings queries compare with. The label embedding tables are stored in the field for
query-time decoding (model.py). The feature cache also gets the labels' own per-point means ("observed"
heads, field/observed.py) that the query engine averages with the field's scores. With `ema_decay` > 0 the
written field is the moving average of the weights.
Training stops at `max_steps` or when the mean loss of a `check_every`-step window has not improved by
`plateau_tol` (relative) for `patience` windows.
A checkpoint beside the field (`FIELD.ovaf.ckpt`) is written every `checkpoint_every` steps and on any
interruption; `resume=True` continues from it; it is removed once the field is complete.
"""
from __future__ import annotations

import contextlib
import math
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable

import numpy as np
import torch

from ..device import resolve_device
from ..errors import InputError
from ..config import saved_config_path
from ..io_utils import staged_outputs
from ..runtime import frozen_gc, keep_freed_memory
from ..perception.labelset import LabelSet
from ..perception.refine import MATCH_VOXELS
from .config import FieldConfig
from .features import FeatureCache, HeadFeatures, basis_from_gram, features_path_for
from .hashgrid import SparseRowAdam
from .io import checkpoint_path, load_checkpoint, save_checkpoint, save_field
from .losses import head_losses, total_loss
from .model import AffordanceField
from .observed import observed_heads, observed_name

EvalCallback = Callable[[int, float, FeatureCache], "float | None"]


def merge_detections(det_emb: np.ndarray, cos: float) -> tuple[np.ndarray, np.ndarray]:
    """Group near-identical detection embeddings (cosine >= cos): (group id per detection, group embeddings).

    Detections of one object seen in many frames embed almost identically; as separate labels they would be
    each other's negatives. Greedy, in detection order; the group target is the normalised member mean.
    """
    d = len(det_emb)
    if d == 0:
        return np.zeros(0, np.int64), np.zeros((0, det_emb.shape[1] if det_emb.ndim == 2 else 1), np.float32)
    e = det_emb.astype(np.float32)
    e = e / np.maximum(np.linalg.norm(e, axis=1, keepdims=True), 1e-12)
    group = np.full(d, -1, np.int64)
    reps = []
    for i in range(d):
        if group[i] >= 0:
            continue
        free = np.flatnonzero(group < 0)
        members = free[e[free] @ e[i] >= cos]
        group[members] = len(reps)
        m = e[members].mean(0)
        reps.append(m / max(float(np.linalg.norm(m)), 1e-12))
    return group, np.stack(reps).astype(np.float32)


@dataclass
class TrainData:
    """Label columns and the two small embedding tables on the training device."""

    xyz: torch.Tensor
    aff: torch.Tensor
    heat: torch.Tensor
    weight: torch.Tensor
    det: torch.Tensor        # detection *group* id, -1 = none
    aff_table: torch.Tensor  # (A, Dt)
    det_table: torch.Tensor  # (G, Dv)

    @staticmethod
    def build(labels: LabelSet, cfg: FieldConfig, device: str) -> "TrainData":
        group, reps = merge_detections(np.asarray(labels.det_emb), cfg.visual_merge_cos)
        det = np.asarray(labels.det_id, np.int64)
        det_g = np.where(det >= 0, group[np.clip(det, 0, None)] if len(group) else -1, -1)
        t = lambda a, dt: torch.as_tensor(np.ascontiguousarray(a), dtype=dt, device=device)  # noqa: E731
        return TrainData(t(labels.xyz, torch.float32), t(labels.aff_id, torch.int64), t(labels.heat, torch.float32),
                         t(labels.weight, torch.float32), t(det_g, torch.int64),
                         t(labels.aff_emb, torch.float32), t(reps, torch.float32))


def scene_bounds(store, labels: LabelSet, margin: float) -> tuple[list[float], list[float]]:
    """Grid box: the scene cloud and the labelled points, padded by the neighbourhood radius."""
    pts = [np.asarray(labels.xyz, np.float32)]
    if store is not None:
        pts.append(store.cloud().xyz)
    lo = np.min([p.min(0) for p in pts if len(p)], axis=0) - margin
    hi = np.max([p.max(0) for p in pts if len(p)], axis=0) + margin
    return lo.astype(float).tolist(), hi.astype(float).tolist()


def field_meta(store, labels: LabelSet, cfg: FieldConfig, bounds) -> dict[str, Any]:
    return {
        "scene_fingerprint": store.fingerprint if store is not None else labels.meta.get("scene_fingerprint"),
        "scene_name": store.name if store is not None else None,
        "text_encoder": labels.meta.get("text_encoder"),
        "visual_encoder": labels.meta.get("visual_encoder"),
        "labeler": labels.meta.get("labeler"),
        "labels_hash": labels.meta.get("config_hash"),  # which LabelSet (pipeline.field_is_current)
        "field_variant": cfg.variant,
        "bounds": [list(bounds[0]), list(bounds[1])],
        "aff_texts": list(labels.aff_texts),
        "aff_info": labels.meta.get("aff_info"),  # per text: the object and part it was made for
    }


def build_model(cfg: FieldConfig, labels: LabelSet, bounds, device: str,
                data: "TrainData | None" = None) -> AffordanceField:
    """A fresh seeded field; with `data`, its label tables (the decoding targets) are set."""
    torch.manual_seed(cfg.seed)
    model = AffordanceField(cfg, bounds, int(labels.det_emb.shape[1]), int(labels.aff_emb.shape[1])).to(device)
    if data is not None:
        model.set_label_tables({"affordance": data.aff_table, "visual": data.det_table})
    return model


def make_optimisers(model: AffordanceField, cfg: FieldConfig) -> list[torch.optim.Optimizer]:
    """SparseRowAdam (touched rows only) for the hash tables, Adam for everything else."""
    rest = [p for n, p in model.named_parameters() if n != "grid.table"]
    # fused: one kernel for all the small tensors (the foreach path dispatches per tensor)
    fused = all(p.device.type in ("cpu", "cuda") for p in rest)
    return [SparseRowAdam([model.grid.table], lr=cfg.lr_grid),
            torch.optim.Adam(rest, lr=cfg.lr, weight_decay=cfg.weight_decay, fused=fused)]


def train_step(model: AffordanceField, data: TrainData, idx: torch.Tensor, cfg: FieldConfig,
               optimisers: list[torch.optim.Optimizer]) -> dict[str, float]:
    """One forward/backward/update on the points `idx`; returns the loss terms."""
    heads = model.heads
    heat = data.heat[idx]
    h, heat_pred = model.trunk(data.xyz[idx], heat if cfg.uses_heat and cfg.teacher_heat else None)
    scale = model.logit_scale()
    la = lv = lh = align = None
    if "affordance" in heads and cfg.alpha:
        la, al = head_losses(h, model.out_heads["affordance"], data.aff[idx], data.aff_table, scale,
                             data.weight[idx], cfg.symmetric)
        align = cfg.alpha * al
    if "visual" in heads and cfg.beta:
        det = data.det[idx]
        sel = (det >= 0).nonzero().squeeze(1)[: cfg.visual_points]
        if len(sel):
            lv, al = head_losses(h[sel], model.out_heads["visual"], det[sel], data.det_table, scale, None,
                                 cfg.symmetric)
            align = cfg.beta * al if align is None else align + cfg.beta * al
    if heat_pred is not None and cfg.heat_weight:
        lh = torch.nn.functional.mse_loss(heat_pred, heat)
    loss = total_loss(la, lv, lh, cfg.alpha, cfg.beta, cfg.heat_weight, align, cfg.align_weight)
    for o in optimisers:
        o.zero_grad(set_to_none=True)
    loss.backward()
    for o in optimisers:
        o.step()
    with torch.no_grad():
        model.log_scale.clamp_(max=math.log(cfg.max_logit_scale))
    loss, la, lv, lh = (None if t is None else t.detach() for t in (loss, la, lv, lh))
    return {"loss": float(loss), "La": float(la) if la is not None else 0.0, "Lv": float(lv) if lv is not None else 0.0,
            "Lh": float(lh) if lh is not None else 0.0}


class WeightAverage:
    """Exponential moving average of every parameter (decay d per step): the field is the average of the
    last ~1/(1-d) steps' weights, which damps the step-to-step jitter that noisy labels cause."""

    def __init__(self, model: AffordanceField, decay: float):
        self.decay = float(decay)
        self.shadow = {n: p.detach().clone() for n, p in model.named_parameters()}

    @torch.no_grad()
    def update(self, model: AffordanceField) -> None:
        for n, p in model.named_parameters():
            self.shadow[n].lerp_(p.detach(), 1.0 - self.decay)

    @torch.no_grad()
    def copy_to(self, model: AffordanceField) -> None:
        for n, p in model.named_parameters():
            p.copy_(self.shadow[n])

    @contextlib.contextmanager
    def applied(self, model: AffordanceField):
        """The averaged weights inside the block, the training weights again after it."""
        keep = {n: p.detach().clone() for n, p in model.named_parameters()}
        self.copy_to(model)
        try:
            yield
        finally:
            with torch.no_grad():
                for n, p in model.named_parameters():
                    p.copy_(keep[n])

    def state_dict(self) -> dict[str, torch.Tensor]:
        return dict(self.shadow)

    def load_state_dict(self, state: dict[str, torch.Tensor]) -> None:
        for n, t in state.items():
            self.shadow[n].copy_(t)


def sampling_probs(aff_id: np.ndarray, power: float) -> torch.Tensor | None:
    """Per-point draw probabilities ~ count(label)^-power (float64 tensor), or None for uniform draws."""
    if not power or len(aff_id) == 0:
        return None
    _, inv, cnt = np.unique(np.asarray(aff_id, np.int64), return_inverse=True, return_counts=True)
    p = cnt[inv.reshape(-1)].astype(np.float64) ** -float(power)
    return torch.as_tensor(p / p.sum())


def draw_batch(n: int, batch: int, probs: torch.Tensor | None, gen: torch.Generator) -> torch.Tensor:
    """Point indices of one batch, with replacement (resumable exactly from the generator state)."""
    if probs is None:
        return torch.randint(n, (batch,), generator=gen)
    return torch.multinomial(probs, batch, replacement=True, generator=gen)


def compute_features(model: AffordanceField, xyz: np.ndarray, meta: dict[str, Any], cfg: FieldConfig,
                     sample: int = 100_000) -> FeatureCache:
    """Evaluate the field at every point (batched, no grad, predicted heat) -> compressed FeatureCache.

    Two passes keep memory at O(N k + D^2): the per-head basis comes from the Gram matrix of the unit features of
    a seeded sample of `sample` points, accumulated batch by batch (as FeatureCache.from_dense would choose it),
    then every point is evaluated straight into the basis's coordinates (`AffordanceField.projected_features`).
    Sample kitchen: 4.5 -> ~2 s, and a peak ~170 MB lower than with the sample's (n, 384) features kept.
    """
    pts = torch.as_tensor(np.asarray(xyz, np.float32))
    n = pts.shape[0]
    pick = torch.randperm(n, generator=torch.Generator().manual_seed(0))[:sample]
    gram = {h: torch.zeros(model.dims[h], model.dims[h], dtype=torch.float64) for h in model.heads}
    for s in range(0, len(pick), cfg.eval_batch):
        f = model.features(pts[pick[s:s + cfg.eval_batch]], cfg.eval_batch)
        for h in model.heads:
            u = f[h] / f[h].norm(dim=1, keepdim=True).clamp_min(1e-12)
            gram[h] += (u.T @ u).double()
    bases = {h: basis_from_gram(g, cfg.feature_rank) for h, g in gram.items()}
    coef = model.projected_features(pts, bases, cfg.eval_batch)
    heads = {h: HeadFeatures(bases[h], coef[h].half().contiguous()) for h in model.heads}
    cmeta = {k: meta.get(k) for k in ("scene_fingerprint", "text_encoder", "visual_encoder", "field_variant")}
    cmeta["dims"] = {h: model.dims[h] for h in model.heads}
    cmeta["aff_texts"] = meta.get("aff_texts")
    cmeta["aff_info"] = meta.get("aff_info")
    return FeatureCache(heads, cmeta)


def _comparable(cfg: dict[str, Any]) -> dict[str, Any]:
    """Config keys that must match to resume (schedule lengths and evaluation settings may change)."""
    free = {"max_steps", "min_steps", "patience", "checkpoint_every", "eval_every", "eval_batch", "feature_rank",
            "decode_scale"}
    return {k: v for k, v in cfg.items() if k not in free}


def train_field(store, labels: LabelSet, out: str | Path, config: FieldConfig | None = None, device: str = "auto",
                progress: bool = True, resume: bool = False, eval_callback: EvalCallback | None = None,
                saved_config: str | None = None) -> Path:
    """Train a field on `labels`, write `out` (.ovaf) and its FeatureCache beside it; returns `out`.
    `saved_config`: the TOML text of the configuration that produced it, written to FIELD.config.toml with them."""
    cfg = config or FieldConfig.from_preset("default")
    out = Path(out)
    labels.validate(out)
    if len(labels) == 0:
        raise InputError(out, "cannot train a field: the labelset has no points")
    dev = resolve_device(device)
    if dev == "cpu":
        keep_freed_memory()
    bounds = scene_bounds(store, labels, cfg.radius)
    cfg = cfg.for_scene(float(np.max(np.subtract(bounds[1], bounds[0]))), len(labels))  # a floor: more capacity
    meta = field_meta(store, labels, cfg, bounds)
    data = TrainData.build(labels, cfg, dev)
    model = build_model(cfg, labels, bounds, dev, data)
    optimisers = make_optimisers(model, cfg)
    gen = torch.Generator().manual_seed(cfg.seed)
    ema = WeightAverage(model, cfg.ema_decay) if cfg.ema_decay > 0 else None
    st: dict[str, Any] = {"step": 0, "window": [], "best": float("inf"), "bad": 0, "seconds": 0.0, "done": False}
    ckpt = checkpoint_path(out)
    if resume and ckpt.is_file():
        st = _restore(ckpt, cfg, meta, model, optimisers, gen, ema)

    def checkpoint() -> None:
        save_checkpoint(ckpt, {"config": cfg.to_dict(), "scene_fingerprint": meta["scene_fingerprint"],
                               "model": model.state_dict(), "optimisers": [o.state_dict() for o in optimisers],
                               "generator": gen.get_state(), "state": dict(st),
                               **({"ema": ema.state_dict()} if ema is not None else {})})

    n = len(labels)
    probs = sampling_probs(np.asarray(labels.aff_id), cfg.sample_power)
    cloud_xyz = store.cloud().xyz if store is not None else labels.xyz
    bar = None
    if progress:
        from tqdm import tqdm
        bar = tqdm(total=cfg.max_steps, initial=st["step"], desc="train field", unit="step", dynamic_ncols=True,
                   disable=None)  # None: only on a terminal (no carriage-return spam in logs)
    model.train()
    try:
        with frozen_gc():  # the long-lived objects stay out of the per-step garbage collections (runtime.py)
            t0 = time.perf_counter() - st["seconds"]
            while not st["done"] and st["step"] < cfg.max_steps:
                idx = draw_batch(n, cfg.batch, probs, gen).to(dev)
                terms = train_step(model, data, idx, cfg, optimisers)
                if not math.isfinite(terms["loss"]):
                    raise FloatingPointError(f"training diverged at step {st['step']} (loss {terms['loss']})")
                if ema is not None:
                    ema.update(model)
                st["step"] += 1
                st["window"].append(terms["loss"])
                if bar is not None:
                    bar.update(1)
                    bar.set_postfix(loss=f"{terms['loss']:.3f}", La=f"{terms['La']:.3f}", Lv=f"{terms['Lv']:.3f}")
                if len(st["window"]) >= cfg.check_every:
                    mean = float(np.mean(st["window"]))
                    st["window"] = []
                    if mean < st["best"] * (1.0 - cfg.plateau_tol):  # losses are >= 0
                        st["best"], st["bad"] = mean, 0
                    else:
                        st["bad"] += 1
                        st["done"] = st["bad"] >= cfg.patience and st["step"] >= cfg.min_steps
                st["seconds"] = time.perf_counter() - t0
                if eval_callback is not None and st["step"] % cfg.eval_every == 0:
                    t_cb = time.perf_counter()
                    with (ema.applied(model) if ema is not None else contextlib.nullcontext()):
                        eval_callback(st["step"], st["seconds"], compute_features(model, cloud_xyz, meta, cfg))
                    model.train()
                    t0 += time.perf_counter() - t_cb  # callback time is not training time
                if st["step"] % cfg.checkpoint_every == 0:
                    checkpoint()
    except FloatingPointError:
        raise  # a diverged model is not worth resuming
    except BaseException:
        checkpoint()  # keep what was learned: `--resume` continues from here
        raise
    finally:
        if bar is not None:
            bar.close()
    meta.update(steps=st["step"], train_seconds=round(st["seconds"], 2))
    if ema is not None:
        ema.copy_to(model)  # the field is the averaged weights
    cache = compute_features(model, cloud_xyz, meta, cfg)
    voxel = store.voxel if store is not None else 0.01
    observed = observed_heads(cloud_xyz, labels, MATCH_VOXELS * voxel, model.heads, cfg.feature_rank)
    # Written with the observations (`observed` in its meta: caches from before lack them and answer with the
    # field alone); the eval callback sees the field alone at every step, the last one included.
    # The cache and the field are renamed into place together (io_utils.staged_outputs), so a field always has
    # its own cache, even when two trainings of one path finish at once.
    finals = [features_path_for(out), out] + ([saved_config_path(out)] if saved_config is not None else [])
    with staged_outputs(finals) as staged:
        FeatureCache({**cache.heads, **{observed_name(h): hf for h, hf in observed.items()}},
                     {**cache.meta, "observed": list(model.heads)}).save(staged[0])
        save_field(staged[1], model, meta)
        if saved_config is not None:
            staged[2].write_text(saved_config)
    if eval_callback is not None and st["step"] % cfg.eval_every != 0:
        eval_callback(st["step"], st["seconds"], cache)
    ckpt.unlink(missing_ok=True)
    return out


def _restore(ckpt: Path, cfg: FieldConfig, meta: dict[str, Any], model: AffordanceField,
             optimisers: list[torch.optim.Optimizer], gen: torch.Generator,
             ema: "WeightAverage | None" = None) -> dict[str, Any]:
    saved = load_checkpoint(ckpt)
    try:
        if _comparable(saved["config"]) != _comparable(cfg.to_dict()):
            raise InputError(ckpt, "cannot resume: the checkpoint was made with another field config")
        if saved["scene_fingerprint"] != meta["scene_fingerprint"]:
            raise InputError(ckpt, "cannot resume: the checkpoint belongs to another scene")
        model.load_state_dict(saved["model"])
        for o, s in zip(optimisers, saved["optimisers"]):
            o.load_state_dict(s)
        gen.set_state(saved["generator"])
        if ema is not None:
            ema.load_state_dict(saved["ema"])
        st = dict(saved["state"])
    except InputError:
        raise
    except (KeyError, RuntimeError, ValueError) as exc:
        raise InputError(ckpt, f"cannot resume: checkpoint does not fit this field ({exc})") from None
    st["done"] = False if st["step"] < cfg.max_steps and st["bad"] < cfg.patience else st["done"]
    return st

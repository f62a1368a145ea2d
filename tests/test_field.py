"""The affordance field: losses, training, determinism, resume, variants, the .ovaf file and the feature cache."""
from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from conftest import plane_frame
from ovaf_app.errors import InputError
from ovaf_app.field.config import VARIANTS, FieldConfig
from ovaf_app.field.features import FeatureCache, features_path_for
from ovaf_app.field.io import checkpoint_path, load_field, read_field_meta
from ovaf_app.field.losses import (head_losses, info_nce, info_nce_linear, linear_head_cosines,
                                   linear_head_cosines_torch, reference_info_nce)
from ovaf_app.field.train import compute_features, merge_detections, train_field
from ovaf_app.perception.labelset import LabelSet
from ovaf_app.scene.model import PointCloud, Scene
from ovaf_app.scene.store import SceneStore, write_scene

ROOT = Path(__file__).resolve().parents[1]
CENTRES = np.array([[0.3, 0.3, 0.3], [0.9, 0.5, 0.4]], np.float32)


def _unit(rng, n, d):
    v = rng.normal(size=(n, d)).astype(np.float32)
    return v / np.linalg.norm(v, axis=1, keepdims=True)


def make_labels(seed: int = 0, n: int = 1500) -> LabelSet:
    """Two blobs (affordances 1 and 2, detections 0 and 1) in a box of background points (affordance 0)."""
    rng = np.random.default_rng(seed)
    nb = n // 3
    blob = [CENTRES[k] + rng.normal(scale=0.04, size=(nb, 3)).astype(np.float32) for k in range(2)]
    bg = rng.uniform([0, 0, 0], [1.2, 0.8, 0.7], size=(n - 2 * nb, 3)).astype(np.float32)
    far = np.min([np.linalg.norm(bg - c, axis=1) for c in CENTRES], axis=0) > 0.2
    bg = bg[far]
    xyz = np.concatenate([*blob, bg]).astype(np.float32)
    m = len(xyz)
    aff = np.concatenate([np.full(nb, 1), np.full(nb, 2), np.zeros(len(bg))]).astype(np.int32)
    det = np.concatenate([np.full(nb, 0), np.full(nb, 1), np.full(len(bg), -1)]).astype(np.int32)
    heat = np.where(aff > 0, 0.9, 0.0).astype(np.float32)
    weight = np.where(aff > 0, 0.8, 0.5).astype(np.float32)
    return LabelSet(xyz, np.full((m, 3), 128, np.uint8), aff, heat, weight, det,
                    ["background", "open the drawer", "pour from the kettle"], _unit(rng, 3, 24), _unit(rng, 2, 16),
                    [{"frame": 0, "object": "drawer"}, {"frame": 0, "object": "kettle"}],
                    {"text_encoder": "test-text", "visual_encoder": "test-visual", "scene_fingerprint": None})


def make_store(tmp_path: Path, labels: LabelSet, name: str = "scene") -> SceneStore:
    """A scene folder whose cloud is the labelled points (one dummy frame)."""
    cloud = PointCloud(labels.xyz, labels.rgb, np.zeros_like(labels.xyz))
    return SceneStore(write_scene(Scene(name, [plane_frame(0)], cloud=cloud), tmp_path / name, color_ext=".png"))


pytestmark = pytest.mark.usefixtures("one_torch_thread")


def tiny(**kw) -> FieldConfig:
    return FieldConfig.from_preset("tiny", **kw)


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("field")
    labels = make_labels()
    store = make_store(tmp, labels)
    curve = []
    out = train_field(store, labels, tmp / "f.ovaf", tiny(), device="cpu", progress=False,
                      eval_callback=lambda step, sec, cache: curve.append((step, sec, cache.num_points)))
    return tmp, store, labels, out, curve


# --- losses -----------------------------------------------------------------------------------------------
@pytest.mark.parametrize("symmetric", [True, False])
def test_grouped_info_nce_equals_literal_masked_batch_loss(symmetric):
    g = torch.Generator().manual_seed(0)
    pred = torch.randn(40, 8, generator=g, dtype=torch.float64, requires_grad=True)
    labels = torch.randint(0, 5, (40,), generator=g)
    labels[0] = 7  # a label seen once
    table = torch.randn(9, 8, generator=g, dtype=torch.float64)
    w = torch.rand(40, generator=g, dtype=torch.float64)
    scale = torch.tensor(3.0, dtype=torch.float64)
    a = info_nce(pred, labels, table, scale, w, symmetric)
    b = reference_info_nce(pred, labels, table, scale, w, symmetric)
    torch.testing.assert_close(a, b)
    ga, = torch.autograd.grad(a, pred)
    gb, = torch.autograd.grad(b, pred)
    torch.testing.assert_close(ga, gb)


def test_linear_head_fast_path_equals_materialised_head():
    g = torch.Generator().manual_seed(1)
    head = torch.nn.Linear(6, 20).double()
    h = torch.randn(30, 6, generator=g, dtype=torch.float64, requires_grad=True)
    labels = torch.randint(0, 4, (30,), generator=g)
    table = torch.randn(4, 20, generator=g, dtype=torch.float64)
    scale = torch.tensor(5.0, dtype=torch.float64)
    a = info_nce_linear(h, head, labels, table, scale)
    b = info_nce(head(h), labels, table, scale)
    torch.testing.assert_close(a, b)
    torch.testing.assert_close(torch.autograd.grad(a, h)[0], torch.autograd.grad(b, h)[0])


def test_head_cosines_function_matches_tensor_version_and_gradchecks():
    g = torch.Generator().manual_seed(4)
    h = torch.randn(25, 6, generator=g, dtype=torch.float64, requires_grad=True)
    w = torch.randn(12, 6, generator=g, dtype=torch.float64, requires_grad=True)
    b = torch.randn(12, generator=g, dtype=torch.float64, requires_grad=True)
    e = torch.nn.functional.normalize(torch.randn(5, 12, generator=g, dtype=torch.float64), dim=1).requires_grad_()
    assert torch.autograd.gradcheck(linear_head_cosines, (h, w, b, e))
    a, r = linear_head_cosines(h, w, b, e), linear_head_cosines_torch(h, w, b, e)
    torch.testing.assert_close(a, r)
    up = torch.randn(a.shape, generator=g, dtype=torch.float64)
    for ga, gr in zip(torch.autograd.grad(a, (h, w, b, e), up), torch.autograd.grad(r, (h, w, b, e), up)):
        torch.testing.assert_close(ga, gr)


def test_head_losses_give_the_info_nce_and_the_weighted_cosine_alignment():
    g = torch.Generator().manual_seed(2)
    head = torch.nn.Linear(6, 20).double()
    h = torch.randn(30, 6, generator=g, dtype=torch.float64)
    labels = torch.randint(0, 4, (30,), generator=g)
    table = torch.randn(4, 20, generator=g, dtype=torch.float64)
    w = torch.rand(30, generator=g, dtype=torch.float64)
    scale = torch.tensor(5.0, dtype=torch.float64)
    nce, align = head_losses(h, head, labels, table, scale, w)
    torch.testing.assert_close(nce, info_nce(head(h), labels, table, scale, w))
    cos = torch.nn.functional.cosine_similarity(head(h), table[labels], dim=1)
    torch.testing.assert_close(align, ((1 - cos) * w).mean())
    # A head whose outputs are exactly the targets has zero alignment loss.
    exact = torch.nn.Linear(4, 20).double()
    with torch.no_grad():
        exact.weight.copy_(table.T)
        exact.bias.zero_()
    assert float(head_losses(torch.eye(4, dtype=torch.float64)[labels], exact, labels, table, scale)[1].detach()) < 1e-9


def test_info_nce_masks_same_label_pairs_out_not_to_zero():
    # All points share one label: with same-label pairs masked out (-inf) there are no negatives, loss 0.
    pred = torch.randn(6, 4, requires_grad=True)
    lab = torch.zeros(6, dtype=torch.long)
    loss = info_nce(pred, lab, torch.randn(2, 4), torch.tensor(10.0))
    assert float(loss.detach()) == pytest.approx(0.0, abs=1e-6)
    loss.backward()
    assert torch.isfinite(pred.grad).all()


def test_merge_detections_groups_near_duplicates():
    e = np.array([[1, 0, 0], [0.999, 0.04, 0], [0, 1, 0]], np.float32)
    group, reps = merge_detections(e, 0.95)
    assert group.tolist() == [0, 0, 1] and reps.shape == (2, 3)


# --- config -----------------------------------------------------------------------------------------------
def test_config_presets_variants_and_files(tmp_path):
    for name in ("default", "fast", "tiny"):
        assert FieldConfig.from_preset(name).preset == name
    (tmp_path / "c.toml").write_text('preset = "fast"\nvariant = "concat"\nmax_steps = 7\n')
    c = FieldConfig.from_file(tmp_path / "c.toml")
    assert (c.preset, c.variant, c.max_steps, c.levels) == ("fast", "concat", 7, FieldConfig.from_preset("fast").levels)
    (tmp_path / "c.json").write_text(json.dumps({"radius": 0.2}))
    assert FieldConfig.from_file(tmp_path / "c.json").radius == 0.2
    (tmp_path / "bad.json").write_text(json.dumps({"no_such_key": 1}))
    with pytest.raises(InputError, match="no_such_key"):
        FieldConfig.from_file(tmp_path / "bad.json")
    (tmp_path / "bad2.json").write_text(json.dumps({"variant": "nope"}))
    with pytest.raises(InputError, match="bad2.json"):
        FieldConfig.from_file(tmp_path / "bad2.json")
    assert FieldConfig.from_dict(c.to_dict()) == c


# --- training ---------------------------------------------------------------------------------------------
def test_training_separates_the_two_labels_and_writes_a_consistent_cache(trained):
    tmp, store, labels, out, curve = trained
    model, meta = load_field(out, store)
    assert meta["scene_fingerprint"] == store.fingerprint and meta["steps"] > 0
    feats = model.features(torch.as_tensor(labels.xyz))
    emb = torch.as_tensor(labels.aff_emb)
    pred = (feats["affordance"] @ emb.T).argmax(1).numpy()
    acc = (pred == labels.aff_id).mean()
    assert acc > 0.9, acc
    vis = (feats["visual"] @ torch.as_tensor(labels.det_emb).T).argmax(1).numpy()
    inside = labels.det_id >= 0
    assert (vis[inside] == labels.det_id[inside]).mean() > 0.9
    # The heat head learned the label heat (it is what the field uses at query time).
    assert np.abs(feats["heat"].numpy() - labels.heat).mean() < 0.15
    # Feature cache beside the field, with the contract's meta, matches the model's outputs.
    cache = FeatureCache.load(features_path_for(out))
    assert cache.num_points == len(store.cloud())
    for k in ("scene_fingerprint", "text_encoder", "visual_encoder", "field_variant", "dims"):
        assert k in cache.meta
    assert cache.meta["dims"] == {"visual": 16, "affordance": 24}
    for j in range(3):
        want = (feats["affordance"] @ emb[j]).numpy()
        np.testing.assert_allclose(cache.similarity("affordance", emb[j].numpy()), want, atol=0.03)
    # ... and the labels' own per-point means (the observations the query engine averages with the field).
    from ovaf_app.field.observed import observed_heads, observed_name

    voxel = float(store.meta["cloud"]["voxel"])
    for h, want in observed_heads(store.cloud().xyz, labels, 2 * voxel, ("visual", "affordance"), 32).items():
        got = cache.heads[observed_name(h)]
        torch.testing.assert_close(got.basis, want.basis)
        torch.testing.assert_close(got.coef, want.coef)
        assert got.coef.float().norm(dim=1).max() > 0.99        # some points were observed
    # eval_callback saw the cache at every eval_every steps and at the end.
    assert [c[0] for c in curve][:2] == [50, 100] and curve[-1][2] == len(store.cloud())
    assert all(b[1] >= a[1] for a, b in zip(curve, curve[1:]))
    assert not checkpoint_path(out).exists()


def test_two_pass_feature_cache_matches_dense_compression(trained):
    tmp, store, labels, out, _ = trained
    model, meta = load_field(out, store)
    cfg = FieldConfig.from_dict(meta["config"])
    two = compute_features(model, labels.xyz, meta, cfg.replace(eval_batch=256), sample=300)
    dense = model.features(torch.as_tensor(labels.xyz))
    assert two.num_points == len(labels) and two.heads["affordance"].coef.dtype == torch.float16
    for j, q in enumerate(labels.aff_emb):
        np.testing.assert_allclose(two.similarity("affordance", q), (dense["affordance"] @ torch.as_tensor(q)).numpy(),
                                   atol=0.03)


def test_projected_features_equal_the_projected_reference_features(trained):
    """The cache pass's shortcut (posterior from trunk-space cosines, projected table) against features @ basis,
    with and without label decoding."""
    tmp, store, labels, out, _ = trained
    model, meta = load_field(out, store)
    xyz = torch.as_tensor(labels.xyz[:700])
    for decode in (True, False):
        model.config = model.config.replace(decode_labels=decode)
        dense = model.features(xyz, batch=256)
        bases = {h: torch.linalg.qr(torch.randn(dense[h].shape[1], 8, generator=torch.Generator().manual_seed(1)))[0]
                 for h in model.heads}
        got = model.projected_features(xyz, bases, batch=256)
        for h, b in bases.items():
            want = torch.nn.functional.normalize(dense[h] @ b, dim=1)
            torch.testing.assert_close(got[h], want, atol=2e-4, rtol=0)


def test_training_lowers_the_loss(tmp_path):
    labels = make_labels(1, 900)
    store = make_store(tmp_path, labels)
    from ovaf_app.field.train import TrainData, build_model, make_optimisers, scene_bounds, train_step
    cfg = tiny()
    model = build_model(cfg, labels, scene_bounds(store, labels, cfg.radius), "cpu")
    data, opts = TrainData.build(labels, cfg, "cpu"), make_optimisers(model, cfg)
    g = torch.Generator().manual_seed(0)
    losses = [train_step(model, data, torch.randint(len(labels), (512,), generator=g), cfg, opts)["loss"]
              for _ in range(80)]
    assert np.mean(losses[-10:]) < 0.5 * np.mean(losses[:5])


def test_query_at_points_never_trained_on(trained):
    tmp, store, labels, out, _ = trained
    model, _ = load_field(out)
    rng = np.random.default_rng(5)
    # Fresh points near each blob centre (not in the labelset) and far from both.
    for k, aff in ((0, 1), (1, 2)):
        pts = CENTRES[k] + rng.normal(scale=0.02, size=(200, 3)).astype(np.float32)
        f = model.features(torch.as_tensor(pts))
        assert f["affordance"].shape == (200, 24) and torch.isfinite(f["affordance"]).all()
        assert f["heat"].mean() > 0.5  # predicted heat, not an input
        best = (f["affordance"] @ torch.as_tensor(labels.aff_emb).T).argmax(1)
        assert (best == aff).float().mean() > 0.8
    far = torch.tensor([[1.15, 0.05, 0.65], [0.05, 0.75, 0.05]])
    assert model.features(far)["heat"].max() < 0.5


def test_training_is_deterministic_on_cpu(tmp_path):
    labels = make_labels(2, 600)
    store = make_store(tmp_path, labels)
    cfg = tiny(max_steps=30, min_steps=30)
    a = train_field(store, labels, tmp_path / "a.ovaf", cfg, device="cpu", progress=False)
    b = train_field(store, labels, tmp_path / "b.ovaf", cfg, device="cpu", progress=False)
    from safetensors.torch import load_file
    wa, wb = load_file(str(a)), load_file(str(b))
    assert wa.keys() == wb.keys()
    for k in wa:
        assert torch.equal(wa[k], wb[k]), k


def interrupt_at(at_step: int):
    """An eval callback that interrupts training (like Ctrl-C) at `at_step`."""
    def boom(step, seconds, cache):
        if step == at_step:
            raise KeyboardInterrupt
    return boom


def interrupt_then_resume(store, labels, out, cfg, at_step: int):
    """Train until an interruption at `at_step` (checkpoint kept, no field yet), then resume to the end."""
    with pytest.raises(KeyboardInterrupt):
        train_field(store, labels, out, cfg, device="cpu", progress=False, eval_callback=interrupt_at(at_step))
    assert checkpoint_path(out).is_file() and not out.exists()
    train_field(store, labels, out, cfg, device="cpu", progress=False, resume=True)
    return out


def test_resume_after_interruption_gives_the_same_field(tmp_path):
    labels = make_labels(3, 600)
    store = make_store(tmp_path, labels)
    cfg = tiny(max_steps=60, min_steps=60, eval_every=20, checkpoint_every=1000)
    out = interrupt_then_resume(store, labels, tmp_path / "r.ovaf", cfg, at_step=40)
    ref = train_field(store, labels, tmp_path / "ref.ovaf", cfg, device="cpu", progress=False)
    from safetensors.torch import load_file
    wa, wb = load_file(str(out)), load_file(str(ref))
    for k in wb:
        torch.testing.assert_close(wa[k], wb[k], rtol=0, atol=0, msg=k)
    assert read_field_meta(out)["steps"] == 60
    # A checkpoint from another config is refused.
    with pytest.raises(KeyboardInterrupt):
        train_field(store, labels, out, cfg, device="cpu", progress=False, eval_callback=interrupt_at(40))
    with pytest.raises(InputError, match="another field config"):
        train_field(store, labels, out, tiny(max_steps=60, dim=8), device="cpu", progress=False, resume=True)


def test_eval_callback_sees_the_field_alone_and_the_written_cache_adds_the_observations(tmp_path):
    labels = make_labels(4, 600)
    store = make_store(tmp_path, labels)
    seen = []
    out = train_field(store, labels, tmp_path / "f.ovaf", tiny(max_steps=40, min_steps=40, eval_every=25),
                      device="cpu", progress=False,
                      eval_callback=lambda step, sec, cache: seen.append((step, set(cache.heads))))
    assert [s for s, _ in seen] == [25, 40]                        # 40 is off the grid: the final call
    assert all(heads == {"visual", "affordance"} for _, heads in seen)
    written = FeatureCache.load(features_path_for(out))
    assert set(written.heads) == {"visual", "affordance", "observed_visual", "observed_affordance"}
    assert set(written.meta["observed"]) == {"visual", "affordance"}


@pytest.mark.parametrize("variant", [v for v in VARIANTS if v != "full"])
def test_variants_build_train_and_load(tmp_path, variant):
    labels = make_labels(4, 600)
    store = make_store(tmp_path, labels)
    out = train_field(store, labels, tmp_path / f"{variant}.ovaf", tiny(variant=variant, max_steps=40, min_steps=40),
                      device="cpu", progress=False)
    model, meta = load_field(out, store)
    assert meta["config"]["variant"] == variant
    cache = FeatureCache.load(features_path_for(out))
    assert set(model.heads) == set(FieldConfig(variant=variant).heads_out) == set(cache.meta["observed"])
    assert set(cache.heads) == set(model.heads) | {f"observed_{h}" for h in model.heads}
    assert cache.meta["field_variant"] == variant
    assert hasattr(model, "attn") == (variant == "affordance_only" or variant == "visual_only")


def test_features_are_the_posterior_mean_of_the_label_embeddings(trained, tmp_path):
    _, store, labels, out, _ = trained
    model, meta = load_field(out, store)
    table = torch.nn.functional.normalize(torch.as_tensor(labels.aff_emb), dim=1)
    torch.testing.assert_close(model.labels_affordance, table)  # stored in the field file
    assert model.labels_visual.shape == (2, 16)
    pts = torch.as_tensor(labels.xyz[::7])
    dec = model.features(pts)["affordance"]
    with torch.no_grad():
        raw = torch.nn.functional.normalize(model(pts)["affordance"], dim=1)
        scale = model.logit_scale() * model.config.decode_scale
        want = torch.nn.functional.normalize(torch.softmax(scale * raw @ table.T, 1) @ table, dim=1)
    torch.testing.assert_close(dec, want)
    assert model.config.decode_scale == FieldConfig().decode_scale < 1.0
    # Decoding sharpens: decoded features sit closer to their label's embedding than the raw outputs do.
    lab = torch.as_tensor(labels.aff_id[::7]).long()
    assert (dec * table[lab]).sum(1).mean() > (raw * table[lab]).sum(1).mean()
    # A field file without label tables (older version) loads and gives its raw outputs.
    from safetensors.torch import load_file, save_file
    from safetensors import safe_open
    w = {k: v for k, v in load_file(str(out)).items() if not k.startswith("labels_")}
    with safe_open(str(out), framework="pt") as fh:
        header = fh.metadata()
    old = tmp_path / "old.ovaf"
    save_file(w, str(old), metadata=header)
    m_old, _ = load_field(old, store)
    assert m_old.labels_affordance.shape[0] == 0
    torch.testing.assert_close(m_old.features(pts)["affordance"], raw)
    # A softer decode (smaller decode_scale) keeps more of the other labels in the mean.
    m_soft = type(model)(model.config.replace(decode_scale=0.2), tuple(meta["bounds"]), 16, 24)
    m_soft.load_state_dict(model.state_dict())
    soft = m_soft.features(pts)["affordance"]
    assert (soft * table[lab]).sum(1).mean() < (dec * table[lab]).sum(1).mean()
    # decode_labels=False gives the raw outputs too.
    cfg = model.config.replace(decode_labels=False)
    m_raw = type(model)(cfg, tuple(meta["bounds"]), 16, 24)
    m_raw.load_state_dict(model.state_dict())
    torch.testing.assert_close(m_raw.features(pts)["affordance"], raw)


def test_weight_average_is_written_and_resumes_exactly(tmp_path):
    labels = make_labels(6, 600)
    store = make_store(tmp_path, labels)
    cfg = tiny(max_steps=40, min_steps=40, eval_every=20, checkpoint_every=1000, ema_decay=0.9)
    out = interrupt_then_resume(store, labels, tmp_path / "e.ovaf", cfg, at_step=20)
    ref = train_field(store, labels, tmp_path / "ref.ovaf", cfg, device="cpu", progress=False)
    plain = train_field(store, labels, tmp_path / "plain.ovaf", cfg.replace(ema_decay=0.0), device="cpu",
                        progress=False)
    from safetensors.torch import load_file
    wa, wb, wp = load_file(str(out)), load_file(str(ref)), load_file(str(plain))
    for k in wb:
        torch.testing.assert_close(wa[k], wb[k], rtol=0, atol=0, msg=k)
    assert not torch.equal(wb["mlp.0.weight"], wp["mlp.0.weight"])  # the average, not the last step


def test_balanced_sampling_gives_small_labels_a_larger_share():
    from ovaf_app.field.train import draw_batch, sampling_probs
    aff = np.repeat([0, 1, 2], [9000, 900, 100])
    assert sampling_probs(aff, 0.0) is None
    g = torch.Generator().manual_seed(0)
    share = lambda p: np.bincount(aff[draw_batch(len(aff), 20000, p, g).numpy()], minlength=3) / 20000  # noqa: E731
    uniform, half = share(None), share(sampling_probs(aff, 0.5))
    np.testing.assert_allclose(uniform, [0.9, 0.09, 0.01], atol=0.01)
    want = np.sqrt([9000, 900, 100]) / np.sqrt([9000, 900, 100]).sum()  # share ~ count^(1 - power)
    np.testing.assert_allclose(half, want, atol=0.015)


def test_training_draws_its_batches_label_balanced(tmp_path, monkeypatch):
    """train_field itself draws batches with the balanced probabilities (not only sampling_probs in isolation):
    the rare blob label gets a share ~ count^(1 - sample_power), far above its share of the points."""
    from ovaf_app.field import train as train_mod

    labels = make_labels(3, 3000)
    rare = np.flatnonzero(labels.aff_id == 2)[:40]  # blob 2 keeps 40 of its 1000 points: the rare label
    labels = labels.rows(np.sort(np.concatenate([np.flatnonzero(labels.aff_id != 2), rare])))
    store = make_store(tmp_path, labels)
    drawn = []
    real_step = train_mod.train_step

    def spy(model, data, idx, cfg, optimisers):
        drawn.append(idx.cpu().numpy().copy())
        return real_step(model, data, idx, cfg, optimisers)

    monkeypatch.setattr(train_mod, "train_step", spy)
    aff = np.asarray(labels.aff_id)
    counts = np.bincount(aff)
    shares = {}
    for power in (0.0, 0.5):
        drawn.clear()
        train_field(store, labels, tmp_path / f"p{power}.ovaf", tiny(max_steps=20, min_steps=20, sample_power=power),
                    device="cpu", progress=False)
        got = np.bincount(aff[np.concatenate(drawn)], minlength=len(counts)) / sum(len(d) for d in drawn)
        shares[power] = got[2]
    uniform = counts[2] / counts.sum()
    balanced = counts[2] ** 0.5 / (counts[counts > 0] ** 0.5).sum()
    assert abs(shares[0.0] - uniform) < 0.01 and abs(shares[0.5] - balanced) < 0.02 and balanced > 2 * uniform


def test_training_stops_on_a_loss_plateau_but_not_before_min_steps(tmp_path):
    """A relative-improvement tolerance no window meets (a 10^4-fold drop): every check after the first counts as a plateau, so
    training stops after `patience` such checks (or at min_steps, whichever is later), well before max_steps."""
    from ovaf_app.field.io import load_field

    labels = make_labels(2, 600)
    store = make_store(tmp_path, labels)
    steps = {}
    for min_steps in (10, 70):
        cfg = tiny(max_steps=400, min_steps=min_steps, check_every=10, patience=2, plateau_tol=0.9999)
        out = train_field(store, labels, tmp_path / f"m{min_steps}.ovaf", cfg, device="cpu", progress=False)
        steps[min_steps] = load_field(out)[1]["steps"]
    assert steps[10] == 30        # the first check sets the best; two checks without improvement end it
    assert steps[70] == 70        # the plateau is reached at 30, but never stops before min_steps


# --- field file -------------------------------------------------------------------------------------------
def test_field_file_round_trip_and_mismatch_errors(trained, tmp_path):
    _, store, labels, out, _ = trained
    model, meta = load_field(out, store, text_encoder="test-text", visual_encoder="test-visual")
    assert meta["format"] == "ovaf-field" and meta["version"] == 1 and meta["dims"] == {"visual": 16, "affordance": 24}
    assert meta["aff_texts"] == labels.aff_texts and len(meta["bounds"]) == 2
    pts = torch.rand(50, 3)
    again, _ = load_field(out)
    for k, v in model.features(pts).items():
        torch.testing.assert_close(v, again.features(pts)[k])
    other = make_store(tmp_path, make_labels(9, 300), "other")
    with pytest.raises(InputError, match=r"f\.ovaf.*trained on scene"):
        load_field(out, other)
    with pytest.raises(InputError, match=r"f\.ovaf.*text encoder"):
        load_field(out, text_encoder="all-MiniLM-L6-v2")
    bad = tmp_path / "bad.ovaf"
    bad.write_bytes(out.read_bytes()[:200])
    with pytest.raises(InputError, match="bad.ovaf"):
        load_field(bad)
    (tmp_path / "junk.ovaf").write_text("not a field")
    with pytest.raises(InputError, match="junk.ovaf"):
        load_field(tmp_path / "junk.ovaf")
    from ovaf_app.field.io import read_field_meta, save_header_only_field

    stub = save_header_only_field(tmp_path / "stub.ovaf", {"scene_fingerprint": store.fingerprint})
    assert read_field_meta(stub)["scene_fingerprint"] == store.fingerprint      # queries read the header ...
    with pytest.raises(InputError, match=r"stub\.ovaf.*no weights"):              # ... but it is no network
        load_field(stub, store)


def test_cli_train_bad_config_is_one_line_exit_2(tmp_path, trained):
    _, store, _, _, _ = trained
    (tmp_path / "c.json").write_text('{"levels": 3, "nope": 1}')
    proc = subprocess.run([sys.executable, str(ROOT / "app.py"), "train", str(store.path), "--out",
                           str(tmp_path / "f.ovaf"), "--config", str(tmp_path / "c.json")],
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode == 2, proc.stderr
    assert len(proc.stderr.strip().splitlines()) == 1 and "nope" in proc.stderr and "c.json" in proc.stderr


def test_field_is_current_checks_scene_config_and_labels(trained, tmp_path):
    from dataclasses import replace

    from ovaf_app.pipeline import field_is_current

    _, store, labels, out, _ = trained
    meta = FeatureCache.read_meta(features_path_for(out))  # header only
    assert meta == FeatureCache.load(features_path_for(out)).meta and meta["scene_fingerprint"] == store.fingerprint
    assert field_is_current(out, store) and field_is_current(out, store, tiny())
    assert not field_is_current(out, store, tiny(sample_power=0.0))  # a changed setting means: retrain
    assert field_is_current(out, store, tiny(), labels)
    relabelled = replace(labels, meta={**labels.meta, "config_hash": "0123456789abcdef"})
    assert not field_is_current(out, store, tiny(), relabelled)      # so do other labels
    assert not field_is_current(tmp_path / "missing.ovaf", store)
    other = make_store(tmp_path, make_labels(3, 300))
    assert not field_is_current(out, other, tiny())


def test_label_columns_equal_torch_unique():
    from ovaf_app.field.losses import label_columns

    g = torch.Generator().manual_seed(5)
    for n, k in ((50, 7), (1, 3), (200, 300)):
        labels = torch.randint(0, k, (n,), generator=g)
        u, inv = label_columns(labels, k)
        ru, rinv = torch.unique(labels, return_inverse=True)
        assert torch.equal(u, ru) and torch.equal(inv, rinv)


def test_cli_train_refuses_to_replace_a_field_without_force(trained, capsys):
    from ovaf_app.cli import main as cli_main

    _, store, _, out, _ = trained
    before = out.read_bytes()
    for extra in ([], ["--resume"]):  # no checkpoint: --resume has nothing to continue, so it is no licence
        rc = cli_main(["train", str(store.path), "--out", str(out), "--quiet", *extra])
        err = capsys.readouterr().err
        assert rc == 2 and "already exists" in err and "--force" in err and len(err.strip().splitlines()) == 1
    assert out.read_bytes() == before and not checkpoint_path(out).exists()

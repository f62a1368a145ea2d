"""Perception: knowledge, Sentence-BERT text encoder, simulated perception from ground truth, LabelSet,
label caching, rerun recording, `label` CLI errors. A tiny ground-truth scene is ray-cast with Open3D."""
from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

os.environ.setdefault("EGL_PLATFORM", "surfaceless")

import numpy as np

from ovaf_app.render.views import look_at_pose
import pytest

from conftest import rrd_contents
from ovaf_app.errors import InputError, OvafError
from ovaf_app.perception.knowledge import SCENEFUN3D_LABELS, Knowledge
from ovaf_app.perception.labelset import BACKGROUND_TEXT, LabelSet
from ovaf_app.scene.model import Frame, Intrinsics, Scene
from ovaf_app.scene.store import SceneStore, write_scene

ROOT = Path(__file__).resolve().parents[1]

KITCHEN = {"refrigerator": ["door", "handle"], "microwave": ["door", "handle", "button"], "stove": ["knob", "burner"],
           "cabinet": ["door", "handle"], "drawer": ["front", "handle"], "sink": ["faucet_handle", "basin"],
           "mug": ["handle", "body"], "knife": ["handle", "blade"], "banana": ["body"], "apple": ["body"],
           "bottle": ["cap", "body"], "kettle": ["handle", "body"], "chair": ["seat", "backrest"], "table": ["top"],
           "light_switch": ["button"], "door": ["handle", "panel"]}
LAB = {"laptop": ["lid", "keyboard"], "monitor": ["screen"], "keyboard": ["keys"], "mouse": ["body"], "desk": ["top"],
       "cabinet": ["door", "handle"], "drawer": ["front", "handle"], "chair": ["seat", "backrest"],
       "scissors": ["handle", "blade"], "mug": ["handle", "body"], "bottle": ["cap", "body"], "door": ["handle", "panel"],
       "light_switch": ["button"], "whiteboard": ["surface"], "marker": ["body"]}

# Tiny GT scene: (object, instance, part, box min, box max, colour). A wall is unlabelled background.
PARTS = [
    ("refrigerator", 0, "door", (-0.9, -0.2, 1.9), (-0.3, 1.0, 2.0), (230, 230, 235)),
    ("refrigerator", 0, "handle", (-0.42, 0.1, 1.85), (-0.38, 0.6, 1.9), (60, 60, 60)),
    ("table", 0, "top", (0.0, 0.55, 1.3), (0.9, 0.6, 1.9), (150, 100, 50)),
    ("mug", 0, "body", (0.3, 0.43, 1.5), (0.42, 0.55, 1.62), (200, 40, 40)),
    ("mug", 0, "handle", (0.42, 0.46, 1.54), (0.46, 0.52, 1.58), (220, 200, 40)),
]
WALL = ((-2.0, -1.5, 2.0), (2.0, 2.0, 2.1), (120, 140, 160))


def _look_at(eye, target) -> np.ndarray:
    """camera-to-world (OpenCV axes: x right, y down, z forward); world y points down here."""
    return look_at_pose(eye, target, (0.0, -1.0, 0.0))


def build_gt_scene(out: Path, n_frames: int = 5, size=(160, 120), masks_2d: bool = True, depth_down: int = 1) -> Path:
    """Ray-cast PARTS into frames; `depth_down` > 1 stores depth smaller than colour (like phone captures)."""
    import cv2
    import open3d as o3d

    from ovaf_app.scene.fusion import FusionConfig, fuse_frames

    rs = o3d.t.geometry.RaycastingScene()
    geom_part, colours = [], []
    for i, (lo, hi, col) in enumerate([(p[3], p[4], p[5]) for p in PARTS] + [WALL]):
        lo, hi = np.array(lo), np.array(hi)
        box = o3d.geometry.TriangleMesh.create_box(*(hi - lo)).translate(lo)
        rs.add_triangles(o3d.t.geometry.TriangleMesh.from_legacy(box))
        geom_part.append(i if i < len(PARTS) else -1)
        colours.append(col)
    geom_part, colours = np.array(geom_part + [-1]), np.array(colours + [(0, 0, 0)], np.uint8)
    w, h = size
    K = Intrinsics(w, h, 140.0, 140.0, (w - 1) / 2, (h - 1) / 2)
    frames, masks = [], {}
    for i in range(n_frames):
        a = -0.35 + 0.7 * i / max(1, n_frames - 1)
        pose = _look_at((1.4 * np.sin(a), 0.1, 1.9 - 1.4 * np.cos(a)), (-0.1, 0.4, 1.7))
        rays = o3d.t.geometry.RaycastingScene.create_rays_pinhole(
            o3d.core.Tensor(K.matrix), o3d.core.Tensor(np.linalg.inv(pose)), w, h)
        hit = rs.cast_rays(rays)
        t = hit["t_hit"].numpy()
        gid = hit["geometry_ids"].numpy().astype(np.int64)
        gid[~np.isfinite(t)] = len(geom_part) - 1
        r = rays.numpy()
        pts = r[..., :3] + r[..., 3:] * np.where(np.isfinite(t), t, 0)[..., None]
        cam = (pts - pose[:3, 3]) @ pose[:3, :3]
        depth = np.where(np.isfinite(t), cam[..., 2], 0).astype(np.float32)
        rgb = colours[gid]
        if depth_down > 1:
            Kd = K.scaled(w // depth_down, h // depth_down)
            depth = cv2.resize(depth, (Kd.width, Kd.height), interpolation=cv2.INTER_NEAREST)
        else:
            Kd = K
        frames.append(Frame(i, rgb, depth, pose, K, Kd))
        masks[f"gt/{i:06d}.part.png"] = (geom_part[gid] + 1).astype(np.uint16)
    fusion = FusionConfig(voxel=0.02)
    cloud = fuse_frames(frames, fusion)
    d = rs.compute_closest_points(o3d.core.Tensor(cloud.xyz))
    ids = geom_part[d["geometry_ids"].numpy().astype(np.int64)]
    dist = np.linalg.norm(d["points"].numpy() - cloud.xyz, axis=1)
    part_ids = np.where(dist < 0.015, ids, -1).astype(np.int32)
    kn = Knowledge.load()
    labels = {"parts": [{"id": i, "object": o, "instance": k, "part": p, "affordance": kn.describe(o, p)[0],
                         "description": kn.describe(o, p)[1]} for i, (o, k, p, *_r) in enumerate(PARTS)]}
    extra = {"labels.json": labels, "part_ids.npy": part_ids, **(masks if masks_2d else {})}
    return write_scene(Scene("tiny", frames, cloud=cloud, source={"format": "test"}), out, fusion,
                       color_ext=".png", extra_files=extra)


@pytest.fixture(scope="module")
def gt_scene(tmp_path_factory) -> Path:
    return build_gt_scene(tmp_path_factory.mktemp("perc") / "tiny")


@pytest.fixture(autouse=True)
def _cache_env(tmp_path_factory, monkeypatch):
    monkeypatch.setenv("OVAF_CACHE", str(tmp_path_factory.getbasetemp() / "ovaf-cache"))


@pytest.fixture(scope="module")
def text():
    from ovaf_app.perception.text import TextEncoder

    return TextEncoder.load()


# --- knowledge ------------------------------------------------------------------------------------
def test_knowledge_covers_inventories_and_validates(tmp_path):
    kn = Knowledge.load()
    assert len(kn.objects) >= 40
    for inv in (KITCHEN, LAB):
        for obj, parts in inv.items():
            assert kn.has(obj), obj
            for part in parts:
                assert part in kn.parts(obj), f"{obj}.{part}"
                aff, desc = kn.describe(obj, part)
                assert aff and len(desc.split()) >= 6, (obj, part, desc)
    assert kn.scenefun3d_label(kn.describe("refrigerator", "handle")[0]) == "hook_pull"
    assert kn.scenefun3d_label(kn.describe("stove", "knob")[0]) == "rotate"
    assert kn.scenefun3d_label(kn.describe("knife", "blade")[0]) == "exclude"
    used = {kn.part_info(o, p).scenefun3d for o in kn.objects for p in kn.parts(o)}
    assert set(SCENEFUN3D_LABELS) <= used
    assert "yellow fruit" in kn.attributes("banana") and "fridge" in kn.synonyms("refrigerator")
    # A user file extends and overrides; a bad one is a one-line InputError naming the file.
    user = tmp_path / "k.json"
    user.write_text(json.dumps({"objects": {"toaster_oven": {"parts": {"door": {"affordance": "open"}}},
                                            "mug": {"parts": {"handle": {"affordance": "grasp",
                                                                         "description": "grip the mug handle"}}}}}))
    k2 = Knowledge.load(user)
    assert k2.describe("toaster_oven", "door")[0] == "open" and "toaster oven" in k2.describe("toaster_oven", "door")[1]
    assert k2.describe("mug", "handle") == ("grasp", "grip the mug handle") and k2.digest != kn.digest
    user.write_text(json.dumps({"objects": {"x": {"parts": {"p": {"affordance": "levitate"}}}}}))
    with pytest.raises(InputError, match="k.json"):
        Knowledge.load(user)


# --- text encoder ---------------------------------------------------------------------------------
def test_text_encoder_real_sbert_normalised_cached(text, tmp_path, monkeypatch):
    assert text.dim == 384 and text.name == "all-MiniLM-L6-v2"
    monkeypatch.setenv("OVAF_CACHE", str(tmp_path))
    sents = ["pull the refrigerator handle to open the fridge", "take out some food from the refrigerator",
             "write notes on the whiteboard with a marker"]
    e = text.encode(sents)
    assert e.shape == (3, 384) and e.dtype == np.float32
    np.testing.assert_allclose(np.linalg.norm(e, axis=1), 1.0, atol=1e-5)
    assert e[0] @ e[1] > e[0] @ e[2] + 0.2
    again = text.encode(list(reversed(sents)))
    np.testing.assert_array_equal(again[::-1], e)
    assert text.in_disk_cache(sents[0]) and list((tmp_path / "text-emb").glob("*.npz"))


def test_text_encoder_direct_path_equals_sentence_transformers(text):
    # Texts skip sentence-transformers' batching (mean pooling done here): the same embeddings.
    assert text._direct is not None
    texts = ["open the fridge", "a longer instruction: lift the black kettle by its handle to pour hot water", "x"]
    ref = text._model.encode(texts, normalize_embeddings=True, convert_to_numpy=True)
    got = text._encode_new(texts)
    np.testing.assert_allclose(got / np.linalg.norm(got, axis=1, keepdims=True), ref, atol=1e-5)


def test_text_model_linear_layers_run_the_small_row_kernel(text, monkeypatch):
    """Every linear layer of the loaded model is packed, and the kernel's embeddings are BLAS's within float32
    rounding (MAX_ROWS = 0 sends every layer to torch's linear, the reference)."""
    import torch

    from ovaf_app import native
    from ovaf_app.perception import linear

    if native.kernels() is None:
        pytest.skip("compiled kernels unavailable")
    body = text._direct[1]
    packed = [m for m in body.modules() if isinstance(m, linear.PackedLinear)]
    assert len(packed) >= 36 and not any(type(m) is torch.nn.Linear for m in body.modules())
    texts = ["open the fridge", "lift the black kettle by its handle to pour hot water"]
    got = text._encode_new(texts)
    assert all(m._panels is not None for m in packed)     # the kernel ran in every layer
    monkeypatch.setattr(linear, "MAX_ROWS", 0)
    ref = text._encode_new(texts)
    np.testing.assert_allclose(got, ref, rtol=0, atol=2e-5 * float(np.abs(ref).max()))
    assert not np.array_equal(got, ref)                   # really two paths (they round differently)


def test_text_embeddings_do_not_depend_on_the_texts_beside_them(text):
    """Each text is encoded alone: bit-identical whatever else is in the call (a padded batch is not)."""
    short, long = "open the fridge", "a much longer instruction that pads every shorter text in a batch"
    alone = text._encode_new([short])[0]
    np.testing.assert_array_equal(text._encode_new([long, short, "x"])[1], alone)
    np.testing.assert_array_equal(text._encode_new([short] * 3)[2], alone)


def test_text_encoder_writes_the_disk_cache_in_batches_and_at_exit(text, tmp_path, monkeypatch):
    from ovaf_app.perception import text as text_mod

    monkeypatch.setenv("OVAF_CACHE", str(tmp_path / "a"))
    text.encode(["a single new query for the batch test"])
    assert not list((tmp_path / "a").glob("text-emb/*.npz"))         # one typed query: not written yet
    text.encode([f"batch text {i}" for i in range(text_mod.FLUSH_EVERY)])
    assert list((tmp_path / "a").glob("text-emb/*.npz"))             # a big batch is written at once
    assert text.in_disk_cache("a single new query for the batch test")
    # A process that encodes one query and exits leaves it in the cache.
    code = ("from ovaf_app.perception.text import TextEncoder; TextEncoder.load().encode(['exit flush query'])")
    env = {**os.environ, "OVAF_CACHE": str(tmp_path / "b")}
    subprocess.run([sys.executable, "-c", code], cwd=ROOT, env=env, check=True, capture_output=True, timeout=120)
    monkeypatch.setenv("OVAF_CACHE", str(tmp_path / "b"))
    assert text.in_disk_cache("exit flush query")


def test_text_encoder_loads_its_model_only_for_texts_missing_from_the_disk_cache(text, tmp_path, monkeypatch):
    from ovaf_app.perception.text import TextEncoder, model_key

    monkeypatch.setenv("OVAF_CACHE", str(tmp_path / "cache"))
    texts = ["lazy-load test: open the fridge", "lazy-load test: boil some water"]
    ref = text.encode(texts)
    text.flush()
    lazy = TextEncoder._build(None)                  # a fresh encoder, as in a new process
    assert not lazy.loaded and lazy.dim == text.dim
    np.testing.assert_array_equal(lazy.encode(texts), ref)
    assert not lazy.loaded                           # every text came from the cache
    new = lazy.encode(["lazy-load test: a text no cache has seen"])
    assert lazy.loaded
    np.testing.assert_allclose(new, text.encode(["lazy-load test: a text no cache has seen"]), atol=1e-6)
    # Without a cache the model loads at once; a model folder whose files change gets a new cache key.
    monkeypatch.setenv("OVAF_CACHE", str(tmp_path / "empty"))
    assert TextEncoder._build(None).loaded
    folder = tmp_path / "model"
    folder.mkdir()
    (folder / "config.json").write_text("{}")
    k0 = model_key("m", str(folder))
    (folder / "config.json").write_text('{"changed": 1}')
    assert model_key("m", str(folder)) != k0 and model_key("m", "hub/name") == model_key("m", "hub/name")


def test_text_encoder_missing_model_is_one_line_error(tmp_path):
    from ovaf_app.perception.text import TextEncoder

    with pytest.raises(OvafError, match="could not be loaded") as ei:
        TextEncoder.load(str(tmp_path / "no-such-model"))
    assert "\n" not in str(ei.value)


# --- annotation labeller --------------------------------------------------------------------------
def _labels(store, text, noise, seed=0, **cfg):
    from ovaf_app.perception.annotations import AnnotationLabeler

    lab = AnnotationLabeler(store, {"seed": seed, **cfg}, noise=noise, text_encoder=text)
    return lab, list(lab.label_frames(store.iter_frames()))


def test_annotation_labeler_clean_matches_gt(gt_scene, text, tmp_path):
    store = SceneStore(gt_scene)
    # 3D part ids projected into frames whose depth is half the colour size must still match the 2D truth.
    small_depth = SceneStore(build_gt_scene(tmp_path / "halfdepth", masks_2d=False, depth_down=2))
    assert small_depth.gt_part_mask(0) is None and small_depth.load_frame(0).depth.shape == (60, 80)
    for source in ("2d", "3d", "3d-halfdepth"):
        lab, out = _labels(small_depth if source == "3d-halfdepth" else store, text, 0.0, gt_source=source[:2])
        assert lab.visual_encoder == "text:all-MiniLM-L6-v2" and lab.visual_dim == 384
        for fl in out:
            gt = store.gt_part_mask(fl.frame_index)  # same geometry and cameras in both scenes
            names = sorted(d.object_name for d in fl.detections)
            visible = sorted({PARTS[i][0] for i in np.unique(gt[gt >= 0])
                              if (np.isin(gt, [j for j, p in enumerate(PARTS) if p[0] == PARTS[i][0]])).sum() >= 40})
            assert names == visible, (source, fl.frame_index)
            for d in fl.detections:
                for m in d.affordances:
                    pid = [i for i, p in enumerate(PARTS) if p[0] == d.object_name and p[2] == m.part]
                    assert pid, (d.object_name, m.part)
                    truth = gt == pid[0]
                    region = m.heat > 0.5
                    if truth.sum() >= (10 if source != "3d-halfdepth" else 60):  # depth-resolution parts
                        iou = (region & truth).sum() / max(1, (region | truth).sum())
                        assert iou > (0.97 if source == "2d" else 0.6), (source, d.object_name, m.part, iou)
                    assert m.heat.min() >= 0 and m.heat.max() <= 1
                np.testing.assert_allclose(np.linalg.norm(d.visual_embedding), 1.0, atol=1e-5)


def test_annotation_labeler_default_noise_is_realistic_and_seeded(gt_scene, text):
    store = SceneStore(gt_scene)
    _, clean = _labels(store, text, 0.0)
    _, a = _labels(store, text, None, seed=3)
    _, b = _labels(store, text, None, seed=3)
    _, c = _labels(store, text, None, seed=4)
    key = lambda out: [(d.object_name, d.box) for fl in out for d in fl.detections]
    assert key(a) == key(b) and key(a) != key(c)
    for fa, fb in zip(a, b):
        for da, db in zip(fa.detections, fb.detections):
            for ma, mb in zip(da.affordances, db.affordances):
                np.testing.assert_array_equal(ma.heat, mb.heat)
    # Over several seeds: boxes jitter, some objects are missed or spurious ones appear, yet most are right.
    n_clean = sum(len(fl.detections) for fl in clean)
    right, total, jitter, ious = 0, 0, [], []
    clean_box = {(fl.frame_index, d.object_name): d.box for fl in clean for d in fl.detections}
    gt_masks = {fl.frame_index: store.gt_part_mask(fl.frame_index) for fl in clean}
    for seed in range(6):
        _, out = _labels(store, text, None, seed=seed)
        for fl in out:
            for d in fl.detections:
                total += 1
                cb = clean_box.get((fl.frame_index, d.object_name))
                if cb is not None:
                    right += 1
                    jitter.append(np.abs(np.subtract(d.box, cb)).max())
                    for m in d.affordances:
                        pid = [i for i, p in enumerate(PARTS) if p[0] == d.object_name and p[2] == m.part]
                        truth = gt_masks[fl.frame_index] == pid[0]
                        if truth.sum() >= 150:
                            r = m.heat > 0.5
                            ious.append((r & truth).sum() / max(1, (r | truth).sum()))
    assert total != 6 * n_clean or right != total, "default noise changed nothing"
    assert right / total > 0.6 and right < 6 * n_clean
    assert np.median(jitter) > 0.5
    assert 0.15 < np.median(ious) < 0.97


# --- LabelSet build, caching ----------------------------------------------------------------------
def test_labelset_build_round_trip_and_cache(gt_scene, text, tmp_path, monkeypatch):
    from ovaf_app.perception import pipeline
    from ovaf_app.perception.pipeline import cache_path, ensure_labels

    store = SceneStore(gt_scene)
    before = set((gt_scene / "cache").glob("labels-*.npz"))
    ls = ensure_labels(store, "auto", config={"build": {"target_points": 20_000}}, progress=False)
    assert ls.meta["labeler"] == "annotations" and ls.meta["scene_fingerprint"] == store.fingerprint
    assert ls.meta["visual_encoder"] == "text:all-MiniLM-L6-v2" and ls.meta["text_encoder"] == "all-MiniLM-L6-v2"
    assert 5_000 < len(ls) <= 21_000 and ls.aff_texts[0] == BACKGROUND_TEXT
    assert (ls.aff_id == 0).any() and (ls.aff_id > 0).any() and (ls.det_id == -1).any()
    assert ls.det_emb.shape == (len(ls.detections), 384) and ls.aff_emb.shape == (len(ls.aff_texts), 384)
    assert ls.det_aff_emb.shape == (len(ls.detections), 384)
    assert ((ls.weight >= 0) & (ls.weight <= 1)).all() and ((ls.heat >= 0) & (ls.heat <= 1)).all()
    assert (ls.weight[ls.aff_id > 0] > 0.5).mean() > 0.8
    # Points labelled "pull the refrigerator handle..." lie near the handle box (noise moves some off it).
    handle = [i for i, t in enumerate(ls.aff_texts) if "refrigerator handle" in t]
    assert handle
    pts = ls.xyz[np.isin(ls.aff_id, handle)]
    lo, hi = np.array(PARTS[1][3]) - 0.08, np.array(PARTS[1][4]) + 0.08
    assert np.mean(np.all((pts >= lo) & (pts <= hi), axis=1)) > 0.5
    # Round trip.
    ls.save(tmp_path / "l.npz")
    back = LabelSet.load(tmp_path / "l.npz")
    np.testing.assert_array_equal(back.xyz, ls.xyz)
    np.testing.assert_array_equal(back.det_aff_emb, ls.det_aff_emb)
    assert back.aff_texts == ls.aff_texts and back.meta == ls.meta
    # Each sample's frame: a labelled frame, the one its detection came from, and saved with the rest.
    np.testing.assert_array_equal(back.frame, ls.frame)
    assert set(np.unique(ls.frame)) <= {int(r["id"]) for r in store.frame_records} and len(np.unique(ls.frame)) > 1
    inside = ls.det_id >= 0
    np.testing.assert_array_equal(ls.frame[inside], [ls.detections[d]["frame"] for d in ls.det_id[inside]])
    # Cached under its key: a second call loads it without labelling again; a config change gives a new hash.
    mine = cache_path(store, ls.meta["config_hash"])
    assert mine.is_file() and set((gt_scene / "cache").glob("labels-*.npz")) <= before | {mine}

    def no_build(*a, **k):
        raise AssertionError("labelled again although the cache holds this key")

    with monkeypatch.context() as m:
        m.setattr(pipeline, "build_labelset", no_build)
        again = ensure_labels(store, "auto", config={"build": {"target_points": 20_000}}, progress=False)
    np.testing.assert_array_equal(again.aff_id, ls.aff_id)
    assert again.meta == ls.meta
    other = ensure_labels(store, "annotations", config={"build": {"target_points": 20_000}}, noise=0.5, progress=False)
    assert other.meta["config_hash"] != ls.meta["config_hash"]
    assert cache_path(store, other.meta["config_hash"]).is_file() and mine.is_file()


def test_label_caches_of_other_keys_are_pruned_least_recently_used_first(gt_scene, monkeypatch):
    from ovaf_app.perception import pipeline

    monkeypatch.setattr(pipeline, "LABEL_CACHE_KEEP", 2)
    store = SceneStore(gt_scene)
    cfg = {"build": {"target_points": 5_000}}

    def names():
        return {p.name for p in (gt_scene / "cache").glob("labels-*.npz")}

    a = pipeline.ensure_labels(store, "annotations", config=cfg, noise=0.5, progress=False)
    b = pipeline.ensure_labels(store, "annotations", config=cfg, noise=0.0, progress=False)
    pipeline.ensure_labels(store, "annotations", config=cfg, noise=0.5, progress=False)  # a loaded: used last
    before = names()
    c = pipeline.ensure_labels(store, "annotations", config=cfg, noise=1.5, progress=False)
    after = names()
    assert len(before) >= 2 and len(after) == 2
    assert not any(b.meta["config_hash"] in n for n in after)            # the least recently used went
    assert {a.meta["config_hash"], c.meta["config_hash"]} == {n[len("labels-"):-len(".npz")] for n in after}


def _halo_case():
    """Cloud points 0-9: a handle segment (0); 10-109: its door's segment (1); 110-209: a wall segment (2) with a
    switch (label 3) on points 110-114. Label 1 = handle, 2 = door, 0 = background."""
    segment = np.r_[np.zeros(10), np.ones(100), np.full(100, 2)].astype(np.int32)
    point, label = [], []
    for p in range(10):
        point += [p] * 3; label += [1] * 3              # the handle: all handle votes
    for p in range(10, 110):                            # the door: 30 halo points vote handle, 70 vote door
        point += [p] * 2; label += [1, 1] if p < 40 else [2, 2]
    for p in range(110, 210):                           # the wall: background, the switch on 5 points
        point += [p]; label += [3 if p < 115 else 0]
    point += [-1, -1]; label += [1, 3]                  # samples that reached no cloud point
    return np.array(point, np.int64), np.array(label, np.int64), segment


def test_halo_samples_of_a_label_off_its_own_segments_are_dropped():
    from ovaf_app.perception.refine import drop_halo, owned_samples

    point, label, segment = _halo_case()
    owned = owned_samples(point, label, segment, 0.5)
    assert owned[:30].all()                              # handle samples on the handle's segment
    assert not owned[30:90].any() and owned[90:230].all()  # halo on the door: not owned; door samples: owned
    assert not owned[230:235].any() and not owned[-2:].any()
    n = len(point)
    ls = LabelSet(np.zeros((n, 3), np.float32), np.zeros((n, 3), np.uint8), label.astype(np.int32),
                  np.ones(n, np.float32), np.ones(n, np.float32), np.full(n, -1, np.int32),
                  [BACKGROUND_TEXT, "handle", "door", "switch"], np.eye(4, 384, dtype=np.float32),
                  np.zeros((0, 384), np.float32))
    out, stats = drop_halo(ls, point, segment, 0.5, min_owned=20)
    keep = np.ones(n, bool); keep[30:90] = False         # only the handle's halo goes
    np.testing.assert_array_equal(out.aff_id, ls.aff_id[keep])
    assert stats["dropped"] == 60 and stats["anchored_labels"] == 2
    assert (out.aff_id == 3).sum() == 6                  # the switch owns no segment: every sample stays
    # A label with fewer owned samples than min_owned is not anchored: its samples all stay.
    out, stats = drop_halo(ls, point, segment, 0.5, min_owned=31)
    assert stats["dropped"] == 0 and len(out) == n
    # The share decides ownership: at 0.25 the 30 % halo owns the door's segment with the door.
    assert owned_samples(point, label, segment, 0.25)[30:90].all()


def test_halo_is_only_near_the_part_another_instance_stays():
    """A handle owns its own segment (points 0-9 at x 0-0.09 m). Its door's segment (points 10-239) holds 30
    halo samples around it (x 0.10-0.13), a second handle's 30 samples 1 m away and, 2 m away, 30 stray
    handle samples on points the door's samples outvote; the handle's votes are too few to own the door's
    segment. Anywhere-halo drops all 90; chained at 3 cm the ring and the strays go, the second handle stays."""
    from ovaf_app.perception.refine import drop_halo

    segment = np.r_[np.zeros(10), np.ones(230)].astype(np.int32)
    x = np.r_[np.arange(10) * 0.01, 0.10 + np.arange(30) * 0.001, 1.0 + np.arange(30) * 0.001,
              2.0 + np.arange(30) * 0.001, 0.4 + np.arange(140) * 0.002]
    point = np.r_[np.arange(240), np.repeat(np.arange(70, 100), 2)].astype(np.int64)
    label = np.r_[np.ones(100), np.full(140, 2), np.full(60, 2)].astype(np.int32)  # 1 = handle, 2 = door
    n = len(point)
    xyz = np.c_[x[point], np.zeros((n, 2))].astype(np.float32)
    ls = LabelSet(xyz, np.zeros((n, 3), np.uint8), label, np.ones(n, np.float32), np.ones(n, np.float32),
                  np.full(n, -1, np.int32), [BACKGROUND_TEXT, "handle", "door"], np.eye(3, 384, dtype=np.float32),
                  np.zeros((0, 384), np.float32))
    everywhere, stats = drop_halo(ls, point, segment, 0.5, min_owned=5)
    assert stats["dropped"] == 90 and (everywhere.aff_id == 1).sum() == 10
    near, stats = drop_halo(ls, point, segment, 0.5, min_owned=5, link=0.03)
    keep = np.ones(n, bool); keep[10:40] = False; keep[70:100] = False  # the ring and the outvoted strays
    assert stats["dropped"] == 60
    np.testing.assert_array_equal(near.xyz, xyz[keep])
    assert ((near.aff_id == 1) & (near.xyz[:, 0] >= 1.0)).sum() == 30
    with pytest.raises(OvafError, match="halo_link_voxels"):
        from ovaf_app.perception.build import BuildConfig
        BuildConfig.from_dict({"halo_link_voxels": -1.0})


def _confirm_set(xyz, det_id, aff_id, dets, frame):
    n = len(xyz)
    return LabelSet(np.asarray(xyz, np.float32), np.zeros((n, 3), np.uint8), np.asarray(aff_id, np.int32),
                    np.ones(n, np.float32), np.ones(n, np.float32), np.asarray(det_id, np.int32),
                    [BACKGROUND_TEXT, "part"], np.eye(2, 384, dtype=np.float32),
                    np.zeros((len(dets), 8), np.float32), [{"frame": f, "object": o} for f, o in dets],
                    frame=np.asarray(frame, np.int32))


def test_region_samples_no_other_view_confirms_are_dropped():
    """A fridge patch two views (frames 0 and 1) agree on, with a spurious "oven" box of frame 2 over it; a
    "lamp" box of frame 3 on a wall that frame 5 saw outside every box; a "mug" seen by one view only, nothing
    else near it; a "cup" of frame 6 beside that frame's "table": a view is no evidence against itself."""
    from ovaf_app.perception.refine import unconfirmed_samples

    rng = np.random.default_rng(0)
    patch = lambda x, k: np.c_[x + rng.uniform(0, 0.03, k), rng.uniform(0, 0.03, (k, 2))]
    xyz = np.r_[patch(0.0, 20), patch(0.0, 20), patch(0.0, 10), patch(1.0, 10), patch(1.0, 10), patch(2.0, 10),
                patch(0.0, 5), patch(3.0, 10), patch(3.0, 10)]
    det = np.r_[np.full(20, 0), np.full(20, 1), np.full(10, 2), np.full(10, 3), np.full(10, -1), np.full(10, 4),
                np.full(5, 2), np.full(10, 5), np.full(10, 6)]
    aff = np.r_[np.ones(60), np.zeros(10), np.ones(10), np.zeros(5), np.ones(20)]  # the oven's 5: its background
    frame = np.r_[np.full(20, 0), np.full(20, 1), np.full(10, 2), np.full(10, 3), np.full(10, 5), np.full(10, 4),
                  np.full(5, 2), np.full(20, 6)]
    dets = [(0, "fridge"), (1, "fridge"), (2, "oven"), (3, "lamp"), (4, "mug"), (6, "cup"), (6, "table")]
    ls = _confirm_set(xyz, det, aff, dets, frame)
    gone = unconfirmed_samples(ls, 0.02, min_others=3)
    np.testing.assert_array_equal(np.flatnonzero(gone), np.r_[40:60])  # the oven's and the lamp's region samples
    assert not unconfirmed_samples(ls, 0.02, min_others=11)[50:60].any()  # 10 others cannot outvote the lamp
    assert not unconfirmed_samples(ls, 0.0, min_others=1).any()           # off
    from dataclasses import replace
    assert not unconfirmed_samples(replace(ls, frame=None), 0.02, min_others=3).any()  # no frames: no views


def test_unconfirmed_samples_match_a_plain_reference():
    """The cell tables against a loop over every pair of samples (27 cells about each, other frames)."""
    from ovaf_app.perception.refine import unconfirmed_samples

    rng = np.random.default_rng(3)
    n, cell = 1500, 0.02
    dets = [(int(rng.integers(0, 8)), f"object{rng.integers(0, 12)}") for _ in range(60)]
    xyz = rng.uniform(-0.15, 0.15, (n, 3))
    det = rng.integers(-1, len(dets), n)
    aff = np.where(det >= 0, rng.integers(0, 2, n), 0)
    frame = np.array([dets[d][0] if d >= 0 else rng.integers(0, 8) for d in det]) * 7 + 3  # any frame ids
    ls = _confirm_set(xyz, det, aff, dets, frame)
    c = np.floor(ls.xyz.astype(np.float64) / cell).astype(np.int64)
    obj = np.array([dets[d][1] if d >= 0 else None for d in det], object)
    want = np.zeros(n, bool)
    for i in np.flatnonzero((aff > 0) & (det >= 0)):
        near = (np.abs(c - c[i]).max(1) <= 1) & (frame != frame[i])
        want[i] = near.sum() >= 4 and not (obj[near] == obj[i]).any()
    got = unconfirmed_samples(ls, cell, min_others=4)
    assert 20 < want.sum() < ((aff > 0) & (det >= 0)).sum() - 20, want.sum()
    np.testing.assert_array_equal(got, want)
    from ovaf_app.perception.build import BuildConfig
    with pytest.raises(OvafError, match="confirm_voxels"):
        BuildConfig.from_dict({"confirm_voxels": float("inf")})
    with pytest.raises(OvafError, match="confirm_min_others"):
        BuildConfig.from_dict({"confirm_min_others": 0})


def test_labels_are_refined_against_the_scene_segments(gt_scene, text):
    """The refined labels are the unrefined ones minus the dropped halo samples (same sampling)."""
    from ovaf_app.perception.pipeline import ensure_labels

    store = SceneStore(gt_scene)
    raw = ensure_labels(store, "auto", config={"build": {"target_points": 20_000, "halo_share": 0.0}}, progress=False)
    ls = ensure_labels(store, "auto", config={"build": {"target_points": 20_000}}, progress=False)
    assert "halo" not in raw.meta and raw.meta["config_hash"] != ls.meta["config_hash"]
    halo = ls.meta["halo"]
    assert halo["region_samples"] == int((raw.aff_id > 0).sum()) and len(raw) - len(ls) == halo["dropped"] > 0
    rows = {r.tobytes() for r in np.c_[raw.xyz, raw.aff_id[:, None].astype(np.float32)]}
    assert all(r.tobytes() in rows for r in np.c_[ls.xyz, ls.aff_id[:, None].astype(np.float32)])
    assert (ls.aff_id == 0).sum() == (raw.aff_id == 0).sum()
    # Unconfirmed samples leave before the halo rule; confirm_voxels 0 keeps them (and drops no background).
    kept = ensure_labels(store, "auto", config={"build": {"target_points": 20_000, "halo_share": 0.0,
                                                          "confirm_voxels": 0.0}}, progress=False)
    assert "unconfirmed" not in kept.meta and len(kept) - len(raw) == raw.meta["unconfirmed"] > 0
    assert (kept.aff_id == 0).sum() == (raw.aff_id == 0).sum()
    with pytest.raises(OvafError, match="halo_share"):
        ensure_labels(store, "auto", config={"build": {"halo_share": float("nan")}}, progress=False)


def test_rerun_recording_written(gt_scene, tmp_path):
    from ovaf_app.perception.pipeline import ensure_labels

    rrd = tmp_path / "rec.rrd"
    ls = ensure_labels(SceneStore(gt_scene), config={"build": {"target_points": 5_000}}, progress=False,
                       rerun_path=str(rrd))
    assert len(ls) > 0 and rrd.is_file() and rrd.stat().st_size > 10_000
    assert rrd.read_bytes()[:4] == b"RRF2"
    from ovaf_app.perception import rerun_log

    got = rrd_contents(rrd)
    for entity, component in ((rerun_log.CLOUD, "Points3D:positions"), (rerun_log.LABELS, "Points3D:class_ids"),
                              (rerun_log.IMAGE, "EncodedImage:blob"), (rerun_log.HEATMAP, "EncodedImage:blob"),
                              (rerun_log.DETECTIONS, "Boxes2D:centers"), (rerun_log.CAMERA, "Pinhole:image_from_camera")):
        assert component in got.get("/" + entity, set()), (entity, sorted(got))


def test_label_cli(tmp_path, gt_scene, capsys, text):
    from conftest import plane_frame

    from ovaf_app.cli import main

    plain = write_scene(Scene("plain", [plane_frame(0)]), tmp_path / "plain")
    env = {**os.environ, "OVAF_CACHE": str(tmp_path / "c")}
    p = subprocess.run([sys.executable, "app.py", "label", str(plain), "--labeler", "annotations"], cwd=ROOT,
                       capture_output=True, text=True, env=env, timeout=120)
    assert p.returncode == 2 and len(p.stderr.strip().splitlines()) == 1 and "ground truth" in p.stderr
    assert "Traceback" not in p.stderr
    bad = tmp_path / "bad.json"
    bad.write_text("{nope")
    settings = tmp_path / "settings.json"
    settings.write_text('{"build": {"confirm_min_others": 0}}')
    for argv, needle in ([str(tmp_path / "nope")], "scene.json"), ([str(gt_scene), "--config", str(bad)], "bad.json"), \
            ([str(gt_scene), "--noise", "-1"], "--noise"), \
            ([str(gt_scene), "--config", str(settings)], "settings.json: build settings: build config: confirm_min_others"):
        assert main(["label", *argv, "--quiet"]) == 2
        err = capsys.readouterr().err.strip()
        assert len(err.splitlines()) == 1 and needle in err, err
    assert main(["label", str(gt_scene), "--quiet", "--noise", "0.7"]) == 0
    out = capsys.readouterr().out
    assert "annotations" in out and "detections" in out and "points" in out and "labels-" in out
    assert "region samples dropped" in out and "unconfirmed:" in out
    rrd = tmp_path / "old.rrd"
    rrd.write_bytes(b"an earlier recording")
    assert main(["label", str(gt_scene), "--quiet", "--rerun", str(rrd)]) == 2   # refused before any labelling
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "old.rrd" in err and "--force" in err
    assert rrd.read_bytes() == b"an earlier recording"


def test_sample_kitchen_is_labelled_from_its_ground_truth(tmp_path, text):
    synthetic = pytest.importorskip("ovaf_app.scene.synthetic")
    from ovaf_app.perception.pipeline import ensure_labels

    store = SceneStore(synthetic.generate_scene("kitchen", tmp_path / "k", num_frames=3, width=160, height=120,
                                                progress=False))
    kn = Knowledge.load()
    gt = {p["id"]: (p["object"], p["part"]) for p in store.gt_parts()}
    assert {o for o, _ in gt.values()} <= set(kn.objects)
    # Clean simulated perception reproduces the generator's 2D part masks.
    _, out = _labels(store, text, 0.0)
    hits = total = 0
    for fl in out:
        mask = store.gt_part_mask(fl.frame_index)
        for d in fl.detections:
            for m in d.affordances:
                r = m.heat > 0.5
                total += int(r.sum())
                hits += int(sum((mask[r] == pid).sum() for pid, op in gt.items() if op == (d.object_name, m.part)))
    assert total > 1000 and hits / total > 0.97
    ls = ensure_labels(store, config={"build": {"target_points": 20_000}}, progress=False)
    assert ls.meta["labeler"] == "annotations" and {d["object"] for d in ls.detections} <= set(kn.objects)
    assert 5_000 < len(ls) <= 21_000 and (ls.aff_id > 0).mean() > 0.3


def test_annotation_labeler_clip_crop_embeddings(gt_scene, text, tmp_path):
    """With a CLIP model configured (here a tiny random one saved with save_pretrained), crops are embedded."""
    pytest.importorskip("transformers")
    import torch
    import transformers as T
    from transformers.models.clip.image_processing_pil_clip import CLIPImageProcessorPil

    torch.manual_seed(0)
    cfg = T.CLIPConfig(text_config=dict(vocab_size=64, hidden_size=16, intermediate_size=32, num_hidden_layers=1,
                                        num_attention_heads=2, max_position_embeddings=16),
                       vision_config=dict(hidden_size=16, intermediate_size=32, num_hidden_layers=1,
                                          num_attention_heads=2, image_size=32, patch_size=8), projection_dim=8)
    T.CLIPModel(cfg).save_pretrained(tmp_path / "clip")
    CLIPImageProcessorPil(size={"shortest_edge": 32}, crop_size={"height": 32, "width": 32}).save_pretrained(
        tmp_path / "clip")
    lab, out = _labels(SceneStore(gt_scene), text, None, clip=str(tmp_path / "clip"), device="cpu")
    assert lab.visual_encoder == f"clip:{tmp_path / 'clip'}" and lab.visual_dim == 8
    embs = np.stack([d.visual_embedding for fl in out for d in fl.detections])
    assert embs.shape[1] == 8 and np.allclose(np.linalg.norm(embs, axis=1), 1, atol=1e-5)
    assert np.unique(embs.round(4), axis=0).shape[0] > 1  # crops differ, so do their embeddings


def test_label_with_a_config_then_train_reuses_those_labels(tmp_path, monkeypatch):
    """`label --config F --noise X` records its request beside the cache; a later `train` labels the same way, so it
    loads that cache entry instead of relabelling with the defaults (which, offline with the models labeller's
    local folders in F, would fail)."""
    import json

    from ovaf_app.cli import main
    from ovaf_app.field.io import read_field_meta
    from ovaf_app.perception import pipeline

    scene = build_gt_scene(tmp_path / "s", n_frames=3, masks_2d=False)
    cfg = tmp_path / "perception.json"
    cfg.write_text(json.dumps({"build": {"target_points": 3000}}))
    assert main(["label", str(scene), "--config", str(cfg), "--noise", "0.5", "--quiet"]) == 0
    cached = set((scene / "cache").glob("labels-*.npz"))
    assert len(cached) == 1 and json.loads(pipeline.settings_path(SceneStore(scene)).read_text())["noise"] == 0.5

    def no_build(*a, **k):
        raise AssertionError("train relabelled the scene although `label` had cached its labels")

    with monkeypatch.context() as m:
        m.setattr(pipeline, "build_labelset", no_build)
        assert main(["train", str(scene), "--out", str(tmp_path / "f.ovaf"), "--preset", "tiny", "--max-steps", "3",
                     "--quiet"]) == 0
    assert set((scene / "cache").glob("labels-*.npz")) == cached
    assert read_field_meta(tmp_path / "f.ovaf")["labels_hash"] in next(iter(cached)).name
    # An explicit --labeler is a new request: the defaults (no config, default noise), so a new cache entry.
    assert main(["train", str(scene), "--out", str(tmp_path / "g.ovaf"), "--preset", "tiny", "--max-steps", "3",
                 "--labeler", "annotations", "--quiet"]) == 0
    assert len(set((scene / "cache").glob("labels-*.npz")) - cached) == 1

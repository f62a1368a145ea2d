"""ModelLabeler on tiny randomly initialised OWL-ViT/OWLv2, CLIPSeg, CLIP and Swin2SR models saved to a temp folder.

Random weights: these tests check shapes, ranges, batching, caching, loading and determinism, never quality.
"""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("transformers")
import torch  # noqa: E402

from ovaf_app.errors import OvafError  # noqa: E402
from ovaf_app.perception import model_nets, models  # noqa: E402
from ovaf_app.perception.models_bench import byte_tokenizer  # noqa: E402
from ovaf_app.perception.superres import ClassicalUpscaler  # noqa: E402
from ovaf_app.scene.model import Frame, Intrinsics  # noqa: E402

from conftest import REDKITCHEN, plane_frame  # noqa: E402

VOCAB = ["refrigerator", "microwave", "cabinet", "light_switch"]


@pytest.fixture(scope="module")
def tiny(tmp_path_factory) -> dict[str, str]:
    import transformers as T
    from transformers.models.clip.image_processing_pil_clip import CLIPImageProcessorPil
    from transformers.models.owlv2.image_processing_pil_owlv2 import Owlv2ImageProcessorPil
    from transformers.models.owlvit.image_processing_pil_owlvit import OwlViTImageProcessorPil
    from transformers.models.vit.image_processing_pil_vit import ViTImageProcessorPil

    root = tmp_path_factory.mktemp("tiny_models")
    tok = byte_tokenizer(max_length=64)
    bos, eos = len(tok) - 2, len(tok) - 1
    text = dict(vocab_size=len(tok), hidden_size=16, intermediate_size=32, num_hidden_layers=1, num_attention_heads=2,
                max_position_embeddings=64, bos_token_id=bos, eos_token_id=eos, pad_token_id=eos)
    vision = dict(hidden_size=16, intermediate_size=32, num_hidden_layers=2, num_attention_heads=2, image_size=32,
                  patch_size=8)
    torch.manual_seed(0)
    # OWL's class head compares text projections with text-width box embeddings: projection_dim = text width.
    built = {
        "clip": (T.CLIPModel(T.CLIPConfig(text_config=text, vision_config=vision, projection_dim=8)),
                 CLIPImageProcessorPil(size={"shortest_edge": 32}, crop_size={"height": 32, "width": 32})),
        # CLIPSeg like CIDAS/clipseg-rd64-refined in miniature: patch 16, the "complex" transposed-conv head.
        "seg": (T.CLIPSegForImageSegmentation(T.CLIPSegConfig(
                    text_config=text, vision_config={**vision, "image_size": 64, "patch_size": 16}, projection_dim=8,
                    extract_layers=[0, 1], reduce_dim=8, decoder_num_attention_heads=2, decoder_intermediate_size=16,
                    use_complex_transposed_convolution=True)),
                ViTImageProcessorPil(size={"height": 64, "width": 64}, image_mean=[0.485, 0.456, 0.406],
                                     image_std=[0.229, 0.224, 0.225])),
        "owl": (T.OwlViTForObjectDetection(T.OwlViTConfig(text_config=text, vision_config=vision, projection_dim=16)),
                OwlViTImageProcessorPil(size={"height": 32, "width": 32}, crop_size={"height": 32, "width": 32})),
        "owl2": (T.Owlv2ForObjectDetection(T.Owlv2Config(text_config=text, vision_config=vision, projection_dim=16)),
                 Owlv2ImageProcessorPil(size={"height": 32, "width": 32})),
    }
    with torch.no_grad():  # random box heads emit degenerate boxes; damp them to jittered patch-grid boxes
        for key in ("owl", "owl2"):
            built[key][0].box_head.dense2.weight.mul_(0.01)
            built[key][0].box_head.dense2.bias.zero_()
    paths = {}
    for key, (model, proc) in built.items():
        paths[key] = str(root / key)
        model.save_pretrained(paths[key])
        tok.save_pretrained(paths[key])
        proc.save_pretrained(paths[key])
    sr = T.Swin2SRForImageSuperResolution(T.Swin2SRConfig(image_size=16, patch_size=1, embed_dim=8, depths=[1],
                                                           num_heads=[2], window_size=4, upscale=2,
                                                           upsampler="pixelshuffle"))
    paths["sr"] = str(root / "sr")
    sr.save_pretrained(paths["sr"])
    return paths


def _frames() -> list[Frame]:
    """Three real 7-Scenes kitchen frames when present, else synthetic gradient frames."""
    if not (REDKITCHEN / "camera-intrinsics.txt").is_file():
        return [plane_frame(i, size=(160, 120)) for i in range(3)]
    import cv2

    K = np.loadtxt(REDKITCHEN / "camera-intrinsics.txt")
    out = []
    for i in range(3):
        stem = REDKITCHEN / f"frame-{i * 10:06d}"
        rgb = cv2.cvtColor(cv2.imread(f"{stem}.color.jpg"), cv2.COLOR_BGR2RGB)
        depth = cv2.imread(f"{stem}.depth.png", cv2.IMREAD_UNCHANGED).astype(np.float32) / 1000.0
        h, w = rgb.shape[:2]
        intr = Intrinsics.from_matrix(K, w, h)
        out.append(Frame(i, rgb, depth, np.loadtxt(f"{stem}.pose.txt"), intr, intr))
    return out


@pytest.fixture(scope="module")
def frames() -> list[Frame]:
    return _frames()


def _config(tiny: dict[str, str], **over) -> dict:
    cfg = {"detector": tiny["owl2"], "segmenter": tiny["seg"], "clip": tiny["clip"], "device": "cpu",
           "vocabulary": VOCAB, "max_detections": 6,
           "thresholds": {"detection": 0.0, "nms_iou": 0.9, "min_box_px": 2},
           "batch_sizes": {"frames": 4, "segmenter": 64, "clip": 64}}
    cfg.update(over)
    return cfg


class CallCounter:
    """Counts forward calls of named submodules with forward hooks."""

    def __init__(self, modules: dict[str, torch.nn.Module]):
        self.counts = {k: 0 for k in modules}
        self.handles = [m.register_forward_hook(self._hook(k)) for k, m in modules.items()]

    def _hook(self, key):
        def hook(*_):
            self.counts[key] += 1
        return hook

    def close(self) -> dict[str, int]:
        for h in self.handles:
            h.remove()
        return dict(self.counts)


def _modules(lab: models.ModelLabeler) -> dict[str, torch.nn.Module]:
    return {"det_vision": lab.detector.model.base_model.vision_model,
            "det_text": lab.detector.model.base_model.text_model,
            "seg_vision": lab.segmenter.model.clip.vision_model,
            "seg_text": lab.segmenter.model.clip.text_model,
            "seg_decoder": lab.segmenter.model.decoder,
            "clip_vision": lab.clip.model.vision_model}


def test_labels_have_contract_shapes(tiny, frames):
    lab = models.ModelLabeler(_config(tiny))
    out = list(lab.label_frames(frames))
    assert [fl.frame_index for fl in out] == [f.index for f in frames]
    assert lab.visual_encoder == f"clip:{tiny['clip']}" and lab.visual_dim == 8
    n = 0
    for f, fl in zip(frames, out):
        H, W = f.rgb.shape[:2]
        assert 1 <= len(fl.detections) <= 6
        for d in fl.detections:
            n += 1
            assert d.object_name in VOCAB
            x0, y0, x1, y1 = d.box
            assert 0 <= x0 < x1 <= W and 0 <= y0 < y1 <= H and 0.0 <= d.score <= 1.0
            assert d.mask.shape == (H, W) and d.mask.dtype == bool and d.mask.any()
            box = np.zeros((H, W), bool)
            box[int(y0):int(np.ceil(y1)), int(x0):int(np.ceil(x1))] = True
            assert not (d.mask & ~box).any()
            assert d.visual_embedding.shape == (8,) and d.visual_embedding.dtype == np.float32
            assert abs(float(np.linalg.norm(d.visual_embedding)) - 1) < 1e-5
            parts = lab.parts[d.object_name]
            assert [a.part for a in d.affordances] == [p.part for p in parts] and parts
            for a in d.affordances:
                assert a.heat.shape == (H, W) and a.heat.dtype == np.float32
                assert a.heat.min() >= 0 and a.heat.max() <= 1 and a.heat[box].max() > 0
                assert not a.heat[~box].any()
                assert a.description and a.affordance
    assert n >= 3
    # Descriptions come from the knowledge file (its refrigerator handle is pulled).
    fridge = {p.part: p for p in lab.parts["refrigerator"]}
    assert fridge["handle"].affordance == "pull" and "refrigerator" in fridge["handle"].description
    assert fridge["handle"].prompt == "handle of the refrigerator"
    assert any("light switch" in q for q in lab.queries)  # underscores become words in prompts


def test_forward_calls_independent_of_detections(tiny, frames):
    counts, ndet = [], []
    for k in (1, 6):
        lab = models.ModelLabeler(_config(tiny, max_detections=k))
        lab.segmenter._cond.clear()
        lab.detector._query_embeds = None
        cc = CallCounter(_modules(lab))
        ndet.append(sum(len(fl.detections) for fl in lab.label_frames(frames)))
        counts.append(cc.close())
    assert ndet[0] == len(frames) and ndet[1] > ndet[0]
    # One frame batch: one pass of each network, whatever the number of detections; text embedded once.
    for c in counts:
        assert c == {"det_vision": 1, "det_text": 1, "seg_vision": 1, "seg_text": 1, "seg_decoder": 1,
                     "clip_vision": 1}
    lab = models.ModelLabeler(_config(tiny, batch_sizes={"frames": 1, "segmenter": 64, "clip": 64}))
    cc = CallCounter(_modules(lab))
    list(lab.label_frames(frames))
    c = cc.close()
    assert c["det_vision"] == c["seg_vision"] == c["clip_vision"] == len(frames)


def test_networks_loaded_once_per_process(tiny, frames):
    a = models.ModelLabeler(_config(tiny))
    b = models.ModelLabeler(_config(tiny, max_detections=2))
    assert a.detector.model is b.detector.model and a.segmenter.model is b.segmenter.model
    for role, key in (("detector", "owl2"), ("segmenter", "seg"), ("clip", "clip")):
        assert model_nets.LOAD_COUNTS[(role, tiny[key])] == 1


def test_deterministic_and_text_embeddings_cached(tiny, frames):
    lab = models.ModelLabeler(_config(tiny))
    first = list(lab.label_frames(frames))
    cc = CallCounter(_modules(lab))
    second = list(lab.label_frames(frames))
    c = cc.close()
    assert c["seg_text"] == 0 and c["det_text"] == 0  # every prompt was embedded by the first run
    for a, b in zip(first, second):
        assert len(a.detections) == len(b.detections)
        for da, db in zip(a.detections, b.detections):
            assert da.object_name == db.object_name and da.box == db.box and da.score == db.score
            np.testing.assert_array_equal(da.mask, db.mask)
            np.testing.assert_array_equal(da.visual_embedding, db.visual_embedding)
            for ha, hb in zip(da.affordances, db.affordances):
                np.testing.assert_array_equal(ha.heat, hb.heat)


def test_split_passes_match_the_models_own_forward(tiny, frames):
    """Cached text queries / vision-once CLIPSeg give what the transformers forward gives."""
    lab = models.ModelLabeler(_config(tiny))
    det = lab.detector
    images = [f.rgb for f in frames[:2]]
    logits, boxes = det.logits_boxes(images)
    enc = det.tokenizer(det.queries, padding="max_length", max_length=64, truncation=True, return_tensors="pt")
    pv = det.pixels(images)
    # The on-device preprocessing has the processor's geometry (OWLv2: content top-left of the square, 3/4 high).
    proc = det.processor(images=images, return_tensors="pt")["pixel_values"]
    rows = int(pv.shape[2] * min(images[0].shape[:2]) / max(images[0].shape[:2])) - 1
    assert float((pv - proc)[:, :, :rows].abs().mean()) < 0.05
    with torch.inference_mode():
        ref = det.model(input_ids=enc["input_ids"].repeat(2, 1), attention_mask=enc["attention_mask"].repeat(2, 1),
                        pixel_values=pv)
    torch.testing.assert_close(logits, ref.logits, atol=1e-4, rtol=1e-4)
    torch.testing.assert_close(boxes, ref.pred_boxes, atol=1e-5, rtol=1e-5)

    seg = lab.segmenter
    crops = [frames[0].rgb[10:90, 20:140], frames[1].rgb[50:70, 30:60]]
    pairs = [(0, "handle of the refrigerator"), (1, "door of the microwave"), (0, "a cabinet")]
    heats = seg.heatmaps(crops, pairs)
    enc = seg.tokenizer([p for _, p in pairs], padding=True, truncation=True, max_length=64, return_tensors="pt")
    with torch.inference_mode():
        ref = seg.model(input_ids=enc["input_ids"], attention_mask=enc["attention_mask"],
                        pixel_values=seg._pixels([crops[i] for i, _ in pairs])).logits.sigmoid().numpy()
    np.testing.assert_allclose(np.stack(heats), ref, atol=1e-5)


def test_owlvit_box_mask_and_learned_superres(tiny, frames):
    lab = models.ModelLabeler(_config(tiny, detector=tiny["owl"], superres=tiny["sr"], mask="box",
                                      superres_min_size=400,
                                      batch_sizes={"frames": 4, "segmenter": 64, "clip": 64, "superres": 32}))
    cc = CallCounter({"sr": lab.upscaler.model})
    out = list(lab.label_frames(frames[:1]))
    assert cc.close()["sr"] == 1  # all small crops of the batch in one pass
    assert out[0].detections
    for fl in out:
        for d in fl.detections:
            x0, y0, x1, y1 = d.box
            # mask = the (integer-rounded) box
            assert d.mask.sum() == (int(np.ceil(y1)) - int(y0)) * (int(np.ceil(x1)) - int(x0))
    crops = [frames[0].rgb[:30, :50], frames[0].rgb[:500, :500]]
    up = lab.upscaler.upscale(crops)
    assert up[0].shape == (60, 100, 3) and up[0].dtype == np.uint8
    assert up[1].shape == crops[1].shape if min(crops[1].shape[:2]) >= 400 else up[1].shape[0] == 2 * crops[1].shape[0]
    assert lab.config()["superres"] == tiny["sr"]


def test_classical_superres():
    up = ClassicalUpscaler("lanczos", 128)
    small, big = np.zeros((20, 60, 3), np.uint8), np.zeros((130, 200, 3), np.uint8)
    a, b = up.upscale([small, big])
    assert a.shape == (128, 384, 3) and b is big
    assert ClassicalUpscaler("bicubic", 128).upscale([np.zeros((4, 5, 3), np.uint8)])[0].shape == (32, 40, 3)


def test_config_captures_output_relevant_settings(tiny):
    a = models.ModelLabeler(_config(tiny)).config()
    b = models.ModelLabeler(_config(tiny, thresholds={"detection": 0.3})).config()
    c = models.ModelLabeler(_config(tiny, device="cpu", batch_sizes={"frames": 1})).config()
    assert a != b and a == c
    assert json.loads(json.dumps(a, sort_keys=True)) == a  # hashable as JSON, nothing lost on the way
    assert a["detector"] == tiny["owl2"] and a["vocabulary"] == VOCAB
    with pytest.raises(OvafError, match="thresholds"):
        models.ModelLabeler(_config(tiny, thresholds={"detectoin": 0.3}))


def test_user_knowledge_and_vocabulary(tiny, tmp_path):
    user = tmp_path / "k.json"
    user.write_text(json.dumps({"objects": {"espresso_grinder": {
        "parts": {"hopper lid": {"affordance": "open", "description": "open the hopper lid to add beans"}}}}}))
    lab = models.ModelLabeler(_config(tiny, vocabulary=["espresso grinder", "plastic food container", "theremin",
                                                                "television"],
                                      knowledge=str(user)))
    # A synonym names its entry ("television" -> "tv").
    assert lab.vocabulary == ["espresso_grinder", "plastic_food_container", "theremin", "tv"]
    (spec,) = lab.parts["espresso_grinder"]
    assert (spec.part, spec.affordance, spec.description) == ("hopper lid", "open", "open the hopper lid to add beans")
    assert spec.prompt == "hopper lid of the espresso grinder"
    assert {s.part for s in lab.parts["plastic_food_container"]} == {"body", "lid"}  # the ontology's category rules
    (unknown,) = lab.parts["theremin"]  # not in any knowledge: one whole-object part
    assert unknown.prompt == "the theremin"


def test_missing_model_is_one_line_error(tiny, tmp_path):
    with pytest.raises(OvafError) as e:
        models.ModelLabeler(_config(tiny, detector="nonexistent-org/owlv2-nothing"))
    msg = str(e.value)
    assert "\n" not in msg and "nonexistent-org/owlv2-nothing" in msg and "local folder" in msg and '"detector"' in msg
    empty = tmp_path / "empty"
    empty.mkdir()
    with pytest.raises(OvafError) as e:
        models.ModelLabeler(_config(tiny, segmenter=str(empty)))
    assert "\n" not in str(e.value) and str(empty) in str(e.value)
    with pytest.raises(OvafError, match="expected one of"):
        models.ModelLabeler(_config(tiny, segmenter=tiny["clip"]))


def test_clip_text_encoder(tiny):
    enc = model_nets.ClipTextEncoder.load(tiny["clip"], device="cpu")
    assert enc is model_nets.ClipTextEncoder.load(f"clip:{tiny['clip']}", device="cpu")
    assert enc.name == f"clip:{tiny['clip']}" and enc.dim == 8
    e = enc.encode(["open the fridge", "press the switch", "open the fridge"])
    assert e.shape == (3, 8) and e.dtype == np.float32
    np.testing.assert_allclose(np.linalg.norm(e, axis=1), 1, atol=1e-5)
    np.testing.assert_array_equal(e[0], e[2])
    assert not np.allclose(e[0], e[1])
    cc = CallCounter({"text": enc._clip.model.text_model})
    enc.encode(["press the switch"])
    assert cc.close()["text"] == 0  # cached
    assert enc.encode([]).shape == (0, 8)


@pytest.fixture
def plain_scene(tmp_path, monkeypatch, frames) -> Path:
    """A scene folder without ground truth (so `auto` picks the models labeller), from the test frames."""
    from ovaf_app.scene.fusion import FusionConfig
    from ovaf_app.scene.model import Scene
    from ovaf_app.scene.store import write_scene

    monkeypatch.setenv("OVAF_CACHE", str(tmp_path / "cache"))
    return write_scene(Scene("plain", frames[:2]), tmp_path / "plain", FusionConfig(voxel=0.05), color_ext=".png")


def test_pipeline_builds_labelset_with_model_labeler(tiny, plain_scene):
    from ovaf_app.perception.pipeline import ensure_labels
    from ovaf_app.scene.store import SceneStore

    store = SceneStore(plain_scene)
    ls = ensure_labels(store, labeler="auto", config={**_config(tiny), "build": {"target_points": 2000}},
                       progress=False)
    assert ls.meta["labeler"] == "models" and ls.meta["visual_encoder"] == f"clip:{tiny['clip']}"
    assert ls.det_emb.shape[1] == 8 and len(ls.detections) == len(ls.det_emb) > 0
    np.testing.assert_allclose(np.linalg.norm(ls.det_emb, axis=1), 1, atol=1e-5)
    assert {d["object"] for d in ls.detections} <= set(VOCAB)


def test_missing_model_through_cli(tiny, plain_scene, tmp_path, capsys):
    from ovaf_app.cli import main

    cfg = tmp_path / "perception.json"
    cfg.write_text(json.dumps({**_config(tiny), "detector": "nonexistent-org/owlv2-nothing"}))
    rc = main(["label", str(plain_scene), "--labeler", "models", "--config", str(cfg), "--quiet"])
    err = capsys.readouterr().err.strip()
    assert rc == 2 and len(err.splitlines()) == 1 and "nonexistent-org/owlv2-nothing" in err

"""Cost of the models labeller at the real networks' sizes: `label_models_s_per_frame_cpu`, `..._peak_rss_mb`.

OWLv2 base patch16 (960 px input), CLIPSeg rd64 (refined decoder) and CLIP ViT-B/32 are built from their
configs with random weights (no download: the real architectures, parameter counts and input sizes) and
handed to a ModelLabeler through the loader's per-process cache, so the labeller runs exactly as with the
real checkpoints: batches of `batch_sizes.frames` 640x480 frames, one detector pass per batch, every crop
through CLIPSeg and CLIP in batches. Random weights give no meaningful detections, so the detection
threshold is 0 and each frame keeps `max_detections` (20, the default) boxes: the cost of a busy frame.
One batch warms up (allocations, first-call costs; not with --quick); the next `batches` (2; quick: 1) are
timed. Peak RSS is the process's; the section runs with torch's threads as set (`ovaf --threads`).
With CUDA available the same runs there too (`label_models_s_per_frame_cuda`).
"""
from __future__ import annotations

import time

import numpy as np

from ..benchmarks import peak_rss_mb

NAMES = {"detector": "bench:owlv2-base-patch16", "segmenter": "bench:clipseg-rd64-refined",
         "clip": "bench:clip-vit-base-patch32"}


def _byte_chars() -> list[str]:
    """The GPT-2/CLIP byte-to-unicode alphabet (a vocabulary covering every byte without merges)."""
    bs = list(range(ord("!"), ord("~") + 1)) + list(range(ord("¡"), ord("¬") + 1)) + list(range(ord("®"), ord("ÿ") + 1))
    cs, n = bs[:], 0
    for b in range(256):
        if b not in bs:
            bs.append(b)
            cs.append(256 + n)
            n += 1
    return [chr(c) for c in cs]


def byte_tokenizer(max_length: int = 77):
    """A CLIP tokenizer over single bytes (no merges: the real vocabulary file cannot be downloaded), with
    <|startoftext|> and <|endoftext|> as its last two ids (bench models keep their real 49408-entry text
    embedding tables; the tests' tiny models size theirs to this vocabulary)."""
    import transformers as T

    chars = _byte_chars()
    vocab = {"<pad>": 0, **{c: 1 + i for i, c in enumerate(chars)},
             **{c + "</w>": 1 + len(chars) + i for i, c in enumerate(chars)}}
    vocab.update({"<|startoftext|>": len(vocab), "<|endoftext|>": len(vocab) + 1})
    return T.CLIPTokenizer(vocab=vocab, merges=[], model_max_length=max_length)


def build_models(device: str = "cpu") -> dict[str, tuple]:
    """(model, tokenizer, processor) per role at the real sizes, random weights, registered with the loader."""
    import torch
    import transformers as T

    from . import model_nets

    torch.manual_seed(0)
    tok = byte_tokenizer()
    owl = T.Owlv2ForObjectDetection(T.Owlv2Config(vision_config={"image_size": 960, "patch_size": 16}))
    with torch.no_grad():  # random box heads emit degenerate boxes: damp them to patch-sized boxes
        owl.box_head.dense2.weight.mul_(0.01)
        owl.box_head.dense2.bias.zero_()
    seg = T.CLIPSegForImageSegmentation(T.CLIPSegConfig(
        vision_config={"image_size": 352, "patch_size": 16}, reduce_dim=64, extract_layers=[3, 6, 9],
        use_complex_transposed_convolution=True))
    clip = T.CLIPModel(T.CLIPConfig())  # the defaults are ViT-B/32, 224 px, projection 512
    built = {"detector": (owl, tok, T.Owlv2ImageProcessor()),
             "segmenter": (seg, tok, T.ViTImageProcessor(size={"height": 352, "width": 352},
                                                         image_mean=[0.485, 0.456, 0.406],
                                                         image_std=[0.229, 0.224, 0.225])),
             "clip": (clip, None, T.CLIPImageProcessor())}
    for role, (m, t, p) in built.items():
        m = m.to(device).eval()
        model_nets._LOADED[(role, NAMES[role], device, "float32")] = (m, t, p)
        built[role] = (m, t, p)
    return built


def _frames(n: int, seed: int = 0):
    from ..scene.model import Frame, Intrinsics

    rng = np.random.default_rng(seed)
    K = Intrinsics(640, 480, 525.0, 525.0, 319.5, 239.5)
    out = []
    for i in range(n):
        base = np.linspace(0, 255, 640, dtype=np.float32)[None, :, None] * np.ones((480, 1, 3), np.float32)
        img = np.clip(base + rng.normal(0, 40, (480, 640, 3)), 0, 255).astype(np.uint8)
        out.append(Frame(i, img, np.full((480, 640), 1.5, np.float32), np.eye(4), K, K))
    return out


def measure(device: str, batches: int, warm_up: bool = True) -> dict[str, float]:
    from .models import ModelLabeler

    t0 = time.perf_counter()
    build_models(device)
    build_s = time.perf_counter() - t0
    cfg = {**NAMES, "device": device, "thresholds": {"detection": 0.0}}
    lab = ModelLabeler(cfg)
    per = int(lab.cfg.batch_sizes.frames)
    w = 1 if warm_up else 0
    frames = _frames(per * (w + batches))
    if warm_up:
        list(lab.label_frames(frames[:per]))
    dets, times, cpu = 0, [], []
    for b in range(batches):
        t, c = time.perf_counter(), time.process_time()
        out = list(lab.label_frames(frames[per * (w + b): per * (w + 1 + b)]))
        times.append((time.perf_counter() - t) / per)
        cpu.append((time.process_time() - c) / per)
        dets += sum(len(fl.detections) for fl in out)
    return {"s_per_frame": float(np.median(times)), "cpu_s_per_frame": float(np.median(cpu)),
            "detections_per_frame": dets / (per * batches),
            "build_s": build_s, "frames_per_batch": per}


def run(quick: bool = False) -> dict:
    import torch

    batches = 1 if quick else 2
    r = measure("cpu", batches, warm_up=not quick)
    out = {"label_models_s_per_frame_cpu": round(r["s_per_frame"], 3),
           "label_models_cpu_time_s_per_frame": round(r["cpu_s_per_frame"], 3),  # CPU seconds: telling on a busy machine
           "label_models_detections_per_frame": round(r["detections_per_frame"], 1),
           "label_models_frames_per_batch": r["frames_per_batch"],
           "label_models_torch_threads": torch.get_num_threads(),
           "label_models_peak_rss_mb": round(peak_rss_mb(), 1)}
    if torch.cuda.is_available():
        c = measure("cuda", batches)
        out["label_models_s_per_frame_cuda"] = round(c["s_per_frame"], 4)
        out["label_models_cuda_peak_mb"] = round(torch.cuda.max_memory_allocated() / 2**20, 1)
    return out

"""Field benchmark: training throughput of the default field, kitchen time-to-quality, pipeline peak RSS.

Keys: hashgrid_train_points_per_s (forward + backward + optimiser step of the default field at batch 8192 on
a synthetic room-sized labelset, median of repeats), hashgrid_train_points_per_s_1thread (same with one
intra-op thread), hashgrid_train_points_per_cpu_s_1thread (per process-CPU second: robust to other load on
a shared machine), cpu_load_1min (the load the figures were measured under), field_kernels ("compiled" or
"torch": which implementation ran, see ovaf_app/native), train_seconds_kitchen (default training of the sample
kitchen until within 2 mIoU points of its final quality), kitchen_final_miou (the field alone: the curve scores
the training's intermediate caches, which hold no observations), kitchen_full_miou (the written field as queries
use it: field averaged with the observations), peak_rss_mb_pipeline, and field_curve_png (mIoU vs seconds).
Stages that do not exist yet in this build report a *_skipped key instead.
"""
from __future__ import annotations

import os
import statistics
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

from ..perception.labelset import LabelSet
from .config import FieldConfig


def synthetic_labels(n: int = 200_000, affordances: int = 30, detections: int = 300, dim: int = 384,
                     seed: int = 0) -> LabelSet:
    """Points on the walls/floor of a 5 x 4 x 2.5 m room with random labels (throughput only, not quality)."""
    rng = np.random.default_rng(seed)
    ext = np.array([5.0, 4.0, 2.5], np.float32)
    xyz = rng.uniform(0, 1, (n, 3)).astype(np.float32) * ext
    ax = rng.integers(0, 3, n)
    xyz[np.arange(n), ax] = rng.integers(0, 2, n) * ext[ax]
    unit = lambda a: (a / np.linalg.norm(a, axis=1, keepdims=True)).astype(np.float32)  # noqa: E731
    aff = rng.integers(0, affordances, n).astype(np.int32)
    det = np.where(rng.random(n) < 0.6, rng.integers(0, detections, n), -1).astype(np.int32)
    return LabelSet(xyz, np.zeros((n, 3), np.uint8), aff, rng.random(n).astype(np.float32),
                    rng.random(n).astype(np.float32), det, ["background"] + [f"a{i}" for i in range(1, affordances)],
                    unit(rng.normal(size=(affordances, dim))), unit(rng.normal(size=(detections, dim))))


def train_throughput(cfg: FieldConfig, repeats: int = 7, threads: int | None = None) -> tuple[float, float]:
    """Points per wall second and per process-CPU second of full training steps (medians after warm-up).

    The CPU-second figure is robust to other processes competing for the cores (with one thread it is
    what the wall figure would be on an idle core).
    """
    from ..runtime import frozen_gc, keep_freed_memory
    from .train import TrainData, build_model, make_optimisers, scene_bounds, train_step

    keep_freed_memory()  # as train_field does
    old = torch.get_num_threads()
    if threads:
        torch.set_num_threads(threads)
    try:
        labels = synthetic_labels()
        model = build_model(cfg, labels, scene_bounds(None, labels, cfg.radius), "cpu")
        data, opts = TrainData.build(labels, cfg, "cpu"), make_optimisers(model, cfg)
        g = torch.Generator().manual_seed(0)
        times, cpu = [], []
        with frozen_gc():  # as train_field's loop
            warm = 5  # first steps allocate the optimiser state and fault the table in
            for i in range(repeats + warm):
                idx = torch.randint(len(labels), (cfg.batch,), generator=g)
                t, c = time.perf_counter(), time.process_time()
                train_step(model, data, idx, cfg, opts)
                if i >= warm:
                    times.append(time.perf_counter() - t)
                    cpu.append(time.process_time() - c)
        return cfg.batch / statistics.median(times), cfg.batch / statistics.median(cpu)
    finally:
        torch.set_num_threads(old)


def kitchen_time_to_quality(out_dir: Path, scene_dir: Path | None = None, config: FieldConfig | None = None,
                            progress: bool = False) -> dict:
    """Train the sample kitchen (default preset), recording mIoU against training seconds.

    `scene_dir` reuses an existing kitchen scene folder instead of generating one.
    """
    from ..benchmarks import peak_rss_mb
    from ..eval.metrics import evaluate
    from ..perception.pipeline import ensure_labels
    from ..query.engine import QueryEngine
    from ..scene.store import SceneStore
    from .train import train_field

    with tempfile.TemporaryDirectory() as tmp:
        if scene_dir is None:
            from ..scene.synthetic import generate_scene

            scene_dir = generate_scene("kitchen", Path(tmp) / "kitchen", progress=progress)
        store = SceneStore(scene_dir)
        labels = ensure_labels(store, progress=progress)
        queries = store.queries()
        curve: list[tuple[float, float]] = []

        def on_eval(step, seconds, cache):
            res = QueryEngine.from_cache(store, cache).run([q["text"] for q in queries])
            curve.append((seconds, float(evaluate(store, res, queries)["mIoU"])))
            if progress:
                print(f"  step {step}: {seconds:.1f} s, mIoU {curve[-1][1]:.2f}", flush=True)

        t = time.perf_counter()
        field = train_field(store, labels, Path(tmp) / "kitchen.ovaf", config or FieldConfig.from_preset("default"),
                            device="cpu", progress=progress, eval_callback=on_eval)
        total = time.perf_counter() - t
        res = QueryEngine(store, field).run([q["text"] for q in queries])  # what `ovaf query` answers with
        full = float(evaluate(store, res, queries)["mIoU"])
    final = curve[-1][1]
    reach = next(s for s, m in curve if m >= final - 2.0)
    png = out_dir / "field_time_to_quality.png"
    _plot(curve, png)
    return {"train_seconds_kitchen": round(reach, 2), "train_wall_seconds_kitchen": round(total, 2),
            "kitchen_final_miou": round(final, 2), "kitchen_full_miou": round(full, 2),
            "peak_rss_mb_pipeline": round(peak_rss_mb(), 1),
            "field_curve": [[round(s, 2), round(m, 2)] for s, m in curve], "field_curve_png": str(png)}


def _plot(curve, png: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(5, 3.2), dpi=120)
    ax.plot([c[0] for c in curve], [c[1] for c in curve], marker="o")
    ax.set_xlabel("training seconds (CPU)")
    ax.set_ylabel("mIoU")
    ax.set_title("sample kitchen: time to quality")
    ax.grid(alpha=0.3)
    fig.tight_layout()
    png.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(png)
    plt.close(fig)


def _load() -> float:
    try:
        return os.getloadavg()[0]
    except OSError:
        return float("nan")


def run(quick: bool = False) -> dict:
    cfg = FieldConfig.from_preset("default")
    reps = 3 if quick else 25  # steps are ~40 ms: a longer median costs nothing and steadies the figure
    wall, _ = train_throughput(cfg, repeats=reps)
    wall1, cpu1 = train_throughput(cfg, repeats=reps, threads=1)
    from .. import native

    res: dict = {"hashgrid_train_points_per_s": round(wall), "hashgrid_train_points_per_s_1thread": round(wall1),
                 "hashgrid_train_points_per_cpu_s_1thread": round(cpu1), "cpu_load_1min": round(_load(), 2),
                 "field_kernels": "compiled" if native.kernels() is not None else "torch"}
    if quick:
        res["train_seconds_kitchen_skipped"] = "quick run"
        return res
    # The plot goes next to the bench JSON when the runner says where that is (OVAF_BENCH_OUT).
    res.update(kitchen_time_to_quality(Path(os.environ.get("OVAF_BENCH_OUT", "bench_out"))))
    return res

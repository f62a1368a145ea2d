"""10 M-point figures: `query_ms_p50_10m` against `query_floor_ms_10m`, `engine_load_s_10m`, `gui_open_s_10m`.

The scene and feature cache are made as in query/bench.py (a surface at ~1 cm spacing, 0.3 m cells of 40
phrases, each point its phrase's embedding plus noise, rank 32, observation heads a second draw), with the
noise drawn directly in each head's 32-dimensional basis (the same distribution after projection; the
384-dimensional draw of 10 M points would take minutes), and written to disk block by block as training
writes a field: `cloud.ply`, a header-only field and its feature cache. Each measurement runs in a child
process so its time and peak RSS are its own, as a user's `ovaf query` / `ovaf gui` would:
  first open     QueryEngine builds the prepared (segment-blended) cache beside the field (once per field)
  query          a fresh open maps it (engine_load_s_10m), then timed new instructions (p50) and, in the same
                 process, the memory read bandwidth: query_floor_ms_10m = prepared (int8) coefficient and scale bytes / bandwidth
  gui            `ovaf gui --query ... --quit` under Xvfb: gui_open_s_10m = the app's scene + field load time
                 (the process's start-up of Python and Open3D before it is apart, gui_process_s_10m), its
                 peak RSS (gui_peak_rss_mb_10m: with the pages of the mapped feature cache it has read) and
                 peak anonymous memory (gui_peak_anon_mb_10m: without them)
"""
from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[2]
N_POINTS = 10_000_000
BLOCK = 500_000


def build(n: int, root: Path, noise: float = 0.035, rank: int = 32) -> tuple[Path, Path]:
    """(scene folder, field path) of an n-point synthetic scene with its feature cache, written streaming."""
    import torch

    from ..field.features import HeadFeatures, features_path_for, write_streaming
    from ..field.io import save_header_only_field
    from ..field.observed import observed_name
    from ..perception.text import TextEncoder
    from ..scene.fusion import FusionConfig, fused_order
    from ..scene.model import Frame, Intrinsics, PointCloud, Scene
    from ..scene.store import SceneStore, write_scene
    from .bench import PHRASES

    enc = TextEncoder.load(None)
    rng = np.random.default_rng(0)
    side = float(np.sqrt(n * 1e-4))
    xyz = np.empty((n, 3), np.float32)
    xyz[:, :2] = rng.random((n, 2), np.float32) * side
    xyz[:, 2] = rng.normal(0, 0.002, n).astype(np.float32)
    xyz = xyz[fused_order(xyz, 0.01)]  # stored as fusion stores a cloud: by voxel key
    cell = np.floor(xyz[:, :2] / 0.3).astype(np.int64)
    h = ((cell[:, 0] * 73856093) ^ (cell[:, 1] * 19349663)) % 1000
    del cell
    n_bg = sum(p.startswith("the ") for p in PHRASES)
    parts = [i for i, p in enumerate(PHRASES) if not p.startswith("the ")]
    bgs = [i for i, p in enumerate(PHRASES) if p.startswith("the ")]
    label = np.where(h < 700, np.array(bgs)[h % n_bg], np.array(parts)[h % len(parts)]).astype(np.int16)
    del h
    normals = np.zeros_like(xyz)
    normals[:, 2] = 1.0
    K = Intrinsics(64, 48, 40.0, 40.0, 31.5, 23.5)
    pose = np.eye(4)
    pose[:3, :3] = np.diag([1.0, -1.0, -1.0])
    pose[:3, 3] = (side / 2, side / 2, 2.0)
    frame = Frame(0, np.zeros((48, 64, 3), np.uint8), np.full((48, 64), 2.0, np.float32), pose, K, K)
    store = SceneStore(write_scene(Scene("bench10m", [frame], PointCloud(xyz, np.full((n, 3), 128, np.uint8), normals)),
                                   root / "scene", FusionConfig(voxel=0.01), color_ext=".png"))
    del xyz, normals
    centres = enc.encode(PHRASES)
    heads = ("affordance", "visual", observed_name("affordance"), observed_name("visual"))
    bases = {}
    for hi, hd in enumerate(heads):
        sample = np.sort(rng.choice(n, min(n, 100_000), replace=False))
        bases[hd] = HeadFeatures.compress(centres[label[sample]] + rng.normal(0, noise, (len(sample), centres.shape[1])),
                                          rank).basis
    specs = {}
    for hd in heads:
        specs[f"{hd}.basis"] = (np.float32, tuple(bases[hd].shape))
        specs[f"{hd}.coef"] = (np.float16, (n, rank))

    def blocks(name: str):
        hd, what = name.split(".")
        if what == "basis":
            yield bases[hd].numpy()
            return
        proj = (torch.as_tensor(centres) @ bases[hd]).numpy()  # (phrases, k)
        for s in range(0, n, BLOCK):
            r = np.random.default_rng([heads.index(hd), s])
            c = proj[label[s:s + BLOCK]] + r.normal(0, noise, (len(label[s:s + BLOCK]), rank)).astype(np.float32)
            yield (c / np.maximum(np.linalg.norm(c, axis=1, keepdims=True), 1e-12)).astype(np.float16)

    meta = {"scene_fingerprint": store.fingerprint, "text_encoder": enc.name, "visual_encoder": f"text:{enc.name}",
            "field_variant": "full", "aff_texts": ["background", *PHRASES], "observed": ["affordance", "visual"]}
    field = root / "bench10m.ovaf"
    save_header_only_field(field, meta)
    write_streaming(features_path_for(field), specs, {"ovaf_meta": json.dumps(meta)}, blocks)
    return store.path, field


def _child(args: list[str], timeout: float = 1800) -> dict:
    """Run a measurement in a child process; its JSON answer with its wall time and peak RSS added."""
    t0 = time.perf_counter()
    proc = subprocess.Popen(args, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=str(ROOT))
    try:
        out, err = proc.communicate(timeout=timeout)
    finally:
        if proc.poll() is None:
            proc.kill()
    wall = time.perf_counter() - t0
    res = {}
    for line in out.splitlines():
        if line.startswith("OVAF_10M "):
            res = json.loads(line[len("OVAF_10M "):])
    if proc.returncode != 0 or not res:
        tail = (err.strip().splitlines() or ["no output"])[-1]
        raise RuntimeError(f"{' '.join(args[:4])}...: exit {proc.returncode}: {tail}")
    res.setdefault("wall_s", wall)
    return res


def _open_and_query(scene: str, field: str, runs: int) -> dict:
    """(in the child) open the engine, time `runs` new instructions, measure the memory read bandwidth."""
    from ..benchmarks import peak_rss_mb
    from ..scene.store import SceneStore
    from .bench import _bandwidth_gbs, _time_queries
    from .engine import QueryEngine

    t0 = time.perf_counter()
    eng = QueryEngine(SceneStore(scene), field)
    load_s = time.perf_counter() - t0
    out = {"load_s": load_s, "open_rss_mb": peak_rss_mb()}
    if runs:
        t = _time_queries(eng, runs, "10m")
        nbytes = sum(eng.cache.heads[h].nbytes for h in eng.weights)  # the rows (and scales) a query reads
        bw = _bandwidth_gbs()
        out.update(query_ms=t["total"], similarity_ms=t.get("similarity", 0.0), encode_ms=t.get("encode", 0.0),
                   bandwidth=bw, floor_ms=nbytes / (bw * 1e9) * 1e3, peak_rss_mb=peak_rss_mb())
    return out


def _gui(scene: Path, field: Path, tmp: Path) -> dict:
    report = tmp / "gui-report.json"
    cmd = [sys.executable, str(ROOT / "app.py"), "gui", str(scene), "--field", str(field), "--query",
           "open the drawer", "--report", str(report), "--quit", "--timeout", "900"]
    if not os.environ.get("DISPLAY"):
        cmd = ["xvfb-run", "-a", "-s", "-screen 0 1600x1000x24"] + cmd
    t0 = time.perf_counter()
    errf = tmp / "gui-stderr.txt"
    with open(errf, "w") as fh:
        proc = subprocess.Popen(cmd, cwd=str(ROOT), stdout=subprocess.DEVNULL, stderr=fh)
        peak_anon = _watch_anon(proc.pid)
        _, status, usage = os.wait4(proc.pid, 0)  # peak RSS of the largest process of the tree (the app)
    proc.returncode = os.waitstatus_to_exitcode(status)
    wall, rss, err = time.perf_counter() - t0, usage.ru_maxrss / 1024.0, errf.read_text()
    if proc.returncode != 0 or not report.is_file():
        tail = (err.strip().splitlines() or ["no output"])[-1]
        return {"gui_open_s_10m_error": f"exit {proc.returncode}: {tail}"}
    rep = json.loads(report.read_text())
    return {"gui_open_s_10m": round(rep.get("load_scene_s", 0.0) + rep.get("load_field_s", 0.0), 2),
            "gui_load_scene_s_10m": round(rep.get("load_scene_s", 0.0), 2),
            "gui_load_field_s_10m": round(rep.get("load_field_s", 0.0), 2),
            "gui_process_s_10m": round(wall, 2), "gui_peak_rss_mb_10m": round(rss, 1),
            "gui_peak_anon_mb_10m": round(peak_anon, 1), "gui_displayed_points_10m": rep.get("displayed_points")}


def _watch_anon(pid: int, interval_s: float = 0.2) -> float:
    """The largest anonymous resident memory (MB) seen in any process of `pid`'s tree until `pid` exits: peak
    RSS less the mapped files' pages (the feature cache's, which the kernel can drop and read again)."""
    import psutil

    try:
        root = psutil.Process(pid)
    except psutil.NoSuchProcess:
        return 0.0
    peak = 0.0
    while True:
        try:
            if root.status() == psutil.STATUS_ZOMBIE:
                break
        except psutil.NoSuchProcess:
            break
        for p in [root] + root.children(recursive=True):
            try:
                with open(f"/proc/{p.pid}/status") as fh:
                    anon = next((int(line.split()[1]) for line in fh if line.startswith("RssAnon:")), 0)
            except OSError:
                continue
            peak = max(peak, anon / 1024.0)
        time.sleep(interval_s)
    return peak


def run(quick: bool = False) -> dict:
    n = int(os.environ.get("OVAF_BENCH_10M_POINTS", 2_000_000 if quick else N_POINTS))
    runs = 5 if quick else 21
    me = [sys.executable, "-m", "ovaf_app.query.bench_10m"]
    with tempfile.TemporaryDirectory(prefix="ovaf-10m-") as tmp:
        t0 = time.perf_counter()
        scene, field = build(n, Path(tmp))
        out: dict = {"points_10m": n, "build_s_10m": round(time.perf_counter() - t0, 1)}
        first = _child(me + ["open", str(scene), str(field), "0"])  # makes the prepared cache
        out["engine_first_open_s_10m"] = round(first["load_s"], 2)
        q = _child(me + ["open", str(scene), str(field), str(runs)])
        out.update({"engine_load_s_10m": round(q["load_s"], 2), "engine_open_rss_mb_10m": round(q["open_rss_mb"], 1),
                    "query_ms_p50_10m": round(q["query_ms"], 2), "query_similarity_ms_p50_10m": round(q["similarity_ms"], 2),
                    "query_encode_ms_p50_10m": round(q["encode_ms"], 2), "query_floor_ms_10m": round(q["floor_ms"], 2),
                    "query_10m_over_floor": round(q["query_ms"] / q["floor_ms"], 2),
                    "query_peak_rss_mb_10m": round(q["peak_rss_mb"], 1), "memory_read_gb_s_10m": round(q["bandwidth"], 2)})
        if os.environ.get("DISPLAY") or (shutil.which("xvfb-run") and shutil.which("Xvfb")):
            out.update(_gui(scene, field, Path(tmp)))
        else:
            out["gui_open_s_10m_skipped"] = "no X server: install xvfb (xvfb-run) or set DISPLAY"
    return out


if __name__ == "__main__":
    if sys.argv[1] == "open":  # torch's default threads, as `ovaf query` runs
        print("OVAF_10M " + json.dumps(_open_and_query(sys.argv[2], sys.argv[3], int(sys.argv[4]))))

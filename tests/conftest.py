"""Shared fixtures: hermetic environment, tiny synthetic frames."""
from __future__ import annotations

import os

os.environ.setdefault("HF_HUB_OFFLINE", "1")
os.environ.setdefault("TRANSFORMERS_OFFLINE", "1")
os.environ.setdefault("TOKENIZERS_PARALLELISM", "false")
os.environ.setdefault("EGL_PLATFORM", "surfaceless")

import atexit
import shutil
import sys
import subprocess
import tempfile
import time
from pathlib import Path


def _private_display() -> None:
    """Under pytest-xdist (`make test` runs two workers) each worker gets its own virtual X server, so the GUI
    tests of two workers never share a screen: their checks read the screen's pixels. Without Xvfb, or outside
    xdist, the inherited DISPLAY (or none) stays."""
    worker = os.environ.get("PYTEST_XDIST_WORKER", "")
    if not worker.startswith("gw") or shutil.which("Xvfb") is None or os.environ.get("OVAF_TEST_XVFB") == worker:
        return  # (conftest may be imported twice: as the plugin and by tests that import its helpers)
    base = 200 + 20 * int(worker[2:] or 0)
    for n in range(base, base + 20):
        if Path(f"/tmp/.X{n}-lock").exists() or Path(f"/tmp/.X11-unix/X{n}").exists():
            continue
        proc = subprocess.Popen(["Xvfb", f":{n}", "-screen", "0", "1600x1000x24", "-nolisten", "tcp"],
                                stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        for _ in range(200):  # up to 10 s for its socket
            if Path(f"/tmp/.X11-unix/X{n}").exists() or proc.poll() is not None:
                break
            time.sleep(0.05)
        if proc.poll() is None and Path(f"/tmp/.X11-unix/X{n}").exists():
            os.environ["DISPLAY"] = f":{n}"
            os.environ["OVAF_TEST_XVFB"] = worker
            os.environ.pop("XAUTHORITY", None)  # the outer xvfb-run's cookie is not this server's
            atexit.register(proc.terminate)
            return
        proc.kill()


_private_display()


def _share_the_cores() -> None:
    """Under pytest-xdist each worker, and every process it starts, runs torch on its share of the cores: two
    workers of two OpenMP threads each on two cores spin-wait on each other (a 26 s README example took 190 s).
    A test that wants more threads sets them itself; an explicit OMP_NUM_THREADS is kept."""
    workers = int(os.environ.get("PYTEST_XDIST_WORKER_COUNT", "0") or 0)
    if workers < 2 or "OMP_NUM_THREADS" in os.environ:
        return
    os.environ["OMP_NUM_THREADS"] = str(max(1, (os.cpu_count() or 1) // workers))


_share_the_cores()

# Every cache and home folder of a run lives in one temporary folder, never the user's ~/.cache/ovaf or the
# checkout's sample_scenes/ and models/ (subprocesses inherit these). The compiled kernels' build cache
# ($OVAF_NATIVE_DIR, default ~/.cache/ovaf/native) stays shared: it is keyed by sources, flags and CPU.
_RUN_TMP = Path(tempfile.mkdtemp(prefix="ovaf-tests-"))
os.environ["OVAF_CACHE"] = str(_RUN_TMP / "cache")
os.environ["OVAF_HOME"] = str(_RUN_TMP / "home")
atexit.register(shutil.rmtree, _RUN_TMP, ignore_errors=True)


def pytest_unconfigure(config) -> None:
    """Remove the run's folder once the tests are done, after the text encoders' pending embeddings are written
    (their exit-time flush would otherwise make its cache folder again after the atexit removal)."""
    text = sys.modules.get("ovaf_app.perception.text")
    if text is not None:
        text.flush_all()
    shutil.rmtree(_RUN_TMP, ignore_errors=True)

import numpy as np
import pytest

from ovaf_app.scene.model import Frame, Intrinsics

SHARED = Path(__file__).resolve().parents[2] / "shared"
REDKITCHEN = SHARED / "data" / "7scenes_redkitchen" / "data"


def plane_frame(index: int = 0, z: float = 1.0, size: tuple[int, int] = (64, 48), pose: np.ndarray | None = None) -> Frame:
    """A camera looking at a fronto-parallel plane at depth z, with a colour gradient."""
    w, h = size
    K = Intrinsics(w, h, 50.0, 50.0, (w - 1) / 2, (h - 1) / 2)
    rgb = np.zeros((h, w, 3), np.uint8)
    rgb[..., 0] = np.linspace(0, 255, w, dtype=np.uint8)[None]
    rgb[..., 1] = np.linspace(0, 255, h, dtype=np.uint8)[:, None]
    depth = np.full((h, w), z, np.float32)
    return Frame(index, rgb, depth, np.eye(4) if pose is None else pose, K, K)


@pytest.fixture
def redkitchen() -> Path:
    if not (REDKITCHEN / "camera-intrinsics.txt").is_file():
        pytest.skip(f"real 7-Scenes capture not present at {REDKITCHEN}")
    return REDKITCHEN


@pytest.fixture(scope="module")
def one_torch_thread():
    """Tiny tensors: one intra-op thread avoids OpenMP spin-waits on a shared 2-core machine."""
    import torch

    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


def rrd_contents(path) -> dict[str, set[str]]:
    """Entity path -> component names of a Rerun recording, decoded by Rerun's own reader (`rerun rrd print`)."""
    import re
    import subprocess
    import sys

    proc = subprocess.run([sys.executable, "-m", "rerun", "rrd", "print", str(path)], capture_output=True, text=True,
                          timeout=120)
    assert proc.returncode == 0, proc.stderr[-2000:]
    out: dict[str, set[str]] = {}
    for m in re.finditer(r"Chunk\(\w+\) with \d+ rows \([^)]*\) - (\S+) - data columns: \[([^\]]*)\]", proc.stdout):
        out.setdefault(m.group(1), set()).update(m.group(2).split())
    return out


@pytest.fixture(scope="session")
def trained_kitchen(tmp_path_factory) -> tuple[Path, Path]:
    """(scene folder, field file): a small synthetic kitchen (16 frames at 192x144) with a field really trained on
    it in this run (the tiny preset, a few seconds), shared by the app tests (query, eval, render, GUI)."""
    from ovaf_app.cli import main as cli_main

    root = tmp_path_factory.mktemp("trained-kitchen")
    scene, field = root / "kitchen", root / "kitchen.ovaf"
    old = {k: os.environ.get(k) for k in ("OVAF_SYNTHETIC_FRAMES", "OVAF_SYNTHETIC_WIDTH")}
    os.environ.update(OVAF_SYNTHETIC_FRAMES="16", OVAF_SYNTHETIC_WIDTH="192")
    try:
        assert cli_main(["ingest", "--synthetic", "kitchen", "--seed", "0", "--out", str(scene)]) == 0
        assert cli_main(["train", str(scene), "--out", str(field), "--preset", "tiny", "--quiet"]) == 0
    finally:
        for k, v in old.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v
    return scene, field


@pytest.fixture(scope="module")
def tabletop(tmp_path_factory):
    """The coloured tabletop scene (render/testscene.py: white mug, green bottle with a blue cap)."""
    from ovaf_app.render.testscene import make_scene
    from ovaf_app.scene.store import SceneStore

    return SceneStore(make_scene(tmp_path_factory.mktemp("tabletop") / "scene", n_points=8000))

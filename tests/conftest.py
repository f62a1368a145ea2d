"""Shared fixtures: hermetic environment, tiny synthetic frames."""
from __future__ import annotations

import os

os.environ.setdefault("HF_HUB_OFFLINE", "1")
os.environ.setdefault("TRANSFORMERS_OFFLINE", "1")
os.environ.setdefault("TOKENIZERS_PARALLELISM", "false")
os.environ.setdefault("EGL_PLATFORM", "surfaceless")

from pathlib import Path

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

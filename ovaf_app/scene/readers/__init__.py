"""Capture readers: one module per format, each `detect(path) -> bool` and `read(path, stride, max_frames) -> Scene`.

`ingest_capture` picks the reader (auto-detection or by name) and writes the scene folder. Readers return
lazily loaded frames (zero-argument loaders), so memory stays flat however long the capture is. A new format
is one module here plus one `READERS.register` line (auto-detection tries them in registration order).
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from ...errors import InputError
from ...registry import Registry
from ..fusion import FusionConfig
from ..model import Scene

READERS: Registry = Registry("capture format")
READERS.register("record3d", f"{__name__}.record3d:", "Record3D .r3d export (iPad/iPhone LiDAR) or its folder")
READERS.register("scannet", f"{__name__}.scannet:", "ScanNet exported frames (color/, depth/, pose/, intrinsic/)")
READERS.register("sevenscenes", f"{__name__}.sevenscenes:", "7-Scenes / TUM-style frame folders")
READERS.register("scenefun3d", f"{__name__}.scenefun3d:", "a SceneFun3D visit in the toolkit's asset layout")


@dataclass(frozen=True)
class ReaderConfig:
    """Which capture frames are read (the `[ingest]` table of an ovaf TOML file)."""

    format: str = "auto"
    """Capture format (a READERS name), or "auto" to detect it."""
    stride: int = 1
    """Use every N-th frame."""
    max_frames: int | None = None
    """Read at most this many frames (after the stride)."""

    def __post_init__(self) -> None:
        if self.format != "auto" and self.format not in READERS:
            raise ValueError(f"unknown capture format {self.format!r} (expected auto or one of: {', '.join(READERS)})")
        if int(self.stride) < 1 or (self.max_frames is not None and int(self.max_frames) < 1):
            raise ValueError("stride and max_frames must be >= 1")


def _reader(name: str):
    if name not in READERS:
        raise InputError(name, f"unknown capture format (expected one of: {', '.join(READERS)})")
    return READERS.get(name)


def detect_format(src: Path) -> str:
    src = Path(src)
    if not src.exists():
        raise InputError(src, "no such file or folder")
    if src.is_dir() and not any(src.iterdir()):
        raise InputError(src, "empty folder")
    for name in READERS:
        if _reader(name).detect(src):
            return name
    raise InputError(src, f"unrecognised capture format (expected one of: {', '.join(READERS)})")


def open_capture(src: Path, fmt: str = "auto", stride: int = 1, max_frames: int | None = None) -> Scene:
    src = Path(src)
    name = detect_format(src) if fmt == "auto" else fmt
    if not src.exists():
        raise InputError(src, "no such file or folder")
    return _reader(name).read(src, stride=stride, max_frames=max_frames)


def ingest_capture(src: Path, out: Path, fmt: str = "auto", fusion: FusionConfig | None = None, stride: int = 1,
                   max_frames: int | None = None, progress: bool = False, overwrite: bool = True) -> Path:
    """Read a capture and write its scene folder atomically (nothing is left at `out` on failure)."""
    from ..store import write_scene

    scene = open_capture(src, fmt, stride, max_frames)
    if not progress:
        return write_scene(scene, out, fusion, overwrite=overwrite)
    from tqdm import tqdm

    with tqdm(total=len(scene), desc=f"ingest {scene.name}", unit="frame", disable=None) as bar:
        return write_scene(scene, out, fusion, on_frame=lambda _i: bar.update(1), overwrite=overwrite)

"""The synthetic capture shared by every generator: render each pose, add capture noise, keep the exact
ground-truth masks, and fuse the noisy frames into the scene's cloud."""
from __future__ import annotations

from typing import Callable

import cv2
import numpy as np
from tqdm import tqdm

from ...errors import OvafError
from ..fusion import FusionConfig, fuse_frames
from ..model import Frame, Intrinsics, PointCloud
from .noise import CaptureNoise, noisy_colour, noisy_depth

MIN_SAMPLES = 6  # at 640x480: fused voxels supported by fewer depth pixels are outliers (flying pixels, noise)


def png(img: np.ndarray) -> bytes:
    ok, buf = cv2.imencode(".png", img, [cv2.IMWRITE_PNG_COMPRESSION, 1])
    if not ok:
        raise OvafError("could not encode a ground-truth mask")
    return buf.tobytes()


def render_frames(renderer, true_poses: np.ndarray, poses: np.ndarray, K: Intrinsics, rng: np.random.Generator,
                  noise: CaptureNoise, desc: str, progress: bool,
                  before_render: Callable[[int], None] | None = None) -> tuple[list, dict[str, bytes]]:
    """Frame loaders (noisy colour and depth rendered at `true_poses`, stored with the drifted `poses`) and the
    ground-truth masks gt/NNNNNN.{part,instance}.png. `before_render(i)` may set up the renderer (lights)."""
    colour: list[np.ndarray] = []
    depth_mm: list[np.ndarray] = []
    extra: dict[str, bytes] = {}
    for i in tqdm(range(len(true_poses)), desc=desc, unit="frame", disable=None if progress else True):
        if before_render is not None:
            before_render(i)
        r = renderer.render(true_poses[i], K)
        depth_mm.append(noisy_depth(r, rng, noise))
        colour.append(noisy_colour(r, rng, noise))
        extra[f"gt/{i:06d}.part.png"] = png((r.part + 1).astype(np.uint16))
        extra[f"gt/{i:06d}.instance.png"] = png((r.instance + 1).astype(np.uint16))

    def frame(i: int) -> Frame:
        return Frame(i, colour[i], depth_mm[i].astype(np.float32) / 1000.0, poses[i], K, K, name=f"{i:06d}")

    return [lambda i=i: frame(i) for i in range(len(true_poses))], extra


def fuse_capture(loaders: list, fusion: FusionConfig, width: int, height: int, what: str) -> PointCloud:
    """The fused cloud of the frames; the outlier threshold is in depth pixels, so it scales with the image size
    (same pixels per voxel)."""
    min_count = max(1, int(round(MIN_SAMPLES * width * height / (640 * 480))))
    cloud = fuse_frames((f() for f in loaders), fusion, min_count=min_count)
    if len(cloud) == 0:
        raise OvafError(f"{what}: no valid depth (frames too small?)")
    return cloud

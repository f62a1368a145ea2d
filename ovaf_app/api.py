"""ovaf from Python: the CLI's stages as functions, for operators' own scripts and robot code.

    from ovaf_app import api

    scene = api.synthetic("kitchen", "scenes/kitchen")          # or api.ingest("capture.r3d", "scenes/mine")
    field = api.train(scene, "fields/kitchen.ovaf")              # or api.load_field(scene, "fields/kitchen.ovaf")
    answers = field.ask("take out some food from the refrigerator", "give me the sharp object")
    for answer in answers:
        best = answer.targets[0]                                 # best first; pose: 4x4 gripper-to-world, metres
        print(answer.query, best.affordance, best.position, best.width)
    api.export(field, answers, "out", targets=True, ply=True)    # the files `ovaf query` writes

Every function takes and returns the same objects the commands use (SceneStore, QueryResult, GraspTarget;
ovaf_app/query/result.py documents their fields and units); errors are OvafError / InputError with the
CLI's one-line messages. Configuration: the same project TOML files as the CLI (ovaf_app/config.py).
"""
from __future__ import annotations

from pathlib import Path
from typing import Callable, Sequence

from .errors import OvafError
from .query.config import QueryConfig
from .query.result import GraspTarget, QueryResult, Region
from .scene.store import SceneStore

__all__ = ["open_scene", "ingest", "synthetic", "label", "train", "load_field", "Field", "export",
           "QueryConfig", "QueryResult", "Region", "GraspTarget", "SceneStore"]


def open_scene(path: str | Path) -> SceneStore:
    """A scene folder written by `ovaf ingest` (or `ingest`/`synthetic` here)."""
    return SceneStore(path)


def ingest(src: str | Path, out: str | Path, config: str | Path | None = None, force: bool = False) -> SceneStore:
    """Read a capture (Record3D, ScanNet, 7-Scenes, SceneFun3D; format detected or [ingest] format) and fuse it
    into the scene folder `out`, with a project file's [ingest] and [fusion] tables when given."""
    from .config import ProjectConfig
    from .scene.readers import ingest_capture

    project = ProjectConfig.load(config) if config else ProjectConfig.from_mapping({})
    reader = project.reader()
    ingest_capture(Path(src), Path(out), fmt=reader.format, fusion=project.fusion(), stride=reader.stride,
                   max_frames=reader.max_frames, overwrite=force)
    return SceneStore(out)


def synthetic(kind: str, out: str | Path, seed: int = 0, force: bool = False) -> SceneStore:
    """A synthetic scene with exact ground truth: "kitchen", "lab" or "home" (see `ovaf ingest --synthetic`)."""
    from .scene.synthetic import KINDS, generate_scene

    if kind not in KINDS:
        raise OvafError(f"unknown synthetic family {kind!r} (expected one of: {', '.join(KINDS)})")
    generate_scene(kind, Path(out), seed=seed, overwrite=force, progress=False)
    return SceneStore(out)


def label(scene: SceneStore, labeler: str | None = None, config: str | Path | None = None,
          noise: float | None = None, progress: bool = False):
    """Label the scene's frames (cached under SCENE/cache) and record the request, as `ovaf label` does;
    returns the LabelSet."""
    from .perception.pipeline import ensure_labels, label_request, save_label_settings

    request = label_request(scene, config, labeler, noise)
    labels = ensure_labels(scene, **request, progress=progress)
    save_label_settings(scene, **request)
    return labels


def train(scene: SceneStore, out: str | Path, config: str | Path | None = None, preset: str | None = None,
          labeler: str | None = None, device: str = "auto", progress: bool = False, force: bool = False) -> "Field":
    """Label (as the last `label`, or the project file's [label]) and train the scene's field into `out` (.ovaf,
    with its feature cache and FIELD.config.toml beside it), as `ovaf train` does; returns the loaded Field."""
    from .field.config import FieldConfig

    cfg = FieldConfig.from_file(config, preset) if config else FieldConfig.from_preset(preset or "default")
    train_scene(scene, out, cfg, config, labeler, device=device, progress=progress, force=force)
    return Field(scene, out)


def train_scene(scene: SceneStore, out: str | Path, cfg, config: str | Path | None = None,
                labeler: str | None = None, keyframes: str | None = None, device: str = "auto",
                progress: bool = False, force: bool = False, resume: bool = False,
                before_training: Callable[[], None] | None = None) -> Path:
    """The training stage behind `ovaf train` and `train`: check every output before any work (the field, its
    feature cache, checkpoint and FIELD.config.toml: writable, apart from the inputs), label the scene as
    `training_label_request` says, and train the field with FieldConfig `cfg`; `before_training()` runs between
    labelling and training. Returns `out`."""
    from .config import field_config_toml, is_project_file, query_config_for, saved_config_path
    from .field.features import features_path_for
    from .field.io import checkpoint_path
    from .field.train import train_field
    from .io_checks import check_apart, check_writable
    from .perception.pipeline import ensure_labels, training_label_request

    out = Path(out)
    if out.suffix != ".ovaf":
        raise OvafError(f"{out}: field files end in .ovaf")
    # An existing field is replaced only on request; resuming an interrupted retrain of it is that request.
    ckpt, feats, saved = checkpoint_path(out), features_path_for(out), saved_config_path(out)
    check_writable(out, force or (resume and ckpt.is_file()))
    for extra in (feats, ckpt, saved):
        check_writable(extra, True)  # written beside the field: no FIFO, device or folder there
    check_apart([out, feats, ckpt, saved], [scene.path, config])
    request = training_label_request(scene, config, labeler, keyframes)
    labels = ensure_labels(scene, **request, progress=progress)
    query = query_config_for(None, config) if config and is_project_file(config) else QueryConfig()
    if before_training is not None:
        before_training()
    train_field(scene, labels, out, cfg, device=device, progress=progress, resume=resume,
                saved_config=field_config_toml(scene, labels, request, cfg, query, out))
    return out


def load_field(scene: SceneStore, path: str | Path, config: QueryConfig | str | Path | None = None) -> "Field":
    """A trained field of `scene`, ready to answer (`config`: a QueryConfig or a project file; default the
    [query] table saved beside the field)."""
    return Field(scene, path, config)


class Field:
    """A scene's trained field with its query engine loaded (the load-time blending is done once)."""

    def __init__(self, scene: SceneStore, path: str | Path, config: QueryConfig | str | Path | None = None):
        from .config import query_config_for
        from .query.engine import QueryEngine

        self.scene, self.path = scene, Path(path)
        if not isinstance(config, QueryConfig):
            config = query_config_for(self.path, config)
        self.engine = QueryEngine(scene, self.path, config)

    def ask(self, *instructions: str, threshold: float | None = None, top_k: int | None = None) -> list[QueryResult]:
        """Answer each instruction: per-point scores, the selected points, regions best first, each with a grasp
        target. `threshold` (manual similarity threshold) or `top_k` (the k best points) replace the automatic
        histogram threshold."""
        if len(instructions) == 1 and not isinstance(instructions[0], str):
            instructions = tuple(instructions[0])  # a list of instructions
        return self.engine.run(list(instructions), threshold=threshold, top_k=top_k)


def export(field: Field, results: Sequence[QueryResult], out_dir: str | Path, json: bool = True,
           targets: bool = True, ply: bool = False, glb: bool = False, ros2_bag: bool = False,
           frame_id: str = "world", force: bool = False) -> list[Path]:
    """Write the answers as `ovaf query` does, into `out_dir`: results.json (indices into cloud.ply),
    targets.json (poses, axis convention), per query a PLY (answer.ply, or answer-NN-<words>.ply with several,
    each with its .region.ply) and a glTF scene (answer*.glb), and a ROS 2 bag folder (ros2_bag/). Each file
    appears whole or not at all. Returns the paths written."""
    from .query import export as ex

    out, store, results = Path(out_dir), field.scene, list(results)
    out.mkdir(parents=True, exist_ok=True)
    written: list[Path] = []
    if json:
        written.append(ex.write_results_json(out / "results.json", results, force=force))
    if targets:
        written.append(ex.write_targets_json(out / "targets.json", results, store, force=force))
    for i, res in enumerate(results):
        if ply:
            p = ex.per_query_path(out / "answer.ply", i, res.query, len(results))
            written += [ex.write_region_ply(p, store, res, force=force),
                        ex.write_region_only_ply(ex.region_only_path(p), store, res, force=force)]
        if glb:
            from .query.gltf import write_glb

            written.append(write_glb(ex.per_query_path(out / "answer.glb", i, res.query, len(results)), store, res,
                                     force=force))
    if ros2_bag:
        from .query.ros2 import write_ros2_bag

        written.append(write_ros2_bag(out / "ros2_bag", store, results, frame_id=frame_id, force=force))
    return written

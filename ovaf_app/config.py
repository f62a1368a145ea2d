"""The project configuration: one TOML file with a table per stage, each read into that stage's typed config.

    [ingest]            ReaderConfig (scene/readers): stride, max_frames, format
    [fusion]            FusionConfig (scene/fusion.py): voxel, depth range, normals ...
    [label]             the labelling request: labeler, noise, keyframes, and settings shared by labellers
                        (text_encoder, knowledge, stride, max_frames, build ...)
    [label.annotations] AnnotationLabelerConfig (perception/annotations_config.py)
    [label.models]      ModelLabelerConfig (perception/models_config.py)
    [field]             FieldConfig (field/config.py; "preset" picks the base)
    [query]             QueryConfig (query/config.py; [query.threshold] for the histogram rule)

Every stage's `--config FILE` takes this file and reads its own table; a file without any of these tables
is the stage's own settings (the older one-stage files). `train` saves the configuration that produced a
field beside it (FIELD.config.toml: its [label], [field] and [query] tables), and `query`, `eval`, `render`
and `gui` read that file's [query] table when they are given no --config.
"""
from __future__ import annotations

import json
import math
from dataclasses import dataclass, fields
from pathlib import Path
from typing import Any, Mapping

from .errors import InputError
from .io_read import read_config_file

SECTIONS = ("ingest", "fusion", "label", "field", "query")
LABEL_KEYS = ("labeler", "noise", "keyframes")  # the request; everything else in [label] is labeller settings


def is_project(data: Mapping[str, Any]) -> bool:
    """Whether a config mapping is a project file (has at least one stage table)."""
    return any(isinstance(data.get(s), dict) for s in SECTIONS)


def is_project_file(path: str | Path) -> bool:
    return is_project(read_config_file(path, "config"))


@dataclass(frozen=True)
class ProjectConfig:
    """A project file's stage tables (missing tables are empty: every stage has its defaults)."""

    source: str
    tables: dict

    @staticmethod
    def load(path: str | Path) -> "ProjectConfig":
        data = read_config_file(path, "config")
        if not any(isinstance(v, dict) for v in data.values()):
            raise InputError(path, f"not an ovaf project file (expected tables: {', '.join(SECTIONS)})")
        project = ProjectConfig.from_mapping(data, str(path))
        project.validate()
        return project

    def validate(self) -> None:
        """Read every table into its typed config, so a mistake anywhere in the file is one line before any
        stage runs (whichever stage reads the file)."""
        from .errors import OvafError
        from .perception.annotations_config import AnnotationLabelerConfig
        from .perception.build import BuildConfig
        from .perception.models_config import ModelLabelerConfig

        self.fusion(), self.reader(), self.field(), self.query()
        for name, kind in (("annotations", AnnotationLabelerConfig), ("models", ModelLabelerConfig)):
            settings = self.labeler_settings(name)
            try:
                kind.from_mapping(settings)
            except OvafError as exc:
                raise InputError(self.source, f"[label.{name}]: {exc}") from None
            try:
                BuildConfig.from_dict(settings.get("build"))
            except OvafError as exc:
                raise InputError(self.source, f"[label.build]: {exc}") from None

    @staticmethod
    def from_mapping(data: Mapping[str, Any], source: str = "config") -> "ProjectConfig":
        unknown = sorted(k for k in data if k not in SECTIONS)
        if unknown:
            raise InputError(source, f"unknown tables {unknown} (known: {', '.join(SECTIONS)})")
        for k, v in data.items():
            if not isinstance(v, dict):
                raise InputError(source, f"[{k}] must be a table")
        return ProjectConfig(source, {k: dict(data.get(k) or {}) for k in SECTIONS})

    # --- per stage ------------------------------------------------------------------------------
    def fusion(self):
        from .scene.fusion import FusionConfig

        return _typed(FusionConfig, self.tables["fusion"], self.source, "fusion")

    def reader(self):
        from .scene.readers import ReaderConfig

        return _typed(ReaderConfig, self.tables["ingest"], self.source, "ingest")

    def label_request(self) -> dict[str, Any]:
        """{"labeler", "noise", "keyframes"} of [label] (None where the file says nothing)."""
        t = self.tables["label"]
        return {k: t.get(k) for k in LABEL_KEYS}

    def labeler_settings(self, labeler: str) -> dict[str, Any]:
        """The settings a labeller gets: [label]'s shared keys, then its own [label.<labeler>] table."""
        t = self.tables["label"]
        shared = {k: v for k, v in t.items() if k not in LABEL_KEYS and not (k in _labeler_names() and isinstance(v, dict))}
        own = t.get(labeler) if isinstance(t.get(labeler), dict) else {}
        return {**shared, **own}

    def field(self, preset: str | None = None):
        from .field.config import FieldConfig

        return FieldConfig.from_dict(self.tables["field"], self.source, preset)

    def query(self):
        from .query.config import QueryConfig
        from .errors import OvafError

        try:
            return QueryConfig.from_mapping(self.tables["query"])
        except OvafError as exc:
            raise InputError(self.source, str(exc)) from None


def _labeler_names() -> tuple[str, ...]:
    from .perception.base import LABELERS

    return LABELERS.names()


def _typed(kind, table: Mapping[str, Any], source: str, section: str):
    known = {f.name for f in fields(kind)}
    unknown = sorted(set(table) - known)
    if unknown:
        raise InputError(source, f"[{section}]: unknown keys {unknown} (known: {', '.join(sorted(known))})")
    try:
        return kind(**table)
    except (TypeError, ValueError) as exc:
        raise InputError(source, f"[{section}]: {exc}") from None


def query_config_for(field_path: str | Path | None, config: str | Path | None = None):
    """The QueryConfig a command answers with: `--config FILE`'s [query] table, else the one saved beside the
    field (FIELD.config.toml), else the defaults."""
    from .query.config import QueryConfig

    if config:
        return ProjectConfig.load(config).query()
    if field_path is not None:
        saved = saved_config_path(field_path)
        if saved.is_file():
            return ProjectConfig.load(saved).query()
    return QueryConfig()


def saved_config_path(field_path: str | Path) -> Path:
    """FIELD.config.toml beside FIELD.ovaf."""
    p = Path(field_path)
    return p.with_name(p.stem + ".config.toml")


def field_config_toml(store, labels, request: Mapping[str, Any], field, query, out: str | Path) -> str:
    """FIELD.config.toml: the [label] request that made the field's labels (as the labels record it), its
    [field] settings and the [query] table its queries answer with; `ovaf train SCENE --config` it to
    reproduce the field."""
    name = str(labels.meta.get("labeler") or request["labeler"])
    label = {"labeler": name, "noise": request.get("noise"), "keyframes": request.get("keyframes"),
             name: dict(request.get("config") or {})}
    return to_toml({"label": label, "field": field.to_dict(), "query": query.to_dict()},
                   header=f"The configuration that produced {Path(out).name} (scene {store.name}, fingerprint "
                          f"{store.fingerprint}).\nQueries of this field read its [query] table.")


# --- writing --------------------------------------------------------------------------------------
def to_toml(tables: Mapping[str, Mapping[str, Any]], header: str = "") -> str:
    """TOML text of `{table: {key: value}}`; nested mappings become sub-tables ([label.models],
    [query.threshold]); None values are left out (TOML has no null)."""
    lines = [f"# {line}" for line in header.splitlines()] + ([""] if header else [])

    def emit(name: str, table: Mapping[str, Any]) -> None:
        scalars = {k: v for k, v in table.items() if not isinstance(v, Mapping) and v is not None}
        subs = {k: v for k, v in table.items() if isinstance(v, Mapping)}
        lines.append(f"[{name}]")
        lines.extend(f"{_key(k)} = {_value(v)}" for k, v in scalars.items())
        lines.append("")
        for k, v in subs.items():
            emit(f"{name}.{_key(k)}", v)

    for name, table in tables.items():
        emit(_key(name), table)
    return "\n".join(lines).rstrip() + "\n"


def _key(k: str) -> str:
    return k if k.replace("_", "").replace("-", "").isalnum() else json.dumps(str(k))


def _value(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        if not math.isfinite(v):
            return "nan" if math.isnan(v) else ("inf" if v > 0 else "-inf")
        return repr(v)
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(_value(x) for x in v if x is not None) + "]"
    if isinstance(v, Mapping):  # inside a list: an inline table
        return "{" + ", ".join(f"{_key(k)} = {_value(x)}" for k, x in v.items() if x is not None) + "}"
    return json.dumps(str(v))  # TOML basic strings share JSON's escapes

"""Atomic file and folder writes: nothing half-written is ever left at the target path."""
from __future__ import annotations

import contextlib
import json
import os
import shutil
import tempfile
from pathlib import Path
from typing import Any, Iterator

from .errors import InputError, OvafError


def check_writable(path: str | Path, force: bool) -> Path:
    """Refuse to overwrite an existing file unless `force`, and a place nothing can be written (before any work)."""
    p = Path(path)
    if p.exists() and not force:
        raise OvafError(f"{p}: already exists (use --force to overwrite)")
    if p.is_dir():
        raise InputError(p, "is a folder, not a file")
    check_can_create(p)
    return p


def check_can_create(path: str | Path) -> Path:
    """Fail early, with one line naming `path`, where it could not be created: the nearest existing folder on its way
    must take a new file (probed with a temp file that is removed at once; missing folders are made later)."""
    p = Path(path)
    anc = p.parent
    while not anc.exists() and anc != anc.parent:
        anc = anc.parent
    if not anc.is_dir():
        raise InputError(p, f"cannot be created: {anc} is not a folder")
    try:
        with tempfile.TemporaryFile(dir=anc, prefix=".ovaf-probe-"):
            pass
    except OSError as exc:
        raise InputError(p, f"cannot be created in {anc} ({exc.strerror or exc})") from None
    return p


def _unwritable(target: Path, exc: OSError) -> OSError:
    """The OSError of a failed write, naming the target rather than its temp path (callers that write caches
    best-effort still catch OSError; the CLI prints it as one line)."""
    return type(exc)(exc.errno, f"cannot write ({exc.strerror or exc})", str(target))


@contextlib.contextmanager
def atomic_path(path: str | Path) -> Iterator[Path]:
    """Yield a temp path beside `path`; rename it onto `path` only if the block succeeds."""
    target = Path(path)
    try:
        target.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(prefix=f".{target.name}.", suffix=".tmp" + target.suffix, dir=target.parent)
    except OSError as exc:
        raise _unwritable(target, exc) from None
    os.close(fd)
    tmp_path = Path(tmp)
    try:
        yield tmp_path
        try:
            os.chmod(tmp_path, 0o666 & ~_umask())  # mkstemp makes 0600; results should have normal permissions
            os.replace(tmp_path, target)
        except OSError as exc:
            raise _unwritable(target, exc) from None
    finally:
        if tmp_path.exists():
            tmp_path.unlink()


@contextlib.contextmanager
def atomic_dir(path: str | Path, overwrite: bool = True) -> Iterator[Path]:
    """Yield a temp folder beside `path`; it replaces `path` only if the block succeeds."""
    target = Path(path)
    try:
        target.parent.mkdir(parents=True, exist_ok=True)
        tmp = Path(tempfile.mkdtemp(prefix=f".{target.name}.", suffix=".tmp", dir=target.parent))
    except OSError as exc:
        raise _unwritable(target, exc) from None
    try:
        yield tmp
        if target.exists():
            if not overwrite:
                raise OvafError(f"{target}: already exists (use --force to overwrite)")
            old = target.with_name(f".{target.name}.old")
            shutil.rmtree(old, ignore_errors=True)
            os.replace(target, old)
            os.replace(tmp, target)
            shutil.rmtree(old, ignore_errors=True)
        else:
            os.replace(tmp, target)
    finally:
        if tmp.exists():
            shutil.rmtree(tmp, ignore_errors=True)


def mark_used(path: Path) -> None:
    """Best effort: stamp a cache entry as just used (its mtime), so `prune_cache` keeps it longest."""
    try:
        os.utime(path)
    except OSError:
        pass


def prune_cache(folder: Path, pattern: str, keep: int) -> list[Path]:
    """Best effort: remove all but the `keep` most recently used files matching `pattern` in `folder` (cache
    entries of other keys: older configs, noise levels, formats); returns what was removed."""
    try:
        entries = sorted(folder.glob(pattern), key=lambda f: f.stat().st_mtime, reverse=True)
    except OSError:
        return []
    removed = []
    for old in entries[keep:]:
        try:
            old.unlink()
            removed.append(old)
        except OSError:
            pass
    return removed


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


def write_json(path: str | Path, obj: Any, indent: int | None = 2) -> None:
    """Write JSON atomically."""
    with atomic_path(path) as tmp:
        tmp.write_text(json.dumps(obj, indent=indent))


def read_json(path: str | Path) -> Any:
    """Read JSON, turning any failure into a one-line InputError."""
    p = Path(path)
    try:
        return json.loads(p.read_text())
    except FileNotFoundError:
        raise InputError(p, "file not found") from None
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise InputError(p, f"not valid JSON ({exc})") from None


def read_config_file(path: str | Path, what: str = "config") -> dict[str, Any]:
    """A JSON or TOML (by suffix) object of settings; any failure is a one-line InputError naming the file."""
    import tomllib

    p = Path(path)
    toml = p.suffix.lower() == ".toml"
    try:
        text = p.read_text()
    except OSError as exc:
        raise InputError(p, f"cannot read {what} ({exc.strerror or exc})") from None
    try:
        data = tomllib.loads(text) if toml else json.loads(text)
    except (tomllib.TOMLDecodeError, json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise InputError(p, f"not valid {'TOML' if toml else 'JSON'} ({exc})") from None
    if not isinstance(data, dict):
        raise InputError(p, f"{what} must be an object of settings")
    return data

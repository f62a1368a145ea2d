"""The one output writer: every file or folder a command writes goes through here.

Rules (docs/ARCHITECTURE.md, "Outputs and faults"):
- Checked before any work (io_checks.py: `check_writable`, `check_output_folder`, `check_apart`): the final name
  fits the file system (length, an existing folder on its way that takes new files); an existing target that is
  not a regular file (FIFO, device, socket, folder) is refused even with --force; an existing file needs --force;
  no output equals, contains or lies inside an input of the same command.
- Written to a staging name beside the final path, unique per process and call (`.NAME.PID-RANDOM.part.SUFFIX`),
  then renamed onto it: the target holds either its old content or the whole new one, never a mixture.
- Concurrent writers of one path: with --force (or for caches) the last rename wins, whole; without --force the
  rename is a hard link that fails when the target appeared meanwhile, so the later writer fails with one line
  and the earlier one's output stays.
- SIGINT, SIGTERM and SIGHUP (handlers installed by the CLI) raise `Interrupted`, which unwinds every writer's
  cleanup; a signal that arrives while outputs are being renamed into place waits until they are all in place.
"""
from __future__ import annotations

import contextlib
import errno
import json
import os
import secrets
import shutil
import stat
from pathlib import Path
from typing import Any, Iterable, Iterator

from .errors import InputError, OvafError
from .io_checks import is_utf8, kind_of, name_max, nearest_folder, stat_or_none
from .interrupts import Interrupted, install_signal_handlers, remove_staged  # noqa: F401 (re-exported)
from .interrupts import remove_path as _remove, signals_deferred as _signals_deferred
from .interrupts import track as _track, untrack as _untrack


def staging_path(target: str | Path, tag: str = "part") -> Path:
    """A fresh name beside `target` (.NAME.PID-RANDOM.TAG.SUFFIX), unique per process and call, that fits the file
    system's name limit however long `target`'s name is (the name is shortened, never the suffix marker)."""
    target = Path(target)
    suffix = target.suffix if len(os.fsencode(target.suffix)) <= 16 else ""
    tail = os.fsencode(f".{os.getpid()}-{secrets.token_hex(4)}.{tag}{suffix}")
    head = os.fsencode("." + target.name)
    room = min(name_max(nearest_folder(target)), 255) - len(tail)
    head = head[:room].decode("utf-8", errors="ignore").encode("utf-8") if is_utf8(head) else head[:room]
    return target.with_name(os.fsdecode(head + tail))


def _unwritable(target: Path, exc: OSError) -> OSError:
    """The OSError of a failed write, naming the target rather than its temp path (callers that write caches
    best-effort still catch OSError; the CLI prints it as one line)."""
    return type(exc)(exc.errno, f"cannot write ({exc.strerror or exc})", str(target))


def _hold() -> None:
    """Fault injection for tests: $OVAF_HOLD_STAGED_S seconds with every output staged and none renamed yet
    (the moment a signal or a concurrent writer does most harm)."""
    hold = os.environ.get("OVAF_HOLD_STAGED_S")
    if hold:
        import time

        time.sleep(float(hold))


def _make_parents(folder: Path) -> list[Path]:
    """mkdir -p; returns the folders it made (deepest last) so a failed write can remove them again."""
    made = []
    q = folder
    while stat_or_none(q) is None and q != q.parent:
        made.append(q)
        q = q.parent
    folder.mkdir(parents=True, exist_ok=True)
    return made[::-1]


def _unmake(made: list[Path]) -> None:
    for d in reversed(made):
        try:
            d.rmdir()
        except OSError:
            break


def _check_target(target: Path, replace: bool) -> None:
    st = stat_or_none(target)
    if st is not None and not stat.S_ISREG(st.st_mode):
        raise InputError(target, f"is {kind_of(st.st_mode)}, not a regular file: refusing to replace it")
    if not replace and os.path.lexists(target):
        raise OvafError(f"{target}: already exists (another process wrote it meanwhile; use --force to replace it)")


def _commit(staged: Path, target: Path, replace: bool) -> None:
    if not replace:
        try:
            os.link(staged, target)  # atomic: fails if the target appeared meanwhile
        except FileExistsError:
            raise OvafError(f"{target}: already exists (another process wrote it meanwhile; use --force to "
                            "replace it)") from None
        except OSError as exc:
            if exc.errno not in (errno.EPERM, errno.EOPNOTSUPP, errno.ENOTSUP, errno.EMLINK, errno.EXDEV):
                raise _unwritable(target, exc) from None
            _check_target(target, False)  # no hard links here: check, then rename
        else:
            staged.unlink()
            return
    try:
        os.replace(staged, target)
    except OSError as exc:
        raise _unwritable(target, exc) from None


@contextlib.contextmanager
def _folders_locked(folders: Iterable[Path], wait_s: float = 5.0) -> Iterator[None]:
    """Hold an advisory lock (flock) on each folder while outputs are renamed into it, so the files of one
    process's output set (a field and its cache) are never interleaved with another's. Released on exit or death."""
    import fcntl
    import time

    fds: list[int] = []
    try:
        for d in sorted({os.path.realpath(f) for f in folders}):  # one order everywhere: no deadlock
            try:
                fd = os.open(d, os.O_RDONLY)
            except OSError:
                continue  # cannot lock here: the renames are still atomic one by one
            fds.append(fd)
            deadline = time.monotonic() + wait_s
            while True:
                try:
                    fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
                    break
                except BlockingIOError:
                    if time.monotonic() > deadline:
                        raise OvafError(f"{d}: another process keeps writing here; try again") from None
                    time.sleep(0.01)
                except OSError:
                    break
        yield
    finally:
        for fd in fds:
            os.close(fd)


@contextlib.contextmanager
def staged_outputs(finals: Iterable[str | Path], replace: bool = True, cache: bool = False) -> Iterator[list[Path]]:
    """Yield one staging path beside each final path; when the block succeeds, all are renamed into place (the
    renames are not interrupted by signals), else all are removed. `replace=False`: a target that appeared
    meanwhile is not replaced (OvafError, nothing renamed). `cache=True`: a cache entry, not a command's output
    (the tests' hold of staged outputs, $OVAF_HOLD_STAGED_S, does not apply)."""
    targets = [Path(f) for f in finals]
    staged: list[Path] = []
    made: list[Path] = []
    done = False
    try:
        with _signals_deferred():  # a staging file exists only once it is tracked for removal
            for t in targets:
                try:
                    made += _make_parents(t.parent)
                    s = staging_path(t)
                    os.close(os.open(s, os.O_CREAT | os.O_EXCL | os.O_WRONLY, 0o666))
                except OSError as exc:
                    raise _unwritable(t, exc) from None
                _track(s)
                staged.append(s)
        yield staged
        if not cache:
            _hold()
        with _signals_deferred(), _folders_locked({t.parent for t in targets}):
            for t in targets:
                _check_target(t, replace)
            for t, s in zip(targets, staged):
                _commit(s, t, replace)
                _untrack(s)
            done = True
    finally:
        for s in staged:
            _untrack(s)
            if os.path.lexists(s):
                _remove(s)
        if not done:
            _unmake(made)


@contextlib.contextmanager
def atomic_path(path: str | Path, replace: bool = True, cache: bool = False) -> Iterator[Path]:
    """Yield a staging path beside `path`; rename it onto `path` only if the block succeeds (`cache`: see
    staged_outputs)."""
    with staged_outputs([path], replace, cache) as (tmp,):
        yield tmp


@contextlib.contextmanager
def atomic_dir(path: str | Path, overwrite: bool = True) -> Iterator[Path]:
    """Yield a staging folder beside `path`; it replaces `path` (a folder) only if the block succeeds. Concurrent
    writers: the last to finish wins, whole (each moves what is there aside and renames its own in)."""
    target = Path(path)
    made: list[Path] = []
    tmp: Path | None = None
    done = False
    try:
        with _signals_deferred():  # the staging folder exists only once it is tracked for removal
            try:
                made = _make_parents(target.parent)
                tmp = staging_path(target)
                os.mkdir(tmp)
            except OSError as exc:
                tmp = None
                raise _unwritable(target, exc) from None
            _track(tmp)
        yield tmp
        _hold()
        with _signals_deferred(), _folders_locked({target.parent}):
            _commit_dir(tmp, target, overwrite)
            done = True
    finally:
        if tmp is not None:
            _untrack(tmp)
            if os.path.lexists(tmp):
                _remove(tmp)
        if not done:
            _unmake(made)


def _commit_dir(tmp: Path, target: Path, overwrite: bool) -> None:
    moved: list[Path] = []  # earlier contents moved aside, removed once the new folder is in place
    try:
        for _ in range(8):
            try:
                os.rename(tmp, target)  # works where nothing is there, or an empty folder
                break
            except OSError as exc:
                if exc.errno == errno.ENOTDIR:
                    raise InputError(target, "is not a folder: refusing to replace it") from None
                if exc.errno not in (errno.ENOTEMPTY, errno.EEXIST):
                    raise _unwritable(target, exc) from None
            if not overwrite:
                raise OvafError(f"{target}: already exists (use --force to replace it)")
            old = staging_path(target, "old")
            try:
                os.rename(target, old)
            except FileNotFoundError:
                continue
            except OSError as exc:
                raise _unwritable(target, exc) from None
            moved.append(old)
        else:
            raise OvafError(f"{target}: other processes keep replacing it; try again")
    except BaseException:
        if moved and not os.path.lexists(target):  # put the last content back rather than leave nothing
            with contextlib.suppress(OSError):
                os.rename(moved.pop(), target)
        raise
    finally:
        for old in moved:
            shutil.rmtree(old, ignore_errors=True)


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


def write_json(path: str | Path, obj: Any, indent: int | None = 2, replace: bool = True) -> None:
    """Write JSON atomically."""
    with atomic_path(path, replace) as tmp:
        tmp.write_text(json.dumps(obj, indent=indent))

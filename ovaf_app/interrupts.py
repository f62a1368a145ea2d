"""Signals and staged outputs: SIGINT, SIGTERM and SIGHUP become `Interrupted` (a KeyboardInterrupt), so every
writer's cleanup runs as the stack unwinds; staged files a process still holds are tracked for a last sweep.
"""
from __future__ import annotations

import contextlib
import os
import shutil
import signal
import threading
from pathlib import Path
from typing import Iterator

SIGNALS = tuple(getattr(signal, n) for n in ("SIGINT", "SIGTERM", "SIGHUP") if hasattr(signal, n))
_live: set[Path] = set()            # staged files and folders of this process not yet renamed or removed
_live_lock = threading.Lock()
_defer = 0                          # > 0 while outputs are renamed into place: signals wait
_pending: int | None = None         # a signal that arrived meanwhile
_interrupted = False


class Interrupted(KeyboardInterrupt):
    """SIGINT, SIGTERM or SIGHUP; `signum` says which (exit status 128 + signum)."""

    def __init__(self, signum: int):
        self.signum = signum
        super().__init__(signal.Signals(signum).name)


def _on_signal(signum: int, _frame) -> None:
    global _pending, _interrupted
    if _defer > 0:
        _pending = _pending or signum
        return
    if _interrupted:  # a second signal while unwinding: sweep the staged files and leave at once
        remove_staged()
        os._exit(128 + signum)
    _interrupted = True
    raise Interrupted(signum)


def install_signal_handlers():
    """Route SIGINT/SIGTERM/SIGHUP to `Interrupted` (main thread only); returns a function restoring the old
    handlers. Called once per command by the CLI."""
    global _interrupted, _pending
    if threading.current_thread() is not threading.main_thread():
        return lambda: None
    _interrupted, _pending = False, None
    old = {s: signal.signal(s, _on_signal) for s in SIGNALS}

    def restore() -> None:
        for s, h in old.items():
            signal.signal(s, h if h is not None else signal.SIG_DFL)

    return restore


@contextlib.contextmanager
def signals_deferred() -> Iterator[None]:
    """Signals wait until the block ends (renames that must all happen, or none)."""
    global _defer, _pending
    _defer += 1
    try:
        yield
    finally:
        _defer -= 1
        if _defer == 0 and _pending is not None:  # delivered again, to the main thread's handler
            signum, _pending = _pending, None
            signal.raise_signal(signum)


def track(path: Path) -> None:
    with _live_lock:
        _live.add(path)


def untrack(path: Path) -> None:
    with _live_lock:
        _live.discard(path)


def remove_staged() -> list[Path]:
    """Remove every staged file or folder this process still holds (the CLI calls it on any failure exit)."""
    with _live_lock:
        items = list(_live)
        _live.clear()
    for p in items:
        remove_path(p)
    return items


def remove_path(p: Path) -> None:
    try:
        if p.is_dir() and not p.is_symlink():
            shutil.rmtree(p, ignore_errors=True)
        else:
            p.unlink()
    except FileNotFoundError:
        pass
    except OSError:
        pass

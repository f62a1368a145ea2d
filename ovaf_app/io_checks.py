"""Checks made before any work: inputs exist and are files, outputs can be created and may be replaced, and no
output is, contains or lies inside an input of the same command (docs/ARCHITECTURE.md, "Outputs and faults").
Each failure is one OvafError / InputError line naming the path."""
from __future__ import annotations

import contextlib
import os
import stat
import tempfile
from pathlib import Path
from typing import Iterable

from .errors import InputError, OvafError


def name_max(folder: Path) -> int:
    try:
        return int(os.pathconf(folder, "PC_NAME_MAX"))
    except (OSError, ValueError):
        return 255


def is_utf8(b: bytes) -> bool:
    try:
        b.decode("utf-8")
        return True
    except UnicodeDecodeError:
        return False


def nearest_folder(p: Path) -> Path:
    anc = p.parent
    while stat_or_none(anc) is None and anc != anc.parent:  # (Path.exists raises on a name that is too long)
        anc = anc.parent
    return anc


def kind_of(mode: int) -> str:
    if stat.S_ISDIR(mode):
        return "a folder"
    if stat.S_ISFIFO(mode):
        return "a FIFO (named pipe)"
    if stat.S_ISCHR(mode) or stat.S_ISBLK(mode):
        return "a device"
    if stat.S_ISSOCK(mode):
        return "a socket"
    return "not a regular file"


def stat_or_none(p: Path) -> os.stat_result | None:
    try:
        return os.stat(p)  # follows links: a link to a device is a device
    except OSError:  # missing, a dangling link, a name the system refuses: check_name says which
        return None


def check_input_file(path: str | Path, what: str = "file") -> Path:
    """An input that is a readable regular file (a FIFO would block a reader for ever, a device never end)."""
    p = Path(path)
    st = stat_or_none(p)
    if st is None:
        raise InputError(p, f"{what} not found")
    if not stat.S_ISREG(st.st_mode):
        raise InputError(p, f"is {kind_of(st.st_mode)}, not a regular {what}")
    return p


def check_name(path: str | Path) -> Path:
    """Fail early, with one line naming `path`, where it could not be created: every missing name on its way must
    fit the file system, and the nearest existing folder must take a new file (probed with a temp file that is
    removed at once; missing folders are made when the output is written)."""
    p = Path(path)
    if p.name in ("", ".", ".."):
        raise InputError(p, "is not a file name")
    if len(os.fsencode(os.path.abspath(p))) >= 4096:
        raise InputError(p, "path is too long (at most 4095 bytes)")
    anc = nearest_folder(p)
    st = stat_or_none(anc)
    if st is None or not stat.S_ISDIR(st.st_mode):
        raise InputError(p, f"cannot be created: {anc} is not a folder")
    limit = name_max(anc)
    q = p
    while q != anc and q != q.parent:
        n = len(os.fsencode(q.name))
        if n > limit:
            raise InputError(p, f"name {q.name[:40]}... is {n} bytes long; the file system allows {limit}")
        q = q.parent
    try:
        with tempfile.TemporaryFile(dir=anc, prefix=".ovaf-probe-"):
            pass
    except OSError as exc:
        raise InputError(p, f"cannot be created in {anc} ({exc.strerror or exc})") from None
    return p


def check_writable(path: str | Path, force: bool) -> Path:
    """Before any work: an output file that may be written. An existing regular file needs `force`; anything
    else there (folder, FIFO, device, socket) is refused even with it."""
    p = Path(path)
    st = stat_or_none(p)
    if st is not None:
        if not stat.S_ISREG(st.st_mode):
            raise InputError(p, f"is {kind_of(st.st_mode)}, not a regular file: refusing to replace it")
        if not force:
            raise OvafError(f"{p}: already exists (use --force to overwrite)")
    check_name(p)
    return p


def check_output_folder(path: str | Path, force: bool, marker: str | None = None) -> Path:
    """Before any work: an output folder that may be written. An existing non-empty folder needs `force` and,
    with `marker`, must hold that file (so --force replaces only what this program wrote); anything else
    there is refused."""
    p = Path(path)
    st = stat_or_none(p)
    if st is not None:
        if not stat.S_ISDIR(st.st_mode):
            raise InputError(p, f"is {'a file' if stat.S_ISREG(st.st_mode) else kind_of(st.st_mode)}, not a folder: "
                                "refusing to replace it")
        if any(p.iterdir()):
            if not force:
                raise OvafError(f"{p}: already exists (use --force to replace it)")
            if marker and not (p / marker).is_file():
                raise InputError(p, f"is a folder without {marker}: refusing to replace it, even with --force")
    check_name(p)
    return p


def check_apart(outputs: Iterable[str | Path | None], inputs: Iterable[str | Path | None]) -> None:
    """Refuse (before anything is touched) an output that is, contains or lies inside an input."""
    ins = [(i, Path(os.path.realpath(i))) for i in inputs if i is not None and str(i) != ""]
    for o in outputs:
        if o is None or str(o) == "":
            continue
        ro = Path(os.path.realpath(o))
        for i, ri in ins:
            same = ro == ri
            if not same and ro.exists() and ri.exists():
                with contextlib.suppress(OSError):
                    same = os.path.samefile(ro, ri)  # a hard link to the input
            if same:
                how = "is"
            elif ri in ro.parents:
                how = "lies inside"
            elif ro in ri.parents:
                how = "contains"
            else:
                continue
            raise InputError(o, f"{how} the input {i}: inputs are never written (choose another output)")

"""Compiled CPU kernels shared by the stages (csrc/: the field's hash grid, attention mixing and InfoNCE; the scene's
segment graph; the query's scoring pass): build once, load, or fall back.

`kernels()` returns the loaded extension module, or None when it cannot be used (no C++ compiler, a
failed build, or OVAF_NATIVE=0); callers then use the reference paths (field/hashgrid.py, attention.py, losses.py,
scene/segments.py, query/engine.py and threshold.py), which compute the same values and stay what the tests compare
the kernels against. The
build goes through torch.utils.cpp_extension (ninja + the system C++ compiler, OpenMP) into
~/.cache/ovaf/native ($OVAF_NATIVE_DIR), in a folder keyed by the sources, flags, torch and Python versions,
and the CPU (the build is tuned with -march=native), so it happens once per machine (about a minute; `make
setup` does it).
"""
from __future__ import annotations

import hashlib
import os
import sys
import warnings
from pathlib import Path
from types import ModuleType

SOURCES = [Path(__file__).with_name("csrc") / f for f in (
    "hashgrid.cpp", "attention.cpp", "losses.cpp", "scores.cpp", "segments.cpp")]
NAME = "ovaf_kernels"
CFLAGS = ["-O3", "-fopenmp", "-fno-math-errno", "-fno-trapping-math"]
# Built on the machine that runs them, so tuned for its CPU (AVX2/AVX-512 loops); the portable flags are the
# fallback when the compiler rejects -march=native.
NATIVE_ARCH = ["-march=native"]
_STATE: dict[str, object] = {}


def enabled() -> bool:
    return os.environ.get("OVAF_NATIVE", "1").strip().lower() not in ("0", "false", "no", "off")


def cpu_signature() -> bytes:
    """What -march=native depends on (a home folder shared between different machines gets one build each)."""
    import platform

    sig = platform.machine()
    try:
        for line in Path("/proc/cpuinfo").read_text(errors="replace").splitlines():
            if line.startswith(("model name", "flags", "Features", "CPU part")):
                sig += line
                if line.startswith(("flags", "Features")):
                    break
    except OSError:
        pass
    return sig.encode()


def build_dir(flags: list[str] | None = None) -> Path:
    import torch

    root = os.environ.get("OVAF_NATIVE_DIR")  # not $OVAF_CACHE: benches point that at fresh temp folders
    base = Path(root) if root else Path.home() / ".cache" / "ovaf" / "native"
    src = b"".join(p.read_bytes() for p in SOURCES)
    flags = CFLAGS + NATIVE_ARCH if flags is None else flags
    key = hashlib.sha256(src + " ".join(flags).encode() + torch.__version__.encode() + sys.version.encode()
                         + cpu_signature()).hexdigest()[:12]
    return base / f"kernels-{key}"


def _build(verbose: bool = False) -> ModuleType:
    """Load (or compile) the tuned build; if the compiler rejects it, the portable one."""
    try:
        return _build_with(CFLAGS + NATIVE_ARCH, verbose)
    except Exception:  # noqa: BLE001 - e.g. a compiler without -march=native: retry portable
        return _build_with(CFLAGS, verbose)


def _build_with(flags: list[str], verbose: bool) -> ModuleType:
    from torch.utils import cpp_extension

    out = _STATE["dir"] = build_dir(flags)
    built = out / f"{NAME}.so"
    if built.is_file():  # the folder is keyed by source + torch: import directly, skipping ninja (~1.5 s)
        import importlib.util

        spec = importlib.util.spec_from_file_location(NAME, built)
        if spec is not None and spec.loader is not None:
            mod = importlib.util.module_from_spec(spec)
            spec.loader.exec_module(mod)
            return mod
    out.mkdir(parents=True, exist_ok=True)
    print(f"ovaf: compiling the CPU kernels once for this machine (about a minute) into {out}",
          file=sys.stderr, flush=True)
    return cpp_extension.load(name=NAME, sources=[str(p) for p in SOURCES], build_directory=str(out),
                              extra_cflags=flags, extra_ldflags=["-fopenmp"], verbose=verbose)


def kernels(verbose: bool = False) -> ModuleType | None:
    """The compiled kernels (built on first use), or None (then a one-time warning says why)."""
    if not enabled():
        return None
    if "module" not in _STATE:
        try:
            _STATE["module"] = _build(verbose)
        except Exception as exc:  # noqa: BLE001 - any build failure means: use the torch path
            _STATE["module"] = None
            first = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
            warnings.warn(f"ovaf: compiled CPU kernels unavailable ({first}); using the slower "
                          "pure-torch path", RuntimeWarning, stacklevel=2)
    return _STATE["module"]  # type: ignore[return-value]


def main() -> int:
    """`python -m ovaf_app.native`: build (or find) the kernels and say where; exit 1 if unavailable."""
    mod = kernels(verbose="-v" in sys.argv)
    if mod is None:
        print("ovaf: compiled CPU kernels unavailable; the reference (torch, scipy) paths will be used")
        return 1
    print(f"ovaf: CPU kernels ready in {_STATE.get('dir', build_dir())}")
    return 0


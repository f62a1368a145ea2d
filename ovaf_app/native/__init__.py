"""Compiled CPU kernels shared by the stages (csrc/: the field's hash grid, attention mixing and InfoNCE; the scene's
segment graph; the query's scoring pass; the text model's small-row linear layers): build once, load, or fall back.

`kernels()` returns the loaded extension module, or None when it cannot be used (no C++ compiler, a failed build,
or OVAF_NATIVE=0); callers then use the reference paths (field/hashgrid.py, attention.py, losses.py,
scene/segments.py, query/engine.py and threshold.py, perception/linear.py), which compute the same values and stay
what the tests compare the kernels against.

Instruction sets. `$OVAF_NATIVE_ISA` picks the build (default `native`, -march=native; the portable build is the
fallback when the compiler rejects it):

| ISA | flags | runs on |
|---|---|---|
| `native` | -march=native | the machine that built it |
| `x86-64-v4` | AVX-512 F/BW/DQ/VL | AVX-512 CPUs |
| `x86-64-v3` | AVX2, FMA, F16C | Haswell / Zen and later |
| `portable` | the compiler's default target | any CPU of the architecture |

Every build compiles with -ffp-contract=off: the compiler never fuses a multiply and an add on its own, so a
kernel's arithmetic is what its source says in every inlined copy (two copies of one loop, contracted
differently, once gave results that depended on which thread ran them). Within one build every kernel's result
is independent of the thread count: work is split into fixed chunks (not per thread) and partial sums are merged
in chunk order. Across builds results agree with the tensor reference within float32 rounding, not bit for bit:
vector widths differ, so dot products are summed in different orders.

The build goes through torch.utils.cpp_extension (ninja + the system C++ compiler, OpenMP) into
~/.cache/ovaf/native ($OVAF_NATIVE_DIR), in a folder keyed by the sources, flags, torch and Python versions and, for
`native`, the CPU, so it happens once per machine and ISA (about a minute; `make setup` builds `native`).
"""
from __future__ import annotations

import hashlib
import os
import sys
import warnings
from pathlib import Path
from types import ModuleType

SOURCES = [Path(__file__).with_name("csrc") / f for f in (
    "hashgrid.cpp", "attention.cpp", "losses.cpp", "scores.cpp", "segments.cpp", "linear.cpp")]
NAME = "ovaf_kernels"
CFLAGS = ["-O3", "-fopenmp", "-fno-math-errno", "-fno-trapping-math", "-ffp-contract=off"]
# ISA name -> extra compiler flags (see the module docstring).
ISA_FLAGS: dict[str, list[str]] = {
    "native": ["-march=native"],
    "x86-64-v4": ["-march=x86-64-v4"],
    "x86-64-v3": ["-march=x86-64-v3"],
    "portable": [],
}
# CPU flags (/proc/cpuinfo) an ISA needs to run; `native` and `portable` run wherever they are built.
ISA_NEEDS: dict[str, tuple[str, ...]] = {
    "x86-64-v4": ("avx512f", "avx512bw", "avx512dq", "avx512vl", "avx2", "fma", "f16c", "bmi2"),
    "x86-64-v3": ("avx2", "fma", "f16c", "bmi2", "movbe"),
}
DEFAULT_ISA = "native"
_STATE: dict[str, object] = {}


def enabled() -> bool:
    return os.environ.get("OVAF_NATIVE", "1").strip().lower() not in ("0", "false", "no", "off")


def selected_isa() -> str:
    """The ISA this process builds and loads ($OVAF_NATIVE_ISA, default `native`)."""
    isa = os.environ.get("OVAF_NATIVE_ISA", DEFAULT_ISA).strip() or DEFAULT_ISA
    if isa not in ISA_FLAGS:
        raise ValueError(f"OVAF_NATIVE_ISA={isa!r}: expected one of {', '.join(ISA_FLAGS)}")
    return isa


def _cpu_lines() -> list[str]:
    try:
        return Path("/proc/cpuinfo").read_text(errors="replace").splitlines()
    except OSError:
        return []


def cpu_flags() -> set[str]:
    """The first CPU's feature flags (empty where /proc/cpuinfo is unreadable)."""
    for line in _cpu_lines():
        if line.startswith(("flags", "Features")):
            return set(line.split(":", 1)[1].split())
    return set()


def runnable_isas() -> list[str]:
    """The ISAs whose builds can run on this CPU (x86-64 levels only on x86-64 machines)."""
    import platform

    have = cpu_flags()
    out = ["native", "portable"]
    if platform.machine() in ("x86_64", "AMD64"):
        out += [isa for isa, need in ISA_NEEDS.items() if all(f in have for f in need)]
    return out


def cpu_signature() -> bytes:
    """What -march=native depends on (a home folder shared between different machines gets one build each)."""
    import platform

    sig = platform.machine()
    for line in _cpu_lines():
        if line.startswith(("model name", "flags", "Features", "CPU part")):
            sig += line
            if line.startswith(("flags", "Features")):
                break
    return sig.encode()


def module_name(isa: str) -> str:
    """The extension's name for an ISA (distinct names let tests load several builds in one process)."""
    return NAME if isa == DEFAULT_ISA else f"{NAME}_{isa.replace('-', '_')}"


def build_dir(isa: str | None = None) -> Path:
    import torch

    isa = selected_isa() if isa is None else isa
    root = os.environ.get("OVAF_NATIVE_DIR")  # not $OVAF_CACHE: benches point that at fresh temp folders
    base = Path(root) if root else Path.home() / ".cache" / "ovaf" / "native"
    src = b"".join(p.read_bytes() for p in SOURCES)
    flags = CFLAGS + ISA_FLAGS[isa]
    key = hashlib.sha256(src + " ".join(flags).encode() + module_name(isa).encode() + torch.__version__.encode()
                         + sys.version.encode() + (cpu_signature() if isa == "native" else b"")).hexdigest()[:12]
    return base / f"kernels-{isa}-{key}"


def load_isa(isa: str, verbose: bool = False) -> ModuleType:
    """Load (or compile) the build for `isa`; raises when it cannot be built."""
    from torch.utils import cpp_extension

    out = build_dir(isa)
    name = module_name(isa)
    built = out / f"{name}.so"
    if built.is_file():  # the folder is keyed by source + flags + torch: import directly, skipping ninja (~1.5 s)
        import importlib.util

        spec = importlib.util.spec_from_file_location(name, built)
        if spec is not None and spec.loader is not None:
            mod = importlib.util.module_from_spec(spec)
            spec.loader.exec_module(mod)
            return mod
    out.mkdir(parents=True, exist_ok=True)
    print(f"ovaf: compiling the CPU kernels ({isa}) once for this machine (about a minute) into {out}",
          file=sys.stderr, flush=True)
    return cpp_extension.load(name=name, sources=[str(p) for p in SOURCES], build_directory=str(out),
                              extra_cflags=CFLAGS + ISA_FLAGS[isa], extra_ldflags=["-fopenmp"], verbose=verbose)


def _build(verbose: bool = False) -> ModuleType:
    """The selected build; for `native`, the portable one if the compiler rejects -march=native."""
    isa = selected_isa()
    _STATE["isa"] = isa
    try:
        return load_isa(isa, verbose)
    except Exception:  # noqa: BLE001 - e.g. a compiler without -march=native: retry portable
        if isa != DEFAULT_ISA:
            raise
        _STATE["isa"] = "portable"
        return load_isa("portable", verbose)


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


def loaded_isa() -> str | None:
    """The ISA of the loaded build (None before `kernels()` or when none loaded)."""
    return _STATE.get("isa") if _STATE.get("module") is not None else None  # type: ignore[return-value]


def main() -> int:
    """`python -m ovaf_app.native [--isa ISA] [-v]`: build (or find) the kernels and say where; exit 1 if unavailable."""
    if "--isa" in sys.argv:
        os.environ["OVAF_NATIVE_ISA"] = sys.argv[sys.argv.index("--isa") + 1]
    mod = kernels(verbose="-v" in sys.argv)
    if mod is None:
        print("ovaf: compiled CPU kernels unavailable; the reference (torch, scipy) paths will be used")
        return 1
    print(f"ovaf: CPU kernels ({loaded_isa()}, vector path: {mod.vector_isa()}) ready in {build_dir(loaded_isa())}")
    return 0

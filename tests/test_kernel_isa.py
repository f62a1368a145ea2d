"""Every instruction-set build the compiler can produce for this CPU passes the kernel tests: the build selected by
$OVAF_NATIVE_ISA is compared with the tensor references (test_kernels.py, test_hashgrid.py) and across thread counts
(test_kernel_threads.py) in a subprocess, so an AVX-512 machine still exercises the AVX2 and portable paths and an
AVX2-only one the portable path. The main run covers the default (`native`) build, so a build whose vector path
is the native build's (x86-64-v3 on an AVX2-only CPU) is not built a second time."""
from __future__ import annotations

import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from ovaf_app import native

ROOT = Path(__file__).resolve().parents[1]
KERNEL_TESTS = ["tests/test_kernels.py", "tests/test_hashgrid.py", "tests/test_kernel_threads.py"]
EXPECTED_VECTOR_PATH = {"portable": "portable", "x86-64-v3": "avx2", "x86-64-v4": "avx512"}
SELF_CHECK = "test_the_loaded_build_is_the_selected_one"
OTHER_ISAS = [isa for isa in native.ISA_FLAGS if isa != native.DEFAULT_ISA]


def expected_native_vector_path() -> str:
    have = native.cpu_flags()
    if "avx512f" in have:
        return "avx512"
    return "avx2" if {"avx2", "fma", "f16c"} <= have else "portable"


def test_the_loaded_build_is_the_selected_one():
    """What the other ISA runs rely on: $OVAF_NATIVE_ISA really selects the build, and its vector path is the
    instruction set it names (so a subprocess run tests what it says it tests)."""
    kern = native.kernels()
    if kern is None:
        assert "OVAF_NATIVE_ISA" not in os.environ, "the selected ISA build failed: its kernels are unavailable"
        pytest.skip("compiled kernels unavailable")
    isa = native.loaded_isa()
    assert isa in (native.selected_isa(), "portable")
    expected = EXPECTED_VECTOR_PATH.get(isa) or expected_native_vector_path()
    assert kern.vector_isa() == expected


@pytest.mark.slow
@pytest.mark.timeout(1500)
@pytest.mark.parametrize("isa", OTHER_ISAS)
def test_isa_build_passes_the_kernel_tests(isa):
    if os.environ.get("OVAF_NATIVE_ISA", native.DEFAULT_ISA) != native.DEFAULT_ISA:
        pytest.skip("already running inside an ISA run")
    if not native.enabled() or (shutil.which("c++") is None and shutil.which("g++") is None):
        pytest.skip("no C++ compiler or kernels switched off")
    if isa not in native.runnable_isas():
        pytest.skip(f"this CPU cannot run {isa} code (flags missing: "
                    f"{sorted(set(native.ISA_NEEDS.get(isa, ())) - native.cpu_flags())})")
    kern = native.kernels()
    if kern is not None and native.loaded_isa() == "native" and kern.vector_isa() == EXPECTED_VECTOR_PATH.get(isa):
        pytest.skip(f"the main run's native build already is the {kern.vector_isa()} path on this CPU")
    env = {**os.environ, "OVAF_NATIVE_ISA": isa}
    proc = subprocess.run([sys.executable, "-m", "pytest", "-q", "-x", "-p", "no:cacheprovider", "-p", "no:randomly",
                           *KERNEL_TESTS, f"{Path(__file__).relative_to(ROOT)}::{SELF_CHECK}"], cwd=ROOT, env=env, capture_output=True, text=True,
                          timeout=1400)
    tail = (proc.stdout + proc.stderr)[-3000:]
    assert proc.returncode == 0, tail
    assert " passed" in proc.stdout and " failed" not in proc.stdout, tail


@pytest.mark.slow
@pytest.mark.timeout(600)
def test_avx512_build_gives_the_avx2_builds_text_products_bit_for_bit():
    """The small-row linear kernel runs the same 256-bit code in x86-64-v4 builds as in x86-64-v3 ones, so text
    embeddings do not depend on which of the two machines made them (only meaningful on an AVX-512 CPU)."""
    import torch

    kern = native.kernels()
    if kern is None or kern.vector_isa() != "avx512" or "x86-64-v3" not in native.runnable_isas():
        pytest.skip("needs an AVX-512 native build and an AVX2 one to compare")
    v3 = native.load_isa("x86-64-v3")
    g = torch.Generator().manual_seed(3)
    w, b, x = torch.randn(1536, 384, generator=g), torch.randn(1536, generator=g), torch.randn(11, 384, generator=g)
    assert torch.equal(kern.pack_linear_weight(w), v3.pack_linear_weight(w))
    assert torch.equal(kern.packed_linear(x, kern.pack_linear_weight(w), b, 1536),
                       v3.packed_linear(x, v3.pack_linear_weight(w), b, 1536))

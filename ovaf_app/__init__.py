"""ovaf: open-vocabulary affordance fields (OVA-Fields) for RGB-D captures.

Data flows one way: scene -> labels -> field -> features -> query -> regions -> exports/rendering.
"""
import os as _os

# OpenMP's default active spin-wait makes 2-thread CPU work ~10x slower than 1 thread on small shared machines
# (measured here: 4.9k vs 67.6k field training points/s), so idle threads sleep (PASSIVE)... after a short
# spin (GOMP_SPINCOUNT, libgomp's iterations): sleeping at once costs a wake-up per parallel region, ~100 per
# training step (2-core machine, field training: idle 176k -> 206k points/s with the spin; beside another
# busy 2-thread process 60-68k -> 64-83k). Both only take effect if set before torch is imported, so they live
# at the package root, which every entry point imports first.
_os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
_os.environ.setdefault("GOMP_SPINCOUNT", "100000")

__version__ = "0.1.0"

"""ovaf: open-vocabulary affordance fields (OVA-Fields) for RGB-D captures.

Data flows one way: scene -> labels -> field -> features -> query -> regions -> exports/rendering.
"""
import os as _os

# Idle OpenMP threads sleep (PASSIVE) after a short spin (GOMP_SPINCOUNT, libgomp's iterations): an active
# spin-wait starves other work on small shared machines, and sleeping at once costs a wake-up per parallel
# region (docs/DECISIONS.md, "Evidence behind defaults"). Both only take effect if set before torch is imported,
# so they live at the package root, which every entry point imports first.
_os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
_os.environ.setdefault("GOMP_SPINCOUNT", "100000")

__version__ = "0.1.0"

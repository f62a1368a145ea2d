"""`ovaf bench`: speed and memory figures measured on this machine, as a table and one JSON object."""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

from ..benchmarks import SCALE_SECTIONS, SECTIONS
from ..errors import OvafError
from ..io_utils import write_json
from ..io_checks import check_writable


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--json", metavar="FILE", help="write the figures as one JSON object")
    p.add_argument("--only", action="append", choices=sorted(SECTIONS), help="run only these sections")
    p.add_argument("--quick", action="store_true", help="smaller sizes and fewer repeats (smoke run)")
    p.add_argument("--scale", action="store_true",
                   help=f"also run the scale sections ({', '.join(SCALE_SECTIONS)}; tens of minutes)")


def _settle() -> None:
    """Flush the previous section's written files before the next one starts: the kernel's writeback of a
    freshly ingested scene otherwise competes for the two cores during the next section's first seconds
    (measured: training steps 41 ms instead of 36 ms right after `ingest`)."""
    if hasattr(os, "sync"):
        os.sync()
    time.sleep(1.0)


def _run_section(name: str, quick: bool, out_dir: Path) -> dict:
    cmd = [sys.executable, "-m", "ovaf_app.benchmarks", name] + (["--quick"] if quick else [])
    _settle()
    t0 = time.perf_counter()
    proc = subprocess.run(cmd, capture_output=True, text=True, env={**os.environ, "OVAF_BENCH_OUT": str(out_dir)})
    for line in proc.stdout.splitlines():
        if line.startswith("OVAF_BENCH_JSON "):
            return json.loads(line.split(" ", 1)[1])
    tail = (proc.stderr.strip().splitlines() or ["no output"])[-1]
    return {f"{name}_error": f"exit {proc.returncode} after {time.perf_counter() - t0:.0f}s: {tail}"}


def run(args: argparse.Namespace) -> int:
    if args.json:
        check_writable(args.json, True)  # the report is rewritten, but never onto a FIFO, device or folder
    out_dir = Path(args.json).parent if args.json else Path("out")  # plots land next to the JSON
    out_dir.mkdir(parents=True, exist_ok=True)
    results: dict = {"machine": {"cpus": os.cpu_count(), "python": sys.version.split()[0]}}
    for name in args.only or [s for s in SECTIONS if args.scale or s not in SCALE_SECTIONS]:
        print(f"bench: {name} ...", file=sys.stderr, flush=True)
        results.update(_run_section(name, args.quick, out_dir))
    width = max(len(k) for k in results)
    for k, v in results.items():
        print(f"{k:<{width}}  {v:.4g}" if isinstance(v, float) else f"{k:<{width}}  {v}")
    if args.json:
        write_json(Path(args.json), results)
    if any(k.endswith("_error") for k in results):
        raise OvafError("some benchmark sections failed (see *_error keys)")
    return 0

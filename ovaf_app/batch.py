"""Many captures in one run: each source -> DIR/NAME/{scene/, field.ovaf, eval.json, log.txt, status.json}, then
a summary (status.json: the source's summary entry, whose stage times a rerun that skips the stage keeps).

A source is a capture path (any format `ovaf ingest` reads) or `synthetic:FAMILY:SEED` (FAMILY: a synthetic
family, or `floor` with an optional `:ROOMS`, e.g. `synthetic:floor:0:4`). Every stage is one `ovaf` command
run as a child process whose output goes to the source's log.txt:
  ingest   skipped when scene/scene.json exists (ingest writes the folder atomically)
  train    labels (cached in scene/cache/) and the field; skipped when field.ovaf belongs to this scene
  eval     only for scenes with ground truth; skipped when eval.json is newer than field.ovaf
The same `process_source` runs either in local processes (a thread per running source waits on its child
processes) or as a Ray task sized by memory (`run_ray`); both write the same files. On a Ray cluster every node
must have ovaf installed and see DIR at the same path (shared storage).
"""
from __future__ import annotations

import json
import os
import re
import sys
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Callable

from .errors import OvafError

ROOT = Path(__file__).resolve().parent.parent
SUMMARY_KEYS = ("points", "frames", "steps", "train_s", "mIoU", "mPrec", "mRec", "accuracy", "target_accuracy",
                "n_queries")
GB = 1 << 30


@dataclass
class BatchOptions:
    preset: str | None = None         # field preset passed to `train` (None: train's default)
    max_steps: int | None = None
    threads: int = 1                  # torch threads of each stage (`ovaf --threads`)
    keyframes: str | None = None      # `--keyframes` of train, when given
    voxel: float | None = None        # ingest options of capture sources
    stride: int | None = None
    max_frames: int | None = None
    memory_gb: float | None = None    # Ray: memory reserved per task (None: estimated per source)
    env: dict[str, str] = field(default_factory=dict)  # extra environment of the stage processes


def parse_source(src: str) -> dict[str, Any]:
    """{"source", "kind": "synthetic"|"capture", "family", "seed", "rooms", "path", "name"} of one SRC."""
    if src.startswith("synthetic:"):
        parts = src.split(":")
        if len(parts) not in (3, 4) or not parts[1] or not re.fullmatch(r"\d+", parts[2]) or \
                (len(parts) == 4 and not re.fullmatch(r"\d+", parts[3])):
            raise OvafError(f"{src}: expected synthetic:FAMILY:SEED (or synthetic:floor:SEED:ROOMS)")
        family, seed = parts[1], int(parts[2])
        rooms = int(parts[3]) if len(parts) == 4 else None
        if rooms is not None and family != "floor":
            raise OvafError(f"{src}: a room count is given only for the floor family")
        name = f"{family}-{seed}" + (f"-{rooms}rooms" if rooms else "")
        return {"source": src, "kind": "synthetic", "family": family, "seed": seed, "rooms": rooms, "name": name}
    p = Path(src)  # a missing capture fails in its own ingest stage, not the whole batch
    stem = p.name[:-len(p.suffix)] if p.suffix and not p.is_dir() else p.name
    name = re.sub(r"[^A-Za-z0-9._-]+", "_", stem).strip("._") or "capture"
    return {"source": src, "kind": "capture", "path": str(p.resolve()), "name": name}


def plan_sources(sources: list[str]) -> list[dict[str, Any]]:
    """Parsed sources with unique names (a repeated name gets -2, -3, ...)."""
    out, seen = [], {}
    for s in sources:
        spec = parse_source(s)
        base = spec["name"]
        seen[base] = seen.get(base, 0) + 1
        if seen[base] > 1:
            spec["name"] = f"{base}-{seen[base]}"
        out.append(spec)
    return out


def estimate_memory_gb(spec: dict[str, Any]) -> float:
    """Memory a source's stages need at most (the Ray task's `memory`): one room ~3 GB; a floor ~1.5 GB a room;
    a capture ~3 GB plus 4x its size on disk (frames are streamed, the fused cloud and labels are not)."""
    if spec["kind"] == "synthetic":
        return 1.0 + 1.5 * spec["rooms"] if spec.get("rooms") else 3.0
    p = Path(spec["path"])
    if not p.exists():
        return 1.0
    size = p.stat().st_size if p.is_file() else sum(f.stat().st_size for f in p.rglob("*") if f.is_file())
    return 3.0 + 4.0 * size / GB


def _stage_commands(spec: dict[str, Any], work: Path, opts: BatchOptions) -> dict[str, list[str]]:
    app = [sys.executable, str(ROOT / "app.py"), "--threads", str(opts.threads)]
    scene, fieldp = work / "scene", work / "field.ovaf"
    if spec["kind"] == "synthetic":
        ingest = [*app, "ingest", "--synthetic", spec["family"], "--seed", str(spec["seed"]), "--out", str(scene)]
        if spec.get("rooms"):
            ingest += ["--rooms", str(spec["rooms"])]
    else:
        ingest = [*app, "ingest", spec["path"], "--out", str(scene)]
        for flag, v in (("--voxel", opts.voxel), ("--stride", opts.stride), ("--max-frames", opts.max_frames)):
            if v is not None:
                ingest += [flag, str(v)]
    ingest.append("--force")  # an unfinished earlier attempt may have left an empty folder
    train = [*app, "train", str(scene), "--out", str(fieldp), "--force", "--quiet"]
    if opts.preset:
        train += ["--preset", opts.preset]
    if opts.max_steps is not None:
        train += ["--max-steps", str(opts.max_steps)]
    if opts.keyframes:
        train += ["--keyframes", opts.keyframes]
    ev = [*app, "eval", str(scene), "--field", str(fieldp), "--json", str(work / "eval.json"), "--force"]
    return {"ingest": ingest, "train": train, "eval": ev}


def _die_with_parent() -> None:
    """(in the child, Linux) end with SIGTERM when the batch process that started it dies."""
    try:
        import ctypes
        import signal

        ctypes.CDLL("libc.so.6", use_errno=True).prctl(1, int(signal.SIGTERM))  # PR_SET_PDEATHSIG
    except (OSError, AttributeError):
        pass


def _run_logged(cmd: list[str], log, env: dict[str, str]) -> tuple[int, float, float, str]:
    """(exit code, seconds, peak RSS MB, last stderr line) of one stage; its output appended to `log`."""
    import subprocess

    log.write(f"$ {' '.join(cmd)}\n")
    log.flush()
    t0 = time.perf_counter()
    proc = subprocess.Popen(cmd, stdout=log, stderr=subprocess.PIPE, text=True, env=env, cwd=str(ROOT),
                            preexec_fn=_die_with_parent if sys.platform.startswith("linux") else None)
    err_lines = []
    for line in proc.stderr:  # stderr goes to the log too, keeping its lines for the error message
        log.write(line)
        if line.strip():
            err_lines.append(line.strip())
    _, status, usage = os.wait4(proc.pid, 0)
    proc.returncode = os.waitstatus_to_exitcode(status)
    secs = time.perf_counter() - t0
    log.write(f"[exit {proc.returncode}, {secs:.1f} s, peak RSS {usage.ru_maxrss / 1024:.0f} MB]\n")
    log.flush()
    return proc.returncode, secs, usage.ru_maxrss / 1024.0, (err_lines[-1] if err_lines else "")


def _field_current(fieldp: Path, scene: Path) -> bool:
    from .pipeline import field_is_current
    from .scene.store import SceneStore

    try:
        return field_is_current(fieldp, SceneStore(scene))
    except OvafError:
        return False


def _figures(work: Path) -> dict[str, Any]:
    """Figures of a finished source read back from its files (scene.json, the field's header, eval.json)."""
    from .field.io import read_field_meta

    out: dict[str, Any] = {}
    try:
        meta = json.loads((work / "scene" / "scene.json").read_text())
        out["frames"] = len(meta.get("frames", [])) or meta.get("num_frames")
        out["points"] = meta.get("num_points") or meta.get("cloud", {}).get("points")
    except (OSError, ValueError):
        pass
    if out.get("points") is None and (work / "scene" / "scene.json").is_file():
        from .scene.store import SceneStore

        out["points"] = len(SceneStore(work / "scene").cloud())
    try:
        fm = read_field_meta(work / "field.ovaf")
        out["steps"], out["train_s"] = fm.get("steps"), round(float(fm.get("train_seconds", 0.0)), 2)
    except (OvafError, OSError, ValueError):
        pass
    ev = work / "eval.json"
    if ev.is_file():
        rep = json.loads(ev.read_text())
        out.update({k: rep[k] for k in SUMMARY_KEYS if k in rep})
    return {k: v for k, v in out.items() if v is not None}


def process_source(spec: dict[str, Any], out_dir: str, opts_dict: dict[str, Any]) -> dict[str, Any]:
    """Run (or skip) the stages of one source; the summary entry. Never raises for a failing stage."""
    opts = BatchOptions(**opts_dict)
    work = Path(out_dir) / spec["name"]
    work.mkdir(parents=True, exist_ok=True)
    env = {**os.environ, **opts.env, "PYTHONPATH": os.pathsep.join(
        [str(ROOT), *filter(None, [os.environ.get("PYTHONPATH")])])}
    entry: dict[str, Any] = {"source": spec["source"], "name": spec["name"], "status": "ok", "error": None,
                             "stages": {}, "seconds": {}, "peak_rss_mb": 0.0, "stage_peak_rss_mb": {}}
    earlier = _read_status(work)
    cmds = _stage_commands(spec, work, opts)
    scene, fieldp, ev = work / "scene", work / "field.ovaf", work / "eval.json"
    with open(work / "log.txt", "a", encoding="utf-8") as log:
        log.write(f"=== {time.strftime('%Y-%m-%d %H:%M:%S')} {spec['source']} ===\n")
        for stage in ("ingest", "train", "eval"):
            if stage == "ingest":
                done = (scene / "scene.json").is_file()
            elif stage == "train":
                done = _field_current(fieldp, scene)
            else:
                from .scene.store import SceneStore

                if not SceneStore(scene).has_ground_truth:
                    entry["stages"][stage] = "none"  # nothing to evaluate against
                    continue
                done = ev.is_file() and fieldp.is_file() and ev.stat().st_mtime_ns >= fieldp.stat().st_mtime_ns
            if done:
                entry["stages"][stage] = "skipped"
                for k in ("seconds", "stage_peak_rss_mb"):  # the figures of the run that did the stage
                    if stage in earlier.get(k, {}):
                        entry[k][stage] = earlier[k][stage]
                entry["peak_rss_mb"] = max(entry["peak_rss_mb"], entry["stage_peak_rss_mb"].get(stage, 0.0))
                log.write(f"[{stage}: already done, skipped]\n")
                continue
            code, secs, rss, last = _run_logged(cmds[stage], log, env)
            entry["seconds"][stage] = round(secs, 2)
            entry["stage_peak_rss_mb"][stage] = round(rss, 1)
            entry["peak_rss_mb"] = round(max(entry["peak_rss_mb"], rss), 1)
            if code != 0:
                entry["stages"][stage] = "failed"
                entry.update(status="failed", error=f"{stage}: {last or f'exit code {code}'}")
                break
            entry["stages"][stage] = "done"
    if entry["status"] == "ok":
        entry.update(_figures(work))
    from .io_utils import write_json

    write_json(work / "status.json", entry)
    return entry


def _read_status(work: Path) -> dict[str, Any]:
    try:
        data = json.loads((work / "status.json").read_text())
        return data if isinstance(data, dict) else {}
    except (OSError, ValueError):
        return {}


def _failed(spec: dict[str, Any], exc: BaseException) -> dict[str, Any]:
    return {"source": spec["source"], "name": spec["name"], "status": "failed",
            "error": f"{type(exc).__name__}: {exc}".splitlines()[0], "stages": {}}


def run_local(specs: list[dict[str, Any]], out_dir: Path, opts: BatchOptions, jobs: int = 1,
              on_done: Callable[[dict], None] | None = None) -> list[dict[str, Any]]:
    """Sources in local processes, `jobs` at a time; results in the sources' order."""
    def one(spec):
        try:
            r = process_source(spec, str(out_dir), asdict(opts))
        except Exception as exc:  # a bug in the driver side of one source must not stop the others
            r = _failed(spec, exc)
        if on_done:
            on_done(r)
        return r

    with ThreadPoolExecutor(max_workers=max(1, jobs)) as pool:
        return list(pool.map(one, specs))


def ray_init(address: str) -> Any:
    """Connect to Ray: "local" starts a private instance on this machine, "auto" joins the running cluster
    (RAY_ADDRESS or a local one) and starts a private instance when there is none, anything else is a
    cluster address (ray://host:10001 or host:6379)."""
    try:
        import ray
    except ImportError:
        raise OvafError("--ray needs Ray: pip install 'ovaf[ray]' (or pip install ray)") from None
    kw = dict(include_dashboard=False, log_to_driver=False, configure_logging=False)
    runtime_env = {"env_vars": {"PYTHONPATH": os.pathsep.join([str(ROOT), *filter(None, [os.environ.get("PYTHONPATH")])])}}
    if address == "local":
        ray.init(address="local", runtime_env=runtime_env, **kw)
    elif address == "auto":
        try:
            ray.init(address="auto", runtime_env=runtime_env, **kw)
        except (ConnectionError, RuntimeError):
            ray.init(address="local", runtime_env=runtime_env, **kw)
    else:
        try:
            ray.init(address=address, runtime_env=runtime_env, **kw)
        except (ConnectionError, RuntimeError, ValueError) as exc:
            raise OvafError(f"--ray {address}: cannot connect to the Ray cluster ({exc})") from None
    return ray


def run_ray(specs: list[dict[str, Any]], out_dir: Path, opts: BatchOptions, address: str,
            on_done: Callable[[dict], None] | None = None) -> list[dict[str, Any]]:
    """Each source as one Ray task reserving its estimated memory (at most the largest node's) and
    `opts.threads` CPUs; Ray runs as many at once as the cluster's CPUs and memory allow."""
    ray = ray_init(address)
    try:
        node_mem = max((n["Resources"].get("memory", 0.0) for n in ray.nodes() if n.get("Alive")), default=0.0)
        task = ray.remote(max_retries=0)(process_source)
        refs = {}
        for spec in specs:
            want = (opts.memory_gb if opts.memory_gb is not None else estimate_memory_gb(spec)) * GB
            mem = int(min(want, node_mem * 0.9)) if node_mem else int(want)
            refs[task.options(num_cpus=opts.threads, memory=mem).remote(spec, str(out_dir.resolve()), asdict(opts))] = spec
        results: dict[str, dict] = {}
        pending = list(refs)
        while pending:
            ready, pending = ray.wait(pending, num_returns=1)
            spec = refs[ready[0]]
            try:
                r = ray.get(ready[0])
            except Exception as exc:  # the task itself died (out of memory, a lost node)
                r = _failed(spec, exc)
            results[spec["name"]] = r
            if on_done:
                on_done(r)
        return [results[s["name"]] for s in specs]
    finally:
        ray.shutdown()


def write_summary(out_dir: Path, results: list[dict[str, Any]]) -> None:
    """DIR/summary.json and DIR/summary.md (atomically)."""
    from .io_utils import atomic_path, write_json

    write_json(out_dir / "summary.json", {"sources": results})
    cols = ("points", "frames", "train_s", "mIoU", "accuracy", "peak_rss_mb")
    lines = ["# Batch summary", "", f"{sum(r['status'] == 'ok' for r in results)} of {len(results)} sources ok.", "",
             "| source | name | status | " + " | ".join(cols) + " | error |",
             "|" + "---|" * (len(cols) + 4)]
    for r in results:
        vals = [r.get(c) for c in cols]
        cells = [f"{v:,}" if isinstance(v, int) else f"{v:.2f}" if isinstance(v, float) else "" for v in vals]
        err = (r.get("error") or "").replace("|", "\\|")
        lines.append(f"| {r['source']} | {r['name']} | {r['status']} | " + " | ".join(cells) + f" | {err} |")
    with atomic_path(out_dir / "summary.md") as tmp:
        Path(tmp).write_text("\n".join(lines) + "\n", encoding="utf-8")

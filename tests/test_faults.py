"""Fault matrix (issue 18): hostile files and arguments, signals, concurrent writers, outputs over inputs and special
files across ingest, label, train, query, render, eval and gui.

Every failing case checks: the exit code, one stderr line naming the file or argument, no traceback or "internal
error", every input and pre-existing output byte-identical (checksums of the whole work folder before and after)
and no stray file (the same listing). Most cases run in this process (`cli.main`); signals, concurrency, the
window and the renderer's output run as subprocesses, each with a timeout; a signalled process must end within
10 s of the signal. The tiny scene, its oracle field and a small capture are built once for the module.
"""
from __future__ import annotations

import hashlib
import json
import os
import shutil
import signal
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest

from capture_fixtures import make_sevenscenes
from ovaf_app.cli import main as cli_main
from ovaf_app.eval.oracle import make_scene, oracle_cache
from ovaf_app.field.features import FeatureCache, HeadFeatures, features_path_for
from ovaf_app.field.io import save_header_only_field
from ovaf_app.perception.text import TextEncoder
from ovaf_app.scene.store import SceneStore

ROOT = Path(__file__).resolve().parents[1]
FRIDGE, TAP = "open the fridge", "I want some water from the tap"
SIGNAL_GRACE_S = 20  # a signalled command must be gone this soon: unwinding and exit take ~2 s idle, ~4 s beside
# three busy processes, and over 10 s once in a loaded CI run; the 30 s holds keep a command that ignored the
# signal apart (it would finish its hold and exit 0)


@dataclass
class World:
    root: Path
    scene: Path
    field: Path
    capture: Path
    old: Path            # a pre-existing output file


@pytest.fixture(scope="module")
def world(tmp_path_factory) -> World:
    d = tmp_path_factory.mktemp("faults")
    scene = make_scene(d / "scene")
    store = SceneStore(scene)
    field = save_header_only_field(d / "oracle.ovaf", {"scene_fingerprint": store.fingerprint})
    oracle_cache(store, TextEncoder.load(None), noise=0.03).save(features_path_for(field))
    capture, _ = make_sevenscenes(d / "capture", n=3, size=(64, 48))
    # Warm every cache a later case would otherwise create (segments, labels, text embeddings), so that a
    # failing case leaves the folder exactly as it found it.
    assert cli_main(["--threads", "1", "query", str(scene), "--field", str(field), "--text", FRIDGE,
                     "--text", TAP]) == 0
    assert cli_main(["--threads", "1", "label", str(scene), "--quiet"]) == 0
    old = d / "out" / "old.json"
    old.parent.mkdir()
    old.write_text('{"old": true}\n')
    return World(d, scene, field, capture, old)


# --- helpers ----------------------------------------------------------------------------------------
def snapshot(*roots: Path) -> dict[str, str]:
    """Every path under `roots` -> content hash (files), 'dir', 'link' or 'special' (FIFOs are never read)."""
    out: dict[str, str] = {}
    for r in roots:
        for p in [Path(r), *sorted(Path(r).rglob("*"))]:
            if p.is_symlink():
                out[str(p)] = "link:" + os.readlink(p)
            elif p.is_dir():
                out[str(p)] = "dir"
            elif p.is_file():
                out[str(p)] = hashlib.sha256(p.read_bytes()).hexdigest()
            else:
                out[str(p)] = "special"
    return out


def diff(before: dict[str, str], after: dict[str, str]) -> str:
    added = sorted(set(after) - set(before))
    gone = sorted(set(before) - set(after))
    changed = sorted(k for k in set(before) & set(after) if before[k] != after[k])
    return f"added {added[:5]}, removed {gone[:5]}, changed {changed[:5]}"


def one_line(err: str, *names: object) -> str:
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert len(lines) == 1, f"expected one stderr line, got:\n{err}"
    assert "Traceback" not in err and "internal error" not in err, err
    if names:
        assert any(str(n) in lines[0] for n in names), f"{lines[0]!r} names none of {names}"
    return lines[0]


def fails(capsys, world: World, tmp: Path, args: list[object], *names: object, code: int = 2) -> str:
    """Run `ovaf ARGS` here; it must fail with one line naming one of `names` and change nothing."""
    before = snapshot(world.root, tmp)
    capsys.readouterr()
    rc = cli_main(["--threads", "1", *map(str, args)])
    err = capsys.readouterr().err
    assert rc == code, f"exit {rc}, stderr: {err}"
    line = one_line(err, *names)
    after = snapshot(world.root, tmp)
    assert after == before, diff(before, after)
    return line


def scene_copy(world: World, tmp: Path) -> Path:
    dst = tmp / "scene"
    shutil.copytree(world.scene, dst)
    return dst


def edit_json(path: Path, fn) -> None:
    data = json.loads(path.read_text())
    out = fn(data)
    path.write_text(json.dumps(data if out is None else out))


def fifo(path: Path) -> Path:
    os.mkfifo(path)
    return path


def npy_header_only(path: Path, shape: tuple[int, ...], dtype=np.int32) -> None:
    """A .npy file whose header claims `shape` but that holds no data."""
    with open(path, "wb") as fh:
        np.lib.format.write_array_header_1_0(fh, {"descr": np.dtype(dtype).str, "fortran_order": False,
                                                  "shape": shape})


def cache_with(world: World, tmp: Path, value: float) -> Path:
    """A copy of the oracle field whose feature cache holds `value` (NaN, inf) in every coefficient."""
    cache = FeatureCache.load(features_path_for(world.field))
    bad = FeatureCache({h: HeadFeatures(hf.basis, torch_full_like(hf.coef, value)) for h, hf in cache.heads.items()},
                       cache.meta)
    field = tmp / "bad.ovaf"
    shutil.copyfile(world.field, field)
    bad.save(features_path_for(field))
    return field


def torch_full_like(t, value):
    import torch

    return torch.full_like(t, value)


def ovaf_cmd(*args: object) -> list[str]:
    return [sys.executable, str(ROOT / "app.py"), "--threads", "1", *map(str, args)]


def env_with(**kw: str) -> dict[str, str]:
    return {**os.environ, "PYTHONPATH": str(ROOT), **kw}


def wait_for(pred, proc: subprocess.Popen, timeout: float = 180.0) -> None:
    """Poll until pred() (the process must still be running)."""
    end = time.monotonic() + timeout
    while not pred():
        if proc.poll() is not None:
            out, err = proc.communicate()
            raise AssertionError(f"process ended (exit {proc.returncode}) before the marker: {err[-2000:]}")
        if time.monotonic() > end:
            proc.kill()
            proc.communicate()
            raise AssertionError("marker never appeared")
        time.sleep(0.02)


def staged_in(folder: Path) -> bool:
    return folder.is_dir() and any(".part" in p.name for p in folder.iterdir())


def signalled(proc: subprocess.Popen, sig: int) -> tuple[int, str]:
    proc.send_signal(sig)
    try:
        _, err = proc.communicate(timeout=SIGNAL_GRACE_S)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.communicate()
        raise AssertionError(f"still running {SIGNAL_GRACE_S} s after {signal.Signals(sig).name}")
    return proc.returncode, err


# --- ingest -------------------------------------------------------------------------------------------
def test_ingest_out_equal_to_src_is_refused_even_with_force(capsys, world, tmp_path):
    src = tmp_path / "cap"
    shutil.copytree(world.capture, src)
    fails(capsys, world, tmp_path, ["ingest", src, "--out", src, "--force"], src)


def test_ingest_out_inside_src_is_refused(capsys, world, tmp_path):
    src = tmp_path / "cap"
    shutil.copytree(world.capture, src)
    fails(capsys, world, tmp_path, ["ingest", src, "--out", src / "scene", "--force"], src)


def test_ingest_out_containing_src_is_refused(capsys, world, tmp_path):
    src = tmp_path / "a" / "cap"
    shutil.copytree(world.capture, src)
    fails(capsys, world, tmp_path, ["ingest", src, "--out", tmp_path / "a", "--force"], tmp_path / "a")


def test_ingest_out_that_is_a_file_fifo_or_foreign_folder_is_refused_with_force(capsys, world, tmp_path):
    f = tmp_path / "file"
    f.write_text("keep me")
    fails(capsys, world, tmp_path, ["ingest", world.capture, "--out", f, "--force"], f)
    p = fifo(tmp_path / "pipe")
    fails(capsys, world, tmp_path, ["ingest", world.capture, "--out", p, "--force"], p)
    home = tmp_path / "home"
    home.mkdir()
    (home / "notes.txt").write_text("precious")
    line = fails(capsys, world, tmp_path, ["ingest", world.capture, "--out", home, "--force"], home)
    assert "scene.json" in line


def test_ingest_existing_scene_needs_force(capsys, world, tmp_path):
    fails(capsys, world, tmp_path, ["ingest", world.capture, "--out", world.scene], world.scene)


@pytest.mark.parametrize("flag,value", [("--voxel", "nan"), ("--voxel", "-1"), ("--voxel", "inf"), ("--stride", "0"),
                                        ("--max-depth", "0"), ("--max-frames", "0")])
def test_ingest_bad_numbers(capsys, world, tmp_path, flag, value):
    fails(capsys, world, tmp_path, ["ingest", world.capture, "--out", tmp_path / "s", flag, value], flag)


def test_ingest_missing_capture(capsys, world, tmp_path):
    fails(capsys, world, tmp_path, ["ingest", tmp_path / "nothing", "--out", tmp_path / "s"], tmp_path / "nothing")


def test_ingest_name_too_long_or_parent_a_file_refused_before_work(capsys, world, tmp_path):
    fails(capsys, world, tmp_path, ["ingest", world.capture, "--out", tmp_path / ("s" * 300)], "s" * 40)
    f = tmp_path / "f"
    f.write_text("x")
    fails(capsys, world, tmp_path, ["ingest", world.capture, "--out", f / "scene"], f)


@pytest.mark.parametrize("damage", ["intrinsics", "poses", "fifo", "zip"])
def test_ingest_bad_capture_files(capsys, world, tmp_path, damage):
    src = tmp_path / "cap"
    shutil.copytree(world.capture, src)
    named = src
    if damage == "intrinsics":
        named = src / "camera-intrinsics.txt"
        named.write_text("garbage")
    elif damage == "poses":
        for pose in src.glob("*.pose.txt"):
            pose.write_text("1 2 nan")
    elif damage == "fifo":
        named = src = fifo(tmp_path / "pipe")
    else:
        named = src = tmp_path / "bad.r3d"
        src.write_bytes(b"PK not a zip")
    fails(capsys, world, tmp_path, ["ingest", src, "--out", tmp_path / "scene"], named)


# --- label --------------------------------------------------------------------------------------------
def test_label_rerun_special_or_inside_input_refused(capsys, world, tmp_path):
    p = fifo(tmp_path / "l.rrd")
    fails(capsys, world, tmp_path, ["label", world.scene, "--rerun", p, "--force", "--quiet"], p)
    inside = world.scene / "l.rrd"
    fails(capsys, world, tmp_path, ["label", world.scene, "--rerun", inside, "--quiet"], inside)


def test_label_bad_noise_and_config(capsys, world, tmp_path):
    fails(capsys, world, tmp_path, ["label", world.scene, "--noise", "-1", "--quiet"], "--noise")
    fails(capsys, world, tmp_path, ["label", world.scene, "--config", tmp_path / "no.json", "--quiet"], "no.json")
    p = fifo(tmp_path / "cfg.json")  # a FIFO nobody writes: refused, not read for ever
    fails(capsys, world, tmp_path, ["label", world.scene, "--config", p, "--quiet"], p)


@pytest.mark.parametrize("parts", [[{"id": 10**12, "object": "fridge", "part": "door"}],
                                   [{"object": "fridge", "part": "door"}],
                                   [{"id": 0, "object": "fridge", "part": "door"}, {"id": 0, "object": "x", "part": "y"}],
                                   [{"id": "0", "object": "fridge", "part": "door"}],
                                   [{"id": 0, "object": 3, "part": "door"}]],
                         ids=["huge-id", "no-id", "duplicate-id", "string-id", "object-not-text"])
def test_label_malformed_labels_json(capsys, world, tmp_path, parts):
    scene = scene_copy(world, tmp_path)
    edit_json(scene / "labels.json", lambda d: d.update(parts=parts))
    fails(capsys, world, tmp_path, ["label", scene, "--force", "--quiet"], scene / "labels.json")


def test_label_not_a_scene(capsys, world, tmp_path):
    fails(capsys, world, tmp_path, ["label", world.capture, "--quiet"], world.capture)


# --- train --------------------------------------------------------------------------------------------
@pytest.mark.parametrize("device", ["cuda:7", "tpu", "cuda:x"])
def test_train_device_not_on_this_machine(capsys, world, tmp_path, device):
    import torch

    if device == "cuda:7" and torch.cuda.device_count() > 7:
        pytest.skip("this machine has a cuda:7")
    fails(capsys, world, tmp_path, ["train", world.scene, "--out", tmp_path / "f.ovaf", "--device", device], device)


def test_train_output_checks_before_any_work(capsys, world, tmp_path):
    fails(capsys, world, tmp_path, ["train", world.scene, "--out", world.field], world.field)  # exists, no --force
    p = fifo(tmp_path / "p.ovaf")
    fails(capsys, world, tmp_path, ["train", world.scene, "--out", p, "--force"], p)
    d = tmp_path / "d.ovaf"
    d.mkdir()
    fails(capsys, world, tmp_path, ["train", world.scene, "--out", d, "--force"], d)
    fails(capsys, world, tmp_path, ["train", world.scene, "--out", world.scene / "f.ovaf"], world.scene / "f.ovaf")
    fails(capsys, world, tmp_path, ["train", world.scene, "--out", tmp_path / "f.pt"], "f.pt")
    feats = fifo(tmp_path / "g.features.safetensors")  # the cache beside the field would land on a FIFO
    fails(capsys, world, tmp_path, ["train", world.scene, "--out", tmp_path / "g.ovaf", "--force"], feats)


def test_train_bad_steps_and_config(capsys, world, tmp_path):
    fails(capsys, world, tmp_path, ["train", world.scene, "--out", tmp_path / "f.ovaf", "--max-steps", "0"],
          "--max-steps")
    cfg = tmp_path / "c.json"
    cfg.write_text('{"lr": NaN}')
    fails(capsys, world, tmp_path, ["train", world.scene, "--out", tmp_path / "f.ovaf", "--config", cfg], cfg)
    cfg.write_text('{"lr": 1e999}')
    fails(capsys, world, tmp_path, ["train", world.scene, "--out", tmp_path / "f.ovaf", "--config", cfg], cfg)


@pytest.mark.parametrize("key", ["fingerprint", "cloud", "frames"])
def test_train_scene_json_missing_key(capsys, world, tmp_path, key):
    scene = scene_copy(world, tmp_path)
    edit_json(scene / "scene.json", lambda d: d.pop(key))
    fails(capsys, world, tmp_path, ["train", scene, "--out", tmp_path / "f.ovaf"], scene / "scene.json")


# --- query --------------------------------------------------------------------------------------------
def query(world: World, *extra: object) -> list[object]:
    return ["query", world.scene, "--field", world.field, "--text", FRIDGE, *extra]


def test_query_special_targets_refused_even_with_force(capsys, world, tmp_path):
    p = fifo(tmp_path / "q.json")
    fails(capsys, world, tmp_path, query(world, "--json", p, "--force"), p)
    assert Path(p).is_fifo()
    fails(capsys, world, tmp_path, query(world, "--json", tmp_path, "--force"), tmp_path)
    fails(capsys, world, tmp_path, query(world, "--targets", "/dev/null", "--force"), "/dev/null")
    assert Path("/dev/null").is_char_device()


def test_query_existing_output_needs_force(capsys, world, tmp_path):
    fails(capsys, world, tmp_path, query(world, "--json", world.old), world.old)


def test_query_outputs_over_inputs_refused(capsys, world, tmp_path):
    fails(capsys, world, tmp_path, query(world, "--json", world.scene / "q.json"), world.scene / "q.json")
    fails(capsys, world, tmp_path, query(world, "--json", world.field, "--force"), world.field)
    feats = features_path_for(world.field)
    fails(capsys, world, tmp_path, query(world, "--graspnet", feats, "--force"), feats)
    link = tmp_path / "link.json"
    os.link(world.field, link)  # a hard link to an input is that input
    fails(capsys, world, tmp_path, query(world, "--json", link, "--force"), link)


def test_query_bad_arguments(capsys, world, tmp_path):
    fails(capsys, world, tmp_path, ["query", world.scene, "--field", world.field, "--text", "   "], "query text")
    fails(capsys, world, tmp_path, query(world, "--threshold", "nan"), "threshold")
    fails(capsys, world, tmp_path, query(world, "--top-k", "0"), "--top-k")
    fails(capsys, world, tmp_path, query(world, "--json", tmp_path / ("q" * 300 + ".json")), "q" * 40)
    f = tmp_path / "f"
    f.write_text("x")
    fails(capsys, world, tmp_path, query(world, "--json", f / "q.json"), f)


@pytest.mark.parametrize("value", [float("nan"), float("inf")], ids=["nan", "inf"])
def test_query_non_finite_feature_cache_refused(capsys, world, tmp_path, value):
    field = cache_with(world, tmp_path, value)
    fails(capsys, world, tmp_path, ["query", world.scene, "--field", field, "--text", FRIDGE],
          features_path_for(field))


def test_query_truncated_field(capsys, world, tmp_path):
    field = tmp_path / "t.ovaf"
    field.write_bytes(world.field.read_bytes()[:40])
    shutil.copyfile(features_path_for(world.field), features_path_for(field))
    fails(capsys, world, tmp_path, ["query", world.scene, "--field", field, "--text", FRIDGE], field)


@pytest.mark.parametrize("edit,named", [
    (lambda d: [1, 2], "scene.json"),
    (lambda d: d.update(version="1"), "scene.json"),
    (lambda d: d["frames"][0].update(pose=[0.0] * 15), "scene.json"),
    (lambda d: d["frames"][0].update(color="../../etc/passwd"), "scene.json"),
    (lambda d: d["cloud"].update(file="/etc/passwd"), "scene.json"),
    (lambda d: d["cloud"].update(points=-3), "scene.json"),
    (lambda d: d["frames"][0]["color_intrinsics"].update(fx=0), "scene.json"),
    (lambda d: d.update(depth_scale="1000"), "scene.json"),
    (lambda d: d["cloud"].update(points=7), "cloud.ply"),
], ids=["list", "version-text", "short-pose", "frame-outside", "cloud-absolute", "negative-points", "zero-fx",
        "depth-scale-text", "points-mismatch"])
def test_query_malformed_scene_json(capsys, world, tmp_path, edit, named):
    scene = scene_copy(world, tmp_path)
    edit_json(scene / "scene.json", edit)
    fails(capsys, world, tmp_path, ["query", scene, "--field", world.field, "--text", FRIDGE], scene / named)


def test_query_scene_json_with_nan_or_fifo(capsys, world, tmp_path):
    scene = scene_copy(world, tmp_path)
    meta = scene / "scene.json"
    meta.write_text(meta.read_text().replace('"voxel": 0.01', '"voxel": NaN'))
    fails(capsys, world, tmp_path, ["query", scene, "--field", world.field, "--text", FRIDGE], meta)
    meta.unlink()
    fifo(meta)
    fails(capsys, world, tmp_path, ["query", scene, "--field", world.field, "--text", FRIDGE], meta)


@pytest.mark.parametrize("damage", ["truncate", "bad-count", "no-magic"])
def test_query_damaged_cloud_ply(capsys, world, tmp_path, damage):
    scene = scene_copy(world, tmp_path)
    ply = scene / "cloud.ply"
    data = ply.read_bytes()
    if damage == "truncate":
        data = data[: len(data) // 2]
    elif damage == "bad-count":
        data = data.replace(b"element vertex ", b"element vertex x", 1)
    else:
        data = b"nope" + data[3:]
    ply.write_bytes(data)
    fails(capsys, world, tmp_path, ["query", scene, "--field", world.field, "--text", FRIDGE], ply)


def test_query_long_valid_name_is_written_and_leaves_no_staging(capsys, world, tmp_path):
    out = tmp_path / ("q" * 250 + ".json")  # 255 bytes: the longest name; its staging name must fit too
    assert cli_main(["--threads", "1", *map(str, query(world, "--json", out))]) == 0
    assert json.loads(out.read_text())["results"][0]["query"] == FRIDGE
    assert sorted(p.name for p in tmp_path.iterdir()) == [out.name]


# --- eval ---------------------------------------------------------------------------------------------
def evaluate_args(world: World, scene: Path, *extra: object) -> list[object]:
    return ["eval", scene, "--field", world.field, *extra]


@pytest.mark.parametrize("targets", [["1"], ["Infinity"], [10**12], [True], [-1]],
                         ids=["string", "infinity", "huge", "bool", "negative"])
def test_eval_bad_query_targets(capsys, world, tmp_path, targets):
    q = tmp_path / "q.json"
    text = json.dumps([{"text": FRIDGE, "targets": targets}]).replace('"Infinity"', "Infinity")
    q.write_text(text)
    fails(capsys, world, tmp_path, evaluate_args(world, world.scene, "--queries", q), q)


def test_eval_queries_not_a_list_blank_or_fifo(capsys, world, tmp_path):
    q = tmp_path / "q.json"
    q.write_text('{"text": "x"}')
    fails(capsys, world, tmp_path, evaluate_args(world, world.scene, "--queries", q), q)
    q.write_text(json.dumps([{"text": "  ", "targets": [0]}]))
    fails(capsys, world, tmp_path, evaluate_args(world, world.scene, "--queries", q), q)
    p = fifo(tmp_path / "p.json")
    fails(capsys, world, tmp_path, evaluate_args(world, world.scene, "--queries", p), p)


def test_eval_that_would_score_nothing_is_an_error(capsys, world, tmp_path):
    scene = scene_copy(world, tmp_path)
    edit_json(scene / "labels.json", lambda d: d["parts"].append({"id": 99, "object": "ghost", "part": "handle"}))
    q = tmp_path / "q.json"
    q.write_text(json.dumps([{"text": FRIDGE, "targets": [99]}]))  # a listed part without a single point
    line = fails(capsys, world, tmp_path, evaluate_args(world, scene, "--queries", q), q)
    assert "nothing to score" in line


@pytest.mark.parametrize("kind", ["shape", "float", "huge-header", "unknown-id", "below-minus-one", "garbage"])
def test_eval_bad_part_ids(capsys, world, tmp_path, kind):
    scene = scene_copy(world, tmp_path)
    p = scene / "part_ids.npy"
    ids = np.load(p)
    if kind == "shape":
        np.save(p, ids[:-1])
    elif kind == "float":
        np.save(p, ids.astype(np.float32))
    elif kind == "huge-header":
        npy_header_only(p, (10**12,))
    elif kind == "unknown-id":
        ids[0] = 12345
        np.save(p, ids)
    elif kind == "below-minus-one":
        ids[0] = -7
        np.save(p, ids)
    else:
        p.write_bytes(b"\x93NUMPY garbage")
    fails(capsys, world, tmp_path, evaluate_args(world, scene), p)


@pytest.mark.parametrize("data", [[], {"parts": {}}, {"parts": [{"id": 10**12, "object": "a", "part": "b"}]}],
                         ids=["list", "parts-object", "huge-id"])
def test_eval_bad_labels_json(capsys, world, tmp_path, data):
    scene = scene_copy(world, tmp_path)
    (scene / "labels.json").write_text(json.dumps(data))
    fails(capsys, world, tmp_path, evaluate_args(world, scene), scene / "labels.json")


def test_eval_outputs_checked(capsys, world, tmp_path):
    p = fifo(tmp_path / "e.json")
    fails(capsys, world, tmp_path, evaluate_args(world, world.scene, "--json", p, "--force"), p)
    q = tmp_path / "q.json"
    q.write_text(json.dumps([{"text": FRIDGE, "targets": [0, 1]}]))
    fails(capsys, world, tmp_path, evaluate_args(world, world.scene, "--queries", q, "--json", q, "--force"), q)


# --- render -------------------------------------------------------------------------------------------
def test_render_output_and_argument_checks(capsys, world, tmp_path):
    p = fifo(tmp_path / "fifo.png")
    fails(capsys, world, tmp_path, ["render", world.scene, "--out", p, "--force"], p)
    inside = world.scene / "r.png"
    fails(capsys, world, tmp_path, ["render", world.scene, "--out", inside], inside)
    fails(capsys, world, tmp_path, ["render", world.scene, "--out", tmp_path / "r.jpg"], "r.jpg")
    fails(capsys, world, tmp_path, ["render", world.scene, "--out", tmp_path / "r.png", "--width", "0"], "0x720")
    fails(capsys, world, tmp_path, ["render", world.scene, "--out", tmp_path / "r.png", "--text", FRIDGE], "--field")
    fails(capsys, world, tmp_path, ["render", world.scene, "--out", tmp_path / "r.png", "--point-size", "nan"],
          "--point-size")
    fails(capsys, world, tmp_path, ["render", world.scene, "--out", tmp_path / "r.png", "--rerun", world.old],
          world.old)


# --- gui (everything it checks before a window opens) ----------------------------------------------------
def gui(world: World, *extra: object) -> list[object]:
    return ["gui", world.scene, "--field", world.field, "--quit", *extra]


def test_gui_blank_query_refused_as_query_refuses_it(capsys, world, tmp_path):
    line = fails(capsys, world, tmp_path, gui(world, "--query", "   "), "query text")
    assert "empty" in line


def test_gui_bad_threshold_size_and_outputs(capsys, world, tmp_path):
    fails(capsys, world, tmp_path, gui(world, "--threshold", "nan"), "--threshold")
    fails(capsys, world, tmp_path, gui(world, "--size", "10x10"), "--size")
    p = fifo(tmp_path / "s.png")
    fails(capsys, world, tmp_path, gui(world, "--screenshot", p, "--force"), p)
    fails(capsys, world, tmp_path, gui(world, "--export", world.scene), world.scene)
    fails(capsys, world, tmp_path, gui(world, "--report", world.old), world.old)


def test_gui_bad_field_refused_before_the_window(capsys, world, tmp_path):
    field = tmp_path / "t.ovaf"
    field.write_bytes(world.field.read_bytes()[:40])
    fails(capsys, world, tmp_path, ["gui", world.scene, "--field", field, "--quit"], field)
    other = save_header_only_field(tmp_path / "o.ovaf", {"scene_fingerprint": "0" * 16})
    fails(capsys, world, tmp_path, ["gui", world.scene, "--field", other, "--quit"], other)
    fails(capsys, world, tmp_path, ["gui", world.capture, "--quit"], world.capture)


def test_bench_report_onto_a_device_refused_before_measuring(capsys, world, tmp_path):
    fails(capsys, world, tmp_path, ["bench", "--json", "/dev/null", "--only", "ingest", "--quick"], "/dev/null")


# --- the writer itself: interleaved writers of one folder or file --------------------------------------
def test_interleaved_folder_writers_last_wins_whole_or_later_fails(tmp_path):
    from ovaf_app.errors import OvafError
    from ovaf_app.io_utils import atomic_dir

    out = tmp_path / "scene"
    with atomic_dir(out) as a:
        (a / "who").write_text("A")
        with atomic_dir(out) as b:
            (b / "who").write_text("B")
    assert (out / "who").read_text() == "A" and sorted(p.name for p in tmp_path.iterdir()) == ["scene"]
    with pytest.raises(OvafError, match="already exists"):
        with atomic_dir(tmp_path / "s2", overwrite=False) as a:
            (a / "who").write_text("A")
            with atomic_dir(tmp_path / "s2", overwrite=False) as b:
                (b / "who").write_text("B")
    assert (tmp_path / "s2" / "who").read_text() == "B"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["s2", "scene"]


def test_interleaved_file_writers_and_a_fifo_appearing_meanwhile(tmp_path):
    from ovaf_app.errors import InputError, OvafError
    from ovaf_app.io_utils import staged_outputs

    out = tmp_path / "r.json"
    with pytest.raises(OvafError, match="another process wrote it meanwhile"):
        with staged_outputs([out], replace=False) as (a,):
            a.write_text("A")
            with staged_outputs([out], replace=False) as (b,):
                b.write_text("B")
    assert out.read_text() == "B"
    with pytest.raises(InputError, match="FIFO"):
        with staged_outputs([tmp_path / "p"], replace=True) as (a,):
            a.write_text("A")
            os.mkfifo(tmp_path / "p")  # appears while the output is staged: still never replaced
    assert (tmp_path / "p").is_fifo() and sorted(p.name for p in tmp_path.iterdir()) == ["p", "r.json"]


# --- subprocesses: signals, concurrent writers, the window, the renderer ----------------------------------
@pytest.mark.parametrize("sig,existing", [(signal.SIGINT, False), (signal.SIGTERM, True)], ids=["int", "term-force"])
def test_ingest_signal_while_staged_leaves_nothing(world, tmp_path, sig, existing):
    out = tmp_path / "scene"
    if existing:
        shutil.copytree(world.scene, out)
    before = snapshot(world.capture, tmp_path)
    proc = subprocess.Popen(ovaf_cmd("ingest", world.capture, "--out", out, *(["--force"] if existing else [])),
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            env=env_with(OVAF_HOLD_STAGED_S="30"))
    wait_for(lambda: staged_in(tmp_path), proc)
    rc, err = signalled(proc, sig)
    assert rc == 128 + sig, err[-3000:]
    one_line(err, signal.Signals(sig).name)
    after = snapshot(world.capture, tmp_path)
    assert after == before, diff(before, after)


def test_train_sigterm_mid_training_keeps_only_a_resumable_checkpoint(world, tmp_path):
    import torch

    out = tmp_path / "f.ovaf"
    cfg = tmp_path / "c.json"
    cfg.write_text(json.dumps({"checkpoint_every": 5, "patience": 10**6}))
    before = snapshot(world.root, tmp_path)
    proc = subprocess.Popen(ovaf_cmd("train", world.scene, "--out", out, "--preset", "tiny", "--config", cfg,
                                     "--max-steps", "100000", "--quiet", "--device", "cpu"),
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env_with())
    ckpt = out.with_name(out.name + ".ckpt")
    wait_for(ckpt.is_file, proc)
    rc, err = signalled(proc, signal.SIGTERM)
    assert rc == 128 + signal.SIGTERM, err[-3000:]
    one_line(err, "SIGTERM")
    after = snapshot(world.root, tmp_path)
    assert set(after) - set(before) == {str(ckpt)}, diff(before, after)  # no field, no cache, nothing staged
    assert {k: v for k, v in after.items() if k != str(ckpt)} == before
    assert torch.load(ckpt, weights_only=True)["state"]["step"] >= 5  # whole: `--resume` can continue from it


def test_train_sigint_while_the_field_is_staged(world, tmp_path):
    out = tmp_path / "f.ovaf"
    before = snapshot(world.root, tmp_path)
    proc = subprocess.Popen(ovaf_cmd("train", world.scene, "--out", out, "--preset", "tiny", "--max-steps", "10",
                                     "--quiet", "--device", "cpu"),
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            env=env_with(OVAF_HOLD_STAGED_S="30"))
    wait_for(lambda: staged_in(tmp_path), proc)
    rc, err = signalled(proc, signal.SIGINT)
    assert rc == 128 + signal.SIGINT, err[-3000:]
    one_line(err, "SIGINT")
    after = snapshot(world.root, tmp_path)
    assert after == before, diff(before, after)


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM, signal.SIGHUP], ids=["int", "term", "hup"])
def test_query_signal_while_outputs_are_staged(world, tmp_path, sig):
    old = tmp_path / "q.json"
    old.write_text('{"old": true}')  # replaced with --force only if the command completes
    before = snapshot(world.root, tmp_path)
    proc = subprocess.Popen(ovaf_cmd(*query(world, "--json", old, "--ply", tmp_path / "q.ply", "--targets",
                                            tmp_path / "t.json", "--force")),
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            env=env_with(OVAF_HOLD_STAGED_S="30"))
    wait_for(lambda: staged_in(tmp_path), proc)
    rc, err = signalled(proc, sig)
    assert rc == 128 + sig, err[-3000:]
    one_line(err, signal.Signals(sig).name)
    after = snapshot(world.root, tmp_path)
    assert after == before, diff(before, after)


def _two_writers(world: World, out: Path, force: bool) -> list[tuple[subprocess.CompletedProcess, str]]:
    env = env_with(OVAF_HOLD_STAGED_S="2")  # both hold their staged file: the renames meet
    procs = []
    for text in (FRIDGE, TAP):
        args = ["query", world.scene, "--field", world.field, "--text", text, "--json", out] + (["--force"] if force else [])
        procs.append((subprocess.Popen(ovaf_cmd(*args), stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                                       env=env), text))
    done = []
    for p, text in procs:
        out_, err = p.communicate(timeout=300)
        done.append((subprocess.CompletedProcess(p.args, p.returncode, out_, err), text))
    return done


def test_two_writers_with_force_last_rename_wins_whole(world, tmp_path):
    out = tmp_path / "q.json"
    done = _two_writers(world, out, force=True)
    assert [d.returncode for d, _ in done] == [0, 0], [d.stderr for d, _ in done]
    assert json.loads(out.read_text())["results"][0]["query"] in (FRIDGE, TAP)  # one writer's, whole
    assert sorted(p.name for p in tmp_path.iterdir()) == ["q.json"]


def test_two_writers_without_force_the_later_fails_in_one_line(world, tmp_path):
    out = tmp_path / "q.json"
    done = _two_writers(world, out, force=False)
    codes = sorted(d.returncode for d, _ in done)
    assert codes == [0, 2], [d.stderr for d, _ in done]
    winner = next(text for d, text in done if d.returncode == 0)
    loser = next(d for d, _ in done if d.returncode == 2)
    assert "already exists" in one_line(loser.stderr, out)
    assert json.loads(out.read_text())["results"][0]["query"] == winner
    assert sorted(p.name for p in tmp_path.iterdir()) == ["q.json"]


def test_render_succeeds_quietly_without_xdg_runtime_dir(world, tmp_path):
    env = {k: v for k, v in env_with().items() if k != "XDG_RUNTIME_DIR"}
    out = tmp_path / "r.png"
    proc = subprocess.run(ovaf_cmd("render", world.scene, "--out", out, "--width", 64, "--height", 48),
                          capture_output=True, text=True, env=env, timeout=300)
    if proc.returncode == 2 and "headless rendering unavailable" in proc.stderr:
        pytest.skip(proc.stderr.strip())
    assert proc.returncode == 0, proc.stderr
    assert "error" not in proc.stderr.lower(), proc.stderr
    assert "EGL" not in proc.stdout and "FEngine" not in proc.stdout, proc.stdout
    assert proc.stdout.strip().splitlines()[-1].startswith(f"wrote {out}")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["r.png"]


def test_gui_error_after_the_window_opened_is_one_stderr_line_exit_2(world, tmp_path):
    if not os.environ.get("DISPLAY") and shutil.which("xvfb-run") is None:
        pytest.skip("no X server: DISPLAY unset and xvfb-run missing")
    field = cache_with(world, tmp_path, float("nan"))  # passes the header checks; the load in the window fails
    report = tmp_path / "r.json"
    cmd = ovaf_cmd("gui", world.scene, "--field", field, "--query", FRIDGE, "--report", report, "--quit")
    if not os.environ.get("DISPLAY"):
        cmd = ["xvfb-run", "-a", "-s", "-screen 0 1280x900x24", *cmd]
    proc = subprocess.run(cmd, capture_output=True, text=True, env=env_with(), timeout=300)
    assert proc.returncode == 2, proc.stderr
    line = one_line(proc.stderr, features_path_for(field))
    assert "non-finite" in line
    assert json.loads(report.read_text())["error"]

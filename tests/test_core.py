"""Core contracts: PLY round trip, fusion, scene folder, feature cache, atomic writes, CLI errors."""
from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from conftest import plane_frame
from ovaf_app.field.features import FeatureCache
from ovaf_app.io_utils import atomic_path
from ovaf_app.scene.fusion import FusionConfig, fuse_frames
from ovaf_app.scene.model import Scene
from ovaf_app.scene.ply import read_cloud_ply, read_ply, write_cloud_ply
from ovaf_app.scene.store import SceneStore, write_scene

ROOT = Path(__file__).resolve().parents[1]


def test_ply_round_trip_with_extras(tmp_path):
    rng = np.random.default_rng(0)
    xyz = rng.normal(size=(100, 3)).astype(np.float32)
    rgb = rng.integers(0, 255, (100, 3)).astype(np.uint8)
    nrm = rng.normal(size=(100, 3)).astype(np.float32)
    write_cloud_ply(tmp_path / "c.ply", xyz, rgb, nrm, extra={"score": np.arange(100, dtype=np.float32)})
    x2, c2, n2 = read_cloud_ply(tmp_path / "c.ply")
    np.testing.assert_array_equal(x2, xyz)
    np.testing.assert_array_equal(c2, rgb)
    np.testing.assert_array_equal(n2, nrm)
    header = (tmp_path / "c.ply").read_bytes()[:400].decode("ascii", "replace")
    assert "property float x" in header and "property uchar red" in header and "property float nx" in header
    assert read_ply(tmp_path / "c.ply")["score"][7] == 7.0



def test_ply_with_non_finite_points_is_refused_and_broken_normals_become_unknown(tmp_path):
    from ovaf_app.errors import InputError

    xyz = np.zeros((5, 3), np.float32) + np.arange(5, dtype=np.float32)[:, None]
    nrm = np.tile(np.float32([0, 0, 1]), (5, 1))
    nrm[1] = np.nan
    write_cloud_ply(tmp_path / "ok.ply", xyz, np.zeros((5, 3), np.uint8), nrm)
    _, _, n2 = read_cloud_ply(tmp_path / "ok.ply")
    assert np.isfinite(n2).all() and not n2[1].any() and n2[0, 2] == 1
    xyz[2, 1] = np.inf
    xyz[4, 0] = np.nan
    write_cloud_ply(tmp_path / "bad.ply", xyz, np.zeros((5, 3), np.uint8), nrm)
    with pytest.raises(InputError, match=r"bad\.ply.*2 of 5 vertices have non-finite"):
        read_cloud_ply(tmp_path / "bad.ply")

def test_fusion_plane_is_voxelised_and_normals_face_camera():
    cloud = fuse_frames([plane_frame(0), plane_frame(1)], FusionConfig(voxel=0.01))
    assert len(cloud) > 100
    np.testing.assert_allclose(cloud.xyz[:, 2], 1.0, atol=0.006)
    # Two identical frames fuse to the same voxels as one.
    assert len(cloud) == len(fuse_frames([plane_frame(0)], FusionConfig(voxel=0.01)))
    # The camera sits at the origin looking down +z: normals point back at it (-z).
    assert np.median(cloud.normals[:, 2]) < -0.99


def test_scene_folder_round_trip(tmp_path):
    frames = [plane_frame(i, z=1.0 + 0.1 * i) for i in range(3)]
    out = write_scene(Scene("plane", frames, source={"format": "test"}), tmp_path / "s", FusionConfig(voxel=0.02),
                      color_ext=".png")
    store = SceneStore(out)
    assert len(store) == 3 and len(store.cloud()) > 0 and len(store.fingerprint) == 16
    fr = store.load_frame(2)
    np.testing.assert_array_equal(fr.rgb, frames[2].rgb)
    np.testing.assert_allclose(fr.depth, frames[2].depth, atol=1e-3)
    assert not store.has_ground_truth
    assert not list(tmp_path.glob(".s.*")), "temp folder left behind"


def test_feature_cache_similarity_matches_dense_cosine(tmp_path):
    rng = np.random.default_rng(1)
    basis = rng.normal(size=(8, 48))  # features of rank 8 in 48-d
    feats = rng.normal(size=(500, 8)) @ basis
    q = rng.normal(size=48)
    cache = FeatureCache.from_dense({"affordance": feats}, {"scene_fingerprint": "x"}, rank=16)
    cache.save(tmp_path / "f.safetensors")
    loaded = FeatureCache.load(tmp_path / "f.safetensors")
    want = feats @ q / (np.linalg.norm(feats, axis=1) * np.linalg.norm(q))
    np.testing.assert_allclose(loaded.similarity("affordance", q), want, atol=3e-3)
    assert loaded.meta["scene_fingerprint"] == "x"


def test_feature_basis_spans_the_top_singular_subspace():
    """compress takes its basis from the Gram matrix's eigenvectors: orthonormal, and the subspace of the
    sample's top right-singular vectors (the SVD it replaces)."""
    import torch

    from ovaf_app.field.features import HeadFeatures

    rng = np.random.default_rng(2)
    labels = rng.normal(size=(40, 96))
    mix = rng.dirichlet(np.full(40, 0.3), size=5000)
    feats = mix @ labels + 0.02 * rng.normal(size=(5000, 96))
    hf = HeadFeatures.compress(feats, 12)
    b = hf.basis.numpy().astype(np.float64)
    assert b.shape == (96, 12)
    np.testing.assert_allclose(b.T @ b, np.eye(12), atol=1e-5)
    unit = feats / np.linalg.norm(feats, axis=1, keepdims=True)
    top = np.linalg.svd(unit, full_matrices=False)[2][:12].T
    assert np.linalg.svd(top.T @ b, compute_uv=False).min() > 0.9999
    assert torch.isfinite(hf.coef.float()).all()


def test_atomic_path_leaves_nothing_on_failure(tmp_path):
    with pytest.raises(RuntimeError):
        with atomic_path(tmp_path / "x.json") as tmp:
            tmp.write_text("half")
            raise RuntimeError("boom")
    assert list(tmp_path.iterdir()) == []


def test_atomic_writes_name_the_target_when_the_place_refuses(tmp_path):
    from ovaf_app.errors import InputError
    from ovaf_app.io_utils import atomic_dir
    from ovaf_app.io_checks import check_name, check_writable

    blocker = tmp_path / "a-file"
    blocker.write_text("x")
    for ctx in (atomic_path, atomic_dir):
        with pytest.raises(OSError) as err:
            with ctx(blocker / "sub" / "out.json"):
                pass
        assert err.value.filename == str(blocker / "sub" / "out.json")
    with pytest.raises(InputError, match="a-file is not a folder"):
        check_name(blocker / "out.json")
    with pytest.raises(InputError, match="is a folder"):
        check_writable(tmp_path, force=True)
    assert check_name(tmp_path / "new" / "deeper" / "x.json") == tmp_path / "new" / "deeper" / "x.json"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a-file"]  # the probes leave nothing behind


@pytest.mark.parametrize("command", ["ingest", "train"])
def test_cli_unwritable_output_fails_first_with_one_line(tmp_path, command):
    blocker = tmp_path / "out" / "a-file"
    blocker.parent.mkdir()
    blocker.write_text("x")
    if command == "ingest":
        args = ["ingest", "--synthetic", "kitchen", "--out", str(blocker / "scene")]
    else:  # a real (tiny) scene, so the output check is what stops it, before any labelling
        from ovaf_app.eval.oracle import make_scene

        args = ["train", str(make_scene(tmp_path / "scene")), "--out", str(blocker / "f.ovaf")]
    proc = subprocess.run([sys.executable, str(ROOT / "app.py"), *args], capture_output=True, text=True, timeout=120)
    assert proc.returncode == 2, proc.stderr
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in proc.stderr and "a-file is not a folder" in lines[0], lines
    assert [p.name for p in blocker.parent.iterdir()] == ["a-file"]
    if command == "train":
        assert not any((tmp_path / "scene" / "cache").glob("labels-*"))  # refused before labelling


@pytest.mark.parametrize("argv, message", [
    (["ingest", "--synthetic", "kitchen", "--voxel", "nan"], "--voxel"),
    (["ingest", "--synthetic", "kitchen", "--voxel", "-0.01"], "--voxel"),
    (["ingest", "--synthetic", "kitchen", "--max-depth", "-1"], "--max-depth"),
    (["ingest", "--synthetic", "kitchen", "--max-depth", "nan"], "--max-depth"),
    (["train", "{scene}", "--out", "{out}.ovaf", "--max-steps", "0"], "--max-steps"),
    (["train", "{scene}", "--out", "{out}.ovaf", "--max-steps", "-5"], "--max-steps"),
    (["render", "{scene}", "--out", "{out}.png", "--point-size", "nan"], "--point-size"),
    (["render", "{scene}", "--out", "{out}.png", "--point-size", "-3"], "--point-size"),
])
def test_cli_bad_numbers_are_refused_before_any_work(tmp_path, capsys, argv, message):
    from ovaf_app.cli import main as cli_main
    from ovaf_app.eval.oracle import make_scene

    scene = make_scene(tmp_path / "scene") if "{scene}" in argv else None
    args = [a.format(scene=scene, out=tmp_path / "out") for a in argv]
    if args[0] == "ingest":
        args += ["--out", str(tmp_path / "out")]
    assert cli_main(args) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and message in err[0], err
    assert not list(tmp_path.glob("out*"))


def test_cli_bad_input_is_one_line_exit_2(tmp_path):
    proc = subprocess.run([sys.executable, str(ROOT / "app.py"), "ingest", str(tmp_path / "nope"), "--out", str(tmp_path / "o")],
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode == 2, proc.stderr
    assert len(proc.stderr.strip().splitlines()) == 1 and "Traceback" not in proc.stderr


def test_cli_threads_option_sets_torch_threads_and_rejects_zero(tmp_path):
    code = ("import sys, torch; from ovaf_app.cli import main, _command_words; "
            "assert _command_words(['--threads', '1', '--debug']) == []; "
            "rc = main(['--threads', '1', 'ingest', sys.argv[1], '--out', sys.argv[2]]); "
            "print(rc, torch.get_num_threads())")
    proc = subprocess.run([sys.executable, "-c", code, str(tmp_path / "nope"), str(tmp_path / "o")], cwd=ROOT,
                          capture_output=True, text=True, timeout=120)
    assert proc.stdout.split() == ["2", "1"], proc.stderr
    bad = subprocess.run([sys.executable, str(ROOT / "app.py"), "--threads", "0", "bench"], capture_output=True, text=True,
                         timeout=120)
    assert bad.returncode == 2 and "--threads" in bad.stderr and "Traceback" not in bad.stderr


def test_frozen_gc_hides_existing_objects_and_restores_them():
    import gc

    from ovaf_app.runtime import frozen_gc

    assert gc.get_freeze_count() == 0
    with frozen_gc():
        assert gc.get_freeze_count() > 1000  # the imported modules' objects
        cycle: list = []
        cycle.append(cycle)  # garbage made inside the block is still collected
        del cycle
        assert gc.collect() >= 1
    assert gc.get_freeze_count() == 0


def test_allocator_tuning_applies_once_on_glibc():
    import platform
    import sys

    from ovaf_app.runtime import keep_freed_memory

    ok = keep_freed_memory()
    assert ok is keep_freed_memory()  # idempotent
    if sys.platform.startswith("linux") and platform.libc_ver()[0] == "glibc":
        assert ok

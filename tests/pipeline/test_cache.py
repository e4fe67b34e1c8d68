"""Tests of stage keys and of the on-disk cache (atomic entries, verification, concurrency)."""

from __future__ import annotations

import hashlib
import json
import multiprocessing
import os
import pickle
import time
from pathlib import Path

import pytest
from omegaconf import OmegaConf

from pipeline.cache import (
    MANIFEST,
    Cache,
    CacheCorruptionWarning,
    StageKey,
    atomic_save_npz,
    atomic_write_json,
    stage_key,
    sweep_stale_tmp,
)
from pipeline.stage import Stage, read_params

RENDER = Stage(
    name="render", version=1, reads=("dataset.name", "render.resolution", "seed"), writes=("views.bin", "meta.json")
)
GUIDED = Stage(name="guided", version=1, reads=("guidance.lambda_g",), needs=("render",), writes=("shape.bin",))
SIMPLE = Stage(name="simple", version=1, reads=("seed",), writes=("a.bin",))


def make_cfg(**overrides: object):
    """A config shaped like the project's, with dotted overrides applied."""
    cfg = OmegaConf.create(
        {
            "dataset": {"name": "synthetic30", "root": "/data/a"},
            "render": {"resolution": 64, "views": [0, 1]},
            "guidance": {"lambda_g": 4},
            "seed": 0,
            "paths": {"output_dir": "/tmp/run1"},
            "tracking": {"uri": "sqlite:///a.db"},
            "hydra": {"run": {"dir": "outputs/2024-01-01"}},
        }
    )
    for key, value in overrides.items():
        OmegaConf.update(cfg, key, value, force_add=True)
    return cfg


def write_render_entry(cache: Cache, key: StageKey, object_id: str = "obj0") -> Path:
    """Publish a small render entry and return its folder."""
    with cache.writer(RENDER, key, object_id) as tmp:
        (tmp / "views.bin").write_bytes(os.urandom(1000))
        (tmp / "meta.json").write_text('{"n": 2}')
    return cache.entry_dir(RENDER.name, key, object_id)


# Keys -------------------------------------------------------------------------------------------


def test_key_is_stable_and_ignores_undeclared_keys() -> None:
    base = stage_key(RENDER, make_cfg())
    assert base == stage_key(RENDER, make_cfg())
    assert len(base) == 64 and base.short == base[:16]
    undeclared = {
        "paths.output_dir": "/tmp/run2",
        "tracking.uri": "http://x",
        "hydra.run.dir": "elsewhere",
        "dataset.root": "/b",
        "render.views": [5],
    }
    for key, value in undeclared.items():
        assert stage_key(RENDER, make_cfg(**{key: value})) == base, key


@pytest.mark.parametrize("key,value", [("dataset.name", "gso30"), ("render.resolution", 128), ("seed", 1)])
def test_key_changes_with_declared_values(key: str, value: object) -> None:
    assert stage_key(RENDER, make_cfg(**{key: value})) != stage_key(RENDER, make_cfg())


def test_key_changes_with_version_and_upstream() -> None:
    cfg = make_cfg()
    bumped = Stage(name="render", version=2, reads=RENDER.reads, writes=RENDER.writes)
    assert stage_key(bumped, cfg) != stage_key(RENDER, cfg)
    up1, up2 = stage_key(RENDER, cfg), stage_key(RENDER, make_cfg(seed=1))
    assert stage_key(GUIDED, cfg, {"render": up1}) != stage_key(GUIDED, cfg, {"render": up2})
    assert stage_key(GUIDED, cfg, {"render": up1}).payload["upstream"] == {"render": up1}


def test_integral_floats_share_a_key_with_ints() -> None:
    key = stage_key(GUIDED, make_cfg(), {"render": "0" * 64})
    assert stage_key(GUIDED, make_cfg(**{"guidance.lambda_g": 4.0}), {"render": "0" * 64}) == key
    assert stage_key(GUIDED, make_cfg(**{"guidance.lambda_g": 4.5}), {"render": "0" * 64}) != key
    assert key.payload["params"] == {"guidance.lambda_g": 4}


def test_missing_declared_key_is_loud() -> None:
    cfg = make_cfg()
    del cfg.render["resolution"]
    with pytest.raises(KeyError, match="render.resolution"):
        stage_key(RENDER, cfg)
    with pytest.raises(KeyError, match="seed"):
        read_params(RENDER, make_cfg(seed="???"))


def test_upstream_keys_must_match_needs_exactly() -> None:
    cfg = make_cfg()
    with pytest.raises(KeyError, match="render"):
        stage_key(GUIDED, cfg, {})
    with pytest.raises(ValueError, match="sample_prior"):
        stage_key(GUIDED, cfg, {"render": "0" * 64, "sample_prior": "1" * 64})
    with pytest.raises(ValueError, match="full stage key"):
        stage_key(GUIDED, cfg, {"render": "abc"})


def test_stage_refuses_keys_that_must_not_define_artifacts() -> None:
    for bad in ("hydra.run.dir", "paths.output_dir", "tracking.uri"):
        with pytest.raises(ValueError, match=bad):
            Stage(name="x", version=1, reads=(bad,))


def test_stage_key_pickles_with_its_payload() -> None:
    key = stage_key(RENDER, make_cfg())
    clone = pickle.loads(pickle.dumps(key))
    assert clone == key and isinstance(clone, StageKey) and clone.payload == key.payload


# Entries ----------------------------------------------------------------------------------------


def test_writer_publishes_entry_with_manifest(tmp_path: Path) -> None:
    cache = Cache(tmp_path)
    key = stage_key(RENDER, make_cfg())
    entry = write_render_entry(cache, key)
    assert entry == tmp_path / "render" / key.short / "obj0"
    manifest = json.loads((entry / MANIFEST).read_text())
    assert (manifest["key"], manifest["full_key"], manifest["object"]) == (key.short, key, "obj0")
    assert manifest["version"] == 1 and manifest["upstream"] == {}
    assert manifest["params"] == {"dataset.name": "synthetic30", "render.resolution": 64, "seed": 0}
    for name in RENDER.writes:
        data = (entry / name).read_bytes()
        assert manifest["files"][name] == {"size": len(data), "sha256": hashlib.sha256(data).hexdigest()}
    assert cache.is_complete(RENDER, key, "obj0")
    assert [p.name for p in entry.parent.iterdir() if p.name.startswith(".tmp-")] == []


def test_exception_inside_writer_leaves_nothing(tmp_path: Path) -> None:
    cache = Cache(tmp_path)
    key = stage_key(RENDER, make_cfg())
    with pytest.raises(ZeroDivisionError):
        with cache.writer(RENDER, key, "obj0") as tmp:
            (tmp / "views.bin").write_bytes(b"x")
            1 / 0
    with pytest.raises(RuntimeError, match="meta.json"):
        with cache.writer(RENDER, key, "obj0") as tmp:
            (tmp / "views.bin").write_bytes(b"x")
    assert [p.name for p in cache.key_dir("render", key).iterdir() if not p.name.endswith(".lock")] == []
    assert not cache.is_complete(RENDER, key, "obj0")


@pytest.mark.parametrize("damage", ["truncate", "edit", "delete_manifest", "garble_manifest"])
def test_damaged_entry_is_reported_and_removed(tmp_path: Path, damage: str) -> None:
    cache = Cache(tmp_path)
    key = stage_key(RENDER, make_cfg())
    entry = write_render_entry(cache, key)
    views = entry / "views.bin"
    if damage == "truncate":
        views.write_bytes(views.read_bytes()[:10])
    elif damage == "edit":
        data = bytearray(views.read_bytes())
        data[0] ^= 0xFF
        views.write_bytes(bytes(data))
    elif damage == "delete_manifest":
        (entry / MANIFEST).unlink()
    else:
        (entry / MANIFEST).write_text("{not json")
    with pytest.warns(CacheCorruptionWarning, match="obj0"):
        assert not cache.is_complete(RENDER, key, "obj0")
    assert not entry.exists()
    write_render_entry(cache, key)
    assert cache.is_complete(RENDER, key, "obj0")


def test_missing_lists_incomplete_ids_in_order(tmp_path: Path) -> None:
    cache = Cache(tmp_path)
    key = stage_key(RENDER, make_cfg())
    write_render_entry(cache, key, "b")
    (cache.entry_dir("render", key, "c")).mkdir(parents=True)
    with pytest.warns(CacheCorruptionWarning, match="no manifest"):
        assert cache.missing(RENDER, key, ["a", "b", "c"]) == ["a", "c"]
    assert not cache.entry_dir("render", key, "c").exists()


def test_writer_replaces_an_incomplete_entry(tmp_path: Path) -> None:
    cache = Cache(tmp_path)
    key = stage_key(RENDER, make_cfg())
    cache.entry_dir("render", key, "obj0").mkdir(parents=True)
    with pytest.warns(CacheCorruptionWarning):
        entry = write_render_entry(cache, key)
    assert cache.is_complete(RENDER, key, "obj0") and (entry / MANIFEST).is_file()


def _write_same_entry(root: str, key: StageKey, barrier: multiprocessing.synchronize.Barrier) -> None:
    """Child process: write a fixed entry, meeting the other writer just before publishing."""
    with Cache(root).writer(SIMPLE, key, "obj") as tmp:
        (tmp / "a.bin").write_bytes(b"same content" * 1000)
        barrier.wait(timeout=30)


def _compute_once(root: str, key: StageKey, marks: str, barrier: multiprocessing.synchronize.Barrier) -> None:
    """Child process: the lock-check-compute pattern; leaves a mark when it computed."""
    cache = Cache(root)
    barrier.wait(timeout=30)
    with cache.lock(SIMPLE, key, "obj"):
        if cache.is_complete(SIMPLE, key, "obj"):
            return
        with cache.writer(SIMPLE, key, "obj") as tmp:
            time.sleep(0.3)
            (tmp / "a.bin").write_bytes(b"computed")
        (Path(marks) / str(os.getpid())).touch()


def _run_two(target, *args) -> None:
    """Run `target(*args)` in two spawned processes at once; both must succeed."""
    ctx = multiprocessing.get_context("spawn")
    procs = [ctx.Process(target=target, args=args) for _ in range(2)]
    for proc in procs:
        proc.start()
    for proc in procs:
        proc.join(timeout=60)
    assert [proc.exitcode for proc in procs] == [0, 0]


def test_concurrent_writers_end_with_one_complete_entry(tmp_path: Path) -> None:
    key = stage_key(SIMPLE, make_cfg())
    _run_two(_write_same_entry, str(tmp_path), key, multiprocessing.get_context("spawn").Barrier(2))
    cache = Cache(tmp_path)
    key_dir = cache.key_dir("simple", key)
    assert sorted(p.name for p in key_dir.iterdir()) == [".obj.lock", "obj"]
    assert cache.is_complete(SIMPLE, key, "obj")
    assert (key_dir / "obj" / "a.bin").read_bytes() == b"same content" * 1000


def test_lock_lets_one_process_compute_and_the_other_reuse(tmp_path: Path) -> None:
    key = stage_key(SIMPLE, make_cfg())
    marks = tmp_path / "marks"
    marks.mkdir()
    _run_two(_compute_once, str(tmp_path / "cache"), key, str(marks), multiprocessing.get_context("spawn").Barrier(2))
    assert len(list(marks.iterdir())) == 1
    assert Cache(tmp_path / "cache").is_complete(SIMPLE, key, "obj")


# Helpers ----------------------------------------------------------------------------------------


def test_atomic_writes_land_at_the_exact_path(tmp_path: Path) -> None:
    import numpy as np

    atomic_write_json(tmp_path / "sub" / "a.json", {"b": 1, "a": [1.5]})
    assert json.loads((tmp_path / "sub" / "a.json").read_text()) == {"a": [1.5], "b": 1}
    atomic_save_npz(tmp_path / "grid.bin", occ=np.ones((2, 2)))
    assert np.load(tmp_path / "grid.bin")["occ"].sum() == 4
    assert sorted(p.name for p in tmp_path.iterdir()) == ["grid.bin", "sub"]


def test_sweep_removes_only_old_tmp_dirs_of_dead_owners(tmp_path: Path) -> None:
    key_dir = tmp_path / "render" / ("0" * 16)
    host = os.uname().nodename
    dead = key_dir / f".tmp-obj@{host}~999999999~ab12"
    alive = key_dir / f".tmp-obj@{host}~{os.getpid()}~ab12"
    young = key_dir / f".tmp-obj@{host}~999999999~cd34"
    for path in (dead, alive, young):
        path.mkdir(parents=True)
    old = time.time() - 7200
    for path in (dead, alive):
        os.utime(path, (old, old))
    assert sweep_stale_tmp(tmp_path, max_age_s=3600) == [dead]
    assert alive.exists() and young.exists()


def test_derived_folder_is_built_once_and_rebuilt_without_its_manifest(tmp_path: Path) -> None:
    cache, builds = Cache(tmp_path), []

    def build(folder: Path) -> None:
        builds.append(folder)
        (folder / "page.png").write_bytes(b"png")

    first = cache.derived("figures", "ab" * 32, build)
    assert (first / "page.png").read_bytes() == b"png" and (first / MANIFEST).is_file()
    assert cache.derived("figures", "ab" * 32, build) == first and len(builds) == 1
    (first / MANIFEST).unlink()
    assert cache.derived("figures", "ab" * 32, build) == first and len(builds) == 2
    assert [p.name for p in first.parent.iterdir()] == [first.name], "no temporary folder left"


def test_failed_derived_build_publishes_nothing(tmp_path: Path) -> None:
    def build(folder: Path) -> None:
        (folder / "half.png").write_bytes(b"p")
        raise RuntimeError("drawing failed")

    with pytest.raises(RuntimeError, match="drawing failed"):
        Cache(tmp_path).derived("figures", "cd" * 32, build)
    assert list((tmp_path / "_figures").iterdir()) == []


def test_sweep_removes_stale_tmp_dirs_of_derived_folders(tmp_path: Path) -> None:
    dead = tmp_path / "_figures" / f".tmp-0123456789abcdef@{os.uname().nodename}~999999999~ab12"
    dead.mkdir(parents=True)
    old = time.time() - 7200
    os.utime(dead, (old, old))
    assert sweep_stale_tmp(tmp_path, max_age_s=3600) == [dead]

"""The on-disk artifact cache: stage keys, atomic writes, verified per-object entries.

Layout: `<root>/<stage>/<key16>/<object_id>/` holds the files a stage writes for one object plus
`manifest.json`, written last, with each file's size and sha256. `<root>/_<kind>/<digest16>/`
holds a folder derived from complete entries (a run's figure pages), published the same way. An entry appears under its final
name only by an atomic rename of a finished temporary folder, so a reader never sees half an entry;
an entry that fails verification later (truncated, edited, no manifest) is removed with a warning
and rebuilt by the next run.

Key choice (what makes two configs share cache): the key is the sha256 of the canonical JSON of
{stage, version, code, params, upstream}; code is the digest of the source the stage runs
(`pipeline.sources`). Canonical JSON sorts keys, has no whitespace, writes floats with
Python's shortest round-trip repr, and turns integral floats into ints first, so
`guidance.lambda_g=4` and `=4.0` share an entry while 0.1 and 0.10000001 do not. Only the keys a
stage declares enter its params, so paths, tracking settings, timestamps and hydra.* never do.
The object id is not hashed: it names the entry folder inside the key folder.
"""

from __future__ import annotations

import contextlib
import enum
import fcntl
import hashlib
import json
import os
import re
import secrets
import shutil
import socket
import threading
import time
import warnings
from collections.abc import Callable, Iterable, Iterator, Mapping
from datetime import datetime, timezone
from pathlib import Path
from typing import Any

from omegaconf import DictConfig

from pipeline.sources import source_digest, target_modules
from pipeline.stage import Stage, read_params
from stages.atomic import (atomic_save_npz, atomic_write_bytes, atomic_write_json, atomic_write_text, write_report,  # noqa: F401
                           fsync_dir)

MANIFEST = "manifest.json"
SHORT_KEY_LEN = 16
TMP_PREFIX = ".tmp-"
_FULL_KEY_RE = re.compile(r"^[0-9a-f]{64}$")
_OBJECT_ID_RE = re.compile(r"^[A-Za-z0-9_][A-Za-z0-9_.+=-]{0,199}$")
_HASH_CHUNK = 1 << 20
_held_locks = threading.local()


def pid_alive(pid: int) -> bool:
    """Whether a process with this id exists on this host (a reused pid reads as alive)."""
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


class CacheCorruptionWarning(UserWarning):
    """Issued when a cache entry fails verification and is removed so that it is rebuilt."""


# Keys ------------------------------------------------------------------------------------------


def _canonical(value: Any) -> Any:
    """Normalise a resolved config value for hashing: integral floats become ints, tuples lists."""
    if isinstance(value, enum.Enum):
        return value.name
    if value is None or isinstance(value, (bool, int, str)):
        return value
    if isinstance(value, float):
        return int(value) if value.is_integer() else value
    if isinstance(value, Mapping):
        if not all(isinstance(k, str) for k in value):
            raise TypeError(f"cannot hash a mapping with non-string keys: {list(value)!r}")
        return {k: _canonical(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_canonical(v) for v in value]
    raise TypeError(f"cannot hash a config value of type {type(value).__name__}: {value!r}")


def canonical_json(value: Any) -> str:
    """The canonical JSON text a key is hashed from (sorted keys, no spaces, normalised numbers)."""
    return json.dumps(_canonical(value), sort_keys=True, separators=(",", ":"))


def _check_full_key(key: str) -> str:
    """Refuse anything but a full 64-hex key (short keys or paths passed by mistake)."""
    if not isinstance(key, str) or not _FULL_KEY_RE.match(key):
        raise ValueError(f"not a full stage key (64 lowercase hex chars): {key!r}")
    return str(key)


def _check_object_id(object_id: str) -> str:
    """An object id names a folder: letters, digits and _.+=- only, not starting with a dot."""
    if not isinstance(object_id, str) or not _OBJECT_ID_RE.match(object_id):
        raise ValueError(f"object id {object_id!r} is not a safe folder name")
    return object_id


class StageKey(str):
    """A stage's full cache key (sha256 hex) that also carries the payload it was hashed from.

    Being a str, it can be passed as an upstream key, logged as a tag and compared; its `payload`
    (normalised params and upstream keys) is what `Cache.writer` records in the manifest.
    """

    payload: dict[str, Any]

    def __new__(cls, payload: Mapping[str, Any]) -> StageKey:
        """Hash the canonical JSON of `payload`."""
        text = canonical_json(payload)
        key = super().__new__(cls, hashlib.sha256(text.encode("utf-8")).hexdigest())
        key.payload = json.loads(text)
        return key

    def __reduce__(self) -> tuple[type[StageKey], tuple[dict[str, Any]]]:
        """Pickle by payload (multiprocessing workers receive keys)."""
        return StageKey, (self.payload,)

    @property
    def short(self) -> str:
        """The first SHORT_KEY_LEN hex chars, used as the folder name."""
        return str(self[:SHORT_KEY_LEN])


def stage_key(stage: Stage, cfg: DictConfig, upstream_keys: Mapping[str, str] | None = None,
              module: str | None = None) -> StageKey:
    """The cache key of `stage` under `cfg`, given the full keys of exactly the stages it needs.

    ``module`` names the stage's module: its source, and that of every ``_target_`` component
    among the params, enters the key through :func:`pipeline.sources.source_digest`, so an edit
    to the code recomputes what it changes.

    A missing upstream key raises KeyError naming it; an upstream key the stage does not need
    raises ValueError (a caller passing everything it has is a sign of a wrong declaration).
    """
    upstream_keys = dict(upstream_keys or {})
    missing = [name for name in stage.needs if name not in upstream_keys]
    if missing:
        raise KeyError(f"stage {stage.name}: no upstream key given for {missing}")
    extra = sorted(set(upstream_keys) - set(stage.needs))
    if extra:
        raise ValueError(f"stage {stage.name}: upstream keys given for stages it does not need: {extra}")
    params = read_params(stage, cfg)
    code = source_digest(target_modules(params) | ({module} if module else set()))
    return StageKey(
        {
            "stage": stage.name,
            "version": stage.version,
            "code": code,
            "params": params,
            "upstream": {name: _check_full_key(upstream_keys[name]) for name in stage.needs},
        }
    )


# Entries ---------------------------------------------------------------------------------------


def _tmp_name(object_id: str) -> str:
    """A unique hidden name `.tmp-<object>@<host>~<pid>~<random>` that records who made it."""
    return f"{TMP_PREFIX}{object_id}@{socket.gethostname()}~{os.getpid()}~{secrets.token_hex(4)}"


def _tmp_owner(name: str) -> tuple[str, int] | None:
    """(host, pid) parsed from a name made by _tmp_name, or None for any other name."""
    match = re.match(rf"^{re.escape(TMP_PREFIX)}.*@(?P<host>[^@~]*)~(?P<pid>\d+)~[0-9a-f]+$", name)
    return (match["host"], int(match["pid"])) if match else None


def _remove_path(path: Path) -> None:
    """Delete a file or folder tree, tolerating its concurrent disappearance."""
    if path.is_dir() and not path.is_symlink():
        shutil.rmtree(path, ignore_errors=True)
    else:
        path.unlink(missing_ok=True)


def _sha256_file(path: Path) -> str:
    """Hex sha256 of a file's bytes."""
    digest = hashlib.sha256()
    with path.open("rb") as handle:
        while chunk := handle.read(_HASH_CHUNK):
            digest.update(chunk)
    return digest.hexdigest()


def _file_record(path: Path) -> dict[str, Any]:
    """The manifest record of one file."""
    return {"size": path.stat().st_size, "sha256": _sha256_file(path)}


def _file_problem(path: Path, record: Any) -> str | None:
    """Why a file does not match its manifest record, or None."""
    if not isinstance(record, dict):
        return "bad manifest record"
    if not path.is_file():
        return "missing"
    size = path.stat().st_size
    if size != record.get("size"):
        return f"size {size} != {record.get('size')}"
    if _sha256_file(path) != record.get("sha256"):
        return "sha256 differs"
    return None


@contextlib.contextmanager
def _flock(path: Path) -> Iterator[None]:
    """Exclusive advisory lock on `path`, re-entrant within a thread (flock would self-deadlock)."""
    counts: dict[str, int] = _held_locks.__dict__.setdefault("counts", {})
    name = str(path)
    fd = -1
    if name not in counts:
        path.parent.mkdir(parents=True, exist_ok=True)
        fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o666)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX)
        except BaseException:
            os.close(fd)
            raise
    counts[name] = counts.get(name, 0) + 1
    try:
        yield
    finally:
        counts[name] -= 1
        if not counts[name]:
            del counts[name]
            os.close(fd)


class Cache:
    """Per-object, per-stage artifact entries under one root folder (see the module docstring)."""

    def __init__(self, root: str | os.PathLike[str]) -> None:
        """Root the cache at `root` (the config's paths.cache)."""
        self.root = Path(root).absolute()

    def key_dir(self, stage_name: str, key: str) -> Path:
        """The folder holding every object's entry of one stage key."""
        if not stage_name.isidentifier():
            raise ValueError(f"stage name {stage_name!r} is not an identifier")
        return self.root / stage_name / _check_full_key(key)[:SHORT_KEY_LEN]

    def entry_dir(self, stage_name: str, key: str, object_id: str) -> Path:
        """The final folder of one object's entry (it may not exist)."""
        return self.key_dir(stage_name, key) / _check_object_id(object_id)

    @contextlib.contextmanager
    def lock(self, stage: Stage, key: str, object_id: str) -> Iterator[None]:
        """Serialise processes working on one entry: hold this while checking then computing it.

        The lock file `<key dir>/.<object_id>.lock` is never deleted (deleting lock files races).
        Re-entrant in a thread, so is_complete and writer may be called while holding it.
        """
        with _flock(self.key_dir(stage.name, key) / f".{_check_object_id(object_id)}.lock"):
            yield

    def is_complete(self, stage: Stage, key: str, object_id: str) -> bool:
        """Whether the entry exists and verifies against its manifest; a failing entry is removed.

        An entry is complete when manifest.json parses, matches the key and object, lists every file
        in stage.writes, and every listed file has its recorded size and sha256. Otherwise it is
        corrupt (or incomplete, without a manifest): a CacheCorruptionWarning names it and the
        reason, and it is deleted so that it is rebuilt.
        """
        entry = self.entry_dir(stage.name, key, object_id)
        if not entry.exists():
            return False
        if self._problem(stage, key, object_id, entry) is None:
            return True
        with self.lock(stage, key, object_id):
            if not entry.exists():
                return False
            problem = self._problem(stage, key, object_id, entry)
            if problem is None:
                return True
            self._discard(entry, problem)
        return False

    def missing(self, stage: Stage, key: str, object_ids: Iterable[str]) -> list[str]:
        """The ids, in order, whose entries are not complete (the batch a caller must compute)."""
        return [object_id for object_id in object_ids if not self.is_complete(stage, key, object_id)]

    @contextlib.contextmanager
    def writer(self, stage: Stage, key: StageKey, object_id: str) -> Iterator[Path]:
        """Yield a fresh temporary folder to write one entry's files into, then publish it atomically.

        On normal exit every file in stage.writes must exist (else RuntimeError, nothing published);
        the manifest is written last and the folder renamed to the entry's final name. If another
        process published a complete entry meanwhile, that one is kept and this one discarded; an
        incomplete one is replaced. On an exception the temporary folder is deleted.
        """
        if not isinstance(key, StageKey):
            raise TypeError("Cache.writer needs the StageKey returned by stage_key (its payload goes in the manifest)")
        if (key.payload["stage"], key.payload["version"]) != (stage.name, stage.version):
            raise ValueError(f"key {key.short} was made for {key.payload['stage']} v{key.payload['version']}")
        entry = self.entry_dir(stage.name, key, object_id)
        entry.parent.mkdir(parents=True, exist_ok=True)
        tmp = entry.parent / _tmp_name(object_id)
        tmp.mkdir()
        try:
            yield tmp
            self._seal(stage, key, object_id, tmp)
            self._install(stage, key, object_id, tmp, entry)
        finally:
            _remove_path(tmp)

    def _derived_dir(self, kind: str, digest: str) -> Path:
        return self.root / f"_{kind}" / digest[:SHORT_KEY_LEN]

    def find_derived(self, kind: str, digest: str) -> Path | None:
        """The published derived folder of ``kind`` and ``digest``, or None if it was never built."""
        folder = self._derived_dir(kind, digest)
        return folder if (folder / MANIFEST).is_file() else None

    def derived(self, kind: str, digest: str, build: Callable[[Path], None]) -> Path:
        """A folder derived from complete entries (e.g. a run's figure pages, digest of what they
        show), built once by ``build(temporary folder)`` and published by an atomic rename as
        ``_<kind>/<digest16>``; later calls return it without building. A folder without its
        manifest (files removed by hand) is rebuilt; a concurrent build publishing first wins."""
        final = self._derived_dir(kind, digest)
        if (final / MANIFEST).is_file():
            return final
        final.parent.mkdir(parents=True, exist_ok=True)
        tmp = final.parent / _tmp_name(final.name)
        tmp.mkdir()
        try:
            build(tmp)
            files = {p.relative_to(tmp).as_posix(): _file_record(p) for p in sorted(tmp.rglob("*")) if p.is_file()}
            atomic_write_json(tmp / MANIFEST, {"kind": kind, "digest": digest, "files": files})
            if final.exists() and not (final / MANIFEST).is_file():
                _remove_path(final)
            with contextlib.suppress(OSError):
                os.rename(tmp, final)
            if not (final / MANIFEST).is_file():
                raise RuntimeError(f"could not publish the derived folder {final}")
        finally:
            _remove_path(tmp)
        return final

    def _seal(self, stage: Stage, key: StageKey, object_id: str, tmp: Path) -> None:
        """Check the declared files exist and write the manifest (last) into the temp folder."""
        if (tmp / MANIFEST).exists():
            raise RuntimeError(f"stage {stage.name}: {MANIFEST} is reserved for the cache")
        missing = [name for name in stage.writes if not (tmp / name).is_file()]
        if missing:
            raise RuntimeError(f"stage {stage.name}, object {object_id}: declared files not written: {missing}")
        files = {p.relative_to(tmp).as_posix(): _file_record(p) for p in sorted(tmp.rglob("*")) if p.is_file()}
        manifest = {
            "stage": stage.name,
            "version": stage.version,
            "key": key.short,
            "full_key": str(key),
            "object": object_id,
            "params": key.payload["params"],
            "upstream": key.payload["upstream"],
            "files": files,
            "created": datetime.now(timezone.utc).isoformat(timespec="seconds"),
        }
        atomic_write_json(tmp / MANIFEST, manifest)

    def _install(self, stage: Stage, key: StageKey, object_id: str, tmp: Path, entry: Path) -> None:
        """Rename the sealed temp folder to the entry, unless a complete entry is already there."""
        with self.lock(stage, key, object_id):
            if entry.exists():
                problem = self._problem(stage, key, object_id, entry)
                if problem is None:
                    return
                self._discard(entry, problem)
            os.rename(tmp, entry)
        fsync_dir(entry.parent)

    def _problem(self, stage: Stage, key: str, object_id: str, entry: Path) -> str | None:
        """Why an existing entry is not complete, or None when it verifies."""
        manifest_path = entry / MANIFEST
        if not manifest_path.is_file():
            return f"no {MANIFEST} (incomplete entry)"
        try:
            manifest = json.loads(manifest_path.read_text(encoding="utf-8"))
        except (OSError, ValueError) as exc:
            return f"unreadable {MANIFEST}: {exc}"
        if not isinstance(manifest, dict) or not isinstance(manifest.get("files"), dict):
            return f"{MANIFEST} has no files table"
        if (manifest.get("full_key"), manifest.get("object")) != (str(key), object_id):
            return f"{MANIFEST} belongs to another key or object"
        unlisted = [name for name in stage.writes if name not in manifest["files"]]
        if unlisted:
            return f"declared files not in {MANIFEST}: {unlisted}"
        for name, record in manifest["files"].items():
            problem = _file_problem(entry / name, record)
            if problem is not None:
                return f"{name}: {problem}"
        return None

    def _discard(self, entry: Path, reason: str) -> None:
        """Warn, move the entry aside atomically, then delete it."""
        message = f"cache entry {entry} is corrupt ({reason}); removed, it will be rebuilt"
        warnings.warn(message, CacheCorruptionWarning, stacklevel=3)
        aside = entry.parent / _tmp_name(entry.name)
        os.rename(entry, aside)
        _remove_path(aside)


def sweep_stale_tmp(root: str | os.PathLike[str], max_age_s: float = 3600) -> list[Path]:
    """Remove temporary folders under a cache root left by killed processes; return what went.

    A `.tmp-*` folder goes when it is older than `max_age_s` and not owned by a live process of
    this host (a long computation writing into its temp folder is never swept from under it).
    """
    cutoff = time.time() - max_age_s
    host = socket.gethostname()
    removed = []
    stale = [*Path(root).glob(f"*/*/{TMP_PREFIX}*"), *Path(root).glob(f"_*/{TMP_PREFIX}*")]
    for path in stale:
        owner = _tmp_owner(path.name)
        try:
            old = path.lstat().st_mtime < cutoff
        except FileNotFoundError:
            continue
        if old and not (owner is not None and owner[0] == host and pid_alive(owner[1])):
            _remove_path(path)
            removed.append(path)
    return removed

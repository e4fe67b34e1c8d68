"""Atomic file writes: readers see the old file or the whole new one, never half of it.

Each write goes to a temporary file beside the target, is fsynced, and replaces the target
with os.replace; the folder is fsynced so that the rename survives a crash.
"""
from __future__ import annotations

import json
import os
import secrets
from collections.abc import Callable
from pathlib import Path
from typing import IO, Any


def fsync_dir(path: Path) -> None:
    """Make a rename inside `path` durable."""
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def _atomic_write(path: str | os.PathLike[str], write: Callable[[IO[bytes]], object]) -> Path:
    """Write through `write` into a temp file beside `path`, fsync it, then os.replace it into place."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.{os.getpid()}-{secrets.token_hex(4)}.part")
    try:
        with open(os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o666), "wb") as handle:
            write(handle)
            handle.flush()
            os.fsync(handle.fileno())
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    fsync_dir(path.parent)
    return path


def atomic_write_bytes(path: str | os.PathLike[str], data: bytes) -> Path:
    """Write `data` to `path` so that readers see either the old file or the whole new one."""
    return _atomic_write(path, lambda handle: handle.write(data))


def atomic_write_text(path: str | os.PathLike[str], text: str) -> Path:
    """Write UTF-8 `text` to `path` atomically (see atomic_write_bytes)."""
    return atomic_write_bytes(path, text.encode("utf-8"))


def atomic_write_json(path: str | os.PathLike[str], obj: Any) -> Path:
    """Write `obj` as indented, key-sorted JSON to `path` atomically."""
    return atomic_write_text(path, json.dumps(obj, indent=2, sort_keys=True) + "\n")


def write_report(folder: str | os.PathLike[str], stem: str, result: Any, markdown: str) -> Path:
    """A benchmark's or report's ``<stem>.json`` (the numbers) and ``<stem>.md`` (the table a
    person reads) in ``folder``, each written atomically; the Markdown path."""
    folder = Path(folder)
    atomic_write_json(folder / f"{stem}.json", result)
    return atomic_write_text(folder / f"{stem}.md", markdown)


def atomic_save_npz(path: str | os.PathLike[str], **arrays: Any) -> Path:
    """Save arrays as an uncompressed .npz at exactly `path` (no suffix is added), atomically."""
    import numpy as np

    return _atomic_write(path, lambda handle: np.savez(handle, **arrays))

"""RGB-D captures as a dataset (`dataset=captures dataset.root=DIR`): one object per capture folder.

`root` is one capture folder (it holds a capture file: rgb.png, depth.npy, depth.png, mask.png or
camera.json) or a folder whose non-hidden sub-folders holding a capture file are the captures,
in name order (the format: stages.capture.io). Every capture is read and validated before any
work (CaptureError naming the file). An object's id is its folder's name, its fingerprint the
sha256 of its capture files' names and bytes (never the simulator's ground_truth files, which a
reconstruction must not see), and `load()` returns the validated `Capture` instead of a mesh:
these objects run through the capture graph (`graph: capture`, pipeline/capture_graph.py).
"""
from __future__ import annotations

import hashlib
from dataclasses import dataclass
from functools import partial
from pathlib import Path

from stages.capture.io import (CAMERA_FILE, DEPTH_NPY, DEPTH_PNG, MASK_FILE, RGB_FILE, CaptureError,
                               MissingCaptureFile, read_capture)
from stages.datasets.loaders import Dataset, ObjectSpec

CAPTURE_FILES = (RGB_FILE, DEPTH_NPY, DEPTH_PNG, MASK_FILE, CAMERA_FILE)
CAPTURE_GRAPH = "capture"


def is_capture_folder(folder: Path) -> bool:
    """Whether a folder holds any capture file."""
    return any((folder / name).is_file() for name in CAPTURE_FILES)


def capture_folders(root: str | Path) -> list[Path]:
    """The capture folders of ``root``: itself when it is one, else its sub-folders that are."""
    root = Path(root).expanduser()
    if not root.is_dir():
        raise MissingCaptureFile(root, "capture folder not found")
    if is_capture_folder(root):
        return [root]
    folders = sorted(p for p in root.iterdir() if p.is_dir() and not p.name.startswith(".") and is_capture_folder(p))
    if not folders:
        raise CaptureError(root, "neither a capture folder nor a folder of capture folders "
                                 f"(no {', '.join(CAPTURE_FILES)} in it or in a sub-folder)")
    return folders


def capture_fingerprint(folder: Path) -> str:
    """sha256 of the names and bytes of a capture's files (ground truth excluded)."""
    digest = hashlib.sha256()
    for name in CAPTURE_FILES:
        if (folder / name).is_file():
            digest.update(name.encode())
            digest.update((folder / name).read_bytes())
    return digest.hexdigest()


def capture_spec(folder: Path) -> ObjectSpec:
    """One validated capture as an object whose `load()` reads it again."""
    read_capture(folder)
    return ObjectSpec(folder.resolve().name, capture_fingerprint(folder), partial(read_capture, folder))


@dataclass
class Captures(Dataset):
    """A capture folder, or a folder of capture folders (module docstring).

    Fields: those of :class:`Dataset` (``mesh_resolution`` and ``base_seed`` unused), and
        graph: the stage graph these objects run through ("capture").
    """

    name: str = "captures"
    graph: str = CAPTURE_GRAPH

    def all_objects(self) -> list[ObjectSpec]:
        """Every capture under ``root``, validated."""
        if self.root in (None, "", "???"):
            raise ValueError("dataset.root is required: a capture folder or a folder of capture folders")
        return [capture_spec(folder) for folder in capture_folders(self.root)]

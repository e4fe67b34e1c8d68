"""RGB-D captures as a dataset (`dataset=captures dataset.root=DIR`): one object per capture folder.

`root` is one capture folder (it holds a capture file: rgb.png or rgb.jpg, depth.npy, depth.png, mask.png or
camera.json, or a `views/` folder of views) or a folder whose non-hidden sub-folders holding one
are the captures, in name order (the format: stages.capture.io, stages.capture.multiview). Every
capture is read and validated before any work (CaptureError naming the file). An object's id is
its folder's name, its fingerprint the sha256 of its capture files' names and bytes, those of
every view (never the simulator's ground_truth files, which a reconstruction must not see), and
`load()` returns the validated `CaptureSet` instead of a mesh:
these objects run through the capture graph (`graph: capture`, pipeline/capture_graph.py).
"""
from __future__ import annotations

import hashlib
from dataclasses import dataclass
from functools import partial
from pathlib import Path

from omegaconf import DictConfig

from stages.capture.io import CaptureError, MissingCaptureFile
from stages.capture.multiview import VIEW_FILES, VIEWS_DIR, has_views, read_capture_set
from stages.datasets.loaders import Dataset, ObjectSpec

CAPTURE_GRAPH = "capture"


def is_capture_dataset(cfg: DictConfig) -> bool:
    """Whether the configured dataset is captures, which run the capture graph (no ground-truth mesh)."""
    return cfg.dataset.get("graph") == CAPTURE_GRAPH


def is_capture_folder(folder: Path) -> bool:
    """Whether a folder holds any capture file or a `views/` folder."""
    return has_views(folder) or any((folder / name).is_file() for name in VIEW_FILES)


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
                                 f"(no {', '.join(VIEW_FILES)} or {VIEWS_DIR}/ in it or in a sub-folder)")
    return folders


def capture_fingerprint(folder: Path) -> str:
    """sha256 of the names and bytes of a capture's files and of its views' (ground truth excluded)."""
    digest = hashlib.sha256()
    views = sorted(p for p in (folder / VIEWS_DIR).iterdir() if p.is_dir()) if has_views(folder) else []
    for view in [folder, *views]:
        for name in VIEW_FILES:
            if (view / name).is_file():
                digest.update(str((view / name).relative_to(folder)).encode())
                digest.update((view / name).read_bytes())
    return digest.hexdigest()


def capture_spec(folder: Path) -> ObjectSpec:
    """One validated capture as an object whose `load()` reads it again."""
    read_capture_set(folder)
    return ObjectSpec(folder.resolve().name, capture_fingerprint(folder), partial(read_capture_set, folder))


@dataclass
class Captures(Dataset):
    """A capture folder, or a folder of capture folders (module docstring).

    Fields: those of :class:`Dataset` (``mesh_resolution``, ``base_seed`` and ``up`` unused: a capture
    gives gravity in its camera.json), and
        graph: the stage graph these objects run through ("capture").
    """

    name: str = "captures"
    graph: str = CAPTURE_GRAPH

    def all_objects(self) -> list[ObjectSpec]:
        """Every capture under ``root``, validated."""
        if self.root in (None, "", "???"):
            raise ValueError("dataset.root is required: a capture folder or a folder of capture folders")
        return [capture_spec(folder) for folder in capture_folders(self.root)]

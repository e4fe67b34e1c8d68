"""Datasets as lists of objects: the embedded benchmark, GSO-30 on disk, any mesh folder.

Each dataset is a component instantiated from ``conf/dataset/<name>.yaml`` (``_target_``).
Every loader validates its objects before any work starts (missing folder, unreadable,
empty or face-less mesh: a MeshError naming the file) and returns canonical meshes
([-0.5, 0.5]^3, z up) through one normalisation. Object ids may be any text (a folder
called ``my chair ü`` is the object ``my chair ü``); the cache folder of an object is a
safe slug of its id plus a hash, so ids never have to be valid file names.
"""
from __future__ import annotations

import functools
import hashlib
import re
from abc import ABC, abstractmethod
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import numpy as np
import trimesh

from stages.datasets.meshing import (MESH_SUFFIXES, MeshError, canonical_similarity, check_extent, check_up, file_up, load_mesh,
                                     normalize_to_canonical, to_z_up)
from stages.datasets.synthetic import kind_for, object_seed, synthetic_object

GSO30_NAMES = ("alarm", "backpack", "bell", "blocks", "chicken", "cream", "elephant", "grandfather",
               "grandmother", "hat", "leather", "lion", "lunch_bag", "mario", "oil", "school_bus1",
               "school_bus2", "shoe", "shoe1", "shoe2", "shoe3", "soap", "sofa", "sorter", "sorting_board",
               "stucking_cups", "teapot", "toaster", "train", "turtle")


@dataclass(frozen=True)
class ObjectSpec:
    """One object: its id, a fingerprint of its source (for cache keys), a mesh loader and, for an
    object read from a mesh file, the similarity from that file's frame to the canonical frame
    (``to_canonical``, computed once; None for objects generated in the canonical frame)."""

    object_id: str
    fingerprint: str
    load: Callable[[], trimesh.Trimesh]
    to_canonical: Callable[[], np.ndarray] | None = None

    @property
    def entry(self) -> str:
        """Cache entry name: the id as a safe slug plus the source fingerprint (edited sources never
        hit stale entries); an id that is not already a safe name also gets a hash of itself."""
        slug = _UNSAFE.sub("_", self.object_id)[:80] or "object"
        if slug != self.object_id or slug.startswith("."):
            slug = f"{slug.lstrip('.') or 'object'}_{hashlib.sha256(self.object_id.encode()).hexdigest()[:8]}"
        return f"{slug}-{self.fingerprint[:10]}"


_UNSAFE = re.compile(r"[^A-Za-z0-9_.+=-]")


def _file_fingerprint(paths: list[Path]) -> str:
    h = hashlib.sha256()
    for p in sorted(paths):
        h.update(p.name.encode())
        h.update(p.read_bytes())
    return h.hexdigest()


def synthetic30(num_objects: int = 30, base_seed: int = 0, mesh_resolution: int = 96, extent: float = 0.9) -> list[ObjectSpec]:
    """The embedded benchmark's evaluation objects (generated on demand, deterministic)."""
    if not 1 <= num_objects <= 30:
        raise ValueError(f"dataset.num_objects must be in [1, 30] for synthetic30, got {num_objects}")
    specs = []
    for i in range(num_objects):
        seed = object_seed("eval", i, base_seed)
        oid = f"{i:02d}_{kind_for('eval', i)}"
        fp = hashlib.sha256(f"synthetic:{seed}:{mesh_resolution}:{extent}:v1".encode()).hexdigest()
        specs.append(ObjectSpec(oid, fp, lambda i=i: synthetic_object("eval", i, base_seed, mesh_resolution, extent)[1]))
    return specs


SOURCE_SUFFIXES = (".mtl", ".bin", ".png", ".jpg", ".jpeg", ".webp", ".tga", ".bmp", ".tif", ".tiff", ".ktx2")
"""Files beside a mesh that it may read (materials, glTF buffers, textures): they enter its fingerprint."""


def _folder_object(oid: str, mesh_path: Path, extent: float, up: str, siblings: list[Path] | None = None) -> ObjectSpec:
    """One object read from a mesh file; ``siblings`` (default: the material and texture files
    under the mesh's folder) enter its fingerprint with the mesh."""
    if siblings is None:
        siblings = [p for p in mesh_path.parent.rglob("*") if p.is_file() and p.suffix.lower() in SOURCE_SUFFIXES]
    load_mesh(mesh_path)
    axis = file_up(mesh_path, up)
    return ObjectSpec(oid, _file_fingerprint([mesh_path, *siblings]) + f"{extent}{axis}",
                      lambda: normalize_to_canonical(to_z_up(load_mesh(mesh_path), axis), extent),
                      functools.cache(lambda: canonical_similarity(load_mesh(mesh_path), axis, extent)))


def gso30(root: str | Path, extent: float = 0.9, names: tuple[str, ...] = GSO30_NAMES,
          up: str = "auto") -> list[ObjectSpec]:
    """GSO objects in their on-disk format: <root>/<name>/meshes/model.obj (z up, metres); ``up``
    as in :func:`mesh_folder`."""
    root = _existing_dir(root)
    specs = []
    for name in names:
        mesh_path = root / name / "meshes" / "model.obj"
        if not mesh_path.is_file():
            raise MeshError(f"GSO object {name!r}: {mesh_path} not found")
        specs.append(_folder_object(name, mesh_path, extent, up))
    return specs


def mesh_folder(root: str | Path, extent: float = 0.9, up: str = "auto") -> list[ObjectSpec]:
    """The objects of a folder of meshes: every sub-folder of ``root`` holding exactly one mesh
    file (named after the sub-folder), and every mesh file directly in ``root`` (named after its
    stem), in name order; each is turned so that the file's up axis (``up``, or under ``auto`` +y
    for glTF and +z otherwise: ``file_up``) is the canonical +z. A file directly in ``root`` may
    read any material or texture beside it, so all of those enter its fingerprint."""
    root = _existing_dir(root)
    found: dict[str, tuple[Path, list[Path] | None]] = {}
    loose = sorted(p for p in root.iterdir() if _is_mesh_file(p))
    beside = [p for p in root.iterdir() if p.is_file() and p.suffix.lower() in SOURCE_SUFFIXES]
    for mesh_path in loose:
        if mesh_path.stem in found:
            raise MeshError(f"{root} holds two mesh files named {mesh_path.stem!r} ({found[mesh_path.stem][0].name}, "
                            f"{mesh_path.name}); keep one")
        found[mesh_path.stem] = (mesh_path, beside)
    for sub in sorted(p for p in root.iterdir() if p.is_dir()):
        meshes = sorted(p for p in sub.rglob("*") if _is_mesh_file(p))
        if not meshes:
            continue
        if len(meshes) > 1:
            raise MeshError(f"object folder {sub} holds {len(meshes)} mesh files ({', '.join(m.name for m in meshes)}); expected one")
        if sub.name in found:
            raise MeshError(f"object {sub.name!r} is both the folder {sub} and the file {found[sub.name][0]}; keep one")
        found[sub.name] = (meshes[0], None)
    if not found:
        raise MeshError(f"no mesh file ({', '.join(MESH_SUFFIXES)}) in {root} or in a sub-folder of it")
    return [_folder_object(name, mesh_path, extent, up, siblings) for name, (mesh_path, siblings) in sorted(found.items())]


def _is_mesh_file(path: Path) -> bool:
    """A mesh file by its suffix, unless hidden: macOS archives put a '._chair.obj' of metadata
    beside every 'chair.obj', which is no mesh."""
    return path.is_file() and path.suffix.lower() in MESH_SUFFIXES and not path.name.startswith(".")


def _existing_dir(root: str | Path | None) -> Path:
    if root in (None, "", "???"):
        raise MeshError("dataset.root is required for this dataset (dataset.root=/path/to/data)")
    path = Path(root).expanduser()
    if not path.is_dir():
        raise MeshError(f"dataset folder not found: {path}")
    return path


def selected_names(objects: object) -> list[str] | None:
    """``dataset.objects`` as a list of distinct names (None: every object), refused naming the
    key otherwise. A folder named by digits is asked for as a number (Hydra reads
    ``dataset.objects=[1,2]`` as integers), so integers are taken as their digits; a string is
    refused (it would be read letter by letter), as are an empty list (it would select every
    object), names given twice and values that are no name (``2.50`` or ``true``: quote them)."""
    if objects is None:
        return None
    if isinstance(objects, str) or not isinstance(objects, Sequence):
        raise ValueError(f"dataset.objects={objects!r}: give a list of object names, e.g. dataset.objects=[{objects}]")
    if not objects:
        raise ValueError("dataset.objects=[]: selects no object; leave it null (the default) for every object")
    for name in objects:
        if not isinstance(name, (str, int)) or isinstance(name, bool):
            raise ValueError(f"dataset.objects: {name!r} is not an object name; quote a name that reads as a "
                             "number or a switch, e.g. dataset.objects=['2.50']")
    names = [str(name) for name in objects]
    repeated = sorted({name for name in names if names.count(name) > 1})
    if repeated:
        raise ValueError(f"dataset.objects: {repeated} listed more than once")
    return names


@dataclass
class Dataset(ABC):
    """A set of objects, selected by ``objects`` then cut to the first ``num_objects``.

    Fields:
        name: the dataset's name in tables and run names.
        root: its folder (datasets read from disk).
        num_objects: how many objects to use (None: all); more than the dataset holds is an error.
        base_seed: seed stream of generated objects (0: the evaluation objects, 1: validation).
        mesh_resolution: marching-cubes resolution of generated meshes.
        extent: largest bounding-box side of every object in the canonical cube.
        objects: optional list of object ids to keep.
        up: the up axis of mesh files read from disk (UP_AXES; ``auto``: +y for glTF, +z otherwise);
            they are turned so that it becomes the canonical +z. Generated objects are z up.
    """

    name: str
    root: str | None = None
    num_objects: int | None = None
    base_seed: int = 0
    mesh_resolution: int = 96
    extent: float = 0.9
    objects: list[str] | None = None
    up: str = "auto"

    def __post_init__(self) -> None:
        check_up(self.up, "dataset.up")
        check_extent(self.extent, "dataset.extent")
        self.objects = selected_names(self.objects)

    @abstractmethod
    def all_objects(self) -> list[ObjectSpec]:
        """Every object of the dataset, validated."""

    def load(self) -> list[ObjectSpec]:
        """The selected objects (``objects``, then the first ``num_objects``)."""
        specs = self.all_objects()
        if self.objects:
            known = {s.object_id for s in specs}
            unknown = [o for o in self.objects if o not in known]
            if unknown:
                raise ValueError(f"dataset.objects names unknown objects: {unknown}")
            specs = [s for s in specs if s.object_id in self.objects]
        if self.num_objects is not None:
            if not 1 <= self.num_objects <= len(specs):
                raise ValueError(f"dataset.num_objects={self.num_objects}: dataset {self.name} has {len(specs)} "
                                 f"objects{' (after dataset.objects)' if self.objects else ''}; choose 1 to {len(specs)}")
            specs = specs[: self.num_objects]
        return specs


MIN_MESH_RESOLUTION = 8
"""The coarsest marching-cubes grid (cells along the largest side) accepted; objects with thin
parts need more, and ``mesh_from_parts`` says so."""


def _is_integer(value: object) -> bool:
    return isinstance(value, int) and not isinstance(value, bool)


@dataclass
class Synthetic30(Dataset):
    """The embedded benchmark: 30 procedural household objects (generated, deterministic).

    Fields: those of :class:`Dataset`.
    """

    name: str = "synthetic30"

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.up not in ("auto", "+z"):
            raise ValueError(f"dataset.up={self.up!r}: synthetic30's objects are generated z up; "
                             "dataset.up applies to mesh files (dataset=mesh_folder or gso30)")
        if not _is_integer(self.base_seed) or self.base_seed < 0:
            raise ValueError(f"dataset.base_seed={self.base_seed!r}: must be an integer >= 0 (0: the evaluation "
                             "objects, 1: validation; below 0 the seeds would reach the training objects')")
        if not _is_integer(self.mesh_resolution) or self.mesh_resolution < MIN_MESH_RESOLUTION:
            raise ValueError(f"dataset.mesh_resolution={self.mesh_resolution!r}: must be an integer >= "
                             f"{MIN_MESH_RESOLUTION} (marching-cubes cells along an object's largest side)")

    def all_objects(self) -> list[ObjectSpec]:
        """The 30 objects of the seed stream ``base_seed``."""
        return synthetic30(30, self.base_seed, self.mesh_resolution, self.extent)


@dataclass
class GSO30(Dataset):
    """GSO-30 in its on-disk format: <root>/<name>/meshes/model.obj for the 30 GSO-30 names.

    Fields: those of :class:`Dataset`.
    """

    name: str = "gso30"

    def all_objects(self) -> list[ObjectSpec]:
        """The GSO objects under ``root`` that the run uses: those ``objects`` names, else the
        first ``num_objects``, else all 30; so a partial download serves a run that selects
        what it holds (before, every one of the 30 had to be there)."""
        names = GSO30_NAMES
        if self.objects:
            names = tuple(name for name in GSO30_NAMES if name in self.objects)
        elif self.num_objects is not None:
            names = GSO30_NAMES[: self.num_objects]
        return gso30(self.root, self.extent, names=names, up=self.up)


@dataclass
class MeshFolder(Dataset):
    """Any folder of meshes: every sub-folder holding one mesh file is an object.

    Fields: those of :class:`Dataset`.
    """

    name: str = "mesh_folder"

    def all_objects(self) -> list[ObjectSpec]:
        """The objects under ``root``, in folder-name order."""
        return mesh_folder(self.root, self.extent, self.up)

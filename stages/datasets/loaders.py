"""Datasets as lists of objects: the embedded benchmark, GSO-30 on disk, any mesh folder.

Every loader validates its objects before any work starts (missing folder, unreadable,
empty or face-less mesh: a MeshError naming the file) and returns canonical meshes
([-0.5, 0.5]^3, z up) through one normalisation.
"""
from __future__ import annotations

import hashlib
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import trimesh

from stages.datasets.meshing import MESH_SUFFIXES, MeshError, load_mesh, normalize_to_canonical
from stages.datasets.synthetic import kind_for, object_seed, synthetic_object

GSO30_NAMES = ("alarm", "backpack", "bell", "blocks", "chicken", "cream", "elephant", "grandfather",
               "grandmother", "hat", "leather", "lion", "lunch_bag", "mario", "oil", "school_bus1",
               "school_bus2", "shoe", "shoe1", "shoe2", "shoe3", "soap", "sofa", "sorter", "sorting_board",
               "stucking_cups", "teapot", "toaster", "train", "turtle")


@dataclass(frozen=True)
class ObjectSpec:
    """One object: its id, a fingerprint of its source (for cache keys), and a mesh loader."""

    object_id: str
    fingerprint: str
    load: Callable[[], trimesh.Trimesh]

    @property
    def entry(self) -> str:
        """Cache entry name: id plus source fingerprint, so edited sources never hit stale entries."""
        return f"{self.object_id}-{self.fingerprint[:10]}"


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


def _folder_object(oid: str, mesh_path: Path, extent: float) -> ObjectSpec:
    siblings = [p for p in mesh_path.parent.rglob("*") if p.is_file() and p.suffix.lower() in (".mtl", ".png", ".jpg")]
    load_mesh(mesh_path)
    return ObjectSpec(oid, _file_fingerprint([mesh_path, *siblings]) + f"{extent}",
                      lambda: normalize_to_canonical(load_mesh(mesh_path), extent))


def gso30(root: str | Path, extent: float = 0.9, names: tuple[str, ...] = GSO30_NAMES) -> list[ObjectSpec]:
    """GSO objects in their on-disk format: <root>/<name>/meshes/model.obj (z up, metres)."""
    root = _existing_dir(root)
    specs = []
    for name in names:
        mesh_path = root / name / "meshes" / "model.obj"
        if not mesh_path.is_file():
            raise MeshError(f"GSO object {name!r}: {mesh_path} not found")
        specs.append(_folder_object(name, mesh_path, extent))
    return specs


def mesh_folder(root: str | Path, extent: float = 0.9) -> list[ObjectSpec]:
    """Every sub-folder of ``root`` holding exactly one mesh file is an object."""
    root = _existing_dir(root)
    specs = []
    for sub in sorted(p for p in root.iterdir() if p.is_dir()):
        meshes = sorted(p for p in sub.rglob("*") if p.is_file() and p.suffix.lower() in MESH_SUFFIXES)
        if not meshes:
            continue
        if len(meshes) > 1:
            raise MeshError(f"object folder {sub} holds {len(meshes)} mesh files ({', '.join(m.name for m in meshes)}); expected one")
        specs.append(_folder_object(sub.name, meshes[0], extent))
    if not specs:
        raise MeshError(f"no object folders with a mesh file ({', '.join(MESH_SUFFIXES)}) under {root}")
    return specs


def _existing_dir(root: str | Path | None) -> Path:
    if root in (None, "", "???"):
        raise MeshError("dataset.root is required for this dataset (dataset.root=/path/to/data)")
    path = Path(root).expanduser()
    if not path.is_dir():
        raise MeshError(f"dataset folder not found: {path}")
    return path


def load_dataset(name: str, root: str | None, num_objects: int | None, base_seed: int, mesh_resolution: int,
                 extent: float, objects: list[str] | None = None) -> list[ObjectSpec]:
    """Objects of a dataset by name, optionally restricted to ``objects`` and the first ``num_objects``."""
    if name == "synthetic30":
        specs = synthetic30(num_objects or 30, base_seed, mesh_resolution, extent)
    elif name == "gso30":
        specs = gso30(root, extent)
    elif name == "mesh_folder":
        specs = mesh_folder(root, extent)
    else:
        raise ValueError(f"unknown dataset {name!r} (synthetic30, gso30, mesh_folder)")
    if objects:
        known = {s.object_id for s in specs}
        unknown = [o for o in objects if o not in known]
        if unknown:
            raise ValueError(f"dataset.objects names unknown objects: {unknown}")
        specs = [s for s in specs if s.object_id in objects]
    if num_objects is not None and name != "synthetic30":
        specs = specs[:num_objects]
    return specs

"""Mesh utilities shared by every dataset: normalisation into the canonical cube,
loading with clear errors, and solid occupancy grids.

Canonical frame (facts.md): the cube [-0.5, 0.5]^3, z up; voxel i of a grid of R has its
centre at (i + 0.5) / R - 0.5; grid dims are (x, y, z).
"""
from __future__ import annotations

from pathlib import Path

import numpy as np
import trimesh
from scipy import ndimage

MESH_SUFFIXES = (".obj", ".glb", ".gltf", ".ply", ".stl", ".off")
UP_AXES = ("auto", "+z", "-z", "+y", "-y", "+x", "-x")
"""How a mesh file's up axis is given: ``auto`` (+y for glTF files, which their specification
fixes, +z for every other format, which has no convention) or the axis itself."""
Y_UP_SUFFIXES = (".glb", ".gltf")
_TO_Z_UP = {
    "+z": ((1, 0, 0), (0, 1, 0), (0, 0, 1)),
    "-z": ((1, 0, 0), (0, -1, 0), (0, 0, -1)),
    "+y": ((1, 0, 0), (0, 0, -1), (0, 1, 0)),  # glTF's front (+z) becomes -y, as Blender imports it
    "-y": ((1, 0, 0), (0, 0, 1), (0, -1, 0)),
    "+x": ((0, 0, -1), (0, 1, 0), (1, 0, 0)),
    "-x": ((0, 0, 1), (0, 1, 0), (-1, 0, 0)),
}


class MeshError(ValueError):
    """A mesh file that cannot be used (missing, unreadable, empty, no faces)."""


def load_mesh(path: str | Path) -> trimesh.Trimesh:
    """Load one mesh file (scenes are flattened), raising MeshError naming the file."""
    path = Path(path)
    if not path.is_file():
        raise MeshError(f"mesh file not found: {path}")
    try:
        loaded = trimesh.load(path, process=False)
    except Exception as exc:  # trimesh raises many types for broken files
        raise MeshError(f"cannot read mesh {path}: {exc}") from exc
    if isinstance(loaded, trimesh.Scene):
        geoms = [g for g in loaded.dump(concatenate=False) if isinstance(g, trimesh.Trimesh)]
        if not geoms:
            raise MeshError(f"mesh {path} contains no triangle geometry")
        loaded = trimesh.util.concatenate(geoms)
    if isinstance(loaded, trimesh.PointCloud) and len(loaded.vertices):
        raise MeshError(f"mesh {path} holds {len(loaded.vertices)} points and no faces: a mesh with triangles is needed "
                        "(observed points go in observations=files, README 'Your own data')")
    if not isinstance(loaded, trimesh.Trimesh) or len(loaded.vertices) == 0:
        raise MeshError(f"mesh {path} is empty")
    if len(loaded.faces) == 0:
        raise MeshError(f"mesh {path} has no faces")
    if not np.all(np.isfinite(loaded.vertices)):
        raise MeshError(f"mesh {path} has non-finite vertices")
    cleaned = clean_mesh(loaded)
    if len(cleaned.faces) == 0:
        raise MeshError(f"mesh {path} has no face of positive area")
    return cleaned


def clean_mesh(mesh: trimesh.Trimesh) -> trimesh.Trimesh:
    """The mesh with coincident vertices merged (texture seams kept), duplicate faces (the same
    three vertices, any order) kept once and zero-area faces dropped, so that area-weighted
    surface samples follow the true surface: a face repeated many times would otherwise draw
    as many times its share of the samples. Vertex colours and texture coordinates are kept."""
    out = mesh.copy()
    out.merge_vertices()
    out.update_faces(out.unique_faces() & out.nondegenerate_faces())
    out.remove_unreferenced_vertices()
    return out


def check_up(up: str, key: str = "up") -> None:
    """Raise ValueError naming ``key`` unless ``up`` is one of UP_AXES."""
    if up not in UP_AXES:
        raise ValueError(f"{key}={up!r}: must be one of {UP_AXES} (the axis that points up in the mesh files)")


def file_up(path: str | Path | None, up: str = "auto") -> str:
    """The up axis of the mesh file at ``path``: ``up`` itself, or under ``auto`` +y for glTF
    (.glb, .gltf: their specification is y up, as Blender and Objaverse write them) and +z for
    every other format (GSO's OBJ files are z up) and for no file (a mesh built in memory)."""
    check_up(up)
    if up != "auto":
        return up
    return "+y" if path is not None and Path(path).suffix.lower() in Y_UP_SUFFIXES else "+z"


def check_extent(extent: float, name: str = "extent") -> None:
    """Raise ValueError naming ``name`` unless ``extent`` (an object's largest side after
    `normalize_to_canonical`) lies in (0, 1]: beyond 1 the object leaves the canonical cube."""
    if not 0 < extent <= 1:
        raise ValueError(f"{name} must be in (0.0, 1.0], got {extent}: an object's largest side in the canonical "
                         "cube [-0.5, 0.5]^3 (beyond 1 it leaves the grid)")


def to_z_up(mesh: trimesh.Trimesh, up: str) -> trimesh.Trimesh:
    """A copy of ``mesh`` turned by the proper rotation that takes its ``up`` axis (+x ... -z) to
    +z, the canonical frame's up (facts.md); +z returns an unturned copy."""
    check_up(up)
    if up == "auto":
        raise ValueError("to_z_up needs the file's axis: resolve 'auto' with file_up first")
    transform = np.eye(4)
    transform[:3, :3] = _TO_Z_UP[up]
    return mesh.copy().apply_transform(transform)


def normalize_to_canonical(mesh: trimesh.Trimesh, extent: float = 0.9) -> trimesh.Trimesh:
    """Centre the bounding box at the origin and scale its largest side to ``extent``."""
    lo, hi = mesh.bounds
    size = float((hi - lo).max())
    if not np.isfinite(size) or size <= 0:
        raise MeshError("mesh has a degenerate bounding box")
    out = mesh.copy()
    out.apply_translation(-(lo + hi) / 2)
    out.apply_scale(extent / size)
    return out


def canonical_similarity(mesh: trimesh.Trimesh, up: str, extent: float = 0.9) -> np.ndarray:
    """The 4x4 similarity that ``normalize_to_canonical(to_z_up(mesh, up), extent)`` applies to the
    points of ``mesh``'s own frame (its file's axes and units): the up turn, then the bounding box
    centred and its largest side scaled to ``extent``. Data given in a mesh file's frame (a user's
    observed points and cameras) reaches the canonical frame by it."""
    lo, hi = to_z_up(mesh, up).bounds
    size = float((hi - lo).max())
    if not np.isfinite(size) or size <= 0:
        raise MeshError("mesh has a degenerate bounding box")
    turn = np.eye(4)
    turn[:3, :3] = _TO_Z_UP[up]
    centre = np.eye(4)
    centre[:3, 3] = -(lo + hi) / 2
    return np.diag([extent / size] * 3 + [1.0]) @ centre @ turn


def outward(mesh: trimesh.Trimesh) -> trimesh.Trimesh:
    """The mesh with outward-facing triangles (a closed mesh of negative volume is inverted)."""
    if mesh.is_watertight and mesh.volume < 0:
        mesh.invert()
    return mesh


def voxel_centers(resolution: int) -> np.ndarray:
    """Centres of a resolution^3 grid in the canonical frame, shape (R, R, R, 3), dims (x, y, z)."""
    c = (np.arange(resolution) + 0.5) / resolution - 0.5
    return np.stack(np.meshgrid(c, c, c, indexing="ij"), axis=-1)


def points_to_voxels(points: np.ndarray, resolution: int) -> np.ndarray:
    """Integer voxel indices of canonical points (no bounds check)."""
    return np.floor((np.asarray(points) + 0.5) * resolution).astype(np.int64)


def occupancy_grid(mesh: trimesh.Trimesh, resolution: int, seed: int = 0) -> np.ndarray:
    """Solid occupancy: voxels the surface passes through, plus the enclosed interior.

    Works for any mesh (dense surface samples mark the shell; holes in the shell at this
    resolution simply leave the interior unfilled), so every dataset uses one definition.
    """
    spacing = 1.0 / (3 * resolution)
    count = int(np.clip(mesh.area / spacing ** 2, 20_000, 2_000_000))
    pts, _ = trimesh.sample.sample_surface(mesh, count, seed=seed)
    pts = np.concatenate([pts, mesh.vertices])
    idx = points_to_voxels(pts, resolution)
    idx = idx[np.all((idx >= 0) & (idx < resolution), axis=1)]
    grid = np.zeros((resolution,) * 3, dtype=bool)
    grid[idx[:, 0], idx[:, 1], idx[:, 2]] = True
    return ndimage.binary_fill_holes(grid)

"""The embedded benchmark: procedural household objects, meshed from signed distances.

``synthetic_object(kind, seed)`` is deterministic. The 30 evaluation objects use seeds
from one stream and the training split from another, so they never overlap.
"""
from __future__ import annotations

import numpy as np
import trimesh
from skimage import measure

from stages.datasets.kinds import KINDS
from stages.datasets.meshing import normalize_to_canonical, outward
from stages.datasets.primitives import Part, union_sdf

EVAL_SEED_BASE = 1_000_000
TRAIN_SEED_BASE = 0


def object_seed(split: str, index: int, base_seed: int = 0) -> int:
    """Seed of object ``index`` of a split; the two splits use disjoint ranges."""
    if split == "eval":
        return EVAL_SEED_BASE + base_seed * 1000 + index
    if split == "train":
        if index >= EVAL_SEED_BASE:
            raise ValueError("training index would overlap the evaluation seed range")
        return TRAIN_SEED_BASE + index
    raise ValueError(f"unknown split {split!r} (expected 'eval' or 'train')")


def kind_for(split: str, index: int) -> str:
    """Kind of object ``index``: evaluation objects cycle through kinds, training ones too."""
    names = sorted(KINDS)
    return names[index % len(names)]


def _bounds(parts: list[Part]) -> tuple[np.ndarray, np.ndarray]:
    solid = [p for p in parts if not p.carve]
    centers = np.array([p.center for p in solid], dtype=float)
    radii = np.array([p.radius() for p in solid])[:, None]
    return (centers - radii).min(0), (centers + radii).max(0)


def _vertex_colors(parts: list[Part], vertices: np.ndarray, nearest: np.ndarray) -> np.ndarray:
    colors = np.array([p.color for p in parts])[nearest]
    stripes = np.array([p.stripes for p in parts])[nearest]
    local_z = np.einsum("nij,nj->ni", np.stack([parts[i].rot.T for i in nearest]),
                        vertices - np.array([parts[i].center for i in nearest]))[:, 2]
    band = np.where(stripes > 0, 0.75 + 0.25 * np.sign(np.sin(stripes * local_z * np.pi)), 1.0)
    rgb = np.clip(colors * band[:, None], 0, 1)
    return np.concatenate([(rgb * 255).astype(np.uint8), np.full((len(rgb), 1), 255, np.uint8)], axis=1)


def mesh_from_parts(parts: list[Part], resolution: int = 96, extent: float = 0.9) -> trimesh.Trimesh:
    """Marching cubes of the union SDF, vertex-coloured by nearest part, normalised to canonical."""
    lo, hi = _bounds(parts)
    pitch = float((hi - lo).max()) / resolution
    axes = [np.arange(lo[i] - 2 * pitch, hi[i] + 2 * pitch, pitch) for i in range(3)]
    grid = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, 3)
    d, _ = union_sdf(parts, grid)
    volume = d.reshape(len(axes[0]), len(axes[1]), len(axes[2]))
    if volume.min() >= 0:
        raise ValueError(f"procedural object has no interior on a grid of {resolution} cells along its largest side: "
                         "a part is thinner than a cell (raise dataset.mesh_resolution)")
    verts, faces, _, _ = measure.marching_cubes(volume, level=0.0, spacing=(pitch,) * 3)
    verts = verts + np.array([a[0] for a in axes])
    _, nearest = union_sdf(parts, verts)
    mesh = trimesh.Trimesh(verts, faces, vertex_colors=_vertex_colors(parts, verts, nearest), process=False)
    return normalize_to_canonical(outward(mesh), extent)


def synthetic_object(split: str, index: int, base_seed: int = 0, resolution: int = 96,
                     extent: float = 0.9) -> tuple[str, trimesh.Trimesh]:
    """(kind, canonical mesh) of object ``index`` of a split."""
    kind = kind_for(split, index)
    rng = np.random.default_rng(object_seed(split, index, base_seed))
    parts = KINDS[kind](rng)
    if rng.random() < 0.5 and kind not in ("blocks",):
        rot = np.array([[-1, 0, 0], [0, -1, 0], [0, 0, 1.0]])
        for p in parts:
            p.center = tuple(rot @ np.asarray(p.center))
            p.rot = rot @ p.rot
    return kind, mesh_from_parts(parts, resolution, extent)

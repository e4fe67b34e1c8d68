"""Ten meshes unlike any procedural kind of the embedded benchmark, built with trimesh, for
generalisation checks through the ``mesh_folder`` dataset (`python -m pipeline.make_meshes`).

Knots, springs, stars, blobs, rockets, stairs: thin tubes, holes, sharp concavities and
organic surfaces that neither the training set (18 household kinds) nor the evaluation
objects contain. Each mesh is deterministic and vertex-coloured.
"""
from __future__ import annotations

from typing import Callable

import numpy as np
import trimesh


def tube(curve: np.ndarray, radius: float, sides: int = 16, closed: bool = False) -> trimesh.Trimesh:
    """A tube of ``radius`` along a polyline (K, 3), with parallel-transported frames; open ends
    are capped, a closed curve joins its last ring to its first."""
    tangents = np.gradient(curve, axis=0)
    tangents /= np.linalg.norm(tangents, axis=1, keepdims=True)
    normal = np.cross(tangents[0], [0.0, 0.0, 1.0] if abs(tangents[0][2]) < 0.9 else [1.0, 0.0, 0.0])
    normal /= np.linalg.norm(normal)
    rings, angles = [], np.linspace(0, 2 * np.pi, sides, endpoint=False)
    for t in tangents:
        normal = normal - t * (normal @ t)
        normal /= np.linalg.norm(normal)
        binormal = np.cross(t, normal)
        rings.append(np.cos(angles)[:, None] * normal + np.sin(angles)[:, None] * binormal)
    vertices = (curve[:, None, :] + radius * np.stack(rings)).reshape(-1, 3)
    count = len(curve) if closed else len(curve) - 1
    faces = []
    for i in range(count):
        j = (i + 1) % len(curve)
        for k in range(sides):
            a, b = i * sides + k, i * sides + (k + 1) % sides
            c, d = j * sides + (k + 1) % sides, j * sides + k
            faces += [[a, b, c], [a, c, d]]
    mesh = trimesh.Trimesh(vertices, faces, process=False)
    if not closed:
        caps = [trimesh.Trimesh(np.vstack([curve[e], vertices[e * sides:(e + 1) * sides]]),
                                [[0, 1 + (k + 1) % sides, 1 + k] if e == 0 else [0, 1 + k, 1 + (k + 1) % sides]
                                 for k in range(sides)], process=False) for e in (0, len(curve) - 1)]
        mesh = trimesh.util.concatenate([mesh, *caps])
    return mesh


def trefoil() -> trimesh.Trimesh:
    """A trefoil knot tube."""
    s = np.linspace(0, 2 * np.pi, 240, endpoint=False)
    curve = np.stack([np.sin(s) + 2 * np.sin(2 * s), np.cos(s) - 2 * np.cos(2 * s), -np.sin(3 * s)], axis=1)
    return tube(curve, 0.35, closed=True)


def spring() -> trimesh.Trimesh:
    """A helical spring of three and a half turns."""
    s = np.linspace(0, 7 * np.pi, 300)
    return tube(np.stack([np.cos(s), np.sin(s), 0.18 * s], axis=1), 0.16)


def star_prism(points: int = 5) -> trimesh.Trimesh:
    """A five-pointed star extruded to a thick slab (fan triangulation from its centre)."""
    angles = np.linspace(0, 2 * np.pi, 2 * points, endpoint=False) + np.pi / 2
    radii = np.where(np.arange(2 * points) % 2 == 0, 1.0, 0.42)
    outline = np.stack([radii * np.cos(angles), radii * np.sin(angles)], axis=1)
    vertices = np.vstack([[0.0, 0.0], outline])
    faces = [[0, 1 + k, 1 + (k + 1) % (2 * points)] for k in range(2 * points)]
    return trimesh.creation.extrude_triangulation(vertices, faces, height=0.45)


def blob() -> trimesh.Trimesh:
    """A smooth potato: an icosphere displaced by low-frequency waves."""
    sphere = trimesh.creation.icosphere(subdivisions=4)
    v = sphere.vertices
    bump = 1 + 0.25 * np.sin(3 * v[:, 0] + 1) * np.cos(2 * v[:, 1]) + 0.18 * np.sin(4 * v[:, 2] + 2 * v[:, 0])
    return trimesh.Trimesh(v * bump[:, None] * [1.0, 0.75, 0.6], sphere.faces, process=False)


def dumbbell() -> trimesh.Trimesh:
    """Two balls joined by a bar."""
    bar = trimesh.creation.cylinder(radius=0.12, height=1.6, sections=24)
    bar.apply_transform(trimesh.transformations.rotation_matrix(np.pi / 2, [0, 1, 0]))
    balls = [trimesh.creation.icosphere(3, radius=0.42).apply_translation([s * 0.85, 0, 0]) for s in (-1, 1)]
    return trimesh.util.concatenate([bar, *balls])


def rocket() -> trimesh.Trimesh:
    """A rocket: body, nose cone and three fins."""
    body = trimesh.creation.cylinder(radius=0.25, height=1.4, sections=32).apply_translation([0, 0, 0.7])
    nose = trimesh.creation.cone(radius=0.25, height=0.5, sections=32).apply_translation([0, 0, 1.4])
    fins = []
    for k in range(3):
        fin = trimesh.creation.box([0.5, 0.05, 0.45]).apply_translation([0.4, 0, 0.22])
        fins.append(fin.apply_transform(trimesh.transformations.rotation_matrix(2 * np.pi * k / 3, [0, 0, 1])))
    return trimesh.util.concatenate([body, nose, *fins])


def stairs(steps: int = 4) -> trimesh.Trimesh:
    """A flight of stairs."""
    blocks = [trimesh.creation.box([0.4, 1.0, 0.3 * (k + 1)]).apply_translation([0.4 * k, 0, 0.15 * (k + 1)])
              for k in range(steps)]
    return trimesh.util.concatenate(blocks)


def _revolved(profile: list[tuple[float, float]]) -> trimesh.Trimesh:
    return trimesh.creation.revolve(np.asarray(profile, dtype=float), sections=48)


def mushroom() -> trimesh.Trimesh:
    """A mushroom: a stem under a wide domed cap (a surface of revolution)."""
    return _revolved([(0, 0), (0.18, 0), (0.15, 0.5), (0.7, 0.55), (0.65, 0.75), (0.45, 0.9), (0, 0.97)])


def goblet() -> trimesh.Trimesh:
    """A goblet: foot, thin stem, open bowl with a wall."""
    return _revolved([(0, 0), (0.45, 0), (0.45, 0.05), (0.07, 0.12), (0.07, 0.6), (0.4, 0.75), (0.5, 1.1),
                      (0.45, 1.1), (0.35, 0.8), (0, 0.72)])


def torus() -> trimesh.Trimesh:
    """A thick ring."""
    return trimesh.creation.torus(major_radius=0.7, minor_radius=0.28, major_sections=48, minor_sections=24)


UNSEEN: dict[str, Callable[[], trimesh.Trimesh]] = {
    "torus": torus, "trefoil_knot": trefoil, "spring": spring, "star": star_prism, "blob": blob,
    "dumbbell": dumbbell, "rocket": rocket, "stairs": stairs, "mushroom": mushroom, "goblet": goblet,
}


def coloured(mesh: trimesh.Trimesh, seed: int) -> trimesh.Trimesh:
    """The mesh with a two-tone vertex colouring along its height (so images carry shading cues)."""
    rng = np.random.default_rng(seed)
    a, b = rng.uniform(0.2, 0.9, 3), rng.uniform(0.2, 0.9, 3)
    z = mesh.vertices[:, 2]
    w = ((z - z.min()) / max(np.ptp(z), 1e-9))[:, None]
    rgb = (255 * ((1 - w) * a + w * b)).astype(np.uint8)
    out = mesh.copy()
    out.visual = trimesh.visual.ColorVisuals(out, vertex_colors=np.hstack([rgb, np.full((len(rgb), 1), 255, np.uint8)]))
    return out


def unseen_meshes() -> dict[str, trimesh.Trimesh]:
    """Every unseen mesh, coloured, by name."""
    return {name: coloured(build(), seed) for seed, (name, build) in enumerate(UNSEEN.items())}

"""Headless rasterisation of meshes (pyrender over EGL): RGB, mask and metric z-depth.

One renderer per image size is kept alive per process, because creating an EGL context
costs far more than a frame (~4 ms at 256 x 256).
"""
from __future__ import annotations

import os
from dataclasses import dataclass

os.environ.setdefault("PYOPENGL_PLATFORM", "egl")

import numpy as np

if not hasattr(np, "infty"):  # pyrender 0.1.45 still uses the alias numpy 2 removed
    np.infty = np.inf

import trimesh

from stages.rendering.cameras import Camera

_GL_FROM_CV = np.diag([1.0, -1.0, -1.0, 1.0])
_RENDERERS: dict[tuple[int, int], object] = {}


@dataclass
class RenderResult:
    """One rendered view: rgb uint8 (H,W,3), mask bool (H,W), depth float32 (H,W), 0 = background."""

    rgb: np.ndarray
    mask: np.ndarray
    depth: np.ndarray


def _renderer(width: int, height: int):
    """One EGL renderer per image size, kept for the life of the process."""
    import pyrender

    key = (width, height)
    if key not in _RENDERERS:
        _RENDERERS[key] = pyrender.OffscreenRenderer(width, height)
    return _RENDERERS[key]


def _scene(mesh: trimesh.Trimesh, camera: Camera, background: tuple[float, float, float]):
    import pyrender

    scene = pyrender.Scene(bg_color=[*background, 1.0], ambient_light=[0.45, 0.45, 0.45])
    rendered = pyrender.Mesh.from_trimesh(mesh, smooth=False)
    for primitive in rendered.primitives:
        if primitive.material is not None:
            primitive.material.doubleSided = True
    scene.add(rendered)
    K = camera.K
    cam = pyrender.IntrinsicsCamera(fx=K[0, 0], fy=K[1, 1], cx=K[0, 2], cy=K[1, 2], znear=0.05, zfar=20.0)
    pose = camera.cam_to_world @ _GL_FROM_CV
    scene.add(cam, pose=pose)
    scene.add(pyrender.DirectionalLight(color=np.ones(3), intensity=2.5), pose=pose)
    return scene


def render_mesh(mesh: trimesh.Trimesh, camera: Camera,
                background: tuple[float, float, float] = (1.0, 1.0, 1.0)) -> RenderResult:
    """Render ``mesh`` (vertex or texture colours) from ``camera``; depth is metric z-depth.

    Materials are double-sided, so the nearest surface is what is seen whatever the
    triangles' winding (meshes from the wild are often inconsistent).
    """
    scene = _scene(mesh, camera, background)
    rgb, depth = _renderer(camera.width, camera.height).render(scene)
    depth = depth.astype(np.float32)
    return RenderResult(rgb=np.ascontiguousarray(rgb[..., :3]), mask=depth > 0, depth=depth)


def render_depth(mesh: trimesh.Trimesh, camera: Camera) -> np.ndarray:
    """Depth only (about twice as fast as a full render)."""
    import pyrender

    scene = _scene(mesh, camera, (1.0, 1.0, 1.0))
    depth = _renderer(camera.width, camera.height).render(scene, flags=pyrender.RenderFlags.DEPTH_ONLY)
    return depth.astype(np.float32)

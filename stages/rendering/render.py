"""Headless rasterisation of meshes (pyrender over EGL): RGB, mask and metric z-depth.

Rendering runs in one long-lived worker process per calling process, a fresh
interpreter, so its EGL context is created in a process that never loaded torch: Mesa's
EGL was seen to segfault when its first context was created late in a torch-heavy process.
A worker that dies is restarted once and the frame retried; a second death raises a clear
error. Inside the worker one renderer per image size is kept
alive, because creating an EGL context costs far more than a frame (~4 ms at 256 x 256).
"""
from __future__ import annotations

import atexit
import os
import pickle
import subprocess
import sys
import threading
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import trimesh

from stages.rendering.cameras import Camera

_GL_FROM_CV = np.diag([1.0, -1.0, -1.0, 1.0])


@dataclass
class RenderResult:
    """One rendered view: rgb uint8 (H,W,3), mask bool (H,W), depth float32 (H,W), 0 = background."""

    rgb: np.ndarray
    mask: np.ndarray
    depth: np.ndarray


class RenderWorkerError(RuntimeError):
    """The rendering worker died twice on the same frame."""


def closed_outward(mesh: trimesh.Trimesh) -> trimesh.Trimesh | None:
    """``mesh`` wound outward if it bounds a solid with consistent winding, else None.

    Consistent and closed means that every directed edge of a face is matched by the reverse
    edge of another, counted with multiplicity (so two solids touching along an edge qualify);
    then a camera outside sees only faces turned towards it once the signed volume is positive.
    """
    faces = np.asarray(mesh.faces, dtype=np.int64)
    if len(faces) == 0:
        return None
    count = int(faces.max()) + 1
    edges = faces[:, [0, 1, 1, 2, 2, 0]].reshape(-1, 2)
    if not np.array_equal(np.sort(edges[:, 0] * count + edges[:, 1]), np.sort(edges[:, 1] * count + edges[:, 0])):
        return None
    corners = np.asarray(mesh.vertices, dtype=np.float64)[faces]
    volume = np.einsum("ij,ij->i", corners[:, 0], np.cross(corners[:, 1], corners[:, 2])).sum()
    if volume >= 0:
        return mesh
    inverted = mesh.copy()
    inverted.invert()
    return inverted


def _mesh_node(mesh: trimesh.Trimesh):
    """The mesh as pyrender draws it, flat-shaded and lit on the side that faces the camera.

    pyrender lights a face by its winding's normal, also from behind, so a face seen from its
    back is left in ambient light alone: the inside of an open cup, a scan's flipped patches,
    a whole mesh wound inwards. A closed, consistently wound mesh is drawn wound outward with
    no face culled (only outward faces are visible from outside); any other mesh is drawn twice,
    once with its faces reversed, culling back faces, so every visible point is drawn by the
    copy whose normal faces the camera (the same depth either way)."""
    import pyrender

    closed = closed_outward(mesh)
    if closed is None:
        reversed_faces = mesh.copy()
        reversed_faces.invert()
        rendered = pyrender.Mesh.from_trimesh([mesh, reversed_faces], smooth=False)
    else:
        rendered = pyrender.Mesh.from_trimesh(closed, smooth=False)
    for primitive in rendered.primitives:
        primitive.material.doubleSided = closed is not None
    return rendered


def _add_camera(scene, camera: Camera) -> list:
    """Add ``camera`` and its head light (a directional light along the view) to ``scene``;
    returns their nodes, to remove them before the next frame."""
    import pyrender

    K = camera.K
    cam = pyrender.IntrinsicsCamera(fx=K[0, 0], fy=K[1, 1], cx=K[0, 2], cy=K[1, 2], znear=0.05, zfar=20.0)
    pose = camera.cam_to_world @ _GL_FROM_CV
    return [scene.add(cam, pose=pose), scene.add(pyrender.DirectionalLight(color=np.ones(3), intensity=2.5), pose=pose)]


def _render_request(renderers: dict, mesh: trimesh.Trimesh, cameras: list[Camera],
                    background: tuple[float, float, float], depth_only: bool) -> list[tuple]:
    """One (rgb, depth) per camera, in order. Per image size one scene holds the mesh, uploaded
    to GL once; between frames only the camera and its light change (8 views of an 80k-face
    mesh: 1.21 -> 1.07 s against a new scene per frame, the same frames bit for bit)."""
    import pyrender

    frames: list[tuple | None] = [None] * len(cameras)
    by_size: dict[tuple[int, int], list[int]] = {}
    for index, camera in enumerate(cameras):
        by_size.setdefault((camera.width, camera.height), []).append(index)
    for size, indices in by_size.items():
        if size not in renderers:
            renderers[size] = pyrender.OffscreenRenderer(*size)
        scene = pyrender.Scene(bg_color=[*background, 1.0], ambient_light=[0.45, 0.45, 0.45])
        scene.add(_mesh_node(mesh))
        for index in indices:
            nodes = _add_camera(scene, cameras[index])
            if depth_only:
                rgb, depth = None, renderers[size].render(scene, flags=pyrender.RenderFlags.DEPTH_ONLY)
            else:
                rgb, depth = renderers[size].render(scene)
                rgb = np.ascontiguousarray(rgb[..., :3])
            frames[index] = (rgb, depth.astype(np.float32))
            for node in nodes:
                scene.remove_node(node)
    return frames


def _worker_main() -> None:
    """Worker loop over pickled requests on stdin/stdout: (mesh, cameras, background, depth_only)
    in, one (rgb, depth) per camera out (the mesh crosses the pipe once for all its views).
    Anything the libraries print goes to stderr, not the protocol."""
    os.environ.setdefault("PYOPENGL_PLATFORM", "egl")
    if not hasattr(np, "infty"):  # pyrender 0.1.45 still uses the alias numpy 2 removed
        np.infty = np.inf

    reply = os.fdopen(os.dup(1), "wb")
    os.dup2(2, 1)
    requests = sys.stdin.buffer
    renderers: dict[tuple[int, int], object] = {}
    while True:
        try:
            mesh, cameras, background, depth_only = pickle.load(requests)
        except EOFError:
            return
        pickle.dump(_render_request(renderers, mesh, cameras, background, depth_only), reply,
                    protocol=pickle.HIGHEST_PROTOCOL)
        reply.flush()


class _Worker:
    """The calling process's rendering worker (started on first use, restarted if it dies).

    A separate interpreter (``python -m stages.rendering.render``), not a multiprocessing
    child, so it neither inherits the caller's state nor re-imports the caller's script.
    """

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._proc: subprocess.Popen | None = None
        self._owner: int | None = None

    def _start(self) -> None:
        root = str(Path(__file__).resolve().parents[2])
        env = dict(os.environ, PYTHONPATH=os.pathsep.join([root, os.environ.get("PYTHONPATH", "")]).rstrip(os.pathsep))
        self._proc = subprocess.Popen([sys.executable, "-m", "stages.rendering.render"], stdin=subprocess.PIPE,
                                      stdout=subprocess.PIPE, cwd=root, env=env)
        self._owner = os.getpid()

    def stop(self) -> None:
        """Close the pipes and wait for the worker (called at exit)."""
        if self._proc is not None and self._owner == os.getpid():
            self._proc.stdin.close()
            try:
                self._proc.wait(timeout=5)
            except subprocess.TimeoutExpired:
                self._proc.kill()
        self._proc = None

    def request(self, payload: tuple) -> list[tuple]:
        """Send one request (a mesh and its cameras); on a dead worker restart it and retry once."""
        with self._lock:
            for attempt in range(2):
                if self._proc is None or self._owner != os.getpid() or self._proc.poll() is not None:
                    self._start()
                try:
                    pickle.dump(payload, self._proc.stdin, protocol=pickle.HIGHEST_PROTOCOL)
                    self._proc.stdin.flush()
                    return pickle.load(self._proc.stdout)
                except (EOFError, BrokenPipeError, ConnectionResetError, pickle.UnpicklingError):
                    code = self._proc.wait()
                    self._proc = None
                    if attempt:
                        raise RenderWorkerError(f"the rendering worker died twice (exit code {code}); "
                                                "check that EGL works: PYOPENGL_PLATFORM=egl python -c "
                                                "'import pyrender; pyrender.OffscreenRenderer(8, 8)'") from None
        raise AssertionError("unreachable")


_WORKER = _Worker()
atexit.register(_WORKER.stop)


def render_mesh(mesh: trimesh.Trimesh, camera: Camera,
                background: tuple[float, float, float] = (1.0, 1.0, 1.0)) -> RenderResult:
    """Render ``mesh`` (vertex or texture colours) from ``camera``; depth is metric z-depth.

    The nearest surface is what is seen and lit on its side facing the camera, whatever the
    triangles' winding (meshes from the wild are often inconsistent): ``_mesh_node``.
    """
    return render_mesh_views(mesh, [camera], background)[0]


def render_mesh_views(mesh: trimesh.Trimesh, cameras: list[Camera],
                      background: tuple[float, float, float] = (1.0, 1.0, 1.0)) -> list[RenderResult]:
    """:func:`render_mesh` from each camera, in one request: the same frames, with the mesh sent
    to the worker once (8 views of a decoded mesh: 0.22 -> 0.18 s)."""
    if not cameras:
        return []
    frames = _WORKER.request((mesh, list(cameras), tuple(background), False))
    return [RenderResult(rgb=rgb, mask=depth > 0, depth=depth) for rgb, depth in frames]


def render_depth(mesh: trimesh.Trimesh, camera: Camera) -> np.ndarray:
    """Depth only (about twice as fast as a full render)."""
    return render_depths(mesh, [camera])[0]


def render_depths(mesh: trimesh.Trimesh, cameras: list[Camera]) -> list[np.ndarray]:
    """:func:`render_depth` from each camera, in one request."""
    if not cameras:
        return []
    return [depth for _, depth in _WORKER.request((mesh, list(cameras), (1.0, 1.0, 1.0), True))]


if __name__ == "__main__":
    _worker_main()

"""Simulated RGB-D captures: any mesh, a random placement in front of a camera and a depth sensor.

`simulate_capture` writes the capture folder `stages.capture.io` reads (rgb.png, mask.png,
depth.npy or depth.png, camera.json) plus `ground_truth.json` and `ground_truth.ply`:

- ground_truth.json: mesh (the source file, or null for an in-memory mesh), mesh_up (the file's
  up axis, turned to +z), mesh_in_camera ("ground_truth.ply"), object_to_camera (the 4x4
  similarity p_cam = s R p_can + t from the canonical cube [-0.5, 0.5]^3 of
  `normalize_to_canonical(to_z_up(load_mesh(mesh), mesh_up), extent)` to the
  camera frame in metres), scale (s), size_m (the object's largest bounding-box side), pose
  (distance, elevation, yaw, tilt, roll, offset, up), settings (every setting, the sensor's
  included), seed, attempts (placements tried) and sensor_dropped (pixels each rule removed).
- ground_truth.ply: the normalised mesh placed by object_to_camera (geometry only, metres).

With `views` > 1 the folder holds `views/view<k>/` (each: rgb.png, mask.png, depth, camera.json
with `cam_to_world`) and no single view's files; view 0 is the placement below and view k is
it turned about gravity through the object's centre by k x azimuth_spread_deg / views (plus up
to azimuth_jitter_deg), so elevation, distance and up are shared. The world frame is gravity-
aligned, turned by a random yaw and shifted by up to 1 m; ground_truth.json then also holds
object_to_world, mesh_in_world (ground_truth.ply is in the world frame) and each view's
object_to_camera, cam_to_world and sensor_dropped (object_to_camera is view 0's). A placement
is redrawn when any view breaks a framing rule.

Placement (world z is gravity "up"): the canonical object stands upright, turned by a uniform
yaw about gravity and tilted by at most max_tilt_deg about a random horizontal axis; its
largest side is uniform in size_range (metres); the camera looks at it from an elevation in
elevation_range_deg, rolled by at most max_roll_deg, from a distance uniform in the part of
distance_range where the largest side spans fill_range of the smaller image side; the object's
centre is shifted by up to center_jitter of the half image. A placement is redrawn (at most
max_tries in all) when a vertex projects within margin_px of the image border or behind the
sensor's near range, when the silhouette has fewer than min_pixels pixels, or when fewer than
half of min_pixels keep a depth reading.

The clean depth and the mask come from casting one ray through each pixel centre (exact z of
the first surface hit, and the hit triangle's normal); the photo is pyrender's shaded RGB of
the mesh's colours or texture (`render_mesh`). Ray casting rather than the renderer's depth
because the rasteriser's depth is read from one multisample position, not the pixel centre.

Sensor (`apply_sensor`, applied to the clean z-depth; every drop rule looks at the clean
depth): pixels are dropped outside depth_range; at grazing angles, where the angle between
the pixel's ray and the surface normal exceeds max_incidence_deg (the simulator passes the
exact angle, otherwise it is estimated from the depth's central differences); at depth edges
(flying pixels), where a 4-neighbour's depth differs by more than edge_jump_footprints pixel
footprints z / fx and, with drop_silhouette, where a 4-neighbour sees no surface; and in holes,
a Poisson(holes_mean) number of discs of radius uniform in hole_radius_px centred on object
pixels. The rest gets Gaussian z noise of standard deviation sigma_base + sigma_quadratic z^2
and is then quantised: "metric" rounds z to depth_step, "disparity" rounds the disparity
disparity_focal * disparity_baseline / z to disparity_subpixel (z steps growing as z^2),
"none" keeps it. Readings that end up <= 0 are dropped.

Writes are atomic: everything goes into a hidden temporary folder beside the output folder,
renamed into place at the end; on any exception the temporary folder is removed.
"""
from __future__ import annotations

import contextlib
import dataclasses
import io
import json
import math
import os
import secrets
import shutil
from collections.abc import Callable, Iterator, Mapping
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import trimesh
from PIL import Image
from scipy.spatial.transform import Rotation

from stages.atomic import atomic_write_bytes, atomic_write_json, fsync_dir
from stages.capture.io import CAMERA_FILE, DEPTH_NPY, DEPTH_PNG, GROUND_TRUTH_FILE, MASK_FILE, RGB_FILE
from stages.capture.multiview import VIEWS_DIR
from stages.datasets.meshing import check_extent, file_up, load_mesh, normalize_to_canonical, to_z_up
from stages.rendering.cameras import Camera, look_at

GROUND_TRUTH_MESH = "ground_truth.ply"
CAPTURE_NAMES = (RGB_FILE, DEPTH_NPY, DEPTH_PNG, MASK_FILE, CAMERA_FILE, VIEWS_DIR, GROUND_TRUTH_FILE, GROUND_TRUTH_MESH)
"""What the simulator writes at the top of a capture folder: overwriting replaces only such a folder."""
QUANTIZATIONS = ("metric", "disparity", "none")
DEPTH_FORMATS = ("npy", "png")


class PlacementError(ValueError):
    """No placement of the mesh satisfied the framing rules within max_tries."""


class CaptureExistsError(FileExistsError):
    """The output folder exists and is not empty, and overwriting was not asked for or would
    replace a folder that is not an earlier simulated capture."""


def _check_pair(name: str, pair: tuple[float, float], low: float) -> None:
    """A (lo, hi) range with low <= lo <= hi."""
    if len(pair) != 2 or not low <= pair[0] <= pair[1]:
        raise ValueError(f"{name} must be (lo, hi) with {low} <= lo <= hi, got {pair}")


def _check_within(name: str, value: float, low: float, high: float, low_open: bool = False) -> None:
    """A setting in [low, high] (in (low, high] when low_open): an angle past its quarter or half
    turn, a negative margin or jitter, means nothing the simulator can draw."""
    if not ((low < value) if low_open else (low <= value)) or not value <= high:
        raise ValueError(f"{name} must be in {'(' if low_open else '['}{low}, {high}], got {value}")


@dataclass(frozen=True)
class SensorModel:
    """The depth sensor (see the module docstring for how each rule applies).

    Fields:
        sigma_base: constant part of the z-noise standard deviation (m).
        sigma_quadratic: z^2 part of it (m per m^2): sigma(z) = sigma_base + sigma_quadratic z^2.
        quantization: "metric", "disparity" or "none".
        depth_step: the metric quantisation step (m).
        disparity_baseline: stereo/projector baseline (m) of the disparity quantisation.
        disparity_focal: focal length (px) of the disparity quantisation (the sensor's own).
        disparity_subpixel: disparity step (px).
        max_incidence_deg: pixels seeing the surface more obliquely than this are dropped.
        edge_jump_footprints: depth jump to a 4-neighbour, in pixel footprints z / fx, above
            which a pixel is a flying pixel and dropped.
        drop_silhouette: also drop pixels with a 4-neighbour that sees no surface.
        holes_mean: mean number of hole discs per image (Poisson).
        hole_radius_px: (lo, hi) radius of a hole disc in pixels.
        depth_range: (near, far) working range in metres; readings outside are dropped.
    """

    sigma_base: float = 0.001
    sigma_quadratic: float = 0.0015
    quantization: str = "metric"
    depth_step: float = 0.001
    disparity_baseline: float = 0.075
    disparity_focal: float = 580.0
    disparity_subpixel: float = 0.125
    max_incidence_deg: float = 75.0
    edge_jump_footprints: float = 5.0
    drop_silhouette: bool = True
    holes_mean: float = 1.0
    hole_radius_px: tuple[float, float] = (2.0, 5.0)
    depth_range: tuple[float, float] = (0.2, 4.0)

    def __post_init__(self) -> None:
        """Validate the settings (ValueError naming the field)."""
        if self.quantization not in QUANTIZATIONS:
            raise ValueError(f"sensor.quantization must be one of {QUANTIZATIONS}, got {self.quantization!r}")
        if not isinstance(self.drop_silhouette, bool):
            raise ValueError(f"sensor.drop_silhouette must be true or false, got {self.drop_silhouette!r}")
        for name in ("depth_step", "disparity_baseline", "disparity_focal", "disparity_subpixel", "edge_jump_footprints"):
            if not getattr(self, name) > 0:
                raise ValueError(f"sensor.{name} must be > 0, got {getattr(self, name)}")
        if min(self.sigma_base, self.sigma_quadratic, self.holes_mean) < 0:
            raise ValueError("sensor.sigma_base, sigma_quadratic and holes_mean must be >= 0")
        _check_pair("sensor.hole_radius_px", self.hole_radius_px, 0.0)
        _check_pair("sensor.depth_range", self.depth_range, 0.0)
        _check_within("sensor.max_incidence_deg", self.max_incidence_deg, 0.0, 90.0, low_open=True)

    def sigma(self, z: np.ndarray) -> np.ndarray:
        """Standard deviation (m) of the z noise at depth z."""
        return self.sigma_base + self.sigma_quadratic * np.square(z)


@dataclass(frozen=True)
class CaptureSettings:
    """Image, placement and output settings of a simulated capture.

    Fields:
        width: image width (px).
        height: image height (px).
        focal: fx = fy (px).
        principal_point: (cx, cy) in px, None for the image centre.
        extent: the canonical object's largest side (the project's normalisation).
        size_range: (lo, hi) of the object's largest side in metres.
        distance_range: (lo, hi) camera-to-object-centre z distance in metres.
        fill_range: (lo, hi) of the largest side's projected length over the smaller image side.
        elevation_range_deg: (lo, hi) camera elevation above the object's horizon.
        max_tilt_deg: largest tilt of the object away from gravity.
        max_roll_deg: largest camera roll about its optical axis.
        center_jitter: largest shift of the object's centre, in half image sizes.
        margin_px: every vertex must project at least this far inside the image.
        min_pixels: the silhouette's least pixel count.
        max_tries: placements tried before PlacementError.
        depth_format: "npy" (float32 metres) or "png" (uint16, metres = value * depth_scale).
        depth_scale: metres per depth.png unit.
        background: RGB in [0, 1] behind the object in the photo.
        sensor: the depth sensor.
        views: cameras (1: a single-view folder; more: views/view<k>/ with cam_to_world each).
        azimuth_spread_deg: view k > 0 is view 0 turned about gravity through the object's centre
            by k x azimuth_spread_deg / views, plus...
        azimuth_jitter_deg: ...a uniform jitter of at most this.
    """

    width: int = 320
    height: int = 240
    focal: float = 300.0
    principal_point: tuple[float, float] | None = None
    extent: float = 0.9
    size_range: tuple[float, float] = (0.05, 0.40)
    distance_range: tuple[float, float] = (0.4, 1.5)
    fill_range: tuple[float, float] = (0.15, 0.75)
    elevation_range_deg: tuple[float, float] = (5.0, 45.0)
    max_tilt_deg: float = 10.0
    max_roll_deg: float = 10.0
    center_jitter: float = 0.1
    margin_px: int = 2
    min_pixels: int = 300
    max_tries: int = 20
    depth_format: str = "npy"
    depth_scale: float = 0.001
    background: tuple[float, float, float] = (1.0, 1.0, 1.0)
    sensor: SensorModel = field(default_factory=SensorModel)
    views: int = 1
    azimuth_spread_deg: float = 360.0
    azimuth_jitter_deg: float = 10.0

    def __post_init__(self) -> None:
        """Validate the settings (ValueError naming the field)."""
        if self.width < 8 or self.height < 8 or not self.focal > 0 or not self.extent > 0:
            raise ValueError(f"width and height must be >= 8, focal and extent > 0, got {self.width}, {self.height}, "
                             f"{self.focal}, {self.extent}")
        if self.depth_format not in DEPTH_FORMATS:
            raise ValueError(f"depth_format must be one of {DEPTH_FORMATS}, got {self.depth_format!r}")
        if not self.depth_scale > 0 or self.max_tries < 1:
            raise ValueError(f"depth_scale must be > 0 and max_tries >= 1, got {self.depth_scale}, {self.max_tries}")
        if self.views < 1 or self.azimuth_jitter_deg < 0:
            raise ValueError(f"views must be >= 1 and azimuth_jitter_deg >= 0, got {self.views}, "
                             f"{self.azimuth_jitter_deg}")
        for name in ("size_range", "distance_range", "fill_range", "elevation_range_deg"):
            _check_pair(name, getattr(self, name), 1e-9 if name != "elevation_range_deg" else -90.0)
        self._check_placement_limits()
        self._check_image()

    def _check_placement_limits(self) -> None:
        """Tilt and roll angles that exist, a non-negative jitter and margin, one pixel at least."""
        check_extent(self.extent)
        _check_within("max_tilt_deg", self.max_tilt_deg, 0.0, 90.0)
        _check_within("max_roll_deg", self.max_roll_deg, 0.0, 180.0)
        _check_within("center_jitter", self.center_jitter, 0.0, 1.0)
        _check_within("margin_px", self.margin_px, 0, min(self.width, self.height) // 2 - 1)
        _check_within("min_pixels", self.min_pixels, 1, self.width * self.height)

    def _check_image(self) -> None:
        """A principal point inside the image and an RGB background in [0, 1]."""
        if self.principal_point is not None:
            if len(self.principal_point) != 2:
                raise ValueError(f"principal_point must be [cx, cy] in px, got {self.principal_point}")
            _check_within("principal_point[0]", self.principal_point[0], 0.0, float(self.width))
            _check_within("principal_point[1]", self.principal_point[1], 0.0, float(self.height))
        if len(self.background) != 3:
            raise ValueError(f"background must be 3 numbers (RGB in [0, 1]), got {self.background}")
        for channel in self.background:
            _check_within("background", channel, 0.0, 1.0)

    @property
    def K(self) -> np.ndarray:
        """The 3x3 intrinsics."""
        cx, cy = self.principal_point if self.principal_point is not None else (self.width / 2, self.height / 2)
        return np.array([[self.focal, 0.0, cx], [0.0, self.focal, cy], [0.0, 0.0, 1.0]])


@dataclass
class Placement:
    """One drawn object pose in the camera frame.

    Fields:
        object_to_camera: (4, 4) similarity from the canonical frame to the camera frame (m).
        scale: its scale s (metres per canonical unit).
        size_m: the object's largest bounding-box side (m).
        distance_m: z of the object's centre in the camera frame.
        elevation_deg: camera elevation above the object's horizon.
        yaw_deg: object rotation about gravity.
        tilt_deg: object tilt away from gravity.
        roll_deg: camera roll about its optical axis.
        offset_px: (2,) image shift of the object's centre from the principal point.
        up: (3,) gravity "up" in camera axes.
        gravity_to_camera: (3, 3) rotation from the gravity frame (z up) to camera axes.
    """

    object_to_camera: np.ndarray
    scale: float
    size_m: float
    distance_m: float
    elevation_deg: float
    yaw_deg: float
    tilt_deg: float
    roll_deg: float
    offset_px: np.ndarray
    up: np.ndarray
    gravity_to_camera: np.ndarray

    def to_json(self) -> dict:
        """The pose part of ground_truth.json."""
        return {"distance_m": self.distance_m, "elevation_deg": self.elevation_deg, "yaw_deg": self.yaw_deg,
                "tilt_deg": self.tilt_deg, "roll_deg": self.roll_deg, "offset_px": self.offset_px.tolist(),
                "up": self.up.tolist()}


@dataclass
class SensorOutput:
    """The sensor's depth and what it dropped.

    Fields:
        depth: (H, W) float64 measured z-depth in metres, 0 where there is no reading.
        dropped: pixels with a surface removed by each rule ("range", "grazing", "edges",
            "holes"; a pixel may count under several).
    """

    depth: np.ndarray
    dropped: dict[str, int]


# Sensor -------------------------------------------------------------------------------------


def _camera_points(depth: np.ndarray, K: np.ndarray) -> np.ndarray:
    """(H, W, 3) camera-frame points of every pixel (pixel centres at integer + 0.5)."""
    rows, cols = np.indices(depth.shape)
    x = (cols + 0.5 - K[0, 2]) / K[0, 0] * depth
    y = (rows + 0.5 - K[1, 2]) / K[1, 1] * depth
    return np.stack([x, y, depth], axis=-1)


def _neighbours(array: np.ndarray) -> list[np.ndarray]:
    """The 4-neighbours of every pixel (edge-replicated: the image border has no neighbour outside)."""
    padded = np.pad(array, [(1, 1), (1, 1)] + [(0, 0)] * (array.ndim - 2), mode="edge")
    return [padded[1:-1, 2:], padded[1:-1, :-2], padded[2:, 1:-1], padded[:-2, 1:-1]]


def incidence_deg(depth: np.ndarray, K: np.ndarray) -> np.ndarray:
    """(H, W) angle in degrees between each pixel's ray and the surface normal estimated by
    central differences of the back-projected depth; NaN where a 4-neighbour has no surface."""
    valid = depth > 0
    ray = _camera_points(depth, K)
    right, left, down, up = _neighbours(ray)
    normal = np.cross(right - left, down - up)
    norms = np.linalg.norm(normal, axis=-1) * np.linalg.norm(ray, axis=-1)
    known = valid & np.logical_and.reduce(_neighbours(valid)) & (norms > 0)
    cos = np.abs(np.sum(normal * ray, axis=-1)) / np.where(known, norms, 1.0)
    return np.where(known, np.degrees(np.arccos(np.clip(cos, 0.0, 1.0))), np.nan)


def flying_pixels(depth: np.ndarray, K: np.ndarray, sensor: SensorModel) -> np.ndarray:
    """(H, W) bool: pixels at depth edges (see SensorModel.edge_jump_footprints, drop_silhouette)."""
    valid = depth > 0
    limit = sensor.edge_jump_footprints * depth / K[0, 0]
    edge = np.zeros(depth.shape, dtype=bool)
    for z, ok in zip(_neighbours(depth), _neighbours(valid)):
        edge |= valid & ok & (np.abs(depth - z) > limit)
        if sensor.drop_silhouette:
            edge |= valid & ~ok
    return edge


def _holes(valid: np.ndarray, sensor: SensorModel, rng: np.random.Generator) -> np.ndarray:
    """(H, W) bool: a Poisson number of discs around random pixels with a surface."""
    count = int(rng.poisson(sensor.holes_mean))
    holes = np.zeros(valid.shape, dtype=bool)
    candidates = np.flatnonzero(valid)
    if count == 0 or len(candidates) == 0:
        return holes
    rows, cols = np.indices(valid.shape)
    for centre, radius in zip(rng.choice(candidates, count), rng.uniform(*sensor.hole_radius_px, count)):
        r, c = divmod(int(centre), valid.shape[1])
        holes |= (rows - r) ** 2 + (cols - c) ** 2 <= radius ** 2
    return holes


def quantize(z: np.ndarray, sensor: SensorModel) -> np.ndarray:
    """Depth after the sensor's quantisation (values <= 0 stay 0)."""
    positive = z > 0
    if sensor.quantization == "metric":
        out = np.round(z / sensor.depth_step) * sensor.depth_step
    elif sensor.quantization == "disparity":
        fb = sensor.disparity_focal * sensor.disparity_baseline
        disparity = np.round(fb / np.where(positive, z, 1.0) / sensor.disparity_subpixel) * sensor.disparity_subpixel
        out = fb / np.where(disparity > 0, disparity, np.inf)
    else:
        out = z.copy()
    return np.where(positive, out, 0.0)


def apply_sensor(depth: np.ndarray, K: np.ndarray, sensor: SensorModel, rng: np.random.Generator,
                 incidence: np.ndarray | None = None) -> SensorOutput:
    """The sensor's reading of a clean z-depth map (0 = no surface); see the module docstring.

    `incidence` (degrees, NaN = unknown) is estimated from the depth by `incidence_deg` when
    not given (the simulator passes the exact angles of its ray casting).
    """
    z = np.asarray(depth, dtype=np.float64)
    valid = z > 0
    angles = incidence_deg(z, K) if incidence is None else incidence
    dropped = {
        "range": valid & ((z < sensor.depth_range[0]) | (z > sensor.depth_range[1])),
        "grazing": valid & (np.nan_to_num(angles, nan=0.0) > sensor.max_incidence_deg),
        "edges": flying_pixels(z, K, sensor),
        "holes": valid & _holes(valid, sensor, rng),
    }
    measured = quantize(z + rng.standard_normal(z.shape) * sensor.sigma(z), sensor)
    keep = valid & ~np.logical_or.reduce(list(dropped.values())) & (measured > 0)
    return SensorOutput(depth=np.where(keep, measured, 0.0), dropped={k: int(v.sum()) for k, v in dropped.items()})


# Placement ----------------------------------------------------------------------------------


def _distance_interval(size: float, settings: CaptureSettings) -> tuple[float, float]:
    """Distances at which the largest side spans fill_range of the smaller image side."""
    side = min(settings.width, settings.height)
    near = size * settings.focal / (settings.fill_range[1] * side)
    far = size * settings.focal / (settings.fill_range[0] * side)
    return max(near, settings.distance_range[0]), min(far, settings.distance_range[1])


def _world_to_camera(elevation_deg: float, roll_deg: float) -> np.ndarray:
    """Rotation from the world (z = gravity up, object at the origin) to the rolled camera."""
    e = math.radians(elevation_deg)
    cam_to_world = look_at(np.array([math.cos(e), 0.0, math.sin(e)]))[:3, :3]
    roll = Rotation.from_rotvec([0.0, 0.0, math.radians(roll_deg)]).as_matrix()
    return (cam_to_world @ roll).T


def sample_placement(settings: CaptureSettings, rng: np.random.Generator) -> Placement | None:
    """One random placement (module docstring), or None when the drawn size fits no distance."""
    size = rng.uniform(*settings.size_range)
    near, far = _distance_interval(size, settings)
    if near > far:
        return None
    distance, yaw, tilt = rng.uniform(near, far), rng.uniform(0.0, 360.0), rng.uniform(0.0, settings.max_tilt_deg)
    axis_angle = rng.uniform(0.0, 2 * math.pi)
    elevation, roll = rng.uniform(*settings.elevation_range_deg), rng.uniform(-settings.max_roll_deg, settings.max_roll_deg)
    offset = rng.uniform(-1.0, 1.0, 2) * settings.center_jitter * np.array([settings.width, settings.height]) / 2
    tilt_axis = np.array([math.cos(axis_angle), math.sin(axis_angle), 0.0])
    object_rotation = Rotation.from_rotvec(tilt_axis * math.radians(tilt)).as_matrix() @ \
        Rotation.from_rotvec([0.0, 0.0, math.radians(yaw)]).as_matrix()
    world_to_camera = _world_to_camera(elevation, roll)
    scale = size / settings.extent
    T = np.eye(4)
    T[:3, :3] = scale * world_to_camera @ object_rotation
    T[:3, 3] = [offset[0] * distance / settings.focal, offset[1] * distance / settings.focal, distance]
    return Placement(object_to_camera=T, scale=scale, size_m=size, distance_m=distance, elevation_deg=elevation,
                     yaw_deg=yaw, tilt_deg=tilt, roll_deg=roll, offset_px=offset, up=world_to_camera[:, 2].copy(),
                     gravity_to_camera=world_to_camera)


def _in_frame(vertices: np.ndarray, settings: CaptureSettings) -> bool:
    """Every vertex is in front of the sensor's near range and margin_px inside the image."""
    z = vertices[:, 2]
    if z.min() <= settings.sensor.depth_range[0]:
        return False
    K, m = settings.K, settings.margin_px
    u = K[0, 0] * vertices[:, 0] / z + K[0, 2]
    v = K[1, 1] * vertices[:, 1] / z + K[1, 2]
    return bool(u.min() >= m and u.max() <= settings.width - m and v.min() >= m and v.max() <= settings.height - m)


def ray_cast_depth(mesh: trimesh.Trimesh, K: np.ndarray, width: int, height: int) -> tuple[np.ndarray, np.ndarray]:
    """Exact z-depth (0 = no surface) and incidence angle in degrees (NaN = no surface) of the
    first surface hit by each pixel-centre ray of a camera at the origin (OpenCV axes)."""
    rows, cols = np.indices((height, width))
    rays = np.stack([(cols + 0.5 - K[0, 2]) / K[0, 0], (rows + 0.5 - K[1, 2]) / K[1, 1], np.ones((height, width))],
                    axis=-1).reshape(-1, 3)
    faces, hit, points = mesh.ray.intersects_id(np.zeros_like(rays), rays, multiple_hits=False, return_locations=True)
    depth, incidence = np.zeros(width * height), np.full(width * height, np.nan)
    depth[hit] = points[:, 2]
    cos = np.abs(np.sum(mesh.face_normals[faces] * rays[hit], axis=1)) / np.linalg.norm(rays[hit], axis=1)
    incidence[hit] = np.degrees(np.arccos(np.clip(cos, 0.0, 1.0)))
    return depth.reshape(height, width), incidence.reshape(height, width)


def _rigid(rotation: np.ndarray, translation: np.ndarray) -> np.ndarray:
    """The 4x4 of a rotation and a translation."""
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = rotation, translation
    return T


def _about_gravity(angle_deg: float) -> np.ndarray:
    """The rotation about the gravity (z) axis by an angle."""
    return Rotation.from_rotvec([0.0, 0.0, math.radians(angle_deg)]).as_matrix()


def view_poses(placement: Placement, settings: CaptureSettings,
               rng: np.random.Generator) -> tuple[list[np.ndarray], list[np.ndarray], np.ndarray]:
    """Every view's object_to_camera and cam_to_world, and object_to_world: view 0 is the
    placement; view k turns it about gravity through the object's centre (module docstring); the
    world frame is the gravity frame turned by a uniform yaw and shifted by up to 1 m (so that
    nothing may assume the world is a camera's frame)."""
    R = placement.gravity_to_camera
    cam0_to_gravity = _rigid(R.T, -R.T @ placement.object_to_camera[:3, 3])
    object_to_gravity = cam0_to_gravity @ placement.object_to_camera
    shift = rng.uniform([-1.0, -1.0, 0.0], [1.0, 1.0, 1.0])
    world_from_gravity = _rigid(_about_gravity(rng.uniform(0.0, 360.0)), shift)
    step = settings.azimuth_spread_deg / settings.views
    angles = [0.0] + [k * step + rng.uniform(-1.0, 1.0) * settings.azimuth_jitter_deg for k in range(1, settings.views)]
    cams = [_rigid(_about_gravity(a), np.zeros(3)) @ cam0_to_gravity for a in angles]
    return ([np.linalg.inv(c) @ object_to_gravity for c in cams], [world_from_gravity @ c for c in cams],
            world_from_gravity @ object_to_gravity)


@dataclass
class _View:
    """One camera's view of a placed object: its pose, the mesh in its camera frame, the
    ray-cast mask and the sensor's reading."""

    object_to_camera: np.ndarray
    cam_to_world: np.ndarray | None
    mesh: trimesh.Trimesh
    mask: np.ndarray
    sensor: SensorOutput


@dataclass
class _Shot:
    """A placement whose every view passed the framing rules (photos are rendered once a shot
    is kept); object_to_world only with several views."""

    placement: Placement
    views: list[_View]
    object_to_world: np.ndarray | None = None
    attempt: int = 0


def _try_view(canonical: trimesh.Trimesh, object_to_camera: np.ndarray, cam_to_world: np.ndarray | None,
              settings: CaptureSettings, sensor_rng: np.random.Generator) -> _View | str:
    """One camera's view with its reading, or why it was rejected."""
    placed = canonical.copy()
    placed.apply_transform(object_to_camera)
    if not _in_frame(placed.vertices, settings):
        return "leaves the image"
    depth, incidence = ray_cast_depth(placed, settings.K, settings.width, settings.height)
    if (depth > 0).sum() < settings.min_pixels:
        return "too few pixels"
    reading = apply_sensor(depth, settings.K, settings.sensor, sensor_rng, incidence)
    if (reading.depth > 0).sum() < settings.min_pixels / 2:
        return "too few depth readings"
    return _View(object_to_camera, cam_to_world, placed, depth > 0, reading)


def _try_placement(canonical: trimesh.Trimesh, settings: CaptureSettings, pose_rng: np.random.Generator,
                   sensor_rng: np.random.Generator, layout_rng: np.random.Generator) -> _Shot | str:
    """One placement with every view's reading, or why it was rejected."""
    placement = sample_placement(settings, pose_rng)
    if placement is None:
        return "no distance fits the size"
    if settings.views == 1:
        poses, worlds, object_to_world = [placement.object_to_camera], [None], None
    else:
        poses, worlds, object_to_world = view_poses(placement, settings, layout_rng)
    views = []
    for k, (pose, world) in enumerate(zip(poses, worlds)):
        view = _try_view(canonical, pose, world, settings, sensor_rng)
        if isinstance(view, str):
            return view if k == 0 else f"view {k} {view}"
        views.append(view)
    return _Shot(placement, views, object_to_world)


def _shoot(canonical: trimesh.Trimesh, settings: CaptureSettings, seed: int) -> _Shot:
    """Draw placements until one frames the object well in every view (PlacementError after max_tries)."""
    pose_rng, sensor_rng = np.random.default_rng([seed, 0]), np.random.default_rng([seed, 1])
    layout_rng = np.random.default_rng([seed, 2])
    reasons: dict[str, int] = {}
    for attempt in range(1, settings.max_tries + 1):
        shot = _try_placement(canonical, settings, pose_rng, sensor_rng, layout_rng)
        if isinstance(shot, _Shot):
            shot.attempt = attempt
            return shot
        reasons[shot] = reasons.get(shot, 0) + 1
    raise PlacementError(f"could not frame the mesh in a {settings.width}x{settings.height} image in "
                         f"{settings.max_tries} tries ({reasons}); widen size_range, distance_range or fill_range, "
                         "or enlarge the image")


def _photo(view: _View, settings: CaptureSettings) -> np.ndarray:
    """The rendered RGB photo of a view's placed mesh (its colours or texture)."""
    from stages.rendering.render import render_mesh

    camera = Camera(settings.K, np.eye(4), settings.width, settings.height)
    return render_mesh(view.mesh, camera, settings.background).rgb


# Writing ------------------------------------------------------------------------------------


def _check_target(out_dir: Path, overwrite: bool) -> None:
    """Refuse a file, a non-empty folder unless overwriting, and, when overwriting, a folder
    that is not an earlier simulated capture (its ground truth and only what the simulator
    writes): publishing replaces the whole folder, so out=<a folder of one's own> would delete it."""
    if out_dir.exists() and not out_dir.is_dir():
        raise CaptureExistsError(f"{out_dir}: exists and is not a folder")
    if not out_dir.is_dir() or not any(out_dir.iterdir()):
        return
    if not overwrite:
        raise CaptureExistsError(f"{out_dir}: folder exists and is not empty (set overwrite=true to replace it)")
    foreign = sorted(p.name for p in out_dir.iterdir() if p.name not in CAPTURE_NAMES)
    if foreign or not (out_dir / GROUND_TRUTH_FILE).is_file():
        held = ", ".join(foreign[:5]) + (" ..." if len(foreign) > 5 else "") if foreign else f"no {GROUND_TRUTH_FILE}"
        raise CaptureExistsError(f"{out_dir}: holds {held}, so it is not a simulated capture; overwrite=true replaces "
                                 "only an earlier simulated capture's folder (the whole folder): choose a new or empty one")


@contextlib.contextmanager
def _staged_folder(out_dir: Path, overwrite: bool) -> Iterator[Path]:
    """A fresh hidden folder beside out_dir, renamed to out_dir on success, removed on failure."""
    out_dir.parent.mkdir(parents=True, exist_ok=True)
    tmp = out_dir.parent / f".{out_dir.name}.tmp-{os.getpid()}-{secrets.token_hex(4)}"
    tmp.mkdir()
    try:
        yield tmp
        _check_target(out_dir, overwrite)
        _publish(tmp, out_dir)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


def _publish(tmp: Path, out_dir: Path) -> None:
    """Rename tmp to out_dir, moving an existing out_dir aside first and deleting it after."""
    aside = None
    if out_dir.is_dir() and any(out_dir.iterdir()):
        aside = out_dir.parent / f".{out_dir.name}.old-{os.getpid()}-{secrets.token_hex(4)}"
        os.rename(out_dir, aside)
    os.rename(tmp, out_dir)
    fsync_dir(out_dir.parent)
    if aside is not None:
        shutil.rmtree(aside, ignore_errors=True)


def _png_bytes(array: np.ndarray) -> bytes:
    """PNG encoding of a uint8 or uint16 array."""
    buffer = io.BytesIO()
    Image.fromarray(array).save(buffer, format="PNG")
    return buffer.getvalue()


def _npy_bytes(array: np.ndarray) -> bytes:
    """.npy encoding of an array."""
    buffer = io.BytesIO()
    np.save(buffer, array, allow_pickle=False)
    return buffer.getvalue()


def _write_depth(folder: Path, depth: np.ndarray, settings: CaptureSettings) -> None:
    """depth.npy (float32 metres) or depth.png (uint16 units of depth_scale; 0 beyond 65535)."""
    if settings.depth_format == "npy":
        atomic_write_bytes(folder / DEPTH_NPY, _npy_bytes(depth.astype(np.float32)))
        return
    units = np.round(depth / settings.depth_scale)
    atomic_write_bytes(folder / DEPTH_PNG, _png_bytes(np.where(units <= 65535, units, 0).astype(np.uint16)))


def _camera_json(shot: _Shot, view: _View, settings: CaptureSettings) -> dict:
    """A view's camera.json content."""
    data = {"K": settings.K.tolist(), "up": shot.placement.up.tolist()}
    if view.cam_to_world is not None:
        data["cam_to_world"] = view.cam_to_world.tolist()
    if settings.depth_format == "png":
        data["depth_scale"] = settings.depth_scale
    return data


def _ground_truth_json(shot: _Shot, settings: CaptureSettings, seed: int, source: str | None, up: str) -> dict:
    """The ground_truth.json content (with several views: the world pose and each view's)."""
    p, first = shot.placement, shot.views[0]
    data = {"mesh": source, "mesh_up": up, "mesh_in_camera": GROUND_TRUTH_MESH, "object_to_camera": first.object_to_camera.tolist(),
            "scale": p.scale, "size_m": p.size_m, "extent": settings.extent, "pose": p.to_json(),
            "settings": json.loads(json.dumps(dataclasses.asdict(settings))), "seed": seed, "attempts": shot.attempt,
            "sensor_dropped": first.sensor.dropped}
    if shot.object_to_world is None:
        return data
    del data["mesh_in_camera"]
    views = [{"view": view_name(k), "object_to_camera": v.object_to_camera.tolist(),
              "cam_to_world": v.cam_to_world.tolist(), "sensor_dropped": v.sensor.dropped}
             for k, v in enumerate(shot.views)]
    return {**data, "mesh_in_world": GROUND_TRUTH_MESH, "object_to_world": shot.object_to_world.tolist(),
            "views": views}


def view_name(index: int) -> str:
    """The folder name of simulated view ``index`` under views/."""
    return f"view{index}"


def _write_view(folder: Path, shot: _Shot, view: _View, rgb: np.ndarray, settings: CaptureSettings) -> None:
    """One view's rgb.png, mask.png, depth and camera.json."""
    folder.mkdir(parents=True, exist_ok=True)
    atomic_write_bytes(folder / RGB_FILE, _png_bytes(rgb))
    atomic_write_bytes(folder / MASK_FILE, _png_bytes(view.mask.astype(np.uint8) * 255))
    _write_depth(folder, view.sensor.depth, settings)
    atomic_write_json(folder / CAMERA_FILE, _camera_json(shot, view, settings))


def _write_capture(folder: Path, shot: _Shot, photos: list[np.ndarray], settings: CaptureSettings, seed: int,
                   source: str | None, up: str) -> None:
    """Every file of the capture folder: one view's files, or views/view<k>/ for several; the
    ground truth (its mesh in the camera frame, or in the world frame with several views)."""
    if shot.object_to_world is None:
        _write_view(folder, shot, shot.views[0], photos[0], settings)
        mesh = shot.views[0].mesh
    else:
        for k, (view, rgb) in enumerate(zip(shot.views, photos)):
            _write_view(folder / VIEWS_DIR / view_name(k), shot, view, rgb, settings)
        mesh = shot.views[0].mesh.copy().apply_transform(shot.views[0].cam_to_world)
    geometry = trimesh.Trimesh(mesh.vertices, mesh.faces, process=False)
    atomic_write_bytes(folder / GROUND_TRUTH_MESH, geometry.export(file_type="ply"))
    atomic_write_json(folder / GROUND_TRUTH_FILE, _ground_truth_json(shot, settings, seed, source, up))


def simulate_capture(mesh: str | Path | trimesh.Trimesh, out_dir: str | Path,
                     settings: CaptureSettings = CaptureSettings(), seed: int = 0, overwrite: bool = False,
                     up: str = "auto") -> Path:
    """Write a simulated capture of `mesh` (a file or a Trimesh) to out_dir; return out_dir.

    The mesh is turned so that its up axis (``up``; ``auto``: ``file_up``'s rule for a file, +z
    for a Trimesh) points against gravity, then normalised with `normalize_to_canonical(mesh,
    settings.extent)`. Raises CaptureExistsError for a non-empty out_dir unless overwrite,
    PlacementError when no placement frames the object, MeshError for an unusable mesh file,
    ValueError for an unknown ``up``.
    """
    out_dir = Path(out_dir)
    _check_target(out_dir, overwrite)
    in_memory = isinstance(mesh, trimesh.Trimesh)
    source = None if in_memory else str(Path(mesh).resolve())
    axis = file_up(source, up)
    upright = to_z_up(mesh if in_memory else load_mesh(mesh), axis)
    shot = _shoot(normalize_to_canonical(upright, settings.extent), settings, seed)
    photos = [_photo(view, settings) for view in shot.views]
    with _staged_folder(out_dir, overwrite) as tmp:
        _write_capture(tmp, shot, photos, settings, seed, source, axis)
    return out_dir


def _tuples(value: object) -> object:
    """Lists (from a config) as tuples, recursively."""
    return tuple(_tuples(v) for v in value) if isinstance(value, list) else value


def _is_number(value: object) -> bool:
    """A finite real number that is not a bool (which Python counts as an int)."""
    return isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value)


def _kind(default: object) -> tuple[str, Callable[[object], bool]] | None:
    """What a setting whose default is ``default`` must be: the phrase for a message and its test
    (None: no required kind, e.g. a nested dataclass, which checks itself). An int default wants
    an integer (not a bool), a float any finite number, a tuple as many finite numbers."""
    if isinstance(default, bool):
        return "true or false", lambda value: isinstance(value, bool)
    if isinstance(default, int):
        return "an integer", lambda value: isinstance(value, int) and not isinstance(value, bool)
    if isinstance(default, float):
        return "a finite number", _is_number
    if isinstance(default, str):
        return "a string", lambda value: isinstance(value, str)
    if isinstance(default, tuple):
        return f"{len(default)} finite numbers", lambda value: (isinstance(value, tuple) and len(value) == len(default)
                                                                and all(map(_is_number, value)))
    return None


def _check_kinds(cls: type, values: Mapping, prefix: str) -> None:
    """ValueError naming the first setting that is not of its default's kind: a string, a
    fractional view count or a pair of the wrong length would otherwise fail inside the checks
    with Python's own message (or, for a count, part way through drawing the capture)."""
    for f in dataclasses.fields(cls):
        if f.name not in values:
            continue
        default = f.default_factory() if f.default is dataclasses.MISSING else f.default
        if default is None:  # principal_point: None or an (x, y) pair
            default = (0.0, 0.0) if values[f.name] is not None else None
        kind = _kind(default)
        if kind is not None and not kind[1](values[f.name]):
            raise ValueError(f"{prefix}{f.name} must be {kind[0]}, got {values[f.name]!r}")


def _known(cls: type, config: Mapping, prefix: str) -> dict:
    """The mapping's values as ``cls``'s fields (lists as tuples); ValueError naming unknown keys
    and values of the wrong kind."""
    names = {f.name for f in dataclasses.fields(cls)}
    unknown = sorted(set(config) - names)
    if unknown:
        raise ValueError(f"unknown setting(s) {[prefix + k for k in unknown]}; known: {sorted(names)}")
    values = {k: _tuples(v) for k, v in config.items()}
    _check_kinds(cls, values, prefix)
    return values


def settings_from_config(config: Mapping) -> CaptureSettings:
    """CaptureSettings from a plain mapping (e.g. the resolved `capture` group of the config);
    ValueError for an unknown key or a bad value, naming it."""
    values = _known(CaptureSettings, {k: v for k, v in config.items() if k != "sensor"}, "")
    sensor = SensorModel(**_known(SensorModel, dict(config.get("sensor") or {}), "sensor."))
    return CaptureSettings(**values, sensor=sensor)

"""Read and validate an RGB-D capture folder (the camera frame, metres).

The folder format::

    my_capture/
      rgb.png        8-bit RGB or RGBA photo (or rgb.jpg / rgb.jpeg: RGB, no alpha)
      depth.npy      float32 H x W z-depth in metres (0 or NaN: no reading)
                     or depth.png: uint16, metres = value * depth_scale
      mask.png       optional: 8-bit, non-zero on the object
      camera.json    {"K": [[fx, 0, cx], [0, fy, cy], [0, 0, 1]],
                      "depth_scale": 0.001,            (only for depth.png)
                      "up": [0, -1, 0],                (optional: gravity "up" in camera axes,
                                                        OpenCV x right, y down, z forward)
                   "cam_to_world": 4x4}             (optional for one view, required in views/:
                                                        the camera's rigid pose, metres)

Several views of one object are sub-folders of `views/`, each such a folder with its
`cam_to_world` (stages.capture.multiview reads them).

A simulated capture may also hold `ground_truth.json` and `ground_truth.ply`; `read_capture`
never opens them, only `read_ground_truth` does, so a reconstruction cannot see the answer.

Everything is checked before any work and bad input raises `CaptureError` (a ValueError;
`MissingCaptureFile` is also a FileNotFoundError) whose message starts with the file at fault.
Pixel (row i, col j) has its centre at (x, y) = (j + 0.5, i + 0.5) in K's pixel coordinates.

The object's pixels come from mask.png, else from the photo's alpha (alpha >= 128; a fully
opaque alpha is ignored), else from the depth by `find_object_mask` (its docstring gives the
rule); `Capture.mask_source` says which.
"""
from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from PIL import Image
from scipy import ndimage, sparse
from scipy.sparse import csgraph
from scipy.spatial import cKDTree

from stages.rendering.cameras import Camera, backproject, check_intrinsics, check_principal_point

RGB_FILE = "rgb.png"
RGB_FILES = (RGB_FILE, "rgb.jpg", "rgb.jpeg")
"""The photo's accepted names (a camera's own JPEG needs no conversion); exactly one is present."""
DEPTH_NPY = "depth.npy"
DEPTH_PNG = "depth.png"
MASK_FILE = "mask.png"
CAMERA_FILE = "camera.json"
GROUND_TRUTH_FILE = "ground_truth.json"
CAMERA_KEYS = ("K", "depth_scale", "up", "cam_to_world")
RIGID_TOLERANCE = 1e-3
"""cam_to_world's rotation may differ from orthonormal by this much per entry (float32 poses)."""

MAX_MEDIAN_DEPTH_M = 20.0
"""A median valid depth above this (metres) means the depth is not in metres."""
MIN_MEDIAN_DEPTH_M = 0.01
"""A median valid depth below this (metres) means the depth is not in metres."""
ALPHA_THRESHOLD = 128
"""Alpha values at or above this mark the object when the photo's alpha is the mask."""


class CaptureError(ValueError):
    """A capture folder that cannot be used; the message starts with the offending file.

    Fields:
        path: the file (or folder) at fault.
    """

    def __init__(self, path: Path, problem: str) -> None:
        """Record the file and build the message `<path>: <problem>`."""
        self.path = Path(path)
        super().__init__(f"{path}: {problem}")


class MissingCaptureFile(CaptureError, FileNotFoundError):
    """A required file of the capture folder does not exist."""


class ObjectNotFound(ValueError):
    """The depth holds no component large enough to be the object (see `find_object_mask`)."""


@dataclass(frozen=True)
class ObjectRule:
    """Parameters of the mask-less object finder (see `find_object_mask`).

    Fields:
        jump_abs: absolute part of the depth jump (m) that separates neighbouring pixels.
        jump_rel: relative part of that jump, times the nearer pixel's depth.
        min_component_pixels: the seed component has at least this many pixels.
        central_fraction: components coming within this fraction of the image diagonal of
            the image centre are central.
        join_distance: components within this 3-D distance (m) of the object join it...
        join_relative: ...or within this fraction of the object's extent so far (the diagonal
            of its points' bounding box), whichever is larger.
    """

    jump_abs: float = 0.005
    jump_rel: float = 0.03
    min_component_pixels: int = 30
    central_fraction: float = 0.25
    join_distance: float = 0.02
    join_relative: float = 0.5


@dataclass
class Capture:
    """One validated RGB-D capture in the camera frame (OpenCV axes, metres).

    Fields:
        folder: the capture folder.
        name: the folder's name.
        rgb: (H, W, 3) uint8 photo.
        depth: (H, W) float64 z-depth in metres, 0 where there is no reading.
        mask: (H, W) bool object pixels, None only when read with find_object=False and
            neither mask.png nor an alpha channel was given.
        K: (3, 3) float64 intrinsics.
        up: (3,) unit gravity "up" in camera axes, or None when camera.json has none.
        mask_source: "mask.png", "rgb.png alpha", "depth components" or None (no mask).
        depth_file: the depth file read ("depth.npy" or "depth.png").
        depth_scale: metres per depth.png unit, None for depth.npy.
        dropped_nonfinite_depth: NaN or infinite depth pixels set to 0.
        dropped_negative_depth: negative depth pixels set to 0.
        notes: human-readable remarks on what the reader decided (ignored keys or alpha,
            how the mask was found).
        cam_to_world: (4, 4) rigid camera-to-world pose (metres) from camera.json, or None.
    """

    folder: Path
    name: str
    rgb: np.ndarray
    depth: np.ndarray
    mask: np.ndarray | None
    K: np.ndarray
    up: np.ndarray | None
    mask_source: str | None
    depth_file: str
    depth_scale: float | None
    dropped_nonfinite_depth: int = 0
    dropped_negative_depth: int = 0
    notes: tuple[str, ...] = field(default_factory=tuple)
    cam_to_world: np.ndarray | None = None

    @property
    def height(self) -> int:
        """Image height in pixels."""
        return int(self.depth.shape[0])

    @property
    def width(self) -> int:
        """Image width in pixels."""
        return int(self.depth.shape[1])

    def camera(self) -> Camera:
        """The capture's camera with the identity pose (the camera frame is the world)."""
        return Camera(self.K.copy(), np.eye(4), self.width, self.height)


@dataclass
class GroundTruth:
    """What a simulated capture was made from (for scoring only; see `read_ground_truth`).

    Fields:
        object_to_camera: (4, 4) similarity mapping the canonical cube [-0.5, 0.5]^3 to the
            camera frame in metres (p_cam = s R p_can + t).
        scale: its scale factor s (metres per canonical unit).
        mesh_path: the ground-truth mesh in metres in the frame reconstructions are written in
            (the camera frame of one view; the world frame of `cam_to_world` for views/), or None.
        info: the whole ground_truth.json (source mesh, pose, sensor settings, seed, ...).
        object_to_world: (4, 4) the same similarity into the world frame of `cam_to_world`
            (object_to_camera for a single view without one).
    """

    object_to_camera: np.ndarray
    scale: float
    mesh_path: Path | None
    info: dict
    object_to_world: np.ndarray | None = None


def read_capture(folder: str | Path, find_object: bool = True, rule: ObjectRule = ObjectRule()) -> Capture:
    """Read and validate a capture folder (format in the module docstring).

    Without mask.png or an alpha channel the object is found from the depth by
    `find_object_mask` (skipped with find_object=False, leaving mask None). Raises
    CaptureError naming the file for anything unusable.
    """
    folder = Path(folder)
    depth_path = _required_files(folder)
    notes: list[str] = []
    camera = _read_camera_json(folder / CAMERA_FILE, depth_path, notes)
    rgb_path = photo_file(folder)
    rgb, alpha = _read_rgb(rgb_path, notes)
    depth, dropped = _read_depth(depth_path, camera.get("depth_scale"))
    mask_path = folder / MASK_FILE
    mask = read_mask(mask_path) if mask_path.is_file() else None
    _check_sizes(folder, {rgb_path.name: rgb.shape[:2], depth_path.name: depth.shape}, mask)
    K = camera["K"]
    _check_principal_point(folder / CAMERA_FILE, K, rgb.shape[1], rgb.shape[0])
    _check_depth_units(depth_path, depth, camera.get("depth_scale"))
    mask, source = _object_mask(folder, depth_path, mask, alpha, depth, K, find_object, rule, notes)
    return Capture(folder=folder, name=folder.name, rgb=rgb, depth=depth, mask=mask, K=K, up=camera.get("up"),
                   mask_source=source, depth_file=depth_path.name, depth_scale=camera.get("depth_scale"),
                   dropped_nonfinite_depth=dropped[0], dropped_negative_depth=dropped[1], notes=tuple(notes),
                   cam_to_world=camera.get("cam_to_world"))


def capture_points(capture: Capture) -> tuple[np.ndarray, np.ndarray]:
    """Camera-frame points (N, 3) of the object's pixels with a depth reading, and their
    pixels (N, 2) as integer (row, col); pixel centres at (col + 0.5, row + 0.5).

    All pixels with a reading when the capture has no mask.
    """
    keep = capture.depth > 0 if capture.mask is None else (capture.depth > 0) & capture.mask
    return backproject(np.where(keep, capture.depth, 0.0), capture.camera())


def read_ground_truth(folder: str | Path) -> GroundTruth:
    """The ground truth of a simulated capture (ground_truth.json), for benchmarks only."""
    path = Path(folder) / GROUND_TRUTH_FILE
    if not path.is_file():
        raise MissingCaptureFile(path, "no ground truth: only simulated captures have one")
    info = _read_json(path)
    try:
        T = np.asarray(info["object_to_camera"], dtype=np.float64)
        scale = float(info["scale"])
    except (KeyError, TypeError, ValueError) as exc:
        raise CaptureError(path, f"needs object_to_camera (4x4) and scale: {exc}") from exc
    if T.shape != (4, 4) or not np.all(np.isfinite(T)) or not scale > 0:
        raise CaptureError(path, f"object_to_camera must be a finite 4x4 and scale > 0, got {T.shape}, {scale}")
    mesh = info.get("mesh_in_world", info.get("mesh_in_camera"))
    world = np.asarray(info.get("object_to_world", T), dtype=np.float64)
    return GroundTruth(object_to_camera=T, scale=scale, mesh_path=None if mesh is None else Path(folder) / mesh,
                       info=info, object_to_world=world)


# Files --------------------------------------------------------------------------------------


def _required_files(folder: Path) -> Path:
    """Check the folder and its required files exist; return the one depth file."""
    if not folder.is_dir():
        raise MissingCaptureFile(folder, "capture folder not found")
    photo_file(folder)
    if not (folder / CAMERA_FILE).is_file():
        raise MissingCaptureFile(folder / CAMERA_FILE, f"missing (a capture needs {CAPTURE_FILES})")
    npy, png = folder / DEPTH_NPY, folder / DEPTH_PNG
    if npy.is_file() and png.is_file():
        raise CaptureError(folder, f"both {DEPTH_NPY} and {DEPTH_PNG} present: ambiguous, keep one")
    if not npy.is_file() and not png.is_file():
        raise MissingCaptureFile(npy, f"missing (nor is there a {DEPTH_PNG})")
    return npy if npy.is_file() else png


CAPTURE_FILES = "rgb.png (or rgb.jpg), depth.npy or depth.png, camera.json"
"""What one view's folder must hold, for messages."""


def photo_file(folder: Path) -> Path:
    """The capture's photo: the one of RGB_FILES the folder holds (none or two raise)."""
    present = [folder / name for name in RGB_FILES if (folder / name).is_file()]
    if not present:
        raise MissingCaptureFile(folder / RGB_FILE, f"missing (a capture needs {CAPTURE_FILES})")
    if len(present) > 1:
        raise CaptureError(folder, f"both {' and '.join(p.name for p in present)} present: ambiguous, keep one")
    return present[0]


def _read_json(path: Path) -> dict:
    """A JSON object from a file."""
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, ValueError) as exc:
        raise CaptureError(path, f"not valid JSON: {exc}") from exc
    if not isinstance(data, dict):
        raise CaptureError(path, f"must hold a JSON object, got {type(data).__name__}")
    return data


def _open_image(path: Path) -> Image.Image:
    """A fully loaded PIL image."""
    try:
        with Image.open(path) as img:
            img.load()
            return img.copy()
    except (OSError, SyntaxError, ValueError) as exc:
        raise CaptureError(path, f"cannot read image: {exc}") from exc


# camera.json --------------------------------------------------------------------------------


def _read_camera_json(path: Path, depth_path: Path, notes: list[str]) -> dict:
    """K, depth_scale (depth.png only), up and cam_to_world, validated."""
    data = _read_json(path)
    ignored = sorted(set(data) - set(CAMERA_KEYS))
    if ignored:
        notes.append(f"{CAMERA_FILE}: ignored keys {ignored}")
    if "K" not in data:
        raise CaptureError(path, 'no "K" (3x3 intrinsics [[fx, 0, cx], [0, fy, cy], [0, 0, 1]])')
    return {"K": _parse_K(path, data["K"]), "depth_scale": _parse_depth_scale(path, data.get("depth_scale"), depth_path),
            "up": _parse_up(path, data.get("up")), "cam_to_world": _parse_cam_to_world(path, data.get("cam_to_world"))}


def _number_array(path: Path, key: str, value: object) -> np.ndarray:
    """A float64 array of a JSON value made of numbers only."""
    if isinstance(value, bool) or value is None:
        raise CaptureError(path, f'"{key}" must be numbers, got {value!r}')
    try:
        array = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise CaptureError(path, f'"{key}" must be numbers, got {value!r}') from exc
    if not np.all(np.isfinite(array)):
        raise CaptureError(path, f'"{key}" has non-finite entries: {value!r}')
    return array


def _parse_K(path: Path, value: object) -> np.ndarray:
    """3x3, finite, positive focal lengths, no skew, last row [0, 0, 1]."""
    K = _number_array(path, "K", value)
    try:
        check_intrinsics(K)
    except ValueError as exc:
        raise CaptureError(path, str(exc)) from exc
    return K


def _parse_depth_scale(path: Path, value: object, depth_path: Path) -> float | None:
    """Metres per depth.png unit; required for depth.png, not allowed (unless 1) for depth.npy."""
    if depth_path.name == DEPTH_NPY:
        if value is not None and _number_array(path, "depth_scale", value).tolist() != 1.0:
            raise CaptureError(path, f'"depth_scale" ({value}) applies only to {DEPTH_PNG}; {DEPTH_NPY} must hold '
                                     "metres: convert it, or remove depth_scale")
        return None
    if value is None:
        raise CaptureError(path, f'{DEPTH_PNG} needs "depth_scale" (metres per unit, e.g. 0.001 for millimetres)')
    scale = _number_array(path, "depth_scale", value)
    if scale.shape != () or not scale > 0:
        raise CaptureError(path, f'"depth_scale" must be one positive number, got {value!r}')
    return float(scale)


def _parse_up(path: Path, value: object) -> np.ndarray | None:
    """The unit gravity-up vector, or None."""
    if value is None:
        return None
    up = _number_array(path, "up", value)
    if up.shape != (3,):
        raise CaptureError(path, f'"up" must be a 3-vector in camera axes, got {value!r}')
    norm = float(np.linalg.norm(up))
    if norm < 1e-9:
        raise CaptureError(path, f'"up" must not be zero, got {value!r}')
    return up / norm


def _parse_cam_to_world(path: Path, value: object) -> np.ndarray | None:
    """A rigid 4x4 pose (rotation orthonormal to RIGID_TOLERANCE, det +1, last row [0, 0, 0, 1]),
    its rotation re-orthonormalised; or None."""
    if value is None:
        return None
    T = _number_array(path, "cam_to_world", value)
    if T.shape != (4, 4):
        raise CaptureError(path, f'"cam_to_world" must be 4x4, got shape {T.shape}')
    if not np.allclose(T[3], [0.0, 0.0, 0.0, 1.0]):
        raise CaptureError(path, f'"cam_to_world" last row must be [0, 0, 0, 1], got {T[3].tolist()}')
    R = T[:3, :3]
    if np.abs(R.T @ R - np.eye(3)).max() > RIGID_TOLERANCE or np.linalg.det(R) < 0:
        raise CaptureError(path, '"cam_to_world" must be a rigid pose (a rotation, no scale or mirror, and a '
                                 f"translation in metres), got rotation {R.tolist()}")
    u, _, vt = np.linalg.svd(R)
    T[:3, :3] = u @ vt
    return T


def _check_principal_point(path: Path, K: np.ndarray, width: int, height: int) -> None:
    """The principal point lies near the image (cameras.check_principal_point)."""
    try:
        check_principal_point(K, width, height)
    except ValueError as exc:
        raise CaptureError(path, str(exc)) from exc


# Images -------------------------------------------------------------------------------------


def _read_rgb(path: Path, notes: list[str]) -> tuple[np.ndarray, np.ndarray | None]:
    """The (H, W, 3) uint8 photo and its alpha channel (None when absent or fully opaque)."""
    img = _open_image(path)
    if img.mode == "P":
        img = img.convert("RGBA" if "transparency" in img.info else "RGB")
    if img.mode in ("L", "LA"):
        notes.append(f"{path.name}: grey-level photo converted to RGB")
        img = img.convert("RGBA" if img.mode == "LA" else "RGB")
    if img.mode not in ("RGB", "RGBA"):
        raise CaptureError(path, f"must be an 8-bit RGB or RGBA image, got mode {img.mode}")
    array = np.asarray(img)
    alpha = array[..., 3] if img.mode == "RGBA" else None
    if alpha is not None and np.all(alpha == 255):
        notes.append(f"{RGB_FILE}: alpha channel fully opaque, ignored")
        alpha = None
    return np.ascontiguousarray(array[..., :3]), alpha


def read_mask(path: Path) -> np.ndarray:
    """A mask image as bool (non-zero on the object; colour masks: any non-zero colour channel);
    an empty one is refused."""
    img = _open_image(path)
    if img.mode == "P":
        img = img.convert("RGB")
    array = np.asarray(img)
    if array.ndim == 3:
        array = array[..., :-1] if img.mode in ("LA", "RGBA") else array
        array = array.any(axis=-1)
    if array.ndim != 2:
        raise CaptureError(path, f"must be a single-channel 8-bit PNG, got mode {img.mode}")
    mask = array != 0
    if not mask.any():
        raise CaptureError(path, "empty mask: no pixel is non-zero")
    return mask


def _read_depth(path: Path, depth_scale: float | None) -> tuple[np.ndarray, tuple[int, int]]:
    """Depth in metres with NaN/inf and negative pixels set to 0, and those two counts."""
    raw = _read_depth_npy(path) if path.name == DEPTH_NPY else read_depth_png(path) * depth_scale
    depth = raw.astype(np.float64)
    nonfinite = ~np.isfinite(depth)
    depth[nonfinite] = 0.0
    negative = depth < 0
    depth[negative] = 0.0
    if not np.any(depth > 0):
        raise CaptureError(path, "no depth reading: every pixel is 0, NaN or negative")
    return depth, (int(nonfinite.sum()), int(negative.sum()))


def _read_depth_npy(path: Path) -> np.ndarray:
    """A real-valued (H, W) or (H, W, 1) array from depth.npy."""
    try:
        array = np.load(path, allow_pickle=False)
    except (OSError, ValueError, EOFError) as exc:
        raise CaptureError(path, f"cannot read: {exc}") from exc
    if not isinstance(array, np.ndarray):
        raise CaptureError(path, "must hold one array (np.save), not an archive")
    if array.ndim == 3 and array.shape[2] == 1:
        array = array[..., 0]
    if array.ndim != 2 or not (np.issubdtype(array.dtype, np.floating) or np.issubdtype(array.dtype, np.integer)):
        raise CaptureError(path, f"must be an H x W real array, got shape {array.shape} dtype {array.dtype}")
    return array


def read_depth_png(path: Path) -> np.ndarray:
    """The raw units of a 16-bit single-channel depth PNG (a sensor's millimetres, say), as float64."""
    img = _open_image(path)
    if img.mode not in ("I;16", "I;16B", "I;16L", "I"):
        raise CaptureError(path, f"must be a 16-bit single-channel PNG, got mode {img.mode}")
    return np.asarray(img).astype(np.float64)


def _check_sizes(folder: Path, sizes: dict[str, tuple[int, int]], mask: np.ndarray | None) -> None:
    """The photo, the depth (``sizes``: (H, W) by file name) and the mask have one size;
    otherwise name all of them."""
    if mask is not None:
        sizes[MASK_FILE] = mask.shape
    if len(set(sizes.values())) > 1:
        listed = ", ".join(f"{name} is {w}x{h}" for name, (h, w) in sizes.items())
        raise CaptureError(folder, f"image sizes differ (width x height): {listed}")


def _check_depth_units(path: Path, depth: np.ndarray, depth_scale: float | None) -> None:
    """The median valid depth is a plausible distance in metres."""
    median = float(np.median(depth[depth > 0]))
    if MIN_MEDIAN_DEPTH_M <= median <= MAX_MEDIAN_DEPTH_M:
        return
    hint = ("depth.npy must hold metres" if depth_scale is None
            else f"metres = value * depth_scale, and depth_scale is {depth_scale}")
    raise CaptureError(path, f"median valid depth is {median:.4g} m, outside [{MIN_MEDIAN_DEPTH_M}, "
                             f"{MAX_MEDIAN_DEPTH_M}] m: the units look wrong ({hint}; depth_scale is probably "
                             "missing or wrong)")


# The object's pixels --------------------------------------------------------------------------


def _object_mask(folder: Path, depth_path: Path, mask: np.ndarray | None, alpha: np.ndarray | None,
                 depth: np.ndarray, K: np.ndarray, find_object: bool, rule: ObjectRule,
                 notes: list[str]) -> tuple[np.ndarray | None, str | None]:
    """The object mask and where it came from (mask.png, else alpha, else the depth)."""
    if mask is not None:
        if alpha is not None:
            notes.append(f"{RGB_FILE}: alpha channel ignored, {MASK_FILE} given")
        source, path = MASK_FILE, folder / MASK_FILE
    elif alpha is not None:
        mask, source, path = _alpha_mask(alpha, folder / RGB_FILE, notes), f"{RGB_FILE} alpha", folder / RGB_FILE
    elif find_object:
        mask, source, path = _depth_mask(depth, K, rule, depth_path, notes), "depth components", depth_path
    else:
        return None, None
    if not np.any(mask & (depth > 0)):
        raise CaptureError(path, f"none of the {int(mask.sum())} object pixels has a depth reading")
    return mask, source


def _alpha_mask(alpha: np.ndarray, path: Path, notes: list[str]) -> np.ndarray:
    """The photo's alpha as the mask (alpha >= ALPHA_THRESHOLD)."""
    mask = alpha >= ALPHA_THRESHOLD
    if not mask.any():
        raise CaptureError(path, f"alpha channel used as the mask is empty (no alpha >= {ALPHA_THRESHOLD})")
    notes.append(f"mask from the alpha channel of {RGB_FILE} (alpha >= {ALPHA_THRESHOLD})")
    return mask


def _depth_mask(depth: np.ndarray, K: np.ndarray, rule: ObjectRule, path: Path, notes: list[str]) -> np.ndarray:
    """The mask found from the depth by find_object_mask."""
    try:
        mask, description = find_object_mask(depth, K, rule)
    except ObjectNotFound as exc:
        raise CaptureError(path, f"{exc}; give {MASK_FILE}") from exc
    notes.append(f"mask found from the depth: {description}")
    return mask


def find_object_mask(depth: np.ndarray, K: np.ndarray, rule: ObjectRule = ObjectRule()) -> tuple[np.ndarray, str]:
    """The object's pixels from depth alone, and a one-line description of what was found.

    Rule: (1) split the pixels with a reading into 4-connected components, neighbours joining
    unless their depths differ by more than jump_abs + jump_rel * (the nearer depth);
    (2) the seed is a component of at least min_component_pixels: preferably one not touching
    the image border (a background or a table runs off the image, a framed object does not),
    then a central one (within central_fraction of the image diagonal of the centre), the
    nearest by median depth among central ones (so not the background seen through a hole in
    the object), else the one nearest the centre; (3) every other component, of any size, not
    touching the border unless the seed does, whose 3-D points come within
    max(join_distance, join_relative * the object's extent so far) of the object and no
    farther than join_distance behind its farthest point joins it, repeatedly (parts split by
    self-occlusion or cut off by missing pixels; clutter that near counts as the object; a
    part seen only behind a gap is lost). It fails on an object resting on a surface that stays
    inside the frame: give mask.png then.
    """
    labels, count = _depth_components(depth, rule)
    sizes = np.bincount(labels[labels >= 0], minlength=count)
    candidates = np.nonzero(sizes >= rule.min_component_pixels)[0]
    if len(candidates) == 0:
        raise ObjectNotFound(f"no object found: no depth component of >= {rule.min_component_pixels} pixels")
    border = _touches_border(labels, count)
    seed = _seed_component(labels, depth, candidates, border, rule.central_fraction)
    allowed = [c for c in range(count) if c != seed and (border[seed] or not border[c])]
    points = backproject(depth, Camera(K, np.eye(4), depth.shape[1], depth.shape[0]))[0]
    joined = _join_near(points, labels[depth > 0], seed, allowed, rule)
    mask = np.isin(labels, [seed, *joined])
    where = "touching the image border" if border[seed] else "inside the frame"
    return mask, (f"seed component of {int(sizes[seed])} px ({where}), {len(joined)} more of {count - 1} "
                  f"components joined; {int(mask.sum())} px")


def _depth_components(depth: np.ndarray, rule: ObjectRule) -> tuple[np.ndarray, int]:
    """Labels (H, W) of depth-continuous components (-1 where no reading) and their count."""
    valid = depth > 0
    index = np.full(depth.shape, -1, dtype=np.int64)
    index[valid] = np.arange(int(valid.sum()))
    rows, cols = [], []
    for a, b in ((np.s_[:, :-1], np.s_[:, 1:]), (np.s_[:-1, :], np.s_[1:, :])):
        za, zb = depth[a], depth[b]
        link = valid[a] & valid[b] & (np.abs(za - zb) <= rule.jump_abs + rule.jump_rel * np.minimum(za, zb))
        rows.append(index[a][link])
        cols.append(index[b][link])
    n = int(valid.sum())
    r, c = np.concatenate(rows), np.concatenate(cols)
    graph = sparse.coo_matrix((np.ones(len(r), dtype=np.int8), (r, c)), shape=(n, n))
    count, component = csgraph.connected_components(graph, directed=False)
    labels = np.full(depth.shape, -1, dtype=np.int64)
    labels[valid] = component
    return labels, int(count)


def _touches_border(labels: np.ndarray, count: int) -> np.ndarray:
    """(count,) bool: the component has a pixel on the image border."""
    edge = np.concatenate([labels[0], labels[-1], labels[:, 0], labels[:, -1]])
    out = np.zeros(count, dtype=bool)
    out[edge[edge >= 0]] = True
    return out


def _seed_component(labels: np.ndarray, depth: np.ndarray, candidates: np.ndarray, border: np.ndarray,
                    central_fraction: float) -> int:
    """Inside-the-frame candidates first, then central ones by median depth, then the rest by
    distance to the image centre."""
    h, w = labels.shape
    rows, cols = np.indices(labels.shape)
    distance = np.hypot(cols + 0.5 - w / 2, rows + 0.5 - h / 2)
    nearest = ndimage.minimum(distance, labels, candidates)
    median = ndimage.median(depth, labels, candidates)
    central = np.asarray(nearest) <= central_fraction * np.hypot(w, h)

    def key(k: int) -> tuple:
        """Sort key of candidate k (smallest wins)."""
        return bool(border[candidates[k]]), not central[k], median[k] if central[k] else nearest[k]

    return int(candidates[min(range(len(candidates)), key=key)])


def _join_near(points: np.ndarray, point_labels: np.ndarray, seed: int, allowed: list[int],
               rule: ObjectRule) -> list[int]:
    """Components (of `allowed`) that come near the seed's growing set (see find_object_mask)."""
    member, pending = point_labels == seed, np.isin(point_labels, allowed)
    while pending.any():
        inside = points[member]
        reach = max(rule.join_distance, rule.join_relative * float(np.linalg.norm(np.ptp(inside, axis=0))))
        hit = np.isfinite(cKDTree(inside).query(points[pending], distance_upper_bound=reach)[0])
        hit &= points[pending][:, 2] <= inside[:, 2].max() + rule.join_distance
        if not hit.any():
            break
        newly = np.isin(point_labels, np.unique(point_labels[pending][hit]))
        member, pending = member | newly, pending & ~newly
    return sorted(int(label) for label in np.unique(point_labels[member & (point_labels != seed)]))

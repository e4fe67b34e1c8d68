"""How well a camera-frame reconstruction explains its capture: depth residual, silhouette, coverage.

With several views each view is compared in its own camera frame and the metrics pool their pixels.

The reconstruction is ray-cast from the capture camera, one ray per pixel centre (the
rasteriser's depth is read off the pixel centre, a bias on slanted surfaces). On the measured
object pixels (mask and a depth reading) it covers, the depth residual is its z minus the
measured z (positive: the reconstruction lies behind the measurement); the metrics are the
median and mean of its absolute value, and its signed median (a bias). The silhouette IoU
compares the pixels whose ray hits the reconstruction with the capture's mask. Coverage is the
fraction of measured object pixels whose residual is within the tolerance
max(coverage_tolerance x the measured points' box diagonal, coverage_min_m); a pixel the
reconstruction misses is not covered.
"""
from __future__ import annotations

from dataclasses import dataclass

import matplotlib
import numpy as np
import trimesh
from PIL import Image, ImageDraw
from scipy import ndimage

from stages.capture.frame import ObjectFrame
from stages.capture.simulate import ray_cast_depth
from stages.metrics.alignment import sample_surface
from stages.metrics.chamfer import chamfer_metrics
from stages.rendering.cameras import Camera, backproject

RESIDUAL_COLORMAP = "coolwarm"
MISSED_COLOUR = (0, 0, 0)
SILHOUETTE_COLOUR = np.array([40.0, 200.0, 60.0])
MASK_OUTLINE_COLOUR = np.array([230, 30, 30], np.uint8)
TITLE_HEIGHT = 14
BAR_HEIGHT = 10
OVERLAY_HEIGHT = 240


@dataclass(frozen=True)
class ReportSettings:
    """The coverage tolerance.

    Fields:
        coverage_tolerance: fraction of the measured points' box diagonal a residual may reach.
        coverage_min_m: the tolerance's floor in metres (the sensor's noise on small objects).
    """

    coverage_tolerance: float = 0.02
    coverage_min_m: float = 0.002

    def __post_init__(self) -> None:
        """Refuse a tolerance that can never be met."""
        if not np.isfinite(self.coverage_tolerance) or not self.coverage_tolerance > 0:
            raise ValueError(f"coverage_tolerance={self.coverage_tolerance!r}: must be a positive fraction of the "
                             "measured box's diagonal")
        if not np.isfinite(self.coverage_min_m) or self.coverage_min_m < 0:
            raise ValueError(f"coverage_min_m={self.coverage_min_m!r}: must be a number of metres >= 0")


@dataclass
class DepthComparison:
    """The reconstruction seen from the capture camera against the measurement.

    Fields:
        silhouette: (H, W) bool pixels whose ray hits the reconstruction.
        residual: (H, W) reconstruction z minus measured z (m), NaN off the measured object
            pixels the reconstruction covers.
        measured: (H, W) bool measured object pixels (mask and a depth reading).
        tolerance_m: the coverage tolerance in metres.
    """

    silhouette: np.ndarray
    residual: np.ndarray
    measured: np.ndarray
    tolerance_m: float


def camera_frame_mesh(mesh: trimesh.Trimesh, frame: ObjectFrame) -> trimesh.Trimesh:
    """A copy of a canonical mesh placed in the camera frame (metres), colours kept."""
    placed = mesh.copy()
    placed.apply_transform(frame.object_to_camera)
    return placed


def box_diagonal(points: np.ndarray) -> float:
    """The diagonal of the axis-aligned box of (N, 3) points."""
    return float(np.linalg.norm(np.ptp(points, axis=0))) if len(points) else 0.0


def compare_depth(mesh: trimesh.Trimesh | None, depth: np.ndarray, mask: np.ndarray, K: np.ndarray,
                  diagonal: float, settings: ReportSettings = ReportSettings()) -> DepthComparison:
    """Ray-cast a camera-frame mesh (None: an empty reconstruction) and compare it with the
    measured depth (H, W, 0 = none) on the object mask; ``diagonal`` sets the tolerance."""
    h, w = depth.shape
    rendered = np.zeros((h, w)) if mesh is None or len(mesh.faces) == 0 else ray_cast_depth(mesh, K, w, h)[0]
    measured = mask & (depth > 0)
    both = measured & (rendered > 0)
    residual = np.where(both, rendered - depth, np.nan)
    tolerance = max(settings.coverage_tolerance * diagonal, settings.coverage_min_m)
    return DepthComparison(rendered > 0, residual, measured, tolerance)


def fitted_depth_scale(comparison: DepthComparison, depth: np.ndarray, limit: float,
                       min_pixels: int = 10) -> float:
    """The scale about the camera centre that best puts the reconstruction on the measured depth:
    the median of measured z / reconstruction z over the covered measured pixels, kept within
    [1 / (1 + limit), 1 + limit]; 1 with fewer than ``min_pixels`` such pixels. Scaling about the
    camera centre moves every surface point along its own ray: the silhouette stays, every
    rendered depth is multiplied by the scale."""
    covered = np.isfinite(comparison.residual)
    if covered.sum() < min_pixels:
        return 1.0
    measured = depth[covered]
    ratio = float(np.median(measured / (measured + comparison.residual[covered])))
    return float(np.clip(ratio, 1 / (1 + limit), 1 + limit))


def fitted_centre_scale(comparisons: list[DepthComparison], depths: list[np.ndarray], Ks: list[np.ndarray],
                        centres: list[np.ndarray], limit: float, min_pixels: int = 10) -> float:
    """The scale about the object's centre that best puts the reconstruction on the measured
    depth of several views: the median, over every view's covered measured pixels, of the
    measured point's distance to the centre over the reconstruction's (exact for a sphere about
    the centre), kept within [1 / (1 + limit), 1 + limit]; 1 with fewer than ``min_pixels``.
    ``centres`` are the object's centre in each view's camera frame."""
    ratios = []
    for comparison, depth, K, centre in zip(comparisons, depths, Ks, centres):
        covered = np.isfinite(comparison.residual)
        camera = Camera(K, np.eye(4), depth.shape[1], depth.shape[0])
        measured, _ = backproject(np.where(covered, depth, 0.0), camera)
        rendered, _ = backproject(np.where(covered, depth + np.nan_to_num(comparison.residual), 0.0), camera)
        reconstructed = np.maximum(np.linalg.norm(rendered - centre, axis=1), 1e-12)
        ratios.append(np.linalg.norm(measured - centre, axis=1) / reconstructed)
    ratios = np.concatenate(ratios)
    if len(ratios) < min_pixels:
        return 1.0
    return float(np.clip(np.median(ratios), 1 / (1 + limit), 1 + limit))


def metrics_of(comparison: DepthComparison, mask: np.ndarray) -> dict[str, float]:
    """The report's metrics of one view (module docstring)."""
    return pooled_metrics([comparison], [mask])


def pooled_metrics(comparisons: list[DepthComparison], masks: list[np.ndarray]) -> dict[str, float]:
    """The report's metrics over the pixels of every view together (module docstring): the
    silhouette IoU is the views' summed intersections over their summed unions, coverage and
    residuals count every measured pixel once; residual statistics only when some pixel has one."""
    union = sum(int((c.silhouette | m).sum()) for c, m in zip(comparisons, masks))
    inter = sum(int((c.silhouette & m).sum()) for c, m in zip(comparisons, masks))
    values = np.concatenate([c.residual[np.isfinite(c.residual)] for c in comparisons])
    measured = sum(int(c.measured.sum()) for c in comparisons)
    tolerance = comparisons[0].tolerance_m
    metrics = {"silhouette_iou": float(inter / union) if union else 1.0,
               "coverage": float((np.abs(values) <= tolerance).sum() / max(measured, 1)),
               "coverage_tolerance_m": tolerance, "measured_pixels": float(measured),
               "empty": float(not any(c.silhouette.any() for c in comparisons))}
    if len(values):
        metrics |= {"depth_residual_median_m": float(np.median(np.abs(values))),
                    "depth_residual_mean_m": float(np.mean(np.abs(values))),
                    "depth_residual_signed_median_m": float(np.median(values))}
    return metrics


def _titled(image: np.ndarray, title: str) -> np.ndarray:
    """The image under a white band holding ``title``."""
    band = Image.new("RGB", (image.shape[1], TITLE_HEIGHT), "white")
    ImageDraw.Draw(band).text((2, 1), title, fill="black")
    return np.concatenate([np.asarray(band), image], axis=0)


def _outline(mask: np.ndarray) -> np.ndarray:
    """The mask's boundary pixels."""
    return mask & ~ndimage.binary_erosion(mask, border_value=0)


def residual_colours(residual: np.ndarray, vmax: float) -> np.ndarray:
    """(..., 3) uint8 diverging colours of residuals in [-vmax, vmax] (blue: in front, red: behind)."""
    values = np.clip((np.nan_to_num(residual) / vmax + 1) / 2, 0.0, 1.0)
    return (matplotlib.colormaps[RESIDUAL_COLORMAP](values)[..., :3] * 255).round().astype(np.uint8)


def object_crop(mask: np.ndarray, silhouette: np.ndarray, margin: float = 0.25) -> tuple[slice, slice]:
    """Rows and columns of the box around the mask and the silhouette, grown by ``margin`` of
    its larger side (the whole image when both are empty)."""
    rows, cols = np.nonzero(mask | silhouette)
    if len(rows) == 0:
        return slice(0, mask.shape[0]), slice(0, mask.shape[1])
    pad = int(np.ceil(margin * max(np.ptp(rows), np.ptp(cols)))) + 2
    return (slice(max(rows.min() - pad, 0), min(rows.max() + pad + 1, mask.shape[0])),
            slice(max(cols.min() - pad, 0), min(cols.max() + pad + 1, mask.shape[1])))


def _enlarged(image: np.ndarray, factor: int) -> np.ndarray:
    """Nearest-neighbour enlargement by an integer factor."""
    return image.repeat(factor, axis=0).repeat(factor, axis=1)


def overlay_image(rgb: np.ndarray, mask: np.ndarray, comparison: DepthComparison) -> np.ndarray:
    """Three panels of the object's region (enlarged to at least OVERLAY_HEIGHT pixels): the
    photo; the reconstruction's silhouette (green) over it with the capture mask's outline (red);
    the depth residual heatmap over the greyed photo, measured pixels the reconstruction misses in
    black; a colour bar under them."""
    c = comparison
    silhouette = rgb.astype(np.float64)
    silhouette[c.silhouette] = 0.55 * silhouette[c.silhouette] + 0.45 * SILHOUETTE_COLOUR
    silhouette = silhouette.round().astype(np.uint8)
    silhouette[_outline(mask)] = MASK_OUTLINE_COLOUR
    grey = (rgb.mean(axis=-1, keepdims=True) * 0.5 + 127).repeat(3, axis=-1).astype(np.uint8)
    finite = np.isfinite(c.residual)
    grey[finite] = residual_colours(c.residual[finite], c.tolerance_m)
    grey[c.measured & ~finite] = MISSED_COLOUR
    crop = object_crop(mask, c.silhouette)
    factor = max(1, -(-OVERLAY_HEIGHT // (crop[0].stop - crop[0].start)))
    titles = ("photo", "reconstruction (green), mask (red)", "depth residual")
    row = np.concatenate([_titled(_enlarged(image[crop], factor), title)
                          for image, title in zip((rgb, silhouette, grey), titles)], axis=1)
    bar = residual_colours(np.linspace(-c.tolerance_m, c.tolerance_m, row.shape[1]), c.tolerance_m)
    mm = 1000 * c.tolerance_m
    legend = _titled(np.repeat(bar[None], BAR_HEIGHT, axis=0),
                     f"reconstruction - measured z: -{mm:.3g} mm (blue) .. +{mm:.3g} mm (red); black: not reconstructed")
    return np.concatenate([row, legend], axis=0)


def stacked(images: list[np.ndarray], titles: list[str]) -> np.ndarray:
    """Images one above the other, each under its title, padded with white to the widest
    (one image: itself, untitled)."""
    if len(images) == 1:
        return images[0]
    width = max(image.shape[1] for image in images)
    rows = [_titled(np.pad(image, ((0, 0), (0, width - image.shape[1]), (0, 0)), constant_values=255), title)
            for image, title in zip(images, titles)]
    return np.concatenate(rows, axis=0)


def chamfer_to_truth(mesh: trimesh.Trimesh | None, truth: trimesh.Trimesh, num_points: int,
                     seed: int = 0) -> float | None:
    """Chamfer distance (m) of a camera-frame reconstruction to the ground truth where it stands
    (no alignment: placement counts): the mean of the two directions' mean nearest-neighbour
    distances (unsquared) between ``num_points`` surface samples of each; None when empty."""
    if mesh is None or len(mesh.faces) == 0 or not mesh.area > 0:
        return None
    result = chamfer_metrics(sample_surface(mesh, num_points, seed), sample_surface(truth, num_points, seed + 1),
                             squared=False, reduction="mean", fscore_thresholds=(), scale=1.0)
    return float(result.metrics["cd"])

"""Novel-view cameras for the perceptual metrics, kept away from the source views.

The paper evaluates LPIPS on 8 random novel views at least 30 degrees from every selected
source view, the same views for every method: selection is seeded and depends only on the
seed and the source cameras.
"""
from __future__ import annotations

import numpy as np

from stages.rendering.cameras import Camera, angle_between_deg, orbit_camera, view_direction


def _far_from_all(direction: np.ndarray, sources: list[np.ndarray], min_angle_deg: float) -> bool:
    return all(angle_between_deg(direction, s) >= min_angle_deg for s in sources)


def select_novel_views(source_cameras: list[Camera], n: int = 8, min_angle_deg: float = 30.0, seed: int = 0,
                       distance: float = 1.6, size: int = 256, focal: float = 280.0,
                       elevation_range: tuple[float, float] = (5.0, 60.0), max_tries: int = 10000) -> list[Camera]:
    """``n`` seeded random orbit cameras, each at least ``min_angle_deg`` from every source view.

    Azimuth is uniform in [0, 360), elevation uniform in ``elevation_range`` (degrees);
    the angle is between view directions (origin to camera centre). Raises ValueError when
    ``max_tries`` candidates do not yield ``n`` views (sources cover the allowed band).
    """
    rng = np.random.default_rng(seed)
    sources = [view_direction(c) for c in source_cameras]
    views: list[Camera] = []
    for _ in range(max_tries):
        if len(views) == n:
            break
        camera = orbit_camera(rng.uniform(0.0, 360.0), rng.uniform(*elevation_range), distance, size, size, focal)
        if _far_from_all(view_direction(camera), sources, min_angle_deg):
            views.append(camera)
    if len(views) < n:
        raise ValueError(f"found only {len(views)} of {n} novel views at least {min_angle_deg} deg from all "
                         f"{len(source_cameras)} source views in {max_tries} tries; lower min_angle_deg or "
                         f"widen elevation_range {elevation_range}")
    return views

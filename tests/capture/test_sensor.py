"""The simulated depth sensor on analytic depth maps: noise, quantisation, grazing, edges, holes."""
from __future__ import annotations

import numpy as np
import pytest
from scipy import ndimage

from stages.capture.simulate import SensorModel, apply_sensor, incidence_deg, quantize

SIZE = 64
K = np.array([[300.0, 0.0, SIZE / 2], [0.0, 300.0, SIZE / 2], [0.0, 0.0, 1.0]])
QUIET = dict(holes_mean=0.0, drop_silhouette=False)


def _plane(z0: float, tilt_deg: float = 0.0, size: int = SIZE) -> np.ndarray:
    """z-depth of a plane through (0, 0, z0) whose normal is tilted by tilt_deg about the y axis."""
    a = np.radians(tilt_deg)
    normal = np.array([np.sin(a), 0.0, -np.cos(a)])
    rows, cols = np.indices((size, size))
    rays = np.stack([(cols + 0.5 - K[0, 2]) / K[0, 0], (rows + 0.5 - K[1, 2]) / K[1, 1], np.ones((size, size))], -1)
    return (normal[2] * z0) / (rays @ normal)


def test_noise_grows_with_distance_as_the_model_says():
    sensor = SensorModel(**QUIET)
    rng = np.random.default_rng(0)
    stds = []
    for z in (0.5, 1.0, 1.5):
        measured = apply_sensor(np.full((SIZE, SIZE), z), K, sensor, rng).depth
        expected = np.hypot(sensor.sigma(z), sensor.depth_step / np.sqrt(12))
        stds.append(measured.std())
        assert measured.std() == pytest.approx(expected, rel=0.08)
        assert abs(measured.mean() - z) < 3 * expected / SIZE
    assert stds[0] < stds[1] < stds[2] and stds[2] > 2.5 * stds[0]


def test_metric_quantisation_rounds_to_the_step():
    z = np.linspace(0.4, 1.5, 1000)
    out = quantize(z, SensorModel(depth_step=0.002))
    np.testing.assert_allclose(out / 0.002, np.round(out / 0.002), atol=1e-9)
    assert np.abs(out - z).max() <= 0.001 + 1e-12
    assert quantize(np.zeros(3), SensorModel()).tolist() == [0.0, 0.0, 0.0]


def test_disparity_quantisation_steps_grow_as_z_squared():
    sensor = SensorModel(quantization="disparity")
    fb = sensor.disparity_focal * sensor.disparity_baseline
    for z in (0.5, 1.5):
        levels = np.unique(quantize(np.linspace(z - 0.05, z + 0.05, 5000), sensor))
        step = np.median(np.diff(levels))
        assert step == pytest.approx(z ** 2 * sensor.disparity_subpixel / fb, rel=0.1)


def test_incidence_is_the_plane_tilt():
    angles = incidence_deg(_plane(1.0, 40.0), K)
    assert angles[SIZE // 2, SIZE // 2] == pytest.approx(40.0, abs=0.5)


def test_grazing_pixels_are_dropped():
    sensor = SensorModel(sigma_base=0.0, sigma_quadratic=0.0, **QUIET)
    rng = np.random.default_rng(0)
    steep = apply_sensor(_plane(1.0, 82.0, size=16), K, sensor, rng)
    assert steep.dropped["grazing"] == 16 * 16 and not (steep.depth > 0).any()
    gentle = apply_sensor(_plane(1.0, 30.0), K, sensor, rng)
    assert gentle.dropped["grazing"] == 0 and (gentle.depth > 0).all()


def test_flying_pixels_at_depth_edges_are_dropped():
    depth = np.full((SIZE, SIZE), 0.6)
    depth[:, SIZE // 2:] = 0.9
    out = apply_sensor(depth, K, SensorModel(sigma_base=0.0, sigma_quadratic=0.0, **QUIET), np.random.default_rng(0))
    dropped_columns = np.nonzero((out.depth == 0).all(axis=0))[0]
    assert dropped_columns.tolist() == [SIZE // 2 - 1, SIZE // 2]
    assert (out.depth[:, : SIZE // 2 - 1] > 0).all() and (out.depth[:, SIZE // 2 + 1:] > 0).all()


@pytest.mark.parametrize("drop_silhouette", [True, False])
def test_silhouette_pixels_are_dropped_when_asked(drop_silhouette):
    rows, cols = np.indices((SIZE, SIZE))
    disc = (rows - 32) ** 2 + (cols - 32) ** 2 <= 15 ** 2
    sensor = SensorModel(holes_mean=0.0, drop_silhouette=drop_silhouette, max_incidence_deg=90.0)
    out = apply_sensor(np.where(disc, 0.7, 0.0), K, sensor, np.random.default_rng(0))
    ring = disc & ~ndimage.binary_erosion(disc)
    assert (out.depth[ring] > 0).sum() == (0 if drop_silhouette else ring.sum())
    assert (out.depth[disc & ~ring] > 0).all()


def test_holes_are_discs_of_the_configured_radius():
    sensor = SensorModel(holes_mean=4.0, hole_radius_px=(2.0, 4.0), sigma_base=0.0, sigma_quadratic=0.0,
                         drop_silhouette=False)
    out = apply_sensor(np.full((128, 128), 0.8), K, sensor, np.random.default_rng(3))
    labels, count = ndimage.label(out.depth == 0)
    assert count >= 2 and out.dropped["holes"] == (out.depth == 0).sum()
    for index, box in enumerate(ndimage.find_objects(labels), start=1):
        area = (labels[box] == index).sum()
        assert max(s.stop - s.start for s in box) <= 2 * 4 + 1
        assert np.pi * 2.0 ** 2 * 0.6 <= area <= np.pi * 4.0 ** 2 * 1.3


def test_out_of_range_readings_are_dropped():
    depth = np.full((8, 8), 0.1)
    depth[:, 4:] = 5.0
    out = apply_sensor(depth, K, SensorModel(**QUIET), np.random.default_rng(0))
    assert out.dropped["range"] == 64 and not (out.depth > 0).any()


@pytest.mark.parametrize("bad", [dict(quantization="log"), dict(depth_step=0.0), dict(sigma_base=-1.0),
                                 dict(depth_range=(2.0, 1.0))])
def test_bad_sensor_settings_are_refused(bad):
    with pytest.raises(ValueError):
        SensorModel(**bad)

"""Novel-view selection, heatmaps and score_object end to end (small meshes and images)."""
from __future__ import annotations

import numpy as np
import pytest
import torch
import trimesh

from stages.metrics import (PerceptualMetric, camera_in_frame, error_colors, heatmap_mesh, normalization_matrix,
                            normalize_unit, render_views, sample_surface, score_object,
                            select_novel_views)
from stages.rendering.cameras import angle_between_deg, orbit_camera, view_direction
from stages.rendering.render import render_mesh

SIZE = 64
FAST = {"num_points": 3000, "icp": {"coarse_points": 1000}}


@pytest.fixture(scope="module", autouse=True)
def single_thread():
    """One intra-op thread: on 2 shared cores, thread barriers dominate small forwards."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


@pytest.fixture(scope="module")
def sources():
    return [orbit_camera(az, 30.0, 1.6) for az in (0.0, 90.0, 200.0)]


@pytest.fixture(scope="module")
def novel(sources):
    return select_novel_views(sources, n=3, size=SIZE, focal=SIZE * 280 / 256)


@pytest.fixture(scope="module")
def box() -> trimesh.Trimesh:
    mesh = trimesh.creation.box([0.8, 0.5, 0.3])
    mesh.visual.vertex_colors = [200, 80, 40, 255]
    return mesh


def test_novel_views_are_far_from_every_source_and_deterministic(sources):
    views = select_novel_views(sources, n=8, seed=3)
    assert len(views) == 8
    for view in views:
        for source in sources:
            assert angle_between_deg(view_direction(view), view_direction(source)) >= 30.0
    again = select_novel_views(sources, n=8, seed=3)
    assert all(np.array_equal(a.cam_to_world, b.cam_to_world) for a, b in zip(views, again))
    other = select_novel_views(sources, n=8, seed=4)
    assert not np.array_equal(views[0].cam_to_world, other[0].cam_to_world)
    assert (views[0].width, views[0].height) == (256, 256)


def test_novel_views_raise_when_impossible(sources):
    with pytest.raises(ValueError, match="novel views"):
        select_novel_views(sources, n=2, min_angle_deg=181.0, max_tries=50)


def test_error_colors_run_blue_to_red():
    colors = error_colors(np.array([0.0, 0.5, 1.0, 3.0]), vmax=1.0)
    assert colors.shape == (4, 4) and colors.dtype == np.uint8
    assert colors[0, 2] > colors[0, 0] and colors[2, 0] > colors[2, 2]
    assert np.array_equal(colors[2], colors[3])


def test_heatmap_mesh_subdivides_long_edges_and_colours_vertices(box):
    points = sample_surface(box, 500, seed=0)
    distances = np.linspace(0.0, 0.1, len(points))
    heat = heatmap_mesh(box, points, distances, vmax=0.1, max_edge=0.1)
    assert heat.edges_unique_length.max() <= 0.1 + 1e-9
    assert heat.visual.vertex_colors.shape == (len(heat.vertices), 4)
    assert len(np.unique(heat.visual.vertex_colors, axis=0)) > 10


def test_camera_in_frame_sees_the_normalised_mesh_alike(box, novel):
    normalised, normalization = normalize_unit(box)
    camera = novel[0]
    before = render_mesh(box, camera).mask
    after = render_mesh(normalised, camera_in_frame(camera, normalization_matrix(normalization))).mask
    assert before.any() and (before != after).mean() < 0.01


def test_score_against_itself_and_against_another_shape(box, novel, sources):
    perceptual = PerceptualMetric(net="alex")
    same = score_object(box.copy(), box, novel, perceptual=perceptual, figure_views=2, **FAST)
    sphere = trimesh.creation.icosphere(subdivisions=3, radius=0.35)
    other = score_object(sphere, box, novel, perceptual=perceptual, figure_views=0, **FAST)
    assert same.metrics["cd"] < 10 and other.metrics["cd"] > 5 * same.metrics["cd"]
    assert same.metrics["stlpips_alex"] < 1e-3 < other.metrics["stlpips_alex"]
    assert same.metrics["psnr"] > other.metrics["psnr"] and same.metrics["empty"] == 0.0
    for key in ("time_icp_s", "time_chamfer_s", "time_render_s", "time_render_wait_s", "time_perceptual_s", "time_total_s"):
        assert same.metrics[key] >= 0
    assert all(isinstance(v, float) for v in same.metrics.values())
    assert same.images["novel_views"].shape == (2 * SIZE, 3 * SIZE, 3)
    title, bar = 14, 10
    assert same.images["error_figure"].shape == (4 * (title + SIZE) + title + bar, 2 * SIZE, 3)
    gt_row = same.images["error_figure"][2 * title + SIZE:2 * (title + SIZE)]
    assert np.array_equal(gt_row, np.concatenate(list(render_views(box, novel[:2])), axis=1)), \
        "the figure's GT row is the GT's novel views"
    assert "error_figure" not in other.images


def test_empty_prediction_renders_white_and_scores_badly(box, novel):
    gt_views = render_views(box, novel)
    score = score_object(None, box, novel, perceptual=None, figure_views=1, gt_views=gt_views, **FAST)
    assert score.metrics["empty"] == 1.0 and np.isfinite(score.metrics["cd"])
    views = score.images["novel_views"]
    assert (views[:SIZE] == 255).all() and np.array_equal(views[SIZE:], np.concatenate(list(gt_views), axis=1))
    assert "stlpips_alex" not in score.metrics and score.images["error_figure"].dtype == np.uint8

"""Tests of the ray traversal counts and the ray-consistent NLL."""
from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from stages.guidance.ray_likelihood import BatchedRayObservations, RayObservations, ray_nll, ray_nll_terms


def centre(i: float, resolution: int) -> float:
    """Canonical coordinate of voxel index i's centre."""
    return (i + 0.5) / resolution - 0.5


def random_rays(n: int, seed: int, inside_origins: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """Origins on spheres of radius 1.5-2 (the last inside_origins inside the cube), points in the cube."""
    rng = np.random.default_rng(seed)
    dirs = rng.normal(size=(n, 3))
    origins = dirs / np.linalg.norm(dirs, axis=1, keepdims=True) * rng.uniform(1.5, 2.0, size=(n, 1))
    origins[n - inside_origins:] = rng.uniform(-0.49, 0.49, size=(inside_origins, 3))
    points = rng.uniform(-0.49, 0.49, size=(n, 3))
    return origins, points


def brute_force_sets(origin: np.ndarray, point: np.ndarray, resolution: int,
                     exclude_surface: bool = True) -> tuple[int, np.ndarray]:
    """(flat s_r, flat indices of F_r) by testing the segment against every open voxel box
    (F_r then holds every crossed voxel when exclude_surface is False)."""
    ijk = np.stack(np.meshgrid(*[np.arange(resolution)] * 3, indexing="ij"), axis=-1).reshape(-1, 3)
    lo = ijk / resolution - 0.5
    hi = lo + 1.0 / resolution
    d = point - origin
    t_enter, t_exit = np.zeros(len(lo)), np.ones(len(lo))
    for a in range(3):
        if d[a] == 0:
            inside = (lo[:, a] < origin[a]) & (origin[a] < hi[:, a])
            t_exit = np.where(inside, t_exit, -np.inf)
            continue
        t1, t2 = (lo[:, a] - origin[a]) / d[a], (hi[:, a] - origin[a]) / d[a]
        t_enter = np.maximum(t_enter, np.minimum(t1, t2))
        t_exit = np.minimum(t_exit, np.maximum(t1, t2))
    ijk = np.clip(np.floor((point + 0.5) * resolution), 0, resolution - 1).astype(int)
    surface = (ijk[0] * resolution + ijk[1]) * resolution + ijk[2]
    crossed = np.nonzero(t_exit > t_enter)[0]
    return surface, crossed[crossed != surface] if exclude_surface else crossed


def brute_force_counts(origins: np.ndarray, points: np.ndarray,
                       resolution: int) -> tuple[np.ndarray, np.ndarray, list]:
    """Dense hit and free counts and the per-ray sets of the brute-force reference."""
    hits, free, sets = np.zeros(resolution**3), np.zeros(resolution**3), []
    for o, p in zip(origins, points):
        surface, crossed = brute_force_sets(o, p, resolution)
        hits[surface] += 1
        free[crossed] += 1
        sets.append((surface, crossed))
    shape = (resolution,) * 3
    return hits.reshape(shape), free.reshape(shape), sets


@pytest.mark.parametrize("resolution,seed", [(8, 0), (16, 1)])
def test_counts_match_brute_force(resolution: int, seed: int) -> None:
    origins, points = random_rays(200, seed, inside_origins=20)
    obs = RayObservations.from_points(origins, points, resolution)
    hits, free, _ = brute_force_counts(origins, points, resolution)
    assert obs.num_rays == 200 and obs.num_dropped == 0 and obs.num_background == 0
    np.testing.assert_array_equal(obs.hit_counts.numpy(), hits)
    np.testing.assert_array_equal(obs.free_counts.numpy(), free)
    assert obs.hit_counts.dtype == torch.float32 and obs.free_counts.dtype == torch.float32


def test_free_margin_shortens_only_the_free_segment() -> None:
    """With a margin of m voxels: hits as without it; free counts are those of the segment
    ending m / R before the point (brute force), its last voxel not claimed empty."""
    resolution, margin = 8, 1.0
    origins, points = random_rays(150, 3)
    obs = RayObservations.from_points(origins, points, resolution, free_margin=margin)
    seg = points - origins
    length = np.linalg.norm(seg, axis=1, keepdims=True)
    ends = origins + seg * (length - margin / resolution) / length
    hits, _, _ = brute_force_counts(origins, points, resolution)
    free = np.zeros(resolution**3)
    for o, e in zip(origins, ends):
        free[brute_force_sets(o, e, resolution, exclude_surface=bool((np.abs(e) <= 0.5).all()))[1]] += 1
    np.testing.assert_array_equal(obs.hit_counts.numpy(), hits)
    np.testing.assert_array_equal(obs.free_counts.numpy().reshape(-1), free)
    assert obs.free_counts.sum() < RayObservations.from_points(origins, points, resolution).free_counts.sum()


def test_sparse_views_cover_exactly_the_nonzero_voxels() -> None:
    obs = RayObservations.from_points(*random_rays(50, 2), 8)
    dense_active = ((obs.hit_counts > 0) | (obs.free_counts > 0)).reshape(-1).nonzero()[:, 0]
    torch.testing.assert_close(obs.active_index, dense_active)
    torch.testing.assert_close(obs.active_hits, obs.hit_counts.reshape(-1)[dense_active])
    torch.testing.assert_close(obs.active_free, obs.free_counts.reshape(-1)[dense_active])


def test_nll_matches_brute_force_per_ray_sum() -> None:
    resolution = 8
    origins, points = random_rays(200, 3, inside_origins=10)
    obs = RayObservations.from_points(torch.tensor(origins), torch.tensor(points), resolution)
    _, _, sets = brute_force_counts(origins, points, resolution)
    generator = torch.Generator().manual_seed(0)
    logits = torch.randn(2, resolution, resolution, resolution, dtype=torch.float64, generator=generator)
    pi = torch.sigmoid(logits).reshape(2, -1)
    for lambda_free in (1.0, 0.3):
        expected = torch.zeros(2, dtype=torch.float64)
        for surface, crossed in sets:
            expected -= torch.log(pi[:, surface]) + lambda_free * torch.log1p(-pi[:, crossed]).sum(dim=1)
        got = ray_nll(logits, obs, lambda_free=lambda_free)
        torch.testing.assert_close(got, expected, rtol=1e-10, atol=1e-9)


def test_known_counts_axis_aligned_ray_through_row_centres() -> None:
    r, j, k = 8, 3, 6
    origin, point = [-1.2, centre(j, r), centre(k, r)], [centre(5, r), centre(j, r), centre(k, r)]
    obs = RayObservations.from_points([origin], [point], r)
    expected_free = torch.zeros(r, r, r)
    expected_free[:5, j, k] = 1
    expected_hits = torch.zeros(r, r, r)
    expected_hits[5, j, k] = 1
    torch.testing.assert_close(obs.free_counts, expected_free)
    torch.testing.assert_close(obs.hit_counts, expected_hits)


def test_known_counts_diagonal_ray_skips_corner_touching_voxels() -> None:
    """Documented tie rule: crossing a corner exactly advances all axes at once."""
    r = 8
    c = centre(5, r)
    obs = RayObservations.from_points([[-1.0, -1.0, -1.0]], [[c, c, c]], r)
    expected = torch.zeros(r, r, r)
    for i in range(5):
        expected[i, i, i] = 1
    torch.testing.assert_close(obs.free_counts, expected)
    assert obs.hit_counts[5, 5, 5] == 1 and obs.hit_counts.sum() == 1


def test_known_counts_planar_diagonal_skips_edge_touching_voxels() -> None:
    r, k = 8, 2
    c = centre(6, r)
    obs = RayObservations.from_points([[-0.9, -0.9, centre(k, r)]], [[c, c, centre(k, r)]], r)
    expected = torch.zeros(r, r, r)
    for i in range(6):
        expected[i, i, k] = 1
    torch.testing.assert_close(obs.free_counts, expected)


def test_ray_lying_in_a_grid_plane_uses_the_positive_side() -> None:
    """Documented degenerate rule: a ray exactly in a grid plane takes the voxels above it."""
    r = 8
    obs = RayObservations.from_points([[-1.0, 0.0, centre(1, r)]], [[centre(6, r), 0.0, centre(1, r)]], r)
    expected = torch.zeros(r, r, r)
    expected[:6, r // 2, 1] = 1
    torch.testing.assert_close(obs.free_counts, expected)
    assert obs.hit_counts[6, r // 2, 1] == 1


def test_point_on_a_voxel_face_belongs_to_the_positive_side() -> None:
    """Documented rule: s_r = floor voxel; the voxel the ray leaves at the face is free."""
    r, face = 8, 5 / 8 - 0.5
    y, z = centre(3, r), centre(4, r)
    from_below = RayObservations.from_points([[-1.0, y, z]], [[face, y, z]], r)
    expected = torch.zeros(r, r, r)
    expected[:5, 3, 4] = 1
    torch.testing.assert_close(from_below.free_counts, expected)
    assert from_below.hit_counts[5, 3, 4] == 1
    from_above = RayObservations.from_points([[1.0, y, z]], [[face, y, z]], r)
    expected = torch.zeros(r, r, r)
    expected[6:, 3, 4] = 1
    torch.testing.assert_close(from_above.free_counts, expected)
    assert from_above.hit_counts[5, 3, 4] == 1


def test_origins_inside_the_grid() -> None:
    r = 8
    c4 = centre(4, r)
    obs = RayObservations.from_points(
        [[centre(1, r), centre(2, r), centre(3, r)], [c4 - 0.01, c4, c4]],
        [[centre(1, r), centre(2, r), centre(6, r)], [c4 + 0.01, c4 + 0.02, c4]], r)
    expected = torch.zeros(r, r, r)
    expected[1, 2, 3:6] = 1
    torch.testing.assert_close(obs.free_counts, expected)
    assert obs.hit_counts[1, 2, 6] == 1 and obs.hit_counts[4, 4, 4] == 1 and obs.num_rays == 2


def test_dropped_rays() -> None:
    r = 8
    origins = [[-2.0, 0.1, 0.1], [-2.0, 0.1, 0.1], [math.nan, 0.0, 0.0], [1.5, 0.0, 0.0]]
    points = [[0.7, 0.1, 0.1], [math.nan, 0.0, 0.0], [0.1, 0.1, 0.1], [0.2, 0.1, 0.1]]
    obs = RayObservations.from_points(origins, points, r)
    assert (obs.num_rays, obs.num_dropped) == (1, 3)
    assert obs.hit_counts.sum() == 1 and obs.hit_counts[5, 4, 4] == 1


def test_empty_observations_give_zero_energy() -> None:
    obs = RayObservations.from_points(np.zeros((0, 3)), np.zeros((0, 3)), 4)
    assert obs.is_empty and obs.num_rays == 0
    logits = torch.randn(3, 4, 4, 4, requires_grad=True)
    for reduction in ("sum", "mean", "per_ray"):
        value = ray_nll(logits, obs, reduction=reduction)
        assert value.shape == (3,) and torch.all(value == 0)
    value.sum().backward()
    assert torch.all(logits.grad == 0)
    all_dropped = RayObservations.from_points([[2.0, 0, 0]], [[0.9, 0, 0]], 4)
    assert all_dropped.is_empty and all_dropped.num_dropped == 1


def test_background_rays_count_every_crossed_voxel() -> None:
    r, i, j = 8, 2, 5
    obs = RayObservations.from_points(
        [[0.01, 0.01, 0.01]], [[0.02, 0.02, 0.02]], r,
        background_origins=[[centre(i, r), centre(j, r), -1.0], [3.0, 3.0, 3.0], [0.0, 0.0, 0.0]],
        background_dirs=[[0.0, 0.0, 2.0], [1.0, 0.0, 0.0], [math.nan, 0.0, 1.0]])
    expected = torch.zeros(r, r, r)
    expected[i, j, :] = 1
    assert obs.num_background == 1 and obs.num_dropped == 1 and obs.num_rays == 1
    torch.testing.assert_close(obs.free_counts, expected)


def test_chunking_gives_identical_counts() -> None:
    origins, points = random_rays(120, 4, inside_origins=10)
    rng = np.random.default_rng(5)
    bg_dirs = rng.normal(size=(40, 3))
    kwargs = dict(background_origins=origins[:40], background_dirs=bg_dirs)
    big = RayObservations.from_points(origins, points, 16, **kwargs)
    small = RayObservations.from_points(origins, points, 16, chunk_size=7, **kwargs)
    torch.testing.assert_close(small.hit_counts, big.hit_counts)
    torch.testing.assert_close(small.free_counts, big.free_counts)
    assert (small.num_rays, small.num_background) == (big.num_rays, big.num_background)
    shared = RayObservations.from_points(origins[0], points, 16, chunk_size=7)
    repeated = RayObservations.from_points(np.repeat(origins[:1], 120, 0), points, 16)
    torch.testing.assert_close(shared.free_counts, repeated.free_counts)


def test_from_depth_plane_hits_one_layer() -> None:
    r, layer, h = 16, 10, 24
    z_plane = centre(layer, r)
    cam_to_world = np.eye(4)
    cam_to_world[:3, :3] = np.diag([1.0, -1.0, -1.0])
    cam_to_world[:3, 3] = [0.0, 0.0, 1.5]
    intrinsics = np.array([[20.0, 0, h / 2], [0, 20.0, h / 2], [0, 0, 1]])
    depth = np.full((h, h), 1.5 - z_plane)
    obs = RayObservations.from_depth(depth, intrinsics, cam_to_world, r)
    assert obs.num_rays > 0 and obs.num_dropped > 0 and obs.num_rays + obs.num_dropped == h * h
    assert obs.hit_counts[:, :, layer].sum() == obs.num_rays
    assert obs.free_counts[:, :, :layer].sum() == 0 and obs.free_counts[:, :, layer + 1:].sum() > 0
    depth_hole = depth.copy()
    depth_hole[10:14, 10:14] = 0
    with_bg = RayObservations.from_depth(depth_hole, intrinsics, cam_to_world, r, background=True)
    assert with_bg.num_background == 16 and with_bg.num_rays == obs.num_rays - 16
    assert with_bg.free_counts[:, :, :layer].sum() > 0


def test_from_depth_pixel_convention() -> None:
    """Top-right pixel of a camera looking down -z (x right, y down) lands at +x, +y."""
    r, h = 8, 4
    cam_to_world = np.eye(4)
    cam_to_world[:3, :3] = np.diag([1.0, -1.0, -1.0])
    cam_to_world[:3, 3] = [0.0, 0.0, 1.5]
    intrinsics = np.array([[4.0, 0, 2.0], [0, 4.0, 2.0], [0, 0, 1]])
    depth = np.zeros((h, h))
    depth[0, h - 1] = 1.2
    obs = RayObservations.from_depth(torch.tensor(depth), intrinsics, cam_to_world, r)
    x = (h - 0.5 - 2.0) / 4.0 * 1.2
    expected = RayObservations.from_points([[0, 0, 1.5]], [[x, x, 0.3]], r)
    assert obs.num_rays == 1 and obs.hit_counts[7, 7, 6] == 1
    torch.testing.assert_close(obs.hit_counts, expected.hit_counts)
    torch.testing.assert_close(obs.free_counts, expected.free_counts)


@pytest.mark.parametrize("reduction", ["sum", "mean", "per_ray"])
def test_gradcheck(reduction: str) -> None:
    obs = RayObservations.from_points(*random_rays(30, 6, inside_origins=5), 4)
    logits = torch.randn(2, 4, 4, 4, dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(lambda x: ray_nll(x, obs, 0.7, reduction), (logits,))
    batched = [obs, RayObservations.from_points(*random_rays(20, 7), 4)]
    assert torch.autograd.gradcheck(lambda x: ray_nll(x, batched, reduction=reduction), (logits,))


def test_reductions_and_terms() -> None:
    obs = RayObservations.from_points(*random_rays(40, 8), 8, background_origins=[[0.0, 0.0, 2.0]],
                                      background_dirs=[[0.0, 0.01, -1.0]])
    logits = torch.randn(3, 8, 8, 8, dtype=torch.float64)
    raw = ray_nll_terms(logits, obs, "sum")
    mean = ray_nll_terms(logits, obs, "mean")
    per_ray = ray_nll_terms(logits, obs, "per_ray")
    torch.testing.assert_close(mean["occupancy"], raw["occupancy"] / obs.hit_counts.sum().item())
    torch.testing.assert_close(mean["free"], raw["free"] / obs.free_counts.sum().item())
    assert obs.num_background == 1
    for name in ("occupancy", "free"):
        torch.testing.assert_close(per_ray[name], raw[name] / 41)
    torch.testing.assert_close(ray_nll(logits, obs, lambda_free=2.0), raw["occupancy"] + 2.0 * raw["free"])
    torch.testing.assert_close(ray_nll(logits, obs, terms="occupancy"), raw["occupancy"])
    torch.testing.assert_close(ray_nll(logits, obs, lambda_free=0.5, terms="free"), 0.5 * raw["free"])
    with pytest.raises(ValueError, match="sum, mean, per_ray"):
        ray_nll(logits, obs, reduction="avg")
    with pytest.raises(ValueError, match="both, occupancy, free"):
        ray_nll(logits, obs, terms="surface")


def test_resolution_and_shape_mismatch_raise() -> None:
    obs = RayObservations.from_points(*random_rays(5, 9), 8)
    with pytest.raises(ValueError, match=r"\(4, 4, 4\).*8"):
        ray_nll(torch.zeros(1, 4, 4, 4), obs)
    with pytest.raises(ValueError, match="B, R, R, R"):
        ray_nll(torch.zeros(1, 1, 8, 8, 8), obs)
    with pytest.raises(ValueError, match="B=2.*B=3"):
        ray_nll(torch.zeros(3, 8, 8, 8), [obs, obs])
    with pytest.raises(ValueError, match="resolutions"):
        obs.merge(RayObservations.from_points(*random_rays(5, 9), 4))


def test_batched_matches_separate_calls() -> None:
    obs_list = [RayObservations.from_points(*random_rays(30 + 10 * b, 10 + b), 8) for b in range(3)]
    logits = torch.randn(3, 8, 8, 8, dtype=torch.float64)
    batched = BatchedRayObservations.from_list(obs_list)
    assert batched.batch_size == 3
    for reduction in ("sum", "mean", "per_ray"):
        separate = torch.cat([ray_nll(logits[b:b + 1], o, lambda_free=0.5, reduction=reduction)
                              for b, o in enumerate(obs_list)])
        torch.testing.assert_close(ray_nll(logits, batched, lambda_free=0.5, reduction=reduction), separate)
        torch.testing.assert_close(ray_nll(logits, obs_list, lambda_free=0.5, reduction=reduction), separate)
    shared = ray_nll(logits, obs_list[0])
    torch.testing.assert_close(shared, ray_nll(logits, [obs_list[0]] * 3))


def test_dense_counts_give_the_gather_path_values_and_gradients() -> None:
    """The dense energy (closed-form backward) against the gather over active voxels."""
    obs_list = [RayObservations.from_points(*random_rays(60, 20 + b), 8) for b in range(3)]
    dense = BatchedRayObservations.from_list(obs_list)
    assert dense.dense_free is not None and dense.batch_index is None, "auto keeps only the dense layout here"
    hit_rows = [int((o.active_hits > 0).sum()) for o in obs_list]
    assert dense.hit_voxel.shape == (3, max(hit_rows)), "hits are padded lists, one row per element"
    gather = BatchedRayObservations.from_list(obs_list, layout="sparse")
    assert gather.dense_free is None and gather.batch_index is not None
    for dtype, tol in ((torch.float64, 1e-12), (torch.float32, 1e-5)):
        logits = (6 * torch.randn(3, 8, 8, 8, generator=torch.Generator().manual_seed(3))).to(dtype)
        weights = torch.tensor([0.3, 1.0, 2.5], dtype=dtype)
        results = []
        for obs in (dense, gather):
            x = logits.clone().requires_grad_(True)
            terms = ray_nll_terms(x, obs, "per_ray")
            (grad,) = torch.autograd.grad((weights * (terms["occupancy"] + 0.7 * terms["free"])).sum(), x)
            results.append((terms["occupancy"], terms["free"], grad))
        for a, b in zip(*results):
            torch.testing.assert_close(a, b, rtol=tol, atol=tol)
    x = torch.randn(3, 8, 8, 8, dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(lambda v: ray_nll(v, dense, 0.7, "mean"), (x,))


def test_extreme_logits_are_finite() -> None:
    obs = RayObservations.from_points(*random_rays(50, 11), 8)
    signs = torch.where(torch.rand(2, 8, 8, 8, generator=torch.Generator().manual_seed(1)) > 0.5, 1.0, -1.0)
    for dtype in (torch.float32, torch.float64):
        logits = (1e4 * signs).to(dtype).requires_grad_(True)
        for reduction in ("sum", "mean", "per_ray"):
            value = ray_nll(logits, obs, reduction=reduction)
            (grad,) = torch.autograd.grad(value.sum(), logits)
            assert torch.isfinite(value).all() and torch.isfinite(grad).all()
            assert (value > 0).all()


def test_merge_concat_and_to() -> None:
    a = RayObservations.from_points(*random_rays(20, 12), 8)
    b = RayObservations.from_points(*random_rays(30, 13), 8)
    merged = a.merge(b)
    torch.testing.assert_close(merged.hit_counts, a.hit_counts + b.hit_counts)
    torch.testing.assert_close(merged.free_counts, a.free_counts + b.free_counts)
    assert merged.num_rays == 50
    both = zip(random_rays(20, 12), random_rays(30, 13))
    joint = RayObservations.from_points(*[np.concatenate(x) for x in both], 8)
    torch.testing.assert_close(RayObservations.concat([a, b]).free_counts, joint.free_counts)
    moved = merged.to("cpu")
    torch.testing.assert_close(moved.active_index, merged.active_index)
    assert moved.resolution == 8 and moved.num_rays == 50


def test_batched_layout_follows_the_active_fraction() -> None:
    """Few active voxels of a large grid stay sparse (no dense grid is built), many go dense;
    an unknown layout is refused."""
    few = [RayObservations.from_points(*random_rays(3, 40 + b), 32) for b in range(2)]
    sparse = BatchedRayObservations.from_list(few)
    assert sparse.dense_free is None and sparse.voxel_index.numel() == sum(o.active_index.numel() for o in few)
    forced = BatchedRayObservations.from_list(few, layout="dense")
    assert forced.dense_free.shape == (2, 32 ** 3) and forced.hits is None
    logits = torch.randn(2, 32, 32, 32, generator=torch.Generator().manual_seed(5))
    torch.testing.assert_close(ray_nll(logits, sparse, 0.5, "per_ray"), ray_nll(logits, forced, 0.5, "per_ray"))
    with pytest.raises(ValueError, match="unknown layout"):
        BatchedRayObservations.from_list(few, layout="packed")

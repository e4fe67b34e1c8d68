"""Hidden-cavity filling: analytic cases, a brute-force reference for the enclosure count, and
the decode stage's declaration."""
from __future__ import annotations

import itertools

import numpy as np
import pytest

from stages.guidance import hidden
from stages.guidance.hidden import (closed_voids, enclosing_directions, fill_hidden, hidden_cavities, seen_free,
                                    viewpoints)
from stages.guidance.likelihoods import Rays
from tests.conftest import compose_config

R = 16


def _centres(idx: np.ndarray) -> np.ndarray:
    return (idx + 0.5) / R - 0.5


def _hollow_box(lo: int = 3, hi: int = 13, wall: int = 2) -> tuple[np.ndarray, np.ndarray]:
    """Logits of a closed box shell (occupied +5) around a free interior (-5), and the interior mask."""
    occupied = np.zeros((R,) * 3, bool)
    occupied[lo:hi, lo:hi, lo:hi] = True
    interior = np.zeros_like(occupied)
    interior[lo + wall:hi - wall, lo + wall:hi - wall, lo + wall:hi - wall] = True
    occupied &= ~interior
    return np.where(occupied, 5.0, -5.0).astype(np.float32), interior


def _rays_to_box(origins: list[np.ndarray], lo: int = 3, hi: int = 13) -> Rays:
    """Rays from each origin to every voxel centre of the box's faces that the origin sees
    (points on the face towards it), like a depth camera would observe the outer surface."""
    starts, ends = [], []
    face_points = [np.array(p) for p in itertools.product(range(lo, hi), repeat=3)
                   if min(p) == lo or max(p) == hi - 1]
    centres = _centres(np.stack(face_points).astype(float))
    box_lo, box_hi = _centres(np.array([lo] * 3, float)) - 0.5 / R, _centres(np.array([hi - 1] * 3, float)) + 0.5 / R
    for origin in origins:
        for point in centres:
            # keep the point only if it lies on a face whose outward side faces the origin
            sees = any((point[a] <= box_lo[a] + 1e-9 + 1 / R and origin[a] < box_lo[a]) or
                       (point[a] >= box_hi[a] - 1e-9 - 1 / R and origin[a] > box_hi[a]) for a in range(3))
            if sees:
                starts.append(origin)
                ends.append(point)
    return Rays.make(np.stack(starts), np.stack(ends))


AROUND = [np.array(o, float) for o in ([2, 0, 0], [-2, 0, 0], [0, 2, 0], [0, -2, 0], [0, 0, 2])]


def test_a_closed_cavity_seen_from_around_is_filled_and_nothing_seen_is_touched():
    logits, interior = _hollow_box()
    rays = _rays_to_box(AROUND)
    filled, count = fill_hidden(logits, rays, 0.0, depth=2.0, enclosure=5, min_views=3)
    seen = seen_free(rays, R)
    assert count == interior.sum() and (filled[interior] > 0).all()
    assert not (seen & (filled > 0) & (logits <= 0)).any()
    assert np.array_equal(filled[~interior], logits[~interior])


def test_one_view_fills_nothing():
    logits, _ = _hollow_box()
    filled, count = fill_hidden(logits, _rays_to_box(AROUND[:1]), 0.0, 2.0, 5, min_views=3)
    assert count == 0 and np.array_equal(filled, logits)


def test_one_view_fills_a_closed_void_when_asked_and_nothing_it_saw():
    logits, interior = _hollow_box()
    rays = _rays_to_box(AROUND[:1])
    filled, count = fill_hidden(logits, rays, 0.0, 2.0, 5, min_views=3, closed=True)
    assert count == interior.sum() and (filled[interior] > 0).all()
    assert np.array_equal(filled[~interior], logits[~interior])
    assert fill_hidden(logits, rays, 0.0, 0.0, 5, min_views=3, closed=True)[1] == interior.sum(), "depth 0 keeps it"
    seen = np.zeros_like(interior)
    seen[8, 8, 8] = True                    # a voxel of the void some ray crossed (voxelisation slop)
    assert closed_voids(logits, seen, 0.0).sum() == interior.sum() - 1


def test_a_void_open_to_the_boundary_is_not_closed():
    """A compartment with an opening (a shelf's, a mug's inside) reaches the boundary through it,
    however the rest of the free space was seen; so does the outside."""
    logits, interior = _hollow_box()
    logits[7:9, 7:9, 11:] = -5.0            # a chimney from the void through the top wall
    assert not closed_voids(logits, np.zeros_like(interior), 0.0).any()
    assert not closed_voids(np.full((R,) * 3, -5.0, np.float32), np.zeros_like(interior), 0.0).any()


def test_closed_voids_match_a_flood_fill_from_the_boundary():
    rng = np.random.default_rng(0)
    logits = np.where(rng.random((8, 8, 8)) < 0.55, 5.0, -5.0).astype(np.float32)
    free = logits <= 0
    reached = np.zeros_like(free)
    todo = [p for p in itertools.product(range(8), repeat=3) if free[p] and (min(p) == 0 or max(p) == 7)]
    for p in todo:
        reached[p] = True
    while todo:
        p = todo.pop()
        for axis, step in itertools.product(range(3), (1, -1)):
            q = list(p)
            q[axis] += step
            q = tuple(q)
            if 0 <= q[axis] < 8 and free[q] and not reached[q]:
                reached[q] = True
                todo.append(q)
    expected = free & ~reached
    assert expected.any() and np.array_equal(closed_voids(logits, np.zeros_like(free), 0.0), expected)


def test_depth_zero_is_off_and_a_bad_enclosure_is_refused():
    logits, _ = _hollow_box()
    rays = _rays_to_box(AROUND)
    assert fill_hidden(logits, rays, 0.0, 0.0, 5, 3)[1] == 0
    with pytest.raises(ValueError, match="enclosure"):
        fill_hidden(logits, rays, 0.0, 2.0, 7, 3)


def test_an_open_pocket_is_kept():
    """A slab over unseen free space that is open sideways (a chair's seat): bounded only from above."""
    occupied = np.zeros((R,) * 3, bool)
    occupied[2:14, 2:14, 10:12] = True
    seen = np.ones_like(occupied)
    seen[2:14, 2:14, 2:10] = False          # the space under the slab: no ray saw it
    seen &= ~occupied
    logits = np.where(occupied, 5.0, -5.0).astype(np.float32)
    assert not hidden_cavities(logits, seen, 0.0, depth=2.0, enclosure=5).any()
    assert hidden_cavities(logits, seen, 0.0, depth=2.0, enclosure=1).any()


def test_unseen_space_open_to_the_grid_boundary_is_kept():
    logits, interior = _hollow_box()
    logits[8:, 7:9, 7:9] = -5.0             # a tunnel from the cavity to the boundary
    seen = np.zeros_like(interior)
    assert not hidden_cavities(logits, seen, 0.0, depth=0.5, enclosure=0).any()


def _enclosure_brute_force(occupied: np.ndarray, seen: np.ndarray) -> np.ndarray:
    out = np.zeros(occupied.shape, int)
    n = occupied.shape[0]
    for i, j, k in itertools.product(range(n), repeat=3):
        for axis, step in itertools.product(range(3), (1, -1)):
            p = [i, j, k]
            while True:
                p[axis] += step
                if not 0 <= p[axis] < n:
                    break
                if occupied[tuple(p)]:
                    out[i, j, k] += 1
                    break
                if seen[tuple(p)]:
                    break
    return out


def test_enclosure_count_matches_plain_loops():
    rng = np.random.default_rng(0)
    occupied = rng.random((7, 7, 7)) < 0.25
    seen = (rng.random((7, 7, 7)) < 0.25) & ~occupied
    assert np.array_equal(enclosing_directions(occupied, seen), _enclosure_brute_force(occupied, seen))


def test_viewpoints_counts_distinct_origins():
    rays = Rays.make(np.array([[1.0, 0, 0], [1.0, 0, 0], [0, 1.0, 0]]), np.zeros((3, 3)),
                     np.array([[0, 0, 1.0]]), np.array([[0, 0, -1.0]]))
    assert viewpoints(rays) == 3


def test_viewpoints_equals_the_distinct_rows_in_any_order():
    rng = np.random.default_rng(0)
    centres = rng.normal(size=(4, 3))
    origins = np.concatenate([np.tile(centres[i], (n, 1)) for i, n in zip([2, 0, 2, 3, 1, 0], [5, 3, 1, 4, 2, 6])])
    for order in (origins, origins[rng.permutation(len(origins))]):
        rays = Rays.make(order, rng.normal(size=order.shape) * 0.1)
        assert viewpoints(rays) == len(np.unique(order, axis=0)) == 4


def test_seen_free_is_kept_per_ray_set_and_returned_as_a_copy(monkeypatch):
    monkeypatch.setattr(hidden, "_SEEN_FREE", type(hidden._SEEN_FREE)())
    traversals, real = [], hidden.traverse_segments
    monkeypatch.setattr(hidden, "traverse_segments", lambda *args: traversals.append(1) or real(*args))

    def rays(z: float) -> Rays:
        return Rays.make(np.array([[0.0, 0.0, 2.0]]), np.array([[0.01, 0.01, z]]),
                         np.array([[0.0, 2.0, 0.0]]), np.array([[0.0, -1.0, 0.0]]))

    first = seen_free(rays(0.01), R)
    expected = first.copy()
    first[:] = False
    assert np.array_equal(seen_free(rays(0.01), R), expected) and expected.any() and len(traversals) == 1
    seen_free(rays(0.02), R)
    assert len(traversals) == 2


def test_seen_free_keeps_a_bounded_number_of_grids(monkeypatch):
    monkeypatch.setattr(hidden, "SEEN_FREE_KEPT", 2)
    monkeypatch.setattr(hidden, "_SEEN_FREE", type(hidden._SEEN_FREE)())
    for z in (0.01, 0.02, 0.03):
        seen_free(Rays.make(np.array([[0.0, 0.0, 2.0]]), np.array([[0.01, 0.01, z]])), R)
    assert len(hidden._SEEN_FREE) == 2


def test_seen_free_excludes_the_surface_voxel():
    rays = Rays.make(np.array([[0.0, 0.0, 2.0]]), np.array([[0.01, 0.01, 0.01]]))
    seen = seen_free(rays, R)
    ijk = tuple(int(v) for v in np.floor((np.array([0.01, 0.01, 0.01]) + 0.5) * R))
    assert not seen[ijk] and seen[ijk[0], ijk[1], ijk[2] + 1] and seen[ijk[0], ijk[1], R - 1]


def test_decode_fills_only_for_guided_methods_and_sweeps_reuse_samples():
    from pipeline.executor import declaration as stage_of
    from stages import decode, sample

    guided = compose_config(["method=ours"])
    assert set(decode.FILL_READS) <= set(stage_of(decode, guided).reads)
    assert decode.FILL_FILE in stage_of(decode, guided).writes
    for method in ("prior", "mv", "spacecontrol", "matching_cond"):
        cfg = compose_config([f"method={method}"])
        assert not decode.fills_hidden(cfg) and not set(decode.FILL_READS) & set(stage_of(decode, cfg).reads)
    assert not decode.fills_hidden(compose_config(["guidance.fill_hidden=0"]))
    closed = compose_config(["guidance.fill_hidden=0", "guidance.fill_closed=true"])
    assert decode.fills_hidden(closed) and "guidance.fill_closed" in stage_of(decode, closed).reads
    assert "guidance.fill_closed" not in stage_of(decode, guided).reads, "entries decoded before the key keep theirs"
    for method in ("ours", "tto"):
        reads = stage_of(sample, compose_config([f"method={method}"])).reads
        assert "guidance.lambda_g" in reads and not any(key.startswith("guidance.fill") for key in reads)

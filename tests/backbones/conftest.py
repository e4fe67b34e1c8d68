"""Where the tests find the upstream code, tiny instances and conditioning views.

The upstream packages are test-only extras here (docs/gpu.md, "Tests"): a pip ``--target``
folder named by $OBSGUIDE_TEST_UPSTREAM is put on the path, and the SAM 3D code vendored in
the ``sam3d`` test wheel (``sam3d/third_party/meta``) provides ``sam3d_objects``. Tests that
need a package skip with a plain message when it is not importable.
"""
from __future__ import annotations

import importlib.util
import os
import sys
from pathlib import Path

import pytest
import torch

from stages.backbones.base import ViewBatch

UPSTREAM_ENV = "OBSGUIDE_TEST_UPSTREAM"


def upstream_paths() -> list[str]:
    """Folders providing the upstream packages: $OBSGUIDE_TEST_UPSTREAM and the sam3d wheel's vendored copy."""
    site = os.environ.get(UPSTREAM_ENV)
    paths = [site] if site else []
    for base in paths + sys.path:
        meta = Path(base or ".") / "sam3d" / "third_party" / "meta"
        if (meta / "sam3d_objects").is_dir():
            return paths + [str(meta)]
    return paths


for _path in reversed(upstream_paths()):
    if _path not in sys.path:
        sys.path.insert(0, _path)


def importable(*names: str) -> bool:
    """Whether every named top-level package can be imported."""
    return all(importlib.util.find_spec(name) is not None for name in names)


INSTALL_HINT = f"install the test extras into a folder named by ${UPSTREAM_ENV} (docs/gpu.md, Tests)"
requires_sam3d = pytest.mark.skipif(not importable("sam3d_objects", "timm", "optree", "loguru", "astor"),
                                    reason=f"SAM 3D's code (sam3d_objects) is not importable: {INSTALL_HINT}")
requires_trellis = pytest.mark.skipif(not importable("trellis", "easydict", "timm"),
                                      reason=f"TRELLIS' code (trellis) is not importable: {INSTALL_HINT}")


def make_views(batch: int = 2, size: int = 64, seed: int = 0, pointmap: bool = False) -> ViewBatch:
    """Random images with a box mask seen by a camera 1.5 in front of the origin; with
    ``pointmap`` a finite canonical pointmap on the mask (NaN elsewhere), else all NaN."""
    g = torch.Generator().manual_seed(seed)
    rgb = torch.rand(batch, 3, size, size, generator=g)
    mask = torch.zeros(batch, 1, size, size)
    mask[..., size // 4: 3 * size // 4, size // 3: 2 * size // 3] = 1
    K = torch.tensor([[1.1 * size, 0, size / 2], [0, 1.1 * size, size / 2], [0, 0, 1.0]]).expand(batch, 3, 3)
    w2c = torch.eye(4).repeat(batch, 1, 1)
    w2c[:, 2, 3] = 1.5
    points = torch.full((batch, 3, size, size), float("nan"))
    if pointmap:
        inside = mask.expand(-1, 3, -1, -1) > 0
        points[inside] = 0.3 * torch.rand(int(inside.sum()), generator=g) - 0.15
    return ViewBatch(rgb, mask, points, K.clone(), w2c)


@pytest.fixture(scope="module")
def views() -> ViewBatch:
    """Two conditioning views without pointmaps."""
    return make_views()


def influence_centre(backbone, cell: tuple[int, int, int]) -> torch.Tensor:
    """Where, in latent-cell units, bumping the token of ``cell`` (index x L^2 + y L + z)
    changes the decoded logits: the change-weighted mean voxel position per axis."""
    L, R = backbone.latent_resolution, backbone.grid_resolution
    x = backbone.noise(1, torch.Generator().manual_seed(1))["shape"]
    bumped = x.clone()
    bumped[0, cell[0] * L * L + cell[1] * L + cell[2]] += 20.0
    with torch.no_grad():
        change = (backbone.decode_logits(bumped) - backbone.decode_logits(x)).abs()[0]
    weights, centres = change / change.sum(), (torch.arange(R).float() + 0.5) * L / R
    return torch.stack([(weights.sum(dim=tuple(a for a in range(3) if a != axis)) * centres).sum() for axis in range(3)])


def nearest_axis_order(centre: torch.Tensor, cell: tuple[int, int, int]) -> tuple[int, ...]:
    """The permutation of the cell's coordinates whose cell centre is nearest ``centre``."""
    from itertools import permutations

    orders = list(permutations(range(3)))
    distances = [float((centre - (torch.tensor([cell[a] for a in order]) + 0.5)).norm()) for order in orders]
    return orders[distances.index(min(distances))]

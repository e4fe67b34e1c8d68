"""`observations=files`: the user's own rays drive guidance, are validated before work, and
enter the cache key through their content."""
from __future__ import annotations

import json

import numpy as np
import pytest
import torch
from hydra.utils import instantiate

from pipeline.experiment import Experiment
from tests.conftest import compose_config, observed_inputs


def _cfg(tmp_path, files: bool, *extra: str):
    """Debug config; no background rays (a user's file holds only the rays that hit something)."""
    overrides = ["debug=default", f"paths.outputs={tmp_path}", "tracking.enabled=false", "sampler.steps=3",
                 "guidance.background_rays=false"]
    if files:
        overrides += ["observations=files", f"observations.root={tmp_path / 'obs'}"]
    return compose_config(overrides + list(extra))


def _write_rendered_rays_as_files(tmp_path) -> list:
    """Save every debug object's rendered rays as a user file (plus 5 NaN rays); return the inputs."""
    experiment, inputs = observed_inputs(_cfg(tmp_path, files=False))
    (tmp_path / "obs").mkdir()
    for spec, inp in zip(experiment.objects, inputs):
        points = np.concatenate([inp.rays.points, np.full((5, 3), np.nan)])
        origins = np.concatenate([inp.rays.origins, inp.rays.origins[:5]])
        np.savez(tmp_path / "obs" / f"{spec.object_id}.npz", points=points, origins=origins)
    return inputs


def _guided(cfg, inputs) -> torch.Tensor:
    experiment = Experiment(cfg, progress=False)
    latents, _ = instantiate(cfg.method).sample(experiment.context.backbone, inputs, cfg, progress=False)
    return latents


def test_files_with_the_rendered_rays_give_the_rendered_sample(tmp_path):
    rendered = _write_rendered_rays_as_files(tmp_path)
    cfg = _cfg(tmp_path, files=True)
    _, from_files = observed_inputs(cfg)
    assert all(i.rays.dropped_nonfinite == 5 for i in from_files)
    assert torch.equal(_guided(_cfg(tmp_path, files=False), rendered), _guided(cfg, from_files))


def test_the_files_content_enters_the_sampling_key_only(tmp_path):
    _write_rendered_rays_as_files(tmp_path)

    def keys() -> tuple[str, str]:
        runs = Experiment(_cfg(tmp_path, files=True), progress=False).executor.resolve()
        return str(runs["sample"].key), str(runs["sample_prior"].key)

    before, prior_before = keys()
    first = sorted((tmp_path / "obs").glob("*.npz"))[0]
    with np.load(first) as data:
        points, origins = data["points"].copy(), data["origins"]
    points[0] += 0.01
    np.savez(first, points=points, origins=origins)
    after, prior_after = keys()
    assert before != after and prior_before == prior_after


def test_missing_or_unusable_files_fail_before_work_naming_the_culprit(tmp_path):
    with pytest.raises(FileNotFoundError, match="not a folder"):
        Experiment(_cfg(tmp_path, files=True), progress=False)
    (tmp_path / "obs").mkdir()
    with pytest.raises(FileNotFoundError, match="no observation file for object"):
        Experiment(_cfg(tmp_path, files=True), progress=False)
    experiment = Experiment(_cfg(tmp_path, files=False), progress=False)
    for spec in experiment.objects:
        np.savez(tmp_path / "obs" / f"{spec.object_id}.npz", points=np.full((10, 3), 3.0), origin=np.zeros(3))
    with pytest.raises(ValueError, match="none of its 10 points lies inside"):
        observed_inputs(_cfg(tmp_path, files=True))


def _moved_mesh_folder(root, scale: float = 0.37) -> None:
    """Two meshes in frames of their own: a glTF file (y up) and an OBJ (z up), each scaled and
    moved away from the origin, as a scan registered to its mesh would be."""
    import trimesh

    for name, suffix, centre in (("ball", ".glb", [3.0, -1.0, 0.5]), ("box", ".obj", [-2.0, 0.5, 1.0])):
        mesh = trimesh.creation.icosphere(subdivisions=2) if name == "ball" else trimesh.creation.box([1.0, 0.6, 0.3])
        mesh.apply_scale(scale)
        mesh.apply_translation(centre)
        (root / name).mkdir(parents=True, exist_ok=True)
        mesh.export(root / name / f"{name}{suffix}")


def _mesh_cfg(tmp_path, obs: str, *extra: str):
    return _cfg(tmp_path, False, "dataset=mesh_folder", f"dataset.root={tmp_path / 'meshes'}", "observations=files",
                f"observations.root={tmp_path / obs}", *extra)


def test_files_in_the_mesh_files_frame_are_moved_into_the_canonical_frame(tmp_path):
    """observations.frame=mesh: the rays of a file in its mesh file's own frame (units, axes and
    offset) become the rays the same file would hold in the canonical frame, so the sample is the
    same; the similarities are recorded in the config and enter the key through the digest."""
    _moved_mesh_folder(tmp_path / "meshes")
    experiment, rendered = observed_inputs(_cfg(tmp_path, False, "dataset=mesh_folder",
                                                f"dataset.root={tmp_path / 'meshes'}"))
    for folder in ("canonical", "mesh"):
        (tmp_path / folder).mkdir()
    for spec, inp in zip(experiment.objects, rendered):
        back = np.linalg.inv(spec.to_canonical())
        np.savez(tmp_path / "canonical" / f"{spec.object_id}.npz", points=inp.rays.points, origins=inp.rays.origins)
        np.savez(tmp_path / "mesh" / f"{spec.object_id}.npz", points=inp.rays.points @ back[:3, :3].T + back[:3, 3],
                 origins=inp.rays.origins @ back[:3, :3].T + back[:3, 3])
    canonical_cfg, mesh_cfg = _mesh_cfg(tmp_path, "canonical"), _mesh_cfg(tmp_path, "mesh", "observations.frame=mesh")
    _, from_canonical = observed_inputs(canonical_cfg)
    _, from_mesh = observed_inputs(mesh_cfg)
    for a, b in zip(from_canonical, from_mesh):
        np.testing.assert_allclose(b.rays.points, a.rays.points, atol=1e-12)
        np.testing.assert_allclose(b.rays.origins, a.rays.origins, atol=1e-12)
    assert set(mesh_cfg.observations.to_canonical) == {"ball", "box"} and canonical_cfg.observations.to_canonical is None
    with pytest.raises(ValueError, match="none of its .* points lies inside .* needs observations.frame=mesh"):
        Experiment(_mesh_cfg(tmp_path, "mesh"), progress=False)
    with pytest.raises(ValueError, match=r"moved from its mesh file's frame, observations.frame=mesh: are its units"):
        Experiment(_mesh_cfg(tmp_path, "canonical", "observations.frame=mesh"), progress=False)

    def sample_key() -> str:
        return str(Experiment(_mesh_cfg(tmp_path, "mesh", "observations.frame=mesh"), progress=False)
                   .executor.resolve()["sample"].key)

    before = sample_key()
    _moved_mesh_folder(tmp_path / "meshes", scale=0.5)
    assert sample_key() != before   # the same files, another mesh: another similarity


def test_a_depth_view_in_the_mesh_files_frame_is_moved_with_its_camera(tmp_path):
    """A JSON depth view (metric depth in the mesh file's units, a rigid pose in its frame) is
    back-projected there and then moved: the points land where the similarity puts them."""
    from stages.observations import load_user_observation

    depth = np.full((16, 16), 2.0)
    np.save(tmp_path / "d.npy", depth)
    pose = np.eye(4)
    pose[:3, 3] = [10.0, 0.0, -2.0]
    (tmp_path / "obj.json").write_text(json.dumps({"views": [{"depth": "d.npy", "K": [[20, 0, 8], [0, 20, 8], [0, 0, 1]],
                                                              "cam_to_world": pose.tolist()}]}))
    similarity = np.diag([0.25, 0.25, 0.25, 1.0])
    similarity[:3, 3] = [-2.5, 0.0, 0.0]
    rays = load_user_observation(tmp_path / "obj.json", similarity)
    np.testing.assert_allclose(rays.origins, np.tile([0.0, 0.0, -0.5], (256, 1)), atol=1e-12)
    np.testing.assert_allclose(rays.points[:, 2], 0.0, atol=1e-12)
    assert np.abs(rays.points[:, :2]).max() <= 0.25 * 2.0 * 8 / 20 + 1e-12


@pytest.mark.parametrize("overrides, match", [
    (["observations.frame=mesh"], "observations.frame=mesh: dataset synthetic30's objects are not read from mesh files"),
    (["observations.frame=camera"], r"observations.frame='camera': must be one of \('canonical', 'mesh'\)"),
])
def test_a_frame_the_dataset_or_the_reader_cannot_give_is_refused(tmp_path, overrides, match):
    (tmp_path / "obs").mkdir()
    with pytest.raises(ValueError, match=match):
        Experiment(_cfg(tmp_path, True, *overrides), progress=False)

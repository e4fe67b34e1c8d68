"""Benchmark data, loaders and simulated observations."""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import trimesh
from scipy.spatial import cKDTree

from stages.datasets.loaders import MeshFolder, Synthetic30, gso30, mesh_folder, synthetic30
from stages.datasets.meshing import UP_AXES, MeshError, file_up, occupancy_grid, to_z_up, voxel_centers
from stages.datasets.synthetic import object_seed, synthetic_object
from stages.observations import clean, from_views, load_user_observation
from stages.render_observations import candidate_cameras, object_rng, select_views
from stages.rendering.cameras import check_rigid, orbit_camera
from stages.rendering.render import closed_outward, render_depth, render_depths, render_mesh, render_mesh_views
from tests.conftest import compose_config


def test_synthetic_objects_are_deterministic_and_canonical():
    _, a = synthetic_object("eval", 3, resolution=40)
    _, b = synthetic_object("eval", 3, resolution=40)
    assert np.array_equal(a.vertices, b.vertices)
    lo, hi = a.bounds
    assert np.all(lo >= -0.5) and np.all(hi <= 0.5)
    assert np.isclose((hi - lo).max(), 0.9)


def test_a_grid_too_coarse_for_a_thin_part_says_which_key_to_raise():
    with pytest.raises(ValueError, match=r"grid of 8 cells .*\(raise dataset\.mesh_resolution\)"):
        synthetic_object("eval", 10, resolution=8)


def test_training_and_evaluation_seeds_never_overlap():
    eval_seeds = {object_seed("eval", i) for i in range(30)}
    train_seeds = {object_seed("train", i) for i in range(100_000)}
    assert not eval_seeds & train_seeds


def test_views_rendered_in_one_request_equal_single_frames():
    _, mesh = synthetic_object("eval", 1, resolution=40)
    cams = [orbit_camera(az, 20, 1.6, 96, 80 + 16 * (az == 200), 105.0) for az in (0, 90, 200)]
    batched, depths = render_mesh_views(mesh, cams), render_depths(mesh, cams)
    for cam, frame, depth in zip(cams, batched, depths):
        single = render_mesh(mesh, cam)
        assert np.array_equal(frame.rgb, single.rgb) and np.array_equal(frame.depth, single.depth)
        assert frame.rgb.shape[:2] == (cam.height, cam.width) and np.array_equal(depth, render_depth(mesh, cam))
    assert render_mesh_views(mesh, []) == [] and render_depths(mesh, []) == []


def test_backprojected_depth_lies_on_the_surface():
    _, mesh = synthetic_object("eval", 0, resolution=48)
    cams = [orbit_camera(az, 30, 1.6, 128, 128, 140.0) for az in (0, 120)]
    depths = np.stack([render_mesh(mesh, c).depth for c in cams])
    rays = from_views(depths, cams, [0, 1])
    surface, _ = trimesh.sample.sample_surface(mesh, 200_000, seed=0)
    dist, _ = cKDTree(surface).query(rays.points)
    assert len(rays) > 1000
    assert np.mean(dist) < 4e-3
    assert np.allclose(rays.origins[0], cams[0].center)
    seg = rays.points[::25] - rays.origins[::25]
    length = np.linalg.norm(seg, axis=1)
    loc, idx, _ = mesh.ray.intersects_location(rays.origins[::25], seg / length[:, None], multiple_hits=False)
    first = np.linalg.norm(loc - rays.origins[::25][idx], axis=1)
    assert np.median(np.abs(length[idx] - first)) < 5e-3, "depth must be of the nearest surface"


def test_meshes_face_outwards_and_inverted_meshes_render_the_same():
    _, mesh = synthetic_object("eval", 2, resolution=40)
    assert mesh.volume > 0
    cam = orbit_camera(30, 30, 1.6, 96, 96, 105.0)
    flipped = mesh.copy()
    flipped.invert()
    outside, inverted = render_mesh(mesh, cam), render_mesh(flipped, cam)
    assert np.allclose(outside.depth, inverted.depth, atol=1e-4)
    assert np.array_equal(outside.rgb, inverted.rgb), "a mesh wound inwards must be lit as the same mesh wound outwards"


def test_a_face_seen_from_behind_is_lit_as_seen_from_the_front():
    closed = trimesh.creation.box((0.6, 0.6, 0.3))
    lidless = closed.copy()
    lidless.update_faces(closed.face_normals[:, 2] < 0.5)
    assert closed_outward(closed) is not None and closed_outward(lidless) is None
    top = orbit_camera(0, 89.9, 1.6, 96, 96, 105.0)
    centre = (slice(44, 52), slice(44, 52))
    lid, floor = render_mesh(closed, top), render_mesh(lidless, top)
    assert np.all(floor.depth[centre] > lid.depth[centre] + 0.25), "the lidless box is seen down to its floor"
    assert np.array_equal(floor.rgb[centre], lid.rgb[centre]), "its floor, seen from behind, is lit as the lid is"
    patchy = closed.copy()
    patchy.faces[::2] = patchy.faces[::2, ::-1]
    assert closed_outward(patchy) is None
    assert np.array_equal(render_mesh(patchy, top).rgb[centre], lid.rgb[centre])


def test_view_levels_are_nested_and_seeded():
    cfg = compose_config([])
    rng = object_rng(0, "obj", "views")
    views = select_views(candidate_cameras(cfg, rng), 5, rng)
    rng2 = object_rng(0, "obj", "views")
    views2 = select_views(candidate_cameras(cfg, rng2), 5, rng2)
    assert all(np.allclose(a.cam_to_world, b.cam_to_world) for a, b in zip(views, views2))
    other = object_rng(1, "obj", "views")
    assert not np.allclose(select_views(candidate_cameras(cfg, other), 5, other)[0].cam_to_world, views[0].cam_to_world)
    for cam in views:
        check_rigid(cam.cam_to_world)


def test_occupancy_grid_of_a_box_is_solid():
    box = trimesh.creation.box((0.5, 0.5, 0.5))
    grid = occupancy_grid(box, 16)
    inside = np.all(np.abs(voxel_centers(16)) < 0.25, axis=-1)
    assert grid[inside].all()
    assert grid.sum() <= inside.sum() * 1.6


def _write(folder, name, mesh):
    folder.mkdir(parents=True)
    mesh.export(folder / name)


def test_mesh_folder_loads_and_normalises(tmp_path):
    _write(tmp_path / "a", "m.obj", trimesh.creation.box((2.0, 1.0, 1.0)))
    _write(tmp_path / "b", "m.ply", trimesh.creation.icosphere(radius=3.0))
    specs = mesh_folder(tmp_path)
    assert [s.object_id for s in specs] == ["a", "b"]
    mesh = specs[0].load()
    assert np.isclose((mesh.bounds[1] - mesh.bounds[0]).max(), 0.9)


def test_bad_folders_and_meshes_fail_naming_the_culprit(tmp_path):
    with pytest.raises(MeshError, match="not found"):
        mesh_folder(tmp_path / "missing")
    (tmp_path / "empty").mkdir()
    (tmp_path / "empty" / "m.obj").write_text("")
    with pytest.raises(MeshError, match="m.obj"):
        mesh_folder(tmp_path)
    (tmp_path / "empty" / "m.obj").write_text("v 0 0 0\nv 1 0 0\nv 0 1 0\n")
    with pytest.raises(MeshError, match=r"m\.obj holds 3 points and no faces"):
        mesh_folder(tmp_path)
    (tmp_path / "empty" / "m.obj").unlink()
    trimesh.PointCloud(np.random.default_rng(0).uniform(size=(50, 3))).export(tmp_path / "empty" / "m.ply")
    with pytest.raises(MeshError, match=r"m\.ply holds 50 points and no faces"):
        mesh_folder(tmp_path)
    with pytest.raises(MeshError, match="model.obj"):
        gso30(tmp_path)
    with pytest.raises(MeshError, match="dataset.root"):
        MeshFolder(root=None).load()


Z_UP_TO_Y_UP = np.array([[1, 0, 0, 0], [0, 0, 1, 0], [0, -1, 0, 0], [0, 0, 0, 1]], float)
"""(x, y, z) -> (x, z, -y): how Blender's glTF exporter writes a z-up scene."""


@pytest.mark.parametrize("up", UP_AXES[1:])
def test_every_up_axis_is_turned_to_z_by_a_rotation(up):
    sign, axis = (1.0 if up[0] == "+" else -1.0), "xyz".index(up[1])
    tip = np.zeros(3)
    tip[axis] = sign
    box = trimesh.creation.box((0.1, 0.1, 0.1))
    box.vertices = np.vstack([box.vertices, tip])  # an unreferenced vertex marks the up axis
    turned = to_z_up(box, up)
    np.testing.assert_allclose(turned.vertices[-1], [0.0, 0.0, 1.0], atol=1e-12)
    assert turned.volume == pytest.approx(box.volume)  # proper: the faces keep facing outwards


def test_gltf_files_are_read_y_up_and_other_formats_z_up(tmp_path):
    tall = trimesh.creation.box((0.2, 0.4, 1.0))  # tallest along z, as the canonical frame wants
    _write(tmp_path / "gltf", "m.glb", tall.copy().apply_transform(Z_UP_TO_Y_UP))
    _write(tmp_path / "ply", "m.ply", tall)
    assert [file_up(tmp_path / f / n) for f, n in (("gltf", "m.glb"), ("ply", "m.ply"))] == ["+y", "+z"]
    for spec in mesh_folder(tmp_path):
        np.testing.assert_allclose(spec.load().extents, [0.18, 0.36, 0.9], atol=1e-6)
    forced = {s.object_id: s for s in mesh_folder(tmp_path, up="+z")}
    np.testing.assert_allclose(forced["gltf"].load().extents, [0.18, 0.9, 0.36], atol=1e-6)
    assert forced["gltf"].fingerprint != mesh_folder(tmp_path)[0].fingerprint


def test_an_unknown_up_axis_is_refused_naming_the_key(tmp_path):
    _write(tmp_path / "a", "m.obj", trimesh.creation.box((1.0, 1.0, 1.0)))
    with pytest.raises(ValueError, match=r"dataset\.up='y': must be one of"):
        MeshFolder(root=str(tmp_path), up="y")
    with pytest.raises(ValueError, match=r"dataset\.up='\+y': synthetic30's objects are generated z up"):
        Synthetic30(up="+y")
    assert Synthetic30(up="+z").up == "+z"


def test_source_fingerprint_changes_with_the_file(tmp_path):
    _write(tmp_path / "a", "m.obj", trimesh.creation.box((1.0, 1.0, 1.0)))
    before = mesh_folder(tmp_path)[0].entry
    trimesh.creation.box((1.0, 2.0, 1.0)).export(tmp_path / "a" / "m.obj")
    assert mesh_folder(tmp_path)[0].entry != before


def test_a_gltf_buffer_enters_the_fingerprint(tmp_path):
    from trimesh.exchange.gltf import export_gltf

    folder = tmp_path / "box"
    folder.mkdir()
    for name, data in export_gltf(trimesh.Scene(trimesh.creation.box())).items():
        (folder / name).write_bytes(data)
    before = mesh_folder(tmp_path)[0]
    np.testing.assert_allclose(before.load().extents, [0.9, 0.9, 0.9], atol=1e-6)
    stretched = export_gltf(trimesh.Scene(trimesh.creation.box((1.0, 2.0, 1.0))))
    buffers = sorted(name for name in stretched if name.endswith(".bin"))
    for name in buffers:
        (folder / name).write_bytes(stretched[name])  # the .gltf file itself is unchanged
    after = mesh_folder(tmp_path)[0]
    assert after.entry != before.entry


def test_naming_objects_is_enough_to_select_them():
    from hydra.utils import instantiate

    cfg = compose_config(["dataset.mesh_resolution=16"])
    everything = instantiate(cfg.dataset).load()
    assert len(everything) == 30
    chosen = [everything[25].object_id, everything[3].object_id]
    cfg = compose_config(["dataset.mesh_resolution=16", f"dataset.objects=[{chosen[0]},{chosen[1]}]"])
    assert [s.object_id for s in instantiate(cfg.dataset).load()] == sorted(chosen)


def test_folders_named_by_digits_are_selected_by_number(tmp_path):
    """Hydra reads ``dataset.objects=[1,2]`` as integers; before, no folder matched them."""
    from hydra.utils import instantiate

    for name in ("1", "2", "07"):
        (tmp_path / name).mkdir()
        trimesh.creation.box().export(tmp_path / name / "box.ply")
    cfg = compose_config(["dataset=mesh_folder", f"dataset.root={tmp_path}", "dataset.objects=[2,1]"])
    assert [s.object_id for s in instantiate(cfg.dataset, _convert_="all").load()] == ["1", "2"]
    cfg = compose_config(["dataset=mesh_folder", f"dataset.root={tmp_path}", "dataset.objects=[07]"])
    assert [s.object_id for s in instantiate(cfg.dataset, _convert_="all").load()] == ["07"]


@pytest.mark.parametrize("selection, message", [
    ("[]", r"dataset\.objects=\[\]: selects no object; leave it null"),
    ("00_alarm_clock", r"dataset\.objects='00_alarm_clock': give a list of object names"),
    ("[00_alarm_clock,03_bottle,00_alarm_clock]", r"dataset\.objects: \['00_alarm_clock'\] listed more than once"),
    ("[2.50]", r"dataset\.objects: 2\.5 is not an object name; quote a name"),
    ("[true]", r"dataset\.objects: True is not an object name"),
])
def test_selections_that_name_no_clear_set_of_objects_are_refused(selection, message):
    """Before, an empty list selected every object, a name without brackets was read letter by
    letter ('unknown objects: ['0', '0', ...]') and a repeated name was kept once."""
    from pipeline.validate import validate

    with pytest.raises(ValueError, match=message):
        validate(compose_config(["dataset.mesh_resolution=16", f"dataset.objects={selection}"]))


def test_a_partial_gso_download_serves_a_run_that_selects_what_it_holds(tmp_path):
    """Before, dataset=gso30 needed all 30 folders, whatever dataset.objects or num_objects chose."""
    from hydra.utils import instantiate

    for name in ("alarm", "backpack", "teapot"):
        (tmp_path / name / "meshes").mkdir(parents=True)
        trimesh.creation.box().export(tmp_path / name / "meshes" / "model.obj")
    chosen = compose_config(["dataset=gso30", f"dataset.root={tmp_path}", "dataset.objects=[teapot,alarm]"])
    assert [s.object_id for s in instantiate(chosen.dataset, _convert_="all").load()] == ["alarm", "teapot"]
    first = compose_config(["dataset=gso30", f"dataset.root={tmp_path}", "dataset.num_objects=2"])
    assert [s.object_id for s in instantiate(first.dataset, _convert_="all").load()] == ["alarm", "backpack"]
    for overrides, missing in ((["dataset.num_objects=3"], "bell"), (["dataset.objects=[teapot,toaster]"], "toaster"),
                               ([], "bell")):
        cfg = compose_config(["dataset=gso30", f"dataset.root={tmp_path}", *overrides])
        with pytest.raises(MeshError, match=rf"GSO object '{missing}'"):
            instantiate(cfg.dataset, _convert_="all").load()
    unknown = compose_config(["dataset=gso30", f"dataset.root={tmp_path}", "dataset.objects=[teapot,mug]"])
    with pytest.raises(ValueError, match=r"unknown objects: \['mug'\]"):
        instantiate(unknown.dataset, _convert_="all").load()


def test_synthetic30_bounds():
    assert len(synthetic30(30)) == 30
    with pytest.raises(ValueError, match="num_objects"):
        synthetic30(31)


def test_user_observations_drop_nans_and_reject_empty(tmp_path):
    pts = np.random.default_rng(0).uniform(-0.3, 0.3, (100, 3))
    pts[:7] = np.nan
    np.savez(tmp_path / "obs.npz", points=pts, origin=np.array([0, 0, 2.0]))
    rays = load_user_observation(tmp_path / "obs.npz")
    assert len(rays) == 93 and rays.dropped_nonfinite == 7
    with pytest.raises(ValueError, match="no finite"):
        clean(np.zeros((3, 3)), np.full((3, 3), np.nan))
    with pytest.raises(ValueError, match="no points"):
        clean(np.zeros((0, 3)), np.zeros((0, 3)))


def test_non_rigid_camera_pose_is_rejected():
    pose = np.eye(4)
    pose[0, 0] = 2.0
    with pytest.raises(ValueError, match="rigid"):
        check_rigid(pose)


def test_ten_million_point_cloud_in_bounded_memory(tmp_path):
    """A 10M-point user cloud (1,000 NaNs) loads and traverses in a fresh process with a peak
    RSS under 3 GB: the points cost memory linearly, the traversal runs in 1M-ray chunks."""
    import subprocess
    import sys

    script = f"""
import resource, numpy as np
from stages.observations import load_user_observation
from stages.guidance.ray_likelihood import RayObservations
rng = np.random.default_rng(0)
p = rng.normal(size=(10_000_000, 3)).astype(np.float32)
p *= 0.4 / np.linalg.norm(p, axis=1, keepdims=True)
p[:1000] = np.nan
np.savez("{tmp_path}/big.npz", points=p, origin=np.array([0.0, -1.6, 0.3]))
del p
rays = load_user_observation("{tmp_path}/big.npz")
obs = RayObservations.from_points(rays.origins, rays.points, 32, free_margin=1.0)
print(obs.num_rays, rays.dropped_nonfinite, int(obs.hit_counts.sum()), resource.getrusage(resource.RUSAGE_SELF).ru_maxrss // 1024)
"""
    out = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=600,
                         cwd=Path(__file__).resolve().parents[2])
    assert out.returncode == 0, out.stderr[-2000:]
    rays, dropped, hits, peak_mb = map(int, out.stdout.split())
    assert (rays, dropped, hits) == (9_999_000, 1000, 9_999_000)
    assert peak_mb < 3000


def _make_meshes(out: Path):
    import subprocess
    import sys

    from tests.conftest import REPO

    return subprocess.run([sys.executable, "-m", "pipeline.make_meshes", f"out={out}"], cwd=REPO, capture_output=True,
                          text=True, timeout=300)


def test_make_meshes_writes_a_mesh_folder_and_nothing_else(tmp_path):
    proc = _make_meshes(tmp_path / "unseen")
    assert proc.returncode == 0, proc.stderr[-2000:]
    specs = mesh_folder(tmp_path / "unseen")
    assert len(specs) == 10 and len(list((tmp_path / "unseen").rglob("*"))) == 20   # no Hydra run folder
    assert all(len(spec.load().faces) > 0 for spec in specs)
    assert "dataset=mesh_folder" in proc.stdout


def test_make_meshes_refuses_a_file_as_its_folder(tmp_path):
    target = tmp_path / "a_file"
    target.write_text("x")
    proc = _make_meshes(target)
    assert proc.returncode == 2 and proc.stderr.startswith(f"error: out={target} is a file")
    assert target.read_text() == "x"


@pytest.mark.parametrize("suffix, up", [(".glb", "auto"), (".obj", "auto"), (".ply", "-x")])
def test_the_file_frames_similarity_moves_the_file_onto_the_canonical_mesh(tmp_path, suffix, up):
    """`ObjectSpec.to_canonical` is what the loader does to a mesh file (the up turn, the centring
    and the scale), so data in the file's frame (observation files, observations.frame=mesh)
    lands on the canonical mesh."""
    from stages.datasets.meshing import load_mesh

    mesh = trimesh.creation.box([0.4, 0.2, 0.1])
    mesh.apply_translation([5.0, -3.0, 2.0])
    (tmp_path / "box").mkdir()
    mesh.export(tmp_path / "box" / f"box{suffix}")
    spec = mesh_folder(tmp_path, extent=0.8, up=up)[0]
    similarity = spec.to_canonical()
    raw = load_mesh(tmp_path / "box" / f"box{suffix}").vertices
    np.testing.assert_allclose(raw @ similarity[:3, :3].T + similarity[:3, 3], spec.load().vertices, atol=1e-12)
    scale = np.cbrt(np.linalg.det(similarity[:3, :3]))   # a proper rotation times the scale (files store float32)
    assert scale == pytest.approx(0.8 / 0.4, rel=1e-5)
    np.testing.assert_allclose(similarity[:3, :3] @ similarity[:3, :3].T / scale ** 2, np.eye(3), atol=1e-12)


def test_mesh_files_directly_in_the_folder_are_objects_too(tmp_path):
    """A folder of loose mesh files (chair.obj, mug.glb) was refused ("no object folders"); each
    is now an object named after its stem, beside the sub-folder objects, in name order. A texture
    beside loose files may belong to any of them, so it enters every loose object's fingerprint."""
    trimesh.creation.box((2.0, 1.0, 1.0)).export(tmp_path / "chair.obj")
    trimesh.creation.icosphere().export(tmp_path / "mug.glb")
    _write(tmp_path / "bowl", "m.ply", trimesh.creation.icosphere(radius=3.0))
    (tmp_path / "._chair.obj").write_bytes(b"\x00\x05\x16\x07 macOS metadata")
    (tmp_path / "bowl" / "._m.ply").write_bytes(b"\x00\x05\x16\x07 macOS metadata")
    specs = mesh_folder(tmp_path)
    assert [s.object_id for s in specs] == ["bowl", "chair", "mug"], "hidden files are no meshes"
    assert np.isclose((specs[1].load().bounds[1] - specs[1].load().bounds[0]).max(), 0.9)
    before = {s.object_id: s.fingerprint for s in specs}
    (tmp_path / "wood.png").write_bytes(b"texture")
    after = {s.object_id: s.fingerprint for s in mesh_folder(tmp_path)}
    assert after["bowl"] == before["bowl"] and after["chair"] != before["chair"] and after["mug"] != before["mug"]
    trimesh.creation.box().export(tmp_path / "chair.stl")
    with pytest.raises(MeshError, match=r"two mesh files named 'chair' \(chair\.obj, chair\.stl\)"):
        mesh_folder(tmp_path)
    (tmp_path / "chair.stl").unlink()
    _write(tmp_path / "mug", "m.obj", trimesh.creation.box())
    with pytest.raises(MeshError, match=r"object 'mug' is both the folder .* and the file .*mug\.glb"):
        mesh_folder(tmp_path)

"""`python -m pipeline.quality`: the reference rows it writes, and the energies it reports read
from the observations stage's counts agree with counting the rays afresh."""
from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from tests.conftest import compose_config, run_pipeline


@pytest.fixture(scope="module")
def quality_store(tmp_path_factory):
    """A debug quality run (2 objects, 4 steps, five views, ensembles of two samples); its outputs
    folder and quality.json."""
    store = tmp_path_factory.mktemp("quality")
    proc = run_pipeline(["debug=default", "observability=high", "tracking.enabled=false", "sampler.ensemble=2"], store,
                        module="pipeline.quality")
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert "latent ceiling" in proc.stdout and "ensembles of 2 samples" in proc.stdout
    assert "where the 2 members disagree" in proc.stdout
    return store, json.loads((store / "quality" / "quality.json").read_text())


def test_quality_writes_every_reference_row(quality_store):
    store, result = quality_store
    for key in ("ceiling_cd", "ceiling_iou", "observed_cd", "observed_iou", "prior_cd", "prior_iou", "ours_cd",
                "ours_iou", "gt_violation_rate", "gt_energy_per_ray", "ours_energy_per_ray", "shuffled_cd",
                "ceiling_volume", "prior_volume", "ours_volume", "prior_uncertainty", "ours_uncertainty"):
        assert key in result, key
    for row in result["per_object"]:
        volume = row["ours_volume"]
        assert volume["ratio"] == pytest.approx(1 - volume["missed"] + volume["extra"])
        assert all(0.0 <= value <= 1.0 for key in ("errors_flagged", "uncertain_wrong")
                   for value in (row["ours_uncertainty"][key], row["prior_uncertainty"][key]))
    assert set(result["gt_energy_per_ray"]) >= {"occupancy", "free"}
    assert result["objects"] == 2 and len(result["per_object"]) == 2
    assert result["ceiling_iou"] > result["prior_iou"] and result["ceiling_cd"] < result["prior_cd"]
    assert 0.0 <= result["gt_violation_rate"] <= 1.0
    assert result["ours_over_ceiling_cd"] == pytest.approx(result["ours_cd"] / result["ceiling_cd"])
    assert result["sampler_ensemble"] == 2
    assert (store / "quality" / f"quality_{result['dataset']}_high_ensemble2__debug=default.md").is_file(), \
        "a debug run never overwrites the evaluation's copy"
    assert result["overrides"] == ["debug=default", "observability=high", "sampler.ensemble=2"]
    assert (store / "quality" / "prior_sheet.png").is_file()


def test_reported_energies_equal_a_fresh_count(quality_store):
    from pipeline.experiment import Experiment
    from pipeline.quality import _energy, reference_rows
    from stages.datasets.meshing import load_mesh, occupancy_grid
    from stages.guidance.likelihoods import occupancy_logits
    from stages.inputs import level_rays
    from stages.methods.ours import likelihood_of, likelihood_rays
    from stages.seeding import noise_seed

    store, result = quality_store
    cfg = compose_config(["debug=default", "observability=high", "tracking.enabled=false", "sampler.ensemble=2",
                          f"paths.outputs={store}"])
    cfg.summary.prior_baseline = True
    experiment = Experiment(cfg, progress=False)
    assert all(n == 0 for n in experiment.run().computed.values()), "the quality run's entries are reused"
    rows = reference_rows(experiment)
    likelihood = likelihood_of(cfg.guidance)
    for row, spec, views in zip(rows, experiment.objects, experiment.executor.artifacts("render_observations")):
        rays = likelihood_rays(level_rays(cfg, spec.object_id, views, noise_seed(cfg.seed, spec.object_id)))
        fresh = likelihood.observe(rays, cfg.backbone.grid_resolution)
        gt = occupancy_logits(torch.from_numpy(occupancy_grid(load_mesh(views.gt_path), cfg.backbone.grid_resolution)))
        assert row["gt_energy_per_ray"] == pytest.approx(_energy(likelihood, gt, fresh), rel=1e-5)
    assert [r["gt_energy_per_ray"] for r in rows] == [o["gt_energy_per_ray"] for o in result["per_object"]]


def test_volume_terms_say_which_way_a_shape_errs():
    from stages.align_score import volume_terms

    truth = np.zeros((8, 8, 8), dtype=bool)
    truth[2:6, 2:6, 2:6] = True                         # 64 voxels
    eroded = np.where(truth, -1.0, -5.0)
    eroded[3:5, 3:5, 3:5] = 5.0                         # its 8 inner voxels
    assert volume_terms(eroded, truth, 0.0) == pytest.approx({"ratio": 8 / 64, "missed": 56 / 64, "extra": 0.0})
    shifted = np.full((8, 8, 8), -5.0)
    shifted[3:7, 2:6, 2:6] = 5.0                        # the same cube one voxel along x
    assert volume_terms(shifted, truth, 0.0) == pytest.approx({"ratio": 1.0, "missed": 16 / 64, "extra": 16 / 64})
    assert volume_terms(shifted, truth, 6.0)["ratio"] == 0.0, "the threshold decides what is occupied"


def test_uncertain_voxels_are_where_an_ensembles_members_disagree():
    from stages.align_score import uncertainty_terms
    from stages.decode import mean_occupancy_logits

    truth = np.zeros((8, 8, 8), dtype=bool)
    truth[2:6, 2:6, 2:6] = True                         # 64 voxels
    right = np.where(truth, 5.0, -6.0)
    shifted = np.full((8, 8, 8), -6.0)
    shifted[3:7, 2:6, 2:6] = 5.0                        # the cube one voxel along x: 16 voxels each side differ
    assert uncertainty_terms(right, truth, 0.0) == {"share": 0.0, "errors_flagged": 0.0, "uncertain_wrong": 0.0}
    confident = uncertainty_terms(shifted, truth, 0.0)
    assert confident["share"] == 0.0 and confident["errors_flagged"] == 0.0, "a sharp wrong shape flags nothing"
    mean = mean_occupancy_logits(torch.from_numpy(np.stack([right, shifted]))).numpy()
    assert (mean > 0).sum() == 48, "voxels one member of two holds stay empty (mean probability just below 0.5)"
    terms = uncertainty_terms(mean, truth, 0.0)
    assert terms == pytest.approx({"share": 32 / 64, "errors_flagged": 1.0, "uncertain_wrong": 16 / 32})


def test_copies_of_validation_runs_and_other_seeds_keep_their_own_names():
    from pipeline.quality import named_stem

    assert named_stem(compose_config()) == "quality_synthetic30_high"
    assert named_stem(compose_config(["observability=low", "dataset.base_seed=1"])) == "quality_synthetic30_low_base1"
    assert named_stem(compose_config(["seed=2"])) == "quality_synthetic30_high_seed2"
    assert named_stem(compose_config(["seed=2", "sampler=ensemble"])) == "quality_synthetic30_high_seed2_ensemble4"


def test_copies_of_other_settings_keep_their_own_names():
    """`python -m pipeline.quality guidance.lambda_g=512,2048 -m` kept one file, the last job's:
    every override that can change a result now names the copy (sorted, so their order does not
    matter); paths, tracking and threads do not, and a long suffix becomes a digest."""
    from pipeline.quality import named_stem, recorded_overrides

    cfg = compose_config()
    assert named_stem(cfg, ["paths.outputs=/x", "tracking.enabled=false", "threads=1"]) == "quality_synthetic30_high"
    lam = named_stem(cfg, ["guidance.lambda_g=512", "observability=high", "paths.outputs=/x"])
    assert lam == "quality_synthetic30_high__guidance.lambda_g=512" != named_stem(cfg, ["guidance.lambda_g=2048"])
    both = ["guidance.lambda_g=512", "+guidance.likelihoods.mine={a: 1}"]
    assert named_stem(cfg, both) == named_stem(cfg, both[::-1]) == \
        "quality_synthetic30_high__+guidance.likelihoods.mine=-a--1-__guidance.lambda_g=512"
    folder = named_stem(cfg, [f"dataset.root=/data/{'deep/' * 30}meshes"])
    assert folder.startswith("quality_synthetic30_high__settings-") and len(folder) < 70
    assert folder != named_stem(cfg, [f"dataset.root=/data/{'deep/' * 31}meshes"])
    assert recorded_overrides(["seed=1", "paths.outputs=/x", "guidance.lambda_g=4"]) == ["guidance.lambda_g=4", "seed=1"]

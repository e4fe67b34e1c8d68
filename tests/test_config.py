"""Every config group option and every ablation composes and validates; bad input fails early."""
from __future__ import annotations

from pathlib import Path

import pytest
from hydra.errors import ConfigCompositionException
from omegaconf import OmegaConf

from pipeline.config import CONF_DIR
from pipeline.validate import BOOLEANS, ConfigError, validate
from tests.conftest import compose_config

GROUPS = ["dataset", "observations", "observability", "backbone", "method", "sampler", "guidance", "render", "decode", "score",
          "tracking", "debug"]


def _options(group: str) -> list[str]:
    return sorted(p.stem for p in (CONF_DIR / group).glob("*.yaml"))


REQUIRED = {"dataset.root": "dataset.root=/data", "observations.root": "observations.root=/data"}


@pytest.mark.parametrize("group,option", [(g, o) for g in GROUPS for o in _options(g)])
def test_every_group_option_composes(group, option):
    """Every option composes and validates (given the keys it requires, which validation names otherwise)."""
    cfg = compose_config([f"{group}={option}"])
    required = sorted(OmegaConf.missing_keys(cfg))
    if required:
        with pytest.raises(ConfigError, match=required[0].replace(".", r"\.")):
            validate(cfg)
        cfg = compose_config([f"{group}={option}", *(REQUIRED[k] for k in required)])
    validate(cfg)
    assert cfg.seed == 0


@pytest.mark.parametrize("ablation", _options("ablation"))
def test_every_ablation_composes_and_declares_a_sweep(ablation):
    cfg = compose_config([f"+ablation={ablation}", "debug=default"])
    validate(cfg)
    assert cfg.tracking.experiment


@pytest.mark.parametrize("row", _options("table2_row"))
def test_table2_rows_compose(row):
    cfg = compose_config(["+ablation=table2", f"+table2_row={row}"])
    validate(cfg)
    assert cfg.ablation_row == row


@pytest.mark.parametrize("ablation", ["table2", "table2_subvoxel"])
def test_table2_computes_no_prior_branch_unless_asked(ablation):
    assert not compose_config([f"+ablation={ablation}"]).summary.prior_baseline
    assert compose_config([f"+ablation={ablation}", "summary.prior_baseline=true"]).summary.prior_baseline


def test_table2_rows_are_cumulative():
    rows = [compose_config(["+ablation=table2", f"+table2_row={r}"]) for r in _options("table2_row")]
    assert [(r.guidance.lambda_g, r.guidance.lambda_f, r.sampler.steps, r.guidance.schedule) for r in rows] == [
        (1.0, 1.0, 50, "constant"), (4.0, 1.0, 50, "constant"), (4.0, 2.0, 50, "constant"),
        (4.0, 2.0, 200, "constant"), (4.0, 2.0, 200, "cooldown")]


def test_default_is_the_validated_recipe():
    """The defaults chosen on validation objects (docs/guidance.md), on the paper's 200 steps and cooldown."""
    cfg = compose_config()
    assert (cfg.method.name, cfg.dataset.name, cfg.observability.name, cfg.backbone.name) == ("ours", "synthetic30", "high", "tiny")
    assert (cfg.guidance.lambda_g, cfg.guidance.lambda_f, cfg.sampler.steps, cfg.guidance.schedule) == (2048.0, 1.0, 200, "cooldown")
    assert (cfg.guidance.likelihood, cfg.guidance.through_network, cfg.guidance.final_steps) == ("subvoxel", False, 20)
    assert cfg.sampler.cfg_strength == 2.0


@pytest.mark.parametrize("name,overrides", [("reconstruct", ["capture=/any"]), ("capture_bench", []),
                                             ("config", ["dataset=captures", "dataset.root=/any"])])
def test_every_capture_entry_selects_the_capture_guidance(name, overrides):
    """conf/guidance/capture.yaml, selected by dataset=captures, whichever entry point composes it."""
    cfg = compose_config(overrides, name=name)
    assert (cfg.guidance.final_steps, cfg.guidance.final_lr, cfg.guidance.lambda_g) == (100, 300.0, 2048.0)
    assert cfg.guidance.likelihoods.subvoxel.free_band == 1.5
    assert compose_config([*overrides, "guidance=default"], name=name).guidance.final_steps == 20
    multiview = compose_config([*overrides, "guidance=capture_multiview"], name=name).guidance
    assert (multiview.final_steps, multiview.likelihoods.subvoxel.free_band) == (100, 0.5)


def test_unknown_key_fails_naming_it():
    with pytest.raises(ConfigCompositionException, match="sampler.stepz"):
        compose_config(["sampler.stepz=3"])


def test_unknown_group_option_fails():
    with pytest.raises(ConfigCompositionException, match="method"):
        compose_config(["method=nonexistent"])


@pytest.mark.parametrize("override,key", [("sampler.steps=-3", "sampler.steps"), ("guidance.lambda_g=-1", "guidance.lambda_g"),
                                          ("guidance.lambda_f=-0.5", "guidance.lambda_f"), ("guidance.reduction=avg", "guidance.reduction"),
                                          ("guidance.schedule=wiggle", "guidance.schedule"), ("sampler.steps=2.5", "sampler.steps"),
                                          ("sampler.cfg_interval=[0.6,0.2]", "sampler.cfg_interval"),
                                          ("guidance.fill_hidden=-1", "guidance.fill_hidden"),
                                          ("guidance.fill_enclosure=7", "guidance.fill_enclosure"),
                                          ("guidance.fill_min_views=0", "guidance.fill_min_views"),
                                          ("backbone.energy_chunk=-2", "backbone.energy_chunk"),
                                          ("backbone.energy_kernel=fast", "backbone.energy_kernel"),
                                          ("backbone.cpu_matmul=fast", "backbone.cpu_matmul"),
                                          ("sampler.checkpoints=-1", "sampler.checkpoints"),
                                          ("sampler.ensemble=0", "sampler.ensemble"),
                                          ("sampler.ensemble=1.5", "sampler.ensemble"),
                                          ("perceptual_reference_mb=-1", "perceptual_reference_mb"),
                                          ("render.focal=0", "render.focal"), ("render.distance=-2", "render.distance"),
                                          ("render.distance=0.5", "render.distance"),
                                          ("render.size=0", "render.size"),
                                          ("render.max_views=30", "render.max_views"),
                                          ("render.elevation_min=70", "render.elevation_min"),
                                          ("render.elevation_max=95", "render.elevation_max"),
                                          ("render.novel_min_angle=180", "render.novel_min_angle"),
                                          ("score.icp.rotation_starts=0", "score.icp.rotation_starts"),
                                          ("score.icp.iterations=-1", "score.icp.iterations"),
                                          ("score.icp.refine_points=2", "score.icp.refine_points"),
                                          ("score.icp.max_correspondence=0", "score.icp.max_correspondence"),
                                          ("dataset.up=+y", "dataset.up"), ("dataset.extent=1.5", "dataset.extent"),
                                          ("dataset.extent=0", "dataset.extent"),
                                          ("dataset.base_seed=-1000", "dataset.base_seed"),
                                          ("dataset.mesh_resolution=0", "dataset.mesh_resolution"),
                                          ("guidance.inner_steps=0", "guidance.inner_steps"),
                                          ("guidance.inner_steps=2.5", "guidance.inner_steps"),
                                          ("guidance.final_steps=-2", "guidance.final_steps"),
                                          ("guidance.final_lr=-5", "guidance.final_lr"),
                                          ("tracking.experiment=", "tracking.experiment"),
                                          ("score.chamfer.reduction=avg", "score.chamfer.reduction"),
                                          ("score.chamfer.fscore_thresholds=0.01", "score.chamfer.fscore_thresholds"),
                                          ("score.chamfer.fscore_thresholds=[0.01,-0.05]", "score.chamfer.fscore_thresholds"),
                                          ("score.perceptual.net=resnet", "score.perceptual.net"),
                                          ("score.perceptual.fallback_net=squeeze", "score.perceptual.fallback_net")])
def test_bad_values_fail_naming_the_key(override, key):
    cfg = compose_config([override])
    with pytest.raises(ConfigError, match=key.replace(".", r"\.")):
        validate(cfg)


def _switches(node, prefix: str = ""):
    """The keys of a composed config whose values are true or false."""
    for key, value in node.items():
        if OmegaConf.is_dict(value):
            yield from _switches(value, f"{prefix}{key}.")
        elif isinstance(value, bool):
            yield f"{prefix}{key}"


SWITCH_CONFIGS = (["backbone=sam3d"], ["backbone=trellis"], ["dataset=captures", "dataset.root=/any"], ["debug=default"])


def test_every_switch_is_checked_to_be_true_or_false():
    """validate's BOOLEANS must list every true/false key a config holds (Hydra's own keys apart)."""
    found = {key for overrides in ([], *SWITCH_CONFIGS) for key in _switches(compose_config(list(overrides)))
             if not key.startswith("hydra.")}
    assert found and found <= set(BOOLEANS), f"not checked by validate: {sorted(found - set(BOOLEANS))}"


@pytest.mark.parametrize("key", BOOLEANS)
def test_a_switch_that_is_not_true_or_false_is_refused(key):
    """A typo (`flase`, `off`) is a non-empty string, which Python reads as true."""
    overrides = ["backbone=sam3d"] if key.startswith("backbone.") else []
    with pytest.raises(ConfigError, match=rf"{key.replace('.', chr(92) + '.')}='flase': must be true or false"):
        validate(compose_config([*overrides, f"{key}=flase"]))


def test_inner_steps_through_the_network_are_refused_before_any_work():
    with pytest.raises(ConfigError, match=r"guidance\.inner_steps=2: must be >= 1, and 1 with through_network"):
        validate(compose_config(["guidance.inner_steps=2", "guidance.through_network=true"]))


def test_observation_files_for_captures_are_refused_before_any_work():
    """A capture's rays come from its own depth, in the frame the capture graph estimates; files
    given with dataset=captures silently replaced them."""
    with pytest.raises(ConfigError, match=r"observations\.source='files': dataset=captures takes its rays"):
        validate(compose_config(["dataset=captures", "dataset.root=/any", "observations=files", "observations.root=/any"]))


def test_a_view_size_the_tiny_backbone_cannot_pool_is_refused_before_any_work(tmp_path):
    from pipeline.experiment import Experiment

    with pytest.raises(ValueError, match=r"render\.size=96: must be a multiple of the tiny backbone's image size 64"):
        Experiment(compose_config(["debug=default", "render.size=96", f"paths.outputs={tmp_path}"]), progress=False)
    assert not (tmp_path / "cache").exists()


def test_ablation_files_are_global_sweeps():
    for path in (CONF_DIR / "ablation").glob("*.yaml"):
        text = Path(path).read_text()
        assert "@package _global_" in text and "MULTIRUN" in text, path.name


@pytest.mark.parametrize("entry", ["pipeline", "pipeline.report", "pipeline.simulate_capture"])
def test_help_says_what_the_program_is_and_lists_the_groups(entry):
    """`python -m pipeline --help` opened with Hydra's own "__main__ is powered by Hydra"; every
    entry point's config selects the project's help (conf/hydra/help/obsguide.yaml)."""
    import subprocess
    import sys

    done = subprocess.run([sys.executable, "-m", entry, "--help"], cwd=CONF_DIR.parent, capture_output=True,
                          text=True, timeout=120)
    assert done.returncode == 0, done.stderr[-2000:]
    assert done.stdout.startswith("obsguide: guided image-to-3D sampling") and "powered by Hydra" not in done.stdout
    if entry == "pipeline":
        assert "method: matching_cond, mv, mv_matching_cond, ours, ours_mv, prior, spacecontrol, tto" in done.stdout


def test_every_entry_points_config_selects_the_projects_help():
    for path in sorted(CONF_DIR.glob("*.yaml")):
        defaults = OmegaConf.to_container(OmegaConf.load(path)).get("defaults", [])
        chosen = {k: v for d in defaults if isinstance(d, dict) for k, v in d.items()}
        assert "config" in defaults or chosen.get("override hydra/help") == "obsguide", path.name


@pytest.mark.parametrize("text, quota", [("max 100000", None), ("150000 100000", 2), ("50000 100000", 1),
                                         ("400000 100000", 4), ("garbage", None), ("100 0", None)])
def test_a_cgroup_quota_caps_the_default_thread_count(text, quota, tmp_path):
    """``threads`` was 2 whatever the machine; it now defaults to the CPUs the process may use,
    a container's quota included (more threads than the quota grants only wait)."""
    import os

    from pipeline.config import cgroup_cpu_quota, usable_cpus

    path = tmp_path / "cpu.max"
    path.write_text(text + "\n")
    assert cgroup_cpu_quota(path) == quota
    affinity = len(os.sched_getaffinity(0))
    assert usable_cpus(path) == (min(affinity, quota) if quota else affinity)
    assert cgroup_cpu_quota(tmp_path / "absent") is None


def test_the_default_thread_count_is_every_usable_cpu():
    from pipeline.config import usable_cpus

    assert compose_config([]).threads == usable_cpus() >= 1
    assert compose_config(["threads=1"]).threads == 1

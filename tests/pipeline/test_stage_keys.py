"""Cache-key invariances users rely on: sweeps reuse what they do not change."""
from __future__ import annotations

from pipeline.executor import Executor
from pipeline.context import Context
from pipeline.cache import Cache
from pipeline.graph import experiment_graph
from tests.conftest import compose_config

NODES = {"render": "render_observations", "novel": "novel_views", "prior": "sample_prior", "guided": "sample",
         "decode": "decode", "score": "align_score"}


class _Object:
    entry = object_id = "obj"


def keys(overrides: list[str]) -> dict[str, str]:
    """All node keys of one configuration, resolved by the executor without running anything."""
    cfg = compose_config(overrides)
    cfg.backbone.fingerprint = "f" * 64
    runs = Executor(experiment_graph(cfg), Context(cfg), [_Object()], Cache("/nonexistent")).resolve()
    return {short: str(runs[node].key) for short, node in NODES.items()}


def test_lambda_sweep_reuses_render_and_prior():
    a, b = keys(["guidance.lambda_g=1"]), keys(["guidance.lambda_g=4"])
    assert a["render"] == b["render"] and a["prior"] == b["prior"]
    assert a["guided"] != b["guided"] and a["score"] != b["score"]


def test_lambda_f_and_cooldown_sweeps_reuse_render_and_prior():
    base = keys([])
    for override in ("guidance.lambda_f=4", "guidance.schedule=constant", "guidance.cooldown_start=0.5"):
        other = keys([override])
        assert other["render"] == base["render"] and other["prior"] == base["prior"], override
        assert other["guided"] != base["guided"], override


def test_steps_sweep_reuses_observations_only():
    a, b = keys(["sampler.steps=50"]), keys(["sampler.steps=200"])
    assert a["render"] == b["render"] and a["novel"] == b["novel"]
    assert a["prior"] != b["prior"] and a["guided"] != b["guided"]


def test_output_dir_and_tracking_change_nothing():
    a = keys([])
    b = keys(["paths.outputs=/somewhere/else", "tracking.uri=sqlite:////tmp/x.db", "tracking.experiment=other",
              "backbone.batch_size=3", "perceptual_reference_mb=0", "threads=1"])
    assert a == b


def test_baselines_ignore_guidance_settings():
    for method in ("mv", "spacecontrol", "matching_cond", "prior"):
        a, b = keys([f"method={method}", "guidance.lambda_g=1"]), keys([f"method={method}", "guidance.lambda_g=8"])
        assert a["guided"] == b["guided"], method


def test_single_view_baselines_ignore_observability_but_guidance_does_not():
    assert keys(["method=matching_cond", "observability=low"])["guided"] == keys(["method=matching_cond", "observability=high"])["guided"]
    assert keys(["observability=low"])["guided"] != keys(["observability=high"])["guided"]
    assert keys(["observability=low"])["render"] == keys(["observability=high"])["render"]
    assert keys(["observability=low"])["prior"] == keys(["observability=high"])["prior"]
    assert keys(["observability=low"])["novel"] != keys(["observability=high"])["novel"]


def test_the_prior_method_is_its_own_baseline_branch():
    """A run of the baseline method computes nothing its prior branch has not."""
    k = keys(["method=prior"])
    assert k["guided"] == k["prior"]


def test_the_up_axis_of_mesh_files_re_renders():
    a, b = keys(["dataset.up=auto"]), keys(["dataset.up=+z"])
    assert a["render"] != b["render"] and a["guided"] != b["guided"]


def test_integral_floats_share_keys():
    assert keys(["guidance.lambda_g=4"]) == keys(["guidance.lambda_g=4.0"])


def test_weights_enter_keys_by_content_not_path(tmp_path):
    """Retrained weights never reuse old samples; the same weights at another path do."""
    import shutil

    from pipeline.experiment import Experiment
    from stages.backbones.tiny.backbone import DEFAULT_WEIGHTS

    def sampled_keys(weights: str | None) -> tuple[str, str]:
        cfg = compose_config(["debug=default", f"paths.outputs={tmp_path}", "tracking.enabled=false",
                              f"backbone.weights={weights or 'null'}"])
        runs = Experiment(cfg, progress=False).executor.resolve()
        return str(runs["sample_prior"].key), str(runs["sample"].key)

    copy = tmp_path / "copy.safetensors"
    shutil.copy(DEFAULT_WEIGHTS, copy)
    assert sampled_keys(None) == sampled_keys(str(copy))
    copy.write_bytes(copy.read_bytes()[:-1] + b" ")
    changed = sampled_keys(str(copy))
    assert changed[0] != sampled_keys(None)[0] and changed[1] != sampled_keys(None)[1]


def test_each_key_holds_the_code_its_node_runs():
    """The mesh loader is the renders' code, the backbone the samples', the scoring only the scores'."""
    from pipeline.sources import source_files, target_modules

    cfg = compose_config([])
    cfg.backbone.fingerprint = "f" * 64
    runs = Executor(experiment_graph(cfg), Context(cfg), [_Object()], Cache("/nonexistent")).resolve()

    def code(node: str) -> set[str]:
        run = runs[node]
        return set(source_files(target_modules(run.key.payload["params"]) | {run.node.module.__name__}))

    assert {"stages.datasets.loaders", "stages.datasets.meshing", "stages.rendering.render"} <= code("render_observations")
    assert {"stages.backbones.tiny.model", "stages.methods.ours", "stages.guidance.likelihoods",
            "stages.guidance.schedules"} <= code("sample")
    assert "stages.methods.ours" not in code("sample_prior") and "stages.backbones.tiny.model" in code("decode")
    assert "stages.metrics.scoring" in code("align_score")
    assert not any("stages.metrics.scoring" in code(node) for node in ("render_observations", "sample", "decode"))

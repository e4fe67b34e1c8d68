"""The experiment's stage graph, declared once.

render_observations -> novel_views (per level) -> [observations] -> sample -> decode ->
align_score, and the prior's branch: the same three stages again with the baseline method
(`summary.baseline`), whose metrics the summary prints beside the method's as `prior_*`.
The observations node runs only when a method scores the observations. RGB-D captures
(`dataset=captures`) run the capture graph instead (pipeline/capture_graph.py).
"""
from __future__ import annotations

from omegaconf import DictConfig, OmegaConf

from pipeline.config import CONF_DIR
from pipeline.executor import Graph, Node
from stages import align_score, decode, novel_views, observe, render_observations, sample
from stages.datasets.captures import is_capture_dataset

RENDER, NOVEL, OBSERVATIONS = "render_observations", "novel_views", "observations"
METHOD_PREFIX, BASELINE_PREFIX = "", "prior_"


def method_config(name: str, key: str = "summary.baseline") -> DictConfig:
    """A method's config as its group option file holds it (``conf/method/<name>.yaml``); an
    unknown name is refused naming ``key``, the config key that asked for it."""
    path = CONF_DIR / "method" / f"{name}.yaml"
    if not path.is_file():
        raise ValueError(f"{key}={name!r}: no method config {path}")
    return OmegaConf.load(path)


def branch(prefix: str, suffix: str, method: DictConfig | None = None) -> list[Node]:
    """Sample, decode and score nodes of one branch (``method`` replaces the configured one)."""
    replace = {"method": method} if method is not None else {}
    return [Node(f"sample{suffix}", sample, replace=replace, branch=prefix),
            Node(f"decode{suffix}", decode, {"sample": f"sample{suffix}"}, replace=replace, branch=prefix),
            Node(f"align_score{suffix}", align_score, {"decode": f"decode{suffix}"}, replace=replace, branch=prefix)]


def observation_nodes() -> list[Node]:
    """What the branches read: the rendered views, the level's novel views and (only when a
    method scores them) the observations counted on the likelihood's grid."""
    return [Node(RENDER, render_observations), Node(NOVEL, novel_views), Node(OBSERVATIONS, observe, optional=True)]


def observation_graph() -> Graph:
    """Only the observations (benchmarks and tools that sample by themselves)."""
    return Graph(tuple(observation_nodes()))


def experiment_graph(cfg: DictConfig) -> Graph:
    """The nodes one experiment runs and the nodes holding each branch's per-object metrics; a
    dataset naming another graph (`dataset.graph: capture`) runs that one."""
    if is_capture_dataset(cfg):
        from pipeline.capture_graph import capture_graph

        return capture_graph(cfg)
    nodes = observation_nodes()
    results = {METHOD_PREFIX: "align_score"}
    if cfg.summary.prior_baseline:
        nodes += branch(BASELINE_PREFIX, "_prior", method_config(cfg.summary.baseline))
        results[BASELINE_PREFIX] = "align_score_prior"
    nodes += branch(METHOD_PREFIX, "")
    return Graph(tuple(nodes), results)

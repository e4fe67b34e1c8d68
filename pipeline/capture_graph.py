"""The capture graph, declared once: RGB-D captures through the generic executor.

capture_observations (frame estimate, conditioning view) -> [sample_round<k> -> decode_round<k>
-> capture_refine<k+1>] x captures.refine_rounds -> sample -> decode -> capture_result, and the
prior's branch (`summary.prior_baseline`): sample, decode and capture_result again with the
baseline method on the same final views, i.e. placed by the same frame estimate. The sampling
and decoding stages are the experiment's own, reading the capture views where they read the
rendered views (and each views node's rays counted once by the observations stage, when a
guided method reads them); every node reads up to `captures.max_views` views of each capture
(`observability.num_views`), all a capture has when it has fewer.
"""
from __future__ import annotations

import math
from typing import TYPE_CHECKING, Any

from omegaconf import DictConfig, OmegaConf

from pipeline.executor import Graph, Node
from pipeline.graph import BASELINE_PREFIX, METHOD_PREFIX, method_config
from pipeline.validate import check_number
from stages import capture_observations, capture_result, decode, observe, sample
from stages.datasets.meshing import check_extent

if TYPE_CHECKING:
    from types import ModuleType

OBSERVE, RESULT = "capture_observations", "capture_result"
VIEWS_NEED, COUNTS_NEED = "render_observations", "observations"


def view_limit(cfg: DictConfig) -> dict[str, Any]:
    """The replacement every capture node gets: at most ``captures.max_views`` views per capture."""
    limit = int(cfg.captures.max_views)
    if limit < 1:
        raise ValueError(f"captures.max_views={limit}: must be >= 1")
    return {"observability.num_views": limit}


def views_nodes(name: str, module: ModuleType, upstream: dict[str, str], replace: dict[str, Any],
                limit: dict[str, Any]) -> list[Node]:
    """A node making views, and the node counting their rays on the likelihood's grid (run only
    when a guided method reads it)."""
    return [Node(name, module, upstream, replace=replace),
            Node(f"{COUNTS_NEED}_{name}", observe, {VIEWS_NEED: name}, replace=limit, optional=True)]


def shape_nodes(suffix: str, views: str, replace: dict[str, Any], branch: str | None) -> list[Node]:
    """Sample and decode nodes conditioned on the views of node ``views``."""
    return [Node(f"sample{suffix}", sample, {VIEWS_NEED: views, COUNTS_NEED: f"{COUNTS_NEED}_{views}"},
                 replace=replace, branch=branch),
            Node(f"decode{suffix}", decode, {"sample": f"sample{suffix}", VIEWS_NEED: views}, replace=replace,
                 branch=branch)]


def refinement(round_index: int, views: str, limit: dict[str, Any]) -> list[Node]:
    """One round: a shape in the frame of ``views``, then the frame re-fitted to it."""
    suffix = f"_round{round_index}"
    return [*shape_nodes(suffix, views, limit, None),
            *views_nodes(f"capture_refine{round_index + 1}", capture_observations,
                         {"decode": f"decode{suffix}", VIEWS_NEED: views},
                         {**limit, capture_observations.REFINE_ROUND: round_index + 1}, limit)]


def result_branch(prefix: str, suffix: str, views: str, limit: dict[str, Any],
                  method: DictConfig | None = None) -> list[Node]:
    """Sample, decode and capture_result nodes of one branch (``method`` replaces the configured one)."""
    replace = {**limit, **({"method": method} if method is not None else {})}
    return [*shape_nodes(suffix, views, replace, prefix),
            Node(f"{RESULT}{suffix}", capture_result, {"decode": f"decode{suffix}", VIEWS_NEED: views},
                 replace=replace, branch=prefix)]


STAGE_SETTINGS = (("captures.frame", capture_observations.frame_settings),
                  ("captures.view", capture_observations.view_settings),
                  ("captures.report", capture_result.report_settings))
"""The settings groups the capture stages build, each checked by its own dataclass."""
NUMBERS = (("captures.view.size", True), ("captures.view.focal", False), ("captures.view.distance", False),
           ("captures.frame.trim", False), ("captures.report.coverage_tolerance", False),
           ("captures.report.coverage_min_m", False))
"""The settings' scalar keys, and whether each must be an integer (the dataclasses check their ranges)."""


def check_capture_settings(cfg: DictConfig) -> None:
    """Refuse, before any work and naming the key, the capture settings a stage would refuse part
    way through (the report's after the sampling): a refinement round set by hand, a value that is
    not a number (or, for the view's size, not an integer), and the frame, view and report
    settings as their dataclasses check them."""
    check_number("captures.depth_fit", cfg.captures.depth_fit, 0.0)  # below 0 the fit's range is reversed
    check_extent(cfg.dataset.extent, "dataset.extent")
    for key, integer in NUMBERS:
        check_number(key, OmegaConf.select(cfg, key), -math.inf, integer=integer)
    if (round_set := capture_observations.refine_round(cfg)) != 0:
        raise ValueError(f"{capture_observations.REFINE_ROUND}={round_set}: set per node by the capture graph, "
                         "leave it at 0 (captures.refine_rounds sets how many re-fits)")
    for group, build in STAGE_SETTINGS:
        try:
            build(cfg)
        except ValueError as exc:
            raise ValueError(f"{group}.{exc}") from None


def capture_graph(cfg: DictConfig) -> Graph:
    """The nodes a capture dataset runs and the nodes holding each branch's per-capture metrics."""
    rounds = int(cfg.captures.refine_rounds)
    if rounds < 0:
        raise ValueError(f"captures.refine_rounds={rounds}: must be >= 0")
    check_capture_settings(cfg)
    limit = view_limit(cfg)
    nodes, views = views_nodes(OBSERVE, capture_observations, {}, limit, limit), OBSERVE
    for k in range(rounds):
        nodes += refinement(k, views, limit)
        views = f"capture_refine{k + 1}"
    results = {METHOD_PREFIX: RESULT}
    if cfg.summary.prior_baseline:
        nodes += result_branch(BASELINE_PREFIX, "_prior", views, limit, method_config(cfg.summary.baseline))
        results[BASELINE_PREFIX] = f"{RESULT}_prior"
    nodes += result_branch(METHOD_PREFIX, "", views, limit)
    return Graph(tuple(nodes), results)

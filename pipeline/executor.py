"""The generic stage executor: walks a stage graph in order, each node's entries a cache hit or
computed in batches, with one progress bar per node counting objects.

It knows no stage by name. A node is an instance of a stage module (see the protocol in
`pipeline.stage`) with the upstream nodes that feed its needs and the config values it
replaces (the prior's branch is the sampling stage again, with the baseline method); its key
is `stage_key` of the module's declaration under the node's config and its upstream keys.
"""
from __future__ import annotations

import contextlib
import time
from dataclasses import dataclass, field
from pathlib import Path
from types import ModuleType
from typing import Any, Iterator, Mapping

from omegaconf import DictConfig, OmegaConf, open_dict
from tqdm import tqdm

from pipeline.cache import Cache, StageKey, stage_key
from pipeline.checkpoints import Checkpoints
from pipeline.config import return_free_heap
from pipeline.context import Context
from pipeline.stage import Stage


@dataclass(frozen=True)
class Node:
    """One use of a stage module in a graph.

    Attributes:
        name: unique in the graph (tags, progress bars, figure folders, `computed.<name>`).
        module: the stage module (exports STAGE or stage(cfg), compute, load).
        upstream: the node feeding each of the stage's needs (default: the node named like the need).
        replace: dotted config keys and the values this node computes under.
        branch: metric prefix of the results this node leads to ("" for the method, "prior_"
            for the baseline), or None for nodes every branch shares; labels its figures.
        optional: the node runs only when a later node reads it (an input some methods need).
    """

    name: str
    module: ModuleType
    upstream: Mapping[str, str] = field(default_factory=dict)
    replace: Mapping[str, Any] = field(default_factory=dict)
    branch: str | None = None
    optional: bool = False


@dataclass(frozen=True)
class Graph:
    """Nodes in a valid order, and which nodes' artifacts hold each branch's per-object metrics."""

    nodes: tuple[Node, ...]
    results: Mapping[str, str] = field(default_factory=dict)

    def __post_init__(self) -> None:
        """Refuse duplicate names, unknown upstream nodes and nodes used before they run."""
        seen: set[str] = set()
        for node in self.nodes:
            if node.name in seen:
                raise ValueError(f"graph: duplicate node {node.name!r}")
            for need, provider in node.upstream.items():
                if provider not in seen:
                    raise ValueError(f"graph: node {node.name!r} needs {need!r} from {provider!r}, "
                                     "which does not run before it")
            seen.add(node.name)
        unknown = sorted(set(self.results.values()) - seen)
        if unknown:
            raise ValueError(f"graph: result nodes {unknown} are not in the graph")

    def node(self, name: str) -> Node:
        """The node called ``name``."""
        for node in self.nodes:
            if node.name == name:
                return node
        raise KeyError(f"graph has no node {name!r}")


@dataclass
class NodeRun:
    """What one node resolved to: its config, declaration, key, entry folders, how many entries it
    computed and the wall seconds that took (its inputs' loading included, waiting for a parallel
    job's entries not; 0 when all were cached)."""

    node: Node
    cfg: DictConfig
    stage: Stage
    key: StageKey
    entries: list[Path]
    computed: int = 0
    seconds: float = 0.0


def declaration(module: ModuleType, cfg: DictConfig) -> Stage:
    """A stage module's declaration under ``cfg`` (STAGE, or stage(cfg) when it depends on components)."""
    if hasattr(module, "STAGE"):
        return module.STAGE
    return module.stage(cfg)


class Executor:
    """Runs a graph for a list of objects through one cache.

    ``objects`` need an ``entry`` (the per-object folder name) and may be anything else the
    stages want. Artifacts are loaded once per node and object and released when every node
    that reads them has run (result nodes keep theirs for the summary); after each node the
    heap's free pages go back to the system (:func:`pipeline.config.return_free_heap`).
    """

    def __init__(self, graph: Graph, ctx: Context, objects: list, cache: Cache) -> None:
        """Bind a graph to a run: the base context, the objects and the cache."""
        self.graph, self.ctx, self.objects, self.cache = graph, ctx, list(objects), cache
        self.runs: dict[str, NodeRun] = {}
        self._loaded: dict[str, dict[str, Any]] = {}
        self._pending: dict[str, int] = {}
        self._cfgs = {node.name: self._node_cfg(node) for node in graph.nodes}
        self._stages = {node.name: declaration(node.module, self._cfgs[node.name]) for node in graph.nodes}
        self._providers = {node.name: {need: node.upstream.get(need, need) for need in self._stages[node.name].needs}
                           for node in graph.nodes}
        self._readers = {n.name: sum(n.name in self._providers[m.name].values() for m in graph.nodes) for n in graph.nodes}

    def _upstream(self, node: Node) -> dict[str, str]:
        return self._providers[node.name]

    def _node_cfg(self, node: Node) -> DictConfig:
        """The run's config with the node's replacements (the base config itself when none)."""
        if not node.replace:
            return self.ctx.cfg
        cfg = self.ctx.cfg.copy()
        with open_dict(cfg):
            for dotted, value in node.replace.items():
                OmegaConf.update(cfg, dotted, value, merge=False)
        return cfg

    def _active(self) -> list[Node]:
        """The nodes that run: every node, except optional ones that no node reads."""
        return [n for n in self.graph.nodes if not (n.optional and self._readers[n.name] == 0)]

    def resolve(self) -> dict[str, NodeRun]:
        """Every running node's config, declaration, key and entry folders, computing nothing."""
        runs: dict[str, NodeRun] = {}
        for node in self._active():
            cfg, stage = self._cfgs[node.name], self._stages[node.name]
            upstream = {need: runs[provider].key for need, provider in self._upstream(node).items()}
            key = stage_key(stage, cfg, upstream, node.module.__name__)
            entries = [self.cache.entry_dir(stage.name, key, o.entry) for o in self.objects]
            runs[node.name] = NodeRun(node, cfg, stage, key, entries)
        return runs

    def run(self, progress: bool | None = None) -> dict[str, NodeRun]:
        """Compute every missing entry of every node, in graph order; returns the node runs."""
        show = self.ctx.progress if progress is None else progress
        self.runs = self.resolve()
        self._pending = dict(self._readers)
        for node in self._active():
            self._run_node(self.runs[node.name], show)
            for provider in self._upstream(node).values():
                self._release_if_done(provider)
            return_free_heap()
        return self.runs

    def _run_node(self, run: NodeRun, show: bool) -> None:
        stage, objects = run.stage, self.objects
        missing = set(self.cache.missing(stage, run.key, [o.entry for o in objects]))
        todo = [(i, o) for i, o in enumerate(objects) if o.entry in missing]
        size = max(1, int(OmegaConf.select(run.cfg, stage.batch))) if stage.batch else 1
        ctx = self.ctx.for_node(run.cfg, Checkpoints(self.cache, run.key))
        with tqdm(total=len(objects), initial=len(objects) - len(todo), desc=run.node.name, disable=not show,
                  unit="object", dynamic_ncols=True) as bar:
            for start in range(0, len(todo), size):
                batch = todo[start:start + size]
                with self._claimed(run, batch) as still_missing:
                    if still_missing:
                        began = time.perf_counter()
                        self._compute_batch(run, ctx, [i for i, _ in still_missing], [o for _, o in still_missing])
                        run.seconds += time.perf_counter() - began
                        run.computed += len(still_missing)
                bar.update(len(batch))

    @contextlib.contextmanager
    def _claimed(self, run: NodeRun, batch: list[tuple[int, Any]]) -> Iterator[list[tuple[int, Any]]]:
        """Hold the entry locks of a batch (taken in name order, so that jobs never deadlock) and
        yield the part of it that is still missing: a parallel job (joblib, submitit, SLURM on one
        store) that computed the same entries meanwhile has published them, and this job waits for
        it and reuses them instead of computing them a second time."""
        with contextlib.ExitStack() as stack:
            for entry in sorted({o.entry for _, o in batch}):
                stack.enter_context(self.cache.lock(run.stage, run.key, entry))
            yield [(i, o) for i, o in batch if not self.cache.is_complete(run.stage, run.key, o.entry)]

    def _compute_batch(self, run: NodeRun, ctx: Context, indices: list[int], objects: list) -> None:
        """One compute call; its entries are published together, or none of them on an error."""
        upstream = {need: [self.artifact(provider, i) for i in indices]
                    for need, provider in self._upstream(run.node).items()}
        with contextlib.ExitStack() as stack:
            out_dirs = [stack.enter_context(self.cache.writer(run.stage, run.key, o.entry)) for o in objects]
            try:
                run.node.module.compute(ctx, objects, upstream, out_dirs)
            except Exception as exc:
                names = ", ".join(str(getattr(o, "object_id", o.entry)) for o in objects)
                exc.add_note(f"while computing {run.node.name} for {names} (nothing of this batch was cached)")
                raise

    def artifact(self, node_name: str, index: int) -> Any:
        """The loaded artifact of one object of a node that has run (memoised)."""
        run = self.runs[node_name]
        loaded = self._loaded.setdefault(node_name, {})
        entry = run.entries[index]
        if entry.name not in loaded:
            loaded[entry.name] = run.node.module.load(entry)
        return loaded[entry.name]

    def artifacts(self, node_name: str) -> list[Any]:
        """Every object's artifact of a node, in object order."""
        return [self.artifact(node_name, i) for i in range(len(self.objects))]

    def _release_if_done(self, node_name: str) -> None:
        self._pending[node_name] -= 1
        if self._pending[node_name] <= 0 and node_name not in self.graph.results.values():
            self._loaded.pop(node_name, None)

    def rows(self, prefix: str = "") -> list[dict]:
        """Per-object metrics of a branch: each artifact's ``metrics`` with the object id first."""
        node = self.graph.results.get(prefix)
        if node is None or node not in self.runs:
            return []
        return [{"object": getattr(o, "object_id", o.entry), **a.metrics}
                for o, a in zip(self.objects, self.artifacts(node))]

    @property
    def keys(self) -> dict[str, str]:
        """Each node's full key."""
        return {name: str(run.key) for name, run in self.runs.items()}

    @property
    def computed(self) -> dict[str, int]:
        """How many entries each node computed (0 everywhere for a fully cached run)."""
        return {name: run.computed for name, run in self.runs.items()}

    @property
    def seconds(self) -> dict[str, float]:
        """Wall seconds each node spent computing its missing entries (where a run's time went)."""
        return {name: run.seconds for name, run in self.runs.items()}


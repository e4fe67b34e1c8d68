"""One experiment made ready before any work: config validated, components checked, the
backbone's fingerprint and the user's observation files hashed into the config, the dataset's
objects listed, and the stage graph bound to the cache."""
from __future__ import annotations

import hashlib
import json
from dataclasses import dataclass

from hydra.utils import instantiate
from omegaconf import DictConfig, open_dict

from pipeline.cache import Cache, sweep_stale_tmp
from pipeline.context import Context
from pipeline.executor import Executor, Graph
from pipeline.graph import BASELINE_PREFIX, METHOD_PREFIX, experiment_graph
from pipeline.validate import ConfigError, validate
from stages.datasets.loaders import ObjectSpec
from stages.inputs import file_frame
from stages.observations import files_digest, load_user_observation, observation_file


@dataclass
class Outcome:
    """What an experiment produced: per-object metrics of the method and of the baseline, each
    node's key, how many entries each node computed and the wall seconds that took."""

    rows: list[dict]
    prior_rows: list[dict]
    keys: dict[str, str]
    computed: dict[str, int]
    seconds: dict[str, float]


class Experiment:
    """A validated experiment: its config, objects, graph and executor."""

    def __init__(self, cfg: DictConfig, progress: bool = True, graph: Graph | None = None) -> None:
        """Validate and prepare everything that can fail before the first stage runs."""
        validate(cfg)
        self.cfg = cfg
        self.objects: list[ObjectSpec] = instantiate(cfg.dataset, _convert_="all").load()
        spec = instantiate(cfg.backbone)
        spec.check()
        spec.check_view_size(cfg.render.size)
        with open_dict(cfg):
            cfg.backbone.fingerprint = spec.weights_fingerprint()
        self._hash_observation_files()
        sweep_stale_tmp(cfg.paths.cache)
        self.graph = graph or experiment_graph(cfg)
        self.executor = Executor(self.graph, Context(cfg, progress), self.objects, Cache(cfg.paths.cache))

    def _hash_observation_files(self) -> None:
        """With observations=files: every object's file found, read and checked (what was dropped
        is counted per file), and their content hashed into the config (what the sampling
        stage's key reads), before any work."""
        obs = self.cfg.observations
        self.observation_counts: dict[str, dict[str, int]] = {}
        if obs.source != "files":
            return
        frames = self._file_frames()
        files = [observation_file(obs.root, o.object_id) for o in self.objects]
        digest = files_digest(files)
        if frames is not None:
            digest = hashlib.sha256(f"{digest}:{json.dumps(frames, sort_keys=True)}".encode()).hexdigest()
        with open_dict(self.cfg):
            self.cfg.observations.content_sha256 = digest
            self.cfg.observations.to_canonical = frames
        for spec, path in zip(self.objects, files):
            rays = load_user_observation(path, file_frame(self.cfg, spec.object_id))
            self.observation_counts[spec.object_id] = {"file": path.name, **rays.counts()}

    def _file_frames(self) -> dict[str, list[list[float]]] | None:
        """With ``observations.frame=mesh``: each object's similarity from its mesh file's frame to
        the canonical frame (what moves its observation file); None in the canonical frame."""
        if self.cfg.observations.frame != "mesh":
            return None
        generated = [spec.object_id for spec in self.objects if spec.to_canonical is None]
        if generated:
            raise ConfigError(f"observations.frame=mesh: dataset {self.cfg.dataset.name}'s objects are not read from "
                              f"mesh files ({generated[0]} has no file frame); use a dataset of mesh files (mesh_folder, "
                              "gso30) or observations.frame=canonical")
        return {spec.object_id: spec.to_canonical().tolist() for spec in self.objects}

    @property
    def context(self) -> Context:
        """The experiment's context (config and shared resources such as the backbone)."""
        return self.executor.ctx

    def run(self) -> Outcome:
        """Run (or reuse) every node; the method's and the baseline's per-object metrics."""
        ex = self.executor
        ex.run()
        return Outcome(ex.rows(METHOD_PREFIX), ex.rows(BASELINE_PREFIX), ex.keys, ex.computed, ex.seconds)

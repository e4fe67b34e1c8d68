"""The declaration of a pipeline stage: what it reads from the config, what it needs, what it writes.

A stage's cache key is derived from what it declares here and from the source code it runs (see
`pipeline.cache.stage_key` and `pipeline.sources`), so the declaration is the single place in the
config that decides when an artifact is reused.

The stage protocol. Every stage module under `stages/` exports the same three things, and the
generic executor (`pipeline.executor`) needs nothing else:

    STAGE: Stage                       the declaration (or `stage(cfg) -> Stage` when what the
                                       stage reads depends on a component, e.g. the method)
    compute(ctx, objects, upstream, out_dirs) -> None
                                       write each object's declared files into its out_dir;
                                       `upstream` maps each name in `needs` to the loaded
                                       artifacts of those objects, in order
    load(entry: Path) -> artifact      read one object's entry back as a typed artifact

Optionally `run_figures(artifacts, out_dir) -> list[Path]` draws figures of a whole run (the
tracking logs them next to the per-object sheets of `Stage.figures`).
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from typing import Any

from omegaconf import DictConfig, ListConfig, OmegaConf
from omegaconf.errors import MissingMandatoryValue

_NAME_RE = re.compile(r"^[A-Za-z_][A-Za-z0-9_]*$")
_KEY_RE = re.compile(r"^[A-Za-z_][A-Za-z0-9_]*(\.[A-Za-z0-9_]+)*$")
# Config roots that must never define an artifact: run locations, MLflow settings, Hydra's own node.
FORBIDDEN_READ_ROOTS = ("hydra", "paths", "tracking")
_MISSING = object()


@dataclass(frozen=True)
class Stage:
    """A stage of the batch pipeline, declared once next to the code that implements it.

    Attributes:
        name: folder-safe identifier, e.g. "render_observations".
        version: bumped by hand when what it writes changes for a reason its Python source cannot
            show (a data file or C kernel it reads; the source itself enters the key through
            `pipeline.sources`); invalidates its cache and, through the upstream keys, everything
            downstream.
        reads: dotted config keys whose resolved values define the output, e.g.
            ("dataset.name", "render.resolution", "seed"). Keys under hydra, paths or tracking are
            refused: where outputs go and how runs are logged never change what is computed.
        needs: names of the upstream stages whose keys enter this stage's key.
        writes: relative file names every per-object cache entry must contain.
        doc: one line for humans (summaries, --help).
        batch: config key holding how many objects one `compute` call may take (None: one).
            It never enters the key: batching must not change what is computed.
        figures: per-object PNG files the stage may write (a subset of what it writes, not
            required); the tracking logs them as labelled sheets.
        shapes: per-object mesh files among ``writes`` that are a branch's result (the decoded
            shape); with ``tracking.log_meshes`` the tracking logs them, one per object.
        shapes_frame: the frame those meshes are in (a phrase: "the canonical frame"), for the lines
            and logs that point to them.
    """

    name: str
    version: int
    reads: tuple[str, ...]
    needs: tuple[str, ...] = ()
    writes: tuple[str, ...] = ()
    doc: str = ""
    batch: str | None = None
    figures: tuple[str, ...] = ()
    shapes: tuple[str, ...] = ()
    shapes_frame: str = "the canonical frame"

    def __post_init__(self) -> None:
        """Coerce lists to tuples and refuse declarations that would make keys ambiguous."""
        for field in ("reads", "needs", "writes", "figures", "shapes"):
            object.__setattr__(self, field, tuple(getattr(self, field)))
        if not _NAME_RE.match(self.name):
            raise ValueError(f"stage name {self.name!r} is not an identifier")
        if isinstance(self.version, bool) or not isinstance(self.version, int) or self.version < 0:
            raise ValueError(f"stage {self.name}: version must be a non-negative int, got {self.version!r}")
        _check_unique(self.name, "reads", self.reads)
        _check_unique(self.name, "needs", self.needs)
        _check_unique(self.name, "writes", self.writes)
        for key in self.reads:
            _check_read_key(self.name, key)
        for dep in self.needs:
            if not _NAME_RE.match(dep) or dep == self.name:
                raise ValueError(f"stage {self.name}: bad upstream stage name {dep!r}")
        for file_name in (*self.writes, *self.figures):
            _check_relative_file(self.name, file_name)
        undeclared = sorted(set(self.shapes) - set(self.writes))
        if undeclared:
            raise ValueError(f"stage {self.name}: shapes {undeclared} are not among the files it writes")
        if self.batch is not None:
            _check_read_key(self.name, self.batch)


def _check_unique(stage: str, field: str, values: tuple[str, ...]) -> None:
    """Refuse duplicates: they hint at a copy-paste error in the declaration."""
    duplicates = sorted({v for v in values if values.count(v) > 1})
    if duplicates:
        raise ValueError(f"stage {stage}: duplicate entries in {field}: {duplicates}")


def _check_read_key(stage: str, key: str) -> None:
    """A read key is a dotted path outside the roots that must never define an artifact."""
    if not isinstance(key, str) or not _KEY_RE.match(key):
        raise ValueError(f"stage {stage}: read key {key!r} is not a dotted config key")
    if key.split(".", 1)[0] in FORBIDDEN_READ_ROOTS:
        raise ValueError(f"stage {stage}: read key {key!r} is under {FORBIDDEN_READ_ROOTS}, which never enter a key")


def _check_relative_file(stage: str, file_name: str) -> None:
    """A written file is a relative path inside the entry folder, not hidden, without '..'."""
    parts = file_name.split("/")
    if not file_name or file_name.startswith("/") or any(p in ("", ".", "..") or p.startswith(".") for p in parts):
        raise ValueError(f"stage {stage}: written file {file_name!r} must be a plain relative path")


def read_params(stage: Stage, cfg: DictConfig) -> dict[str, Any]:
    """Resolve every key the stage declares in `cfg`, as plain Python values keyed by dotted key.

    Containers are converted with interpolations resolved. A declared key that does not exist, or
    whose value is the mandatory marker '???', raises KeyError naming the stage and the key: a
    declaration that does not match the config is a programming error and must be loud.
    """
    params: dict[str, Any] = {}
    for key in stage.reads:
        try:
            value = OmegaConf.select(cfg, key, default=_MISSING, throw_on_missing=True)
            if isinstance(value, (DictConfig, ListConfig)):
                value = OmegaConf.to_container(value, resolve=True, throw_on_missing=True)
        except MissingMandatoryValue as exc:
            raise KeyError(f"stage {stage.name}: config key {key!r} holds an unset mandatory value ('???')") from exc
        if value is _MISSING:
            raise KeyError(f"stage {stage.name}: declared config key {key!r} does not exist")
        params[key] = value
    return params

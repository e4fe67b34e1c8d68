"""The code in a stage's key (`pipeline.sources`): an edit to a user's own component or to the
project's science recomputes what it changes, a comment or docstring edit recomputes nothing,
an installed package enters by its version and the plumbing never."""
from __future__ import annotations

import importlib
import json
import os
import subprocess
import sys
import textwrap
import types
from collections.abc import Iterator
from pathlib import Path

import pytest
from hydra.utils import instantiate
from omegaconf import OmegaConf

from pipeline.cache import Cache, stage_key
from pipeline.context import Context
from pipeline.executor import Executor, Graph, Node
from pipeline.sources import source_digest, source_files, target_modules
from pipeline.stage import Stage
from tests.pipeline.test_executor import Obj

SCALE = Stage("scale", 1, reads=("component",), writes=("value.json",))


def _write(path: Path, text: str) -> None:
    """Write a module and move its mtime on, as a later edit would (filesystems with coarse clocks)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    stamp = path.stat().st_mtime_ns + 10**9 if path.exists() else None
    path.write_text(textwrap.dedent(text))
    if stamp is not None:
        os.utime(path, ns=(stamp, stamp))


@pytest.fixture
def user_package(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Iterator[Path]:
    """A user's package outside the project, on sys.path: a schedule whose factor a helper gives
    (and a module only type checkers import)."""
    root = tmp_path / "userlib"
    _write(root / "myguidance" / "__init__.py", "")
    _write(root / "myguidance" / "helpers.py", "FACTOR = 2.0\n")
    _write(root / "myguidance" / "typing_only.py", "Hint = float\n")
    _write(root / "myguidance" / "schedule.py", """\
        '''A user's guidance schedule.'''
        from typing import TYPE_CHECKING

        from myguidance.helpers import FACTOR

        if TYPE_CHECKING:
            from myguidance.typing_only import Hint


        class Doubling:
            '''Twice the time.'''

            def __call__(self, t: float) -> float:
                return FACTOR * t
        """)
    monkeypatch.syspath_prepend(str(root))
    yield root
    _forget_user_package()


def _forget_user_package() -> None:
    """Drop the user's package from the loaded modules, as a new process would start."""
    for name in [n for n in sys.modules if n.split(".")[0] == "myguidance"]:
        del sys.modules[name]


def _key(cfg_component: dict) -> str:
    """The key of a stage reading ``component`` under a config holding it."""
    return str(stage_key(SCALE, OmegaConf.create({"component": cfg_component}), module=__name__))


def test_a_users_component_edit_changes_the_key_and_a_comment_does_not(user_package: Path) -> None:
    component = {"_target_": "myguidance.schedule.Doubling"}
    before = _key(component)
    schedule = user_package / "myguidance" / "schedule.py"
    text = schedule.read_text()
    _write(schedule, text.replace("'''Twice the time.'''", "'''Two times t.'''  # reworded"))
    assert _key(component) == before
    _write(schedule, text.replace("FACTOR * t", "FACTOR * t * t"))
    edited = _key(component)
    assert edited != before
    _write(user_package / "myguidance" / "helpers.py", "FACTOR = 3.0\n")
    assert _key(component) != edited


def test_what_a_users_module_reaches(user_package: Path) -> None:
    files = source_files(["myguidance.schedule"])
    assert set(files) == {"myguidance.schedule", "myguidance.helpers"}
    assert files["myguidance.helpers"] == (user_package / "myguidance" / "helpers.py").resolve()


def test_installed_libraries_enter_by_version_and_the_plumbing_never() -> None:
    """A target in an installed package (one's own, installed without -e) is its release; what
    the standard library or the plumbing holds adds nothing."""
    assert source_files(["pipeline.executor", "hydra.utils", "torch.nn"]) == {}
    assert source_digest(["json", "pipeline.cache", "pipeline"]) == source_digest([])
    assert source_digest(["torch.nn"]) == source_digest(["torch.functional", "json"]) != source_digest([])
    assert source_digest(["torch.nn"]) != source_digest(["omegaconf"])


def test_the_science_a_method_reaches() -> None:
    files = source_files(["stages.methods.ours"])
    assert {"stages.methods.ours", "stages.methods.guided", "stages.guidance.ray_likelihood"} <= set(files)
    assert not any(name.startswith("pipeline") for name in files)
    assert "stages.metrics.scoring" not in files
    assert source_digest(["stages.methods.ours"]) != source_digest(["stages.methods.prior"])


def test_targets_are_found_wherever_the_params_hold_them() -> None:
    params = {"method": {"_target_": "stages.methods.ours.Ours", "name": "ours"},
              "guidance": {"schedules": {"c": {"_target_": "stages.guidance.schedules.Constant"}},
                           "list": [{"_target_": "myguidance.schedule.Doubling"}]},
              "backbone._target_": "stages.backbones.tiny.backbone.TinySpec", "seed": 0}
    assert target_modules(params) == {"stages.methods.ours", "stages.guidance.schedules", "myguidance.schedule",
                                      "stages.backbones.tiny.backbone"}


def _compute(ctx, objects, upstream, out_dirs) -> None:
    """The toy stage: the component called at t = 0.5."""
    value = instantiate(ctx.cfg.component)(0.5)
    for out in out_dirs:
        (out / "value.json").write_text(json.dumps(value))


def test_a_rerun_after_editing_a_users_component_recomputes(user_package: Path, tmp_path: Path) -> None:
    """The executor's key holds the code: before, the edited schedule's run reused the entries."""
    module = types.ModuleType(__name__ + "_toy")
    module.STAGE, module.compute = SCALE, _compute
    module.load = lambda entry: types.SimpleNamespace(metrics={"v": json.loads((entry / "value.json").read_text())})
    cfg = OmegaConf.create({"component": {"_target_": "myguidance.schedule.Doubling"}})

    def run() -> tuple[list[dict], dict]:
        executor = Executor(Graph((Node("scale", module),), {"": "scale"}), Context(cfg, progress=False),
                            [Obj("a")], Cache(tmp_path / "cache"))
        executor.run()
        return executor.rows(), executor.computed

    assert run() == ([{"object": "a", "v": 1.0}], {"scale": 1})
    assert run() == ([{"object": "a", "v": 1.0}], {"scale": 0})
    _write(user_package / "myguidance" / "helpers.py", "FACTOR = 4.0\n")
    _forget_user_package()
    assert run() == ([{"object": "a", "v": 2.0}], {"scale": 1})


def test_the_digest_is_the_same_in_a_fresh_process_elsewhere(tmp_path: Path) -> None:
    """Keys must agree across processes (parallel jobs share entries): a process started in another
    folder, which has imported none of the modules, finds the same files."""
    roots = ["stages.sample", "stages.methods.ours", "stages.align_score"]
    for name in roots:
        importlib.import_module(name)
    assert len(source_files(roots)) > 10 and source_digest(roots) != source_digest([])
    code = f"from pipeline.sources import source_digest; print(source_digest({roots!r}))"
    fresh = subprocess.run([sys.executable, "-c", code], cwd=tmp_path, capture_output=True, text=True, check=True)
    assert fresh.stdout.strip() == source_digest(roots)

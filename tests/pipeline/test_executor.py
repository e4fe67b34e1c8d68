"""The generic executor on a toy two-stage graph: keys, reuse, batching, replaced config values,
all-or-nothing batches and artifact release, without any science."""
from __future__ import annotations

import json
import multiprocessing
import os
import time
import types
from dataclasses import dataclass
from pathlib import Path

import pytest
from omegaconf import OmegaConf

from pipeline.cache import Cache
from pipeline.context import Context
from pipeline.executor import Executor, Graph, Node
from pipeline.stage import Stage
from pipeline.summary import seconds_line

CALLS: list[tuple[str, list[str]]] = []


@dataclass
class Obj:
    object_id: str

    @property
    def entry(self) -> str:
        return self.object_id


def _module(name: str, stage: Stage, compute, load) -> types.ModuleType:
    module = types.ModuleType(name)
    module.STAGE, module.compute, module.load = stage, compute, load
    return module


def _count_compute(ctx, objects, upstream, out_dirs):
    CALLS.append(("count", [o.object_id for o in objects]))
    for o, out in zip(objects, out_dirs):
        (out / "n.json").write_text(json.dumps(len(o.object_id) * ctx.cfg.scale))


def _double_compute(ctx, objects, upstream, out_dirs):
    CALLS.append(("double", [o.object_id for o in objects]))
    if ctx.cfg.fail_on in [o.object_id for o in objects]:
        raise ValueError("boom")
    for n, out in zip(upstream["count"], out_dirs):
        (out / "m.json").write_text(json.dumps(2 * n))


COUNT = _module("toy_count", Stage("count", 1, reads=("scale",), writes=("n.json",)), _count_compute,
                lambda entry: json.loads((entry / "n.json").read_text()))
DOUBLE = _module("toy_double", Stage("double", 1, reads=(), needs=("count",), writes=("m.json",), batch="batch"),
                 _double_compute, lambda entry: types.SimpleNamespace(metrics={"m": json.loads((entry / "m.json").read_text())}))


def _graph(with_second: bool = False) -> Graph:
    nodes = [Node("count", COUNT), Node("double", DOUBLE)]
    if with_second:
        nodes += [Node("count_x10", COUNT, replace={"scale": 10}), Node("double_x10", DOUBLE, {"count": "count_x10"})]
    return Graph(tuple(nodes), {"": "double", "x10_": "double_x10"} if with_second else {"": "double"})


def _executor(tmp_path: Path, graph: Graph, **cfg) -> Executor:
    config = OmegaConf.create({"scale": 1, "batch": 2, "fail_on": None} | cfg)
    return Executor(graph, Context(config, progress=False), [Obj("a"), Obj("bb"), Obj("ccc")], Cache(tmp_path))


def test_keys_reuse_and_batching(tmp_path):
    CALLS.clear()
    ex = _executor(tmp_path, _graph())
    ex.run()
    assert ex.rows() == [{"object": "a", "m": 2}, {"object": "bb", "m": 4}, {"object": "ccc", "m": 6}]
    assert CALLS == [("count", ["a"]), ("count", ["bb"]), ("count", ["ccc"]), ("double", ["a", "bb"]), ("double", ["ccc"])]
    assert ex.computed == {"count": 3, "double": 3}
    CALLS.clear()
    again = _executor(tmp_path, _graph(), batch=3)
    again.run()
    assert CALLS == [] and again.computed == {"count": 0, "double": 0} and again.keys == ex.keys
    assert again.seconds == {"count": 0.0, "double": 0.0}
    changed = _executor(tmp_path, _graph(), scale=2)
    assert changed.resolve()["count"].key != ex.keys["count"]
    assert changed.resolve()["double"].key != ex.keys["double"]


def test_a_second_instance_computes_under_its_replaced_values(tmp_path):
    ex = _executor(tmp_path, _graph(with_second=True))
    ex.run()
    assert [r["m"] for r in ex.rows("x10_")] == [20, 40, 60]
    assert ex.keys["count_x10"] != ex.keys["count"]


def test_a_failing_batch_publishes_nothing_of_itself(tmp_path):
    ex = _executor(tmp_path, _graph(), fail_on="ccc")
    with pytest.raises(ValueError, match="boom") as info:
        ex.run()
    assert any("double for ccc" in note for note in info.value.__notes__)
    done = sorted(p.parent.name for p in tmp_path.glob("double/*/*/manifest.json"))
    assert done == ["a", "bb"] and not list(tmp_path.glob("double/*/.tmp-*"))


def test_artifacts_of_a_node_are_released_once_its_readers_ran(tmp_path):
    ex = _executor(tmp_path, _graph())
    ex.run()
    assert "count" not in ex._loaded
    ex.rows()
    assert set(ex._loaded) == {"double"}
    assert ex.resolve().keys() == ex.runs.keys()


def test_the_heap_is_trimmed_after_every_node_after_its_inputs_are_released(tmp_path, monkeypatch):
    ex = _executor(tmp_path, _graph())
    trims = []
    monkeypatch.setattr("pipeline.executor.return_free_heap", lambda: trims.append(set(ex._loaded)))
    ex.run()
    assert trims == [set(), set()]   # the second: "count", read by "double", already released


def test_a_graph_refuses_unknown_or_later_providers():
    with pytest.raises(ValueError, match="does not run before it"):
        Graph((Node("double", DOUBLE, {"count": "count"}), Node("count", COUNT)))
    with pytest.raises(ValueError, match="duplicate node"):
        Graph((Node("count", COUNT), Node("count", COUNT)))


def test_an_optional_node_runs_only_when_a_later_node_reads_it(tmp_path):
    unread = Graph((Node("count", COUNT, optional=True), Node("other", COUNT, replace={"scale": 3})))
    ex = _executor(tmp_path, unread)
    ex.run()
    assert set(ex.runs) == {"other"} and set(ex.resolve()) == {"other"}
    read = _executor(tmp_path, Graph((Node("count", COUNT, optional=True), Node("double", DOUBLE))))
    read.run()
    assert set(read.runs) == {"count", "double"} and set(read.resolve()) == {"count", "double"}


def _slow_compute(ctx, objects, upstream, out_dirs):
    time.sleep(0.05 * len(objects))
    _count_compute(ctx, objects, upstream, out_dirs)


def test_each_node_reports_the_seconds_it_spent_computing(tmp_path):
    slow = _module("toy_slow", Stage("count", 1, reads=("scale",), writes=("n.json",)), _slow_compute, COUNT.load)
    ex = _executor(tmp_path, Graph((Node("count", slow), Node("double", DOUBLE)), {"": "double"}))
    ex.run()
    assert ex.seconds["count"] >= 0.15 > ex.seconds["double"] > 0.0


def test_the_seconds_line_names_the_nodes_that_took_time_largest_first():
    assert seconds_line({"decode": 0.2, "sample": 31.4, "align_score": 4.25}) == "computed in: sample 31 s, align_score 4.2 s"
    assert seconds_line({"sample": 0.0, "decode": 0.0}) == ""


def _marked_slow_compute(ctx, objects, upstream, out_dirs):
    """Compute slowly and leave one mark file per object computed, named by process and object."""
    time.sleep(0.2)
    for o in objects:
        (Path(ctx.cfg.marks) / f"{os.getpid()}-{o.object_id}").touch()
    _count_compute(ctx, objects, upstream, out_dirs)


def _run_parallel_job(root: str, marks: str, barrier) -> None:
    """Child process: one job of a parallel sweep, sharing the store with its sibling."""
    slow = _module("toy_marked", Stage("count", 1, reads=("scale",), writes=("n.json",)), _marked_slow_compute, COUNT.load)
    config = OmegaConf.create({"scale": 1, "batch": 2, "fail_on": None, "marks": marks})
    ex = Executor(Graph((Node("count", slow), Node("double", DOUBLE)), {"": "double"}),
                  Context(config, progress=False), [Obj("a"), Obj("bb"), Obj("ccc")], Cache(root))
    barrier.wait(timeout=30)
    ex.run()
    assert ex.rows() == [{"object": "a", "m": 2}, {"object": "bb", "m": 4}, {"object": "ccc", "m": 6}]
    (Path(marks) / f"{os.getpid()}-computed-{ex.computed['count']}").touch()


def test_parallel_jobs_on_one_store_compute_each_entry_once(tmp_path):
    marks = tmp_path / "marks"
    marks.mkdir()
    ctx = multiprocessing.get_context("spawn")
    barrier = ctx.Barrier(2)
    procs = [ctx.Process(target=_run_parallel_job, args=(str(tmp_path / "store"), str(marks), barrier)) for _ in range(2)]
    for proc in procs:
        proc.start()
    for proc in procs:
        proc.join(timeout=120)
    assert [proc.exitcode for proc in procs] == [0, 0]
    computed = sorted(p.name.split("-", 1)[1] for p in marks.iterdir() if "-computed-" not in p.name)
    assert computed == ["a", "bb", "ccc"]
    counts = sorted(int(p.name.rsplit("-", 1)[1]) for p in marks.iterdir() if "-computed-" in p.name)
    assert sum(counts) == 3

"""`python -m pipeline.figure`: its own settings are checked before any sampling."""
from __future__ import annotations

import pytest

from pipeline.figure import check_figure
from pipeline.validate import ConfigError
from tests.conftest import compose_config


@pytest.mark.parametrize("override, message", [
    ("figure.objects=0", r"figure\.objects=0: must be >= 1"),
    ("figure.size=0", r"figure\.size=0: must be >= 32"),
    ("figure.size=1.5", r"figure\.size=1\.5: must be an integer"),
])
def test_a_figure_that_cannot_be_drawn_is_refused_naming_the_key(override, message):
    with pytest.raises(ConfigError, match=message):
        check_figure(compose_config([override], name="figure").figure)


def test_an_out_below_a_file_or_at_a_folder_is_refused_and_the_default_is_accepted(tmp_path):
    (tmp_path / "notes").write_text("x")
    with pytest.raises(ConfigError, match=r"figure\.out=.*notes is a file, not a folder"):
        check_figure(compose_config([f"figure.out={tmp_path / 'notes' / 'fig.png'}"], name="figure").figure)
    check_figure(compose_config([f"figure.out={tmp_path / 'new' / 'fig.png'}"], name="figure").figure)
    with pytest.raises(ConfigError, match=r"figure\.out=.*: is a folder; give the picture's file name"):
        check_figure(compose_config([f"figure.out={tmp_path}"], name="figure").figure)
    check_figure(compose_config([], name="figure").figure)


def test_a_dataset_smaller_than_the_figure_is_drawn_whole(tmp_path):
    """figure.objects=4 (the default) on a folder of two meshes was refused naming
    dataset.num_objects, a key the user never set; now the figure shows both. A num_objects the
    user gives still caps it and is still checked by the experiment."""
    import trimesh

    from pipeline.figure import figure_object_count

    for name in ("a", "b"):
        (tmp_path / name).mkdir()
        trimesh.creation.box([0.3, 0.2, 0.1]).export(tmp_path / name / "m.obj")
    folder = ["dataset=mesh_folder", f"dataset.root={tmp_path}"]
    assert figure_object_count(compose_config(folder, name="figure")) == 2
    assert figure_object_count(compose_config([*folder, "dataset.num_objects=1"], name="figure")) == 1
    assert figure_object_count(compose_config([*folder, "dataset.num_objects=5"], name="figure")) == 4
    assert figure_object_count(compose_config([], name="figure")) == 4
    assert figure_object_count(compose_config(["figure.objects=40"], name="figure")) == 30


def test_the_figure_goes_to_the_outputs_folder_unless_told_otherwise(tmp_path):
    """By default the picture lands under paths.outputs: a figure of one's own data or of a
    debug run replaced the README's tracked docs/figures/overview.png."""
    from pathlib import Path

    from pipeline.config import REPO_ROOT

    cfg = compose_config([f"paths.outputs={tmp_path}"], name="figure")
    assert Path(cfg.figure.out) == tmp_path / "figures" / "overview.png"
    assert not Path(compose_config([], name="figure").figure.out).is_relative_to(REPO_ROOT / "docs")

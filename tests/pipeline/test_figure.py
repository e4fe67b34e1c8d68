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

"""An empty or blank path option is an error for every command that writes (it would mean '.')."""
import os

import pytest
from typer.testing import CliRunner

from datagen.cli import app


@pytest.mark.parametrize("args, option", [
    (["synth", "--out", ""], "--out"),
    (["run", "indoor", "--out", " "], "--out"),
    (["render", "--out", "\t"], "--out"),
    (["pair", ""], "DIR"),
    (["export", "extremerotation", "somewhere", "--dest", ""], "--dest"),
])
def test_blank_output_path_is_one_line_exit_2(args, option, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    r = CliRunner().invoke(app, args)
    assert r.exit_code == 2, r.output
    assert f"{option} " in r.output and "empty path is not allowed" in r.output
    assert len(r.output.strip().splitlines()) == 1
    assert os.listdir(tmp_path) == []  # nothing written into the current folder

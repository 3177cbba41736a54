"""No command writes, renames or deletes through a symbolic link it did not make (issue 16, item 1).

DIR/pairs.work may link to a scratch disk (it can need gigabytes): `pair` then works in a folder of
its own there and touches nothing else; every other folder a command writes into inside a dataset
folder (views/, parts/, pairs/, panoramas/, an export's pano folders) and the lock file are refused,
in one line, when they are links.
"""
from __future__ import annotations

import hashlib
import shutil
from pathlib import Path

import pytest
from typer.testing import CliRunner

from datagen import DatagenError
from datagen.cli import app
from datagen.pairs.stage import pair_dataset
from datagen.pairs.work import WORK_DIR, work_folder
from datagen.storage import LOCK_NAME

from pair_support import make_views_dir, street

PAIR = ["--pairs-per-pano", "8", "--test-pairs", "10", "--shard-size", "30", "--workers", "2"]
KW = dict(pairs_per_pano=8, test_pairs=10, shard_size=30, workers=1, progress=False)


def cli(*args):
    return CliRunner().invoke(app, [str(a) for a in args])


def files(d: Path) -> dict[str, str]:
    """sha256 of every file under d; links are listed, not followed."""
    out = {}
    for p in sorted(d.rglob("*")):
        if p.is_symlink():
            out[str(p.relative_to(d))] = "-> " + str(p.readlink())
        elif p.is_file():
            out[str(p.relative_to(d))] = hashlib.sha256(p.read_bytes()).hexdigest()
    return out


def someone_elses(folder: Path) -> dict[str, str]:
    """A folder of files this command did not make (one in a subfolder); their hashes."""
    (folder / "sub").mkdir(parents=True)
    (folder / "notes.txt").write_text("not datagen's")
    (folder / "train-000000.tar").write_bytes(b"another dataset's shard")
    (folder / "sub" / "runs").write_text("a name datagen uses, in someone else's folder")
    return files(folder)


@pytest.fixture(scope="module")
def views(tmp_path_factory):
    return make_views_dir(tmp_path_factory.mktemp("links"), street(), views_per_pano=12)


@pytest.fixture(scope="module")
def reference(views, tmp_path_factory):
    d = tmp_path_factory.mktemp("ref") / "d"
    shutil.copytree(views, d)
    res = cli("pair", d, *PAIR)
    assert res.exit_code == 0, res.output
    return files(d)


def _copy(views, where: Path) -> Path:
    shutil.copytree(views, where)
    return where


def _interrupted_in_the_shard_wave(d: Path, monkeypatch) -> None:
    """A pair run stopped after its work files are written (as a kill would leave it)."""
    def killed(unit):
        raise KeyboardInterrupt
    monkeypatch.setattr("datagen.pairs.stage.write_shard_unit", killed)
    with pytest.raises(KeyboardInterrupt):
        pair_dataset(d, **KW)
    monkeypatch.undo()


def test_pairs_work_on_a_scratch_disk(views, reference, tmp_path, monkeypatch):
    """pairs.work links to a scratch folder holding other files: the work goes into a folder of its
    own there, resumes from it, and at the end only that folder is gone (the link and the other
    files stay); the dataset is byte for byte the one paired without the link."""
    d = _copy(views, tmp_path / "d")
    scratch = tmp_path / "scratch"
    theirs = someone_elses(scratch)
    (d / WORK_DIR).symlink_to(scratch)
    _interrupted_in_the_shard_wave(d, monkeypatch)
    own = scratch / Path(work_folder(d)).name
    assert sorted(p.name for p in (own / "runs").iterdir()) == ["bucket-000000.arrow"]
    assert {k: v for k, v in files(scratch).items() if not k.startswith(own.name)} == theirs
    res = cli("pair", d, *PAIR)
    assert res.exit_code == 0, res.output
    assert files(scratch) == theirs and (d / WORK_DIR).is_symlink()
    assert {k: v for k, v in files(d).items() if k != WORK_DIR} == reference


def test_two_datasets_share_one_scratch_folder(views, reference, tmp_path, monkeypatch):
    """Two datasets whose pairs.work link to the same folder: each works in its own folder there; one
    finishing (and removing its work) leaves the other's unfinished work alone, which then resumes."""
    scratch = tmp_path / "scratch"
    theirs = someone_elses(scratch)
    a, b = _copy(views, tmp_path / "a"), _copy(views, tmp_path / "b")
    for d in (a, b):
        (d / WORK_DIR).symlink_to(scratch)
    _interrupted_in_the_shard_wave(a, monkeypatch)
    a_work = files(Path(work_folder(a)))
    assert a_work and work_folder(a) != work_folder(b)
    res = cli("pair", b, *PAIR, "--seed", "3")
    assert res.exit_code == 0, res.output
    assert files(Path(work_folder(a))) == a_work  # untouched by b's run and its clean-up
    res = cli("pair", a, *PAIR)
    assert res.exit_code == 0, res.output
    assert files(scratch) == theirs
    assert {k: v for k, v in files(a).items() if k != WORK_DIR} == reference


def test_removing_a_work_folder_never_follows_a_link(views, tmp_path, monkeypatch):
    """A link planted inside the work folder, and a plan that changed: the work folder is removed,
    the link with it, and what the link points at is left as it was."""
    d = _copy(views, tmp_path / "d")
    _interrupted_in_the_shard_wave(d, monkeypatch)
    elsewhere = tmp_path / "elsewhere"
    theirs = someone_elses(elsewhere)
    (Path(work_folder(d)) / "cells" / "more").symlink_to(elsewhere)
    pair_dataset(d, **dict(KW, seed=5), overwrite=True)  # another plan: the old work folder goes
    assert not (d / WORK_DIR).exists()
    assert files(elsewhere) == theirs


def test_links_a_command_would_write_through_are_refused(views, tmp_path):
    """views/, pairs/, a work subfolder and the lock file as links: one line naming the link, exit 2,
    and nothing changes where they point."""
    elsewhere = tmp_path / "elsewhere"
    theirs = someone_elses(elsewhere)
    cases = []
    d = _copy(views, tmp_path / "pairs-link")
    shutil.rmtree(d / "pairs", ignore_errors=True)
    (d / "pairs").symlink_to(elsewhere)
    cases.append((d / "pairs", cli("pair", d, *PAIR, "--overwrite")))
    d = _copy(views, tmp_path / "runs-link")
    (Path(work_folder(d))).mkdir(parents=True)
    (Path(work_folder(d)) / "runs").symlink_to(elsewhere)
    cases.append((Path(work_folder(d)) / "runs", cli("pair", d, *PAIR)))
    d = _copy(views, tmp_path / "lock-link")
    (d / LOCK_NAME).symlink_to(elsewhere / "notes.txt")
    cases.append((d / LOCK_NAME, cli("pair", d, *PAIR)))
    d = _copy(views, tmp_path / "work-to-file")
    (d / WORK_DIR).symlink_to(elsewhere / "notes.txt")
    cases.append((d / WORK_DIR, cli("pair", d, *PAIR)))
    out = tmp_path / "render-out"
    out.mkdir()
    (out / "views").symlink_to(elsewhere)
    cases.append((out / "views", cli("render", "--out", out, "--views-per-pano", 2, "--size", 32, "--workers", 1)))
    for link, res in cases:
        lines = res.output.strip().splitlines()
        assert res.exit_code == 2 and len(lines) == 1 and str(link) in lines[0], (link, res.output)
        assert "link" in lines[0], res.output
        assert files(elsewhere) == theirs, link
        assert not list(elsewhere.rglob("*.tmp-*"))


def test_export_and_synth_refuse_links(views, tmp_path):
    d = _copy(views, tmp_path / "d")
    pair_dataset(d, **KW)
    elsewhere = tmp_path / "elsewhere"
    theirs = someone_elses(elsewhere)
    dest = tmp_path / "dest"
    dest.mkdir()
    (dest / "p00").symlink_to(elsewhere)
    res = cli("export", "extremerotation", d, "--dest", dest)  # a --dest holding files export did not write
    assert res.exit_code == 2 and "not written by an export" in res.output, res.output
    res = cli("export", "extremerotation", d, "--dest", dest, "--overwrite")  # over files, never through a link
    assert res.exit_code == 2 and str(dest / "p00") in res.output and "link" in res.output, res.output
    assert files(elsewhere) == theirs and files(dest) == {"p00": f"-> {elsewhere}"}
    out = tmp_path / "synth"
    out.mkdir()
    (out / "panoramas").symlink_to(elsewhere)
    (elsewhere / "synth_street_0_0_000.jpg").write_bytes(b"not a panorama of this run")
    theirs = files(elsewhere)
    res = cli("synth", "--out", out, "--n-panos", 1, "--n-scenes", 1, "--width", 64, "--workers", 1)
    assert res.exit_code == 2 and str(out / "panoramas") in res.output and "link" in res.output, res.output
    assert files(elsewhere) == theirs


def test_remove_tree_refuses_a_link(tmp_path):
    from datagen import storage
    elsewhere = tmp_path / "elsewhere"
    theirs = someone_elses(elsewhere)
    (tmp_path / "link").symlink_to(elsewhere)
    with pytest.raises(DatagenError, match="is a symbolic link"):
        storage.remove_tree(tmp_path / "link")
    with pytest.raises(DatagenError, match="is a symbolic link"):
        storage.remove_temporaries(tmp_path / "link")
    assert files(elsewhere) == theirs

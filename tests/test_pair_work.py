"""A resumed `pair` takes only work files its own plan made (issue 16, items 6 and 12).

Each work file carries a stamp in its schema metadata: its kind and the sha256 of the plan.json it
was written under. A file of another run (another seed), of another kind, of no stamp, or unreadable
is redone, so the resumed dataset is byte for byte the uninterrupted one.
"""
from __future__ import annotations

import hashlib
import json
import shutil
from pathlib import Path

import pyarrow as pa
import pytest
from typer.testing import CliRunner

from datagen.cli import app
from datagen.pairs.stage import pair_dataset
from datagen.pairs.work import STAMP_KEY, work_folder, work_path
from pair_support import make_views_dir, street

KW = dict(max_translation=10.0, pairs_per_pano=8, cross_pairs_per_pano=8, test_pairs=30, shard_size=40,
          workers=1, progress=False, seed=7)
ARGS = ["--max-translation", "10", "--pairs-per-pano", "8", "--cross-pairs-per-pano", "8", "--test-pairs", "30",
        "--shard-size", "40", "--workers", "1", "--seed", "7"]


def outputs(d: Path) -> dict[str, bytes]:
    return {str(p.relative_to(d)): p.read_bytes() for p in sorted(d.rglob("*"))
            if p.is_file() and "pairs.work" not in p.parts}


@pytest.fixture(scope="module")
def views(tmp_path_factory):
    return make_views_dir(tmp_path_factory.mktemp("work"), street(), views_per_pano=12)


@pytest.fixture(scope="module")
def reference(views, tmp_path_factory):
    d = tmp_path_factory.mktemp("ref") / "d"
    shutil.copytree(views, d)
    pair_dataset(d, **KW)
    return outputs(d)


def interrupted(views, where: Path, monkeypatch, **kw) -> Path:
    """A copy of the views paired until the shard wave, then stopped: its work files are all there."""
    shutil.copytree(views, where)

    def killed(unit):
        raise KeyboardInterrupt
    monkeypatch.setattr("datagen.pairs.stage.write_shard_unit", killed)
    with pytest.raises(KeyboardInterrupt):
        pair_dataset(where, **{**KW, **kw})
    monkeypatch.undo()
    return where


def work_file(d: Path, kind: str, i: int = 0) -> Path:
    return Path(work_path(d, kind, i))


def resume(d: Path):
    res = CliRunner().invoke(app, ["pair", str(d), *ARGS])
    assert res.exit_code == 0, res.output
    return res


def test_work_files_carry_their_plans_stamp(views, tmp_path, monkeypatch):
    d = interrupted(views, tmp_path / "d", monkeypatch)
    plan = hashlib.sha256((Path(work_folder(d)) / "plan.json").read_bytes()).hexdigest()
    for kind in ("cells", "buckets", "runs"):
        paths = sorted((Path(work_folder(d)) / kind).iterdir())
        assert paths
        for p in paths:
            stamp = json.loads(pa.ipc.open_file(pa.memory_map(str(p))).schema.metadata[STAMP_KEY])
            assert stamp == {"kind": kind, "plan": plan}, p


def test_work_file_of_another_seed_is_redone(views, reference, tmp_path, monkeypatch):
    """A run file of a seed-0 run in a seed-7 run's work folder (same names, same sizes of plan):
    redone, not taken; the result is the seed-7 dataset."""
    d = interrupted(views, tmp_path / "d", monkeypatch)
    other = interrupted(views, tmp_path / "other", monkeypatch, seed=0)
    for kind in ("runs", "buckets"):
        assert work_file(d, kind).read_bytes() != work_file(other, kind).read_bytes()
    shutil.copy(work_file(other, "runs"), work_file(d, "runs"))
    resume(d)
    assert outputs(d) == reference


@pytest.mark.parametrize("planted", ["cells file as a run", "run file as a draw", "foreign arrow", "truncated"])
def test_work_file_of_another_kind_or_damaged_is_redone(views, reference, tmp_path, monkeypatch, planted):
    """A valid Arrow file of the wrong kind, one of no stamp, or a damaged one: redone, never a
    KeyError or a traceback."""
    d = interrupted(views, tmp_path / "d", monkeypatch)
    if planted == "cells file as a run":
        shutil.copy(work_file(d, "cells"), work_file(d, "runs"))
    elif planted == "run file as a draw":
        shutil.copy(work_file(d, "runs"), work_file(d, "buckets"))
    elif planted == "foreign arrow":
        t = pa.table({"_key": pa.array([1, 2], pa.uint64()), "x": [1.0, 2.0]})
        with pa.ipc.new_file(str(work_file(d, "buckets")), t.schema) as w:
            w.write_table(t)
    else:
        data = work_file(d, "runs").read_bytes()
        work_file(d, "runs").write_bytes(data[:len(data) // 2])
    resume(d)
    assert outputs(d) == reference


def _result_file(tmp_path, result, metadata=None) -> Path:
    from datagen.pairs.work import write_batches
    (tmp_path / "w" / "buckets").mkdir(parents=True)
    (tmp_path / "w" / "plan.json").write_text("{}")
    path = tmp_path / "w" / "buckets" / "unit-000000.arrow"
    schema = pa.schema([("x", pa.int64())])
    write_batches(path, schema, [pa.record_batch([pa.array([1, 2])], schema=schema)], result)
    return path


def test_a_unit_result_keeps_its_arrays_exactly(tmp_path):
    import numpy as np
    from datagen.pairs.work import unit_result
    counts = np.arange(4096 * 12, dtype=np.int64).reshape(4096, 2, 2, 3) * (2 ** 40 + 1)
    path = _result_file(tmp_path, {"counts": counts, "views": 7})
    got = unit_result(path)
    assert got["views"] == 7 and got["counts"].dtype == np.int64 and got["counts"].shape == counts.shape
    assert np.array_equal(got["counts"], counts)


@pytest.mark.parametrize("damage", ["bytes", "dtype", "shape"])
def test_a_damaged_result_array_is_one_line_naming_the_file(tmp_path, damage):
    """A work file whose result's array bytes, dtype or shape do not hold together: DatagenError
    naming the file and the fix, never a numpy reshape error or a wrong count."""
    import numpy as np
    from datagen import DatagenError
    from datagen.pairs import work
    real = work._result_metadata

    def damaged(doc):
        meta = real(doc)
        head = json.loads(meta["result"])
        if damage == "bytes":
            meta["array:counts"] = meta["array:counts"][:-3]
        elif damage == "dtype":
            head["_arrays"]["counts"][0] = "|O"
        else:
            head["_arrays"]["counts"][1] = [4096, 2, 2, 4]
        meta["result"] = json.dumps(head)
        return meta
    work._result_metadata = damaged
    try:
        path = _result_file(tmp_path, {"counts": np.ones((4096, 2, 2, 3), np.int64)})
    finally:
        work._result_metadata = real
    with pytest.raises(DatagenError, match=r"unit-000000\.arrow: work file without its result.*remove pairs\.work/"):
        work.unit_result(path)
